"""The live bridge node ``timo_live``: the running twin in Foxglove over a WebSocket.

Run alone::

    live_bridge [--ros-args -r __ns:=/arm2 -p port:=8765 -p max_rate_hz:=60.0]
    ros2 run timo_live live_bridge

or in a process that already runs the plant and/or the controller (the one-process container)
through :func:`start`.  It serves (:mod:`timo_live.server`):

* every twin topic of its namespace (:data:`timo_msgs_py.topics.TOPICS`) as a Foxglove channel
  (``ros2msg`` schema = the recorder's definition text, ``cdr`` bytes undecoded, simulation-time
  log times, the Time capability fed from ``clock``), every periodic topic thinned to at
  most ``max_rate_hz`` messages a second of wall time, always the newest (per topic:
  ``topic_rates.<topic>``; 0 = everything; ``thinning:=simulation``: the control-rate topics
  on a grid of ``max_rate_hz`` of simulation time instead), each stamp once;
* the parameters of ``timo_plant`` and ``timo_controller`` in its namespace, named as
  ``foxglove_bridge`` names them (``/timo_controller.theta_desired``,
  ``/arm2/timo_plant.duration``), through the nodes' own parameter services;
* the plant's services ``reset`` (std_srvs/Trigger) and ``pause`` (std_srvs/SetBool).

**Message input** is :meth:`LiveBridge.forward` (``relative topic, CDR bytes``).  Alone, raw
DDS subscriptions (``raw=True``) feed it.  In a process that runs some of the twin's roles
(``in_process_roles``: 'plant', 'controller'), the topics whose every publisher is in the
process (:func:`timo_msgs_py.topics.in_process_topics`) are fed by the intra-process hand-off
instead (:func:`timo_msgs_py.intra.subscribe`: the publishing thread hands the bytes over, no
DDS delivery, ~0.3 µs instead of ~8 µs a message); the others still come over DDS.

**Nothing blocks the executor**, nor the WebSocket server: the SDK's callbacks (in its own
threads) answer parameter reads from a cache and queue every ROS call; a 20 ms timer of the
node starts the queued calls (``call_async``) and completes them when their futures are done.
The cache is loaded through ListParameters/GetParameters when a node's services appear and
kept current from ``/parameter_events``, so a change made elsewhere (``ros2 param set``,
another client) reaches the clients subscribed to it.  A set answers at once with the value
as it is, then the node's answer follows: accepted, the new value; refused, a warning status
with the node's reason and the unchanged value.  A service call waits (in the SDK's blocking
pool) for the plant's answer, ``service_timeout`` s at most.

Diagnostics: a ``timo_live`` status on ``diagnostics`` every ``diagnostics_period`` wall s
(clients, messages forwarded and thinned, sent per client, the SDK's slow-client reports) and
the same counts in the log at the end (``live_bridge`` also prints them as one JSON line
``LIVE_REPORT {...}``).

CPU priority (parameter ``cpu_priority``, default ``idle`` when run alone): the bridge
process only uses CPU time the plant and the controller leave over.  (The recorder's default
is ``normal``: a bag must keep up under load; a view that skips frames under load is still
the newest state, thinned.)
"""
from __future__ import annotations

import importlib
import json
import queue
import sys
import threading
import time
from collections.abc import Callable, Iterable

from timo_live.server import (
    DEFAULT_HOST,
    DEFAULT_MAX_RATE,
    DEFAULT_PORT,
    THINNINGS,
    LiveServer,
    ParameterBackend,
    ServiceSpec,
    address_text,
    foxglove_link,
)

NODE_NAME = 'timo_live'


def thinned_topics(thinning: str) -> tuple[str, ...]:
    """The topics thinned: on the wall clock every periodic one (:data:`timo_msgs_py.topics.
    CADENCE`: no screen draws 2 kHz, nor the profiles' 100 Hz of simulation time at several
    times real time); on the simulation-time grid the control-rate ones.  Events and
    diagnostics always pass whole."""
    from timo_msgs_py import topics
    return tuple(topics.CADENCE) if thinning == 'wall' else control_rate_topics()


def _counting(sink: Callable[[bytes], None], received: list[int]) -> Callable[[bytes], None]:
    """A DDS callback that counts what it gives a wall-thinned topic's sink."""
    def on_message(data: bytes) -> None:
        received[0] += 1
        sink(data)
    return on_message


def control_rate_topics() -> tuple[str, ...]:
    """The twin topics published every control period (2 kHz sim): thinned for the live view.
    Profiles, energy and the marker (every profile_decimation periods) pass as they are."""
    from timo_msgs_py import topics
    return (topics.BOUNDARY_STATE, topics.COMMAND, topics.DISTURBANCE,
            topics.CONTROLLER_STATE, topics.CLOCK, topics.BOUNDARY_STATE_TRUE,
            topics.APPLIED_COMMAND)


#: ROS's topic of parameter changes (every node publishes there, whatever its namespace).
PARAMETER_EVENTS = '/parameter_events'
#: Reader depth of the raw DDS subscriptions: 0.5 s at the control rate, as the writers keep,
#: so that a bridge starved of CPU (SCHED_IDLE on a loaded machine) for less than that loses
#: nothing (with 100 a loaded test run lost 25 consecutive samples).
READER_DEPTH = 1000
#: Period (s) of the timer that starts queued ROS calls and completes their futures.
WORK_PERIOD = 0.02
#: Period (s) of the retry of a node whose parameters are not loaded yet.
RELOAD_PERIOD = 0.25


def _message_class(type_name: str):
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


# --- parameter values: ROS <-> Foxglove ------------------------------------------------------

def to_foxglove(name: str, value_msg):
    """A foxglove Parameter named ``name`` from an rcl_interfaces/ParameterValue."""
    from foxglove import Parameter, ParameterType
    from rcl_interfaces.msg import ParameterType as T
    from rclpy.parameter import parameter_value_to_python

    kind = value_msg.type
    if kind == T.PARAMETER_NOT_SET:
        return Parameter(name)
    value = parameter_value_to_python(value_msg)
    if kind == T.PARAMETER_DOUBLE:
        return Parameter(name, value=float(value), type=ParameterType.Float64)
    if kind == T.PARAMETER_DOUBLE_ARRAY:
        return Parameter(name, value=[float(v) for v in value], type=ParameterType.Float64Array)
    if kind == T.PARAMETER_BYTE_ARRAY:
        return Parameter(name, value=bytes(value), type=ParameterType.ByteArray)
    if kind in (T.PARAMETER_BOOL_ARRAY, T.PARAMETER_INTEGER_ARRAY, T.PARAMETER_STRING_ARRAY):
        return Parameter(name, value=list(value))
    return Parameter(name, value=value)


def from_foxglove(value, kind: int | None):
    """An rcl_interfaces/ParameterValue of type ``kind`` (the node's declared type; None:
    inferred) from a client's value; ValueError if the value cannot be that type."""
    from rcl_interfaces.msg import ParameterType as T
    from rcl_interfaces.msg import ParameterValue

    def number(v, integral: bool):
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ValueError(f'{v!r} is not a number')
        if integral:
            if float(v) != int(v):
                raise ValueError(f'{v!r} is not an integer')
            return int(v)
        return float(v)

    if kind is None:
        kind = (T.PARAMETER_BOOL if isinstance(value, bool) else
                T.PARAMETER_INTEGER if isinstance(value, int) else
                T.PARAMETER_DOUBLE if isinstance(value, float) else
                T.PARAMETER_STRING if isinstance(value, str) else
                T.PARAMETER_BYTE_ARRAY if isinstance(value, bytes) else
                T.PARAMETER_DOUBLE_ARRAY if isinstance(value, list) else None)
        if kind is None:
            raise ValueError(f'{value!r} has no ROS parameter type')
    out = ParameterValue(type=kind)
    if kind == T.PARAMETER_BOOL:
        if not isinstance(value, bool):
            raise ValueError(f'{value!r} is not a bool')
        out.bool_value = value
    elif kind == T.PARAMETER_INTEGER:
        out.integer_value = number(value, True)
    elif kind == T.PARAMETER_DOUBLE:
        out.double_value = number(value, False)
    elif kind == T.PARAMETER_STRING:
        if not isinstance(value, str):
            raise ValueError(f'{value!r} is not a string')
        out.string_value = value
    elif kind == T.PARAMETER_BYTE_ARRAY:
        out.byte_array_value = [bytes([b]) for b in bytes(value)]
    elif kind == T.PARAMETER_BOOL_ARRAY:
        out.bool_array_value = [bool(v) for v in value]
    elif kind == T.PARAMETER_INTEGER_ARRAY:
        out.integer_array_value = [number(v, True) for v in value]
    elif kind == T.PARAMETER_DOUBLE_ARRAY:
        out.double_array_value = [number(v, False) for v in value]
    elif kind == T.PARAMETER_STRING_ARRAY:
        out.string_array_value = [str(v) for v in value]
    else:
        raise ValueError(f'parameter type {kind} cannot be set')
    return out


def split_name(full: str) -> tuple[str, str]:
    """``/ns/node.param.sub`` → (``/ns/node``, ``param.sub``): the node is before the first
    dot, as foxglove_bridge splits it (node names cannot hold dots)."""
    node, dot, name = full.partition('.')
    if not dot or not node.startswith('/') or not name:
        raise ValueError(f'{full!r} is not a parameter name of the form /node.parameter')
    return node, name


# --- the ROS side of parameters ----------------------------------------------------------------

class _Work:
    """ROS calls queued by SDK threads, started and completed by the node's timer (the
    executor's thread): no rclpy entity is touched from another thread."""

    def __init__(self) -> None:
        self.queue: queue.SimpleQueue[Callable[[], None]] = queue.SimpleQueue()
        self.inflight: list[tuple[object, Callable[[object], None]]] = []

    def later(self, job: Callable[[], None]) -> None:
        self.queue.put(job)

    def when_done(self, future, then: Callable[[object], None]) -> None:
        self.inflight.append((future, then))

    def run(self) -> None:
        while True:
            try:
                job = self.queue.get_nowait()
            except queue.Empty:
                break
            job()
        if self.inflight:
            pending = []
            for future, then in self.inflight:
                if future.done():
                    then(future)
                else:
                    pending.append((future, then))
            self.inflight = pending


class NodeParameters(ParameterBackend):
    """The parameters of some nodes, for the server: a cache kept by ListParameters,
    GetParameters and ``/parameter_events``; sets through SetParameters."""

    def __init__(self, node, node_names: Iterable[str], server_ref: Callable[[], LiveServer],
                 work: _Work, log) -> None:
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.parameter_client import AsyncParameterClient
        from rclpy.qos import qos_profile_parameter_events

        self._server = server_ref
        self._work = work
        self._log = log
        self._lock = threading.Lock()
        #: full name → rcl_interfaces/ParameterValue
        self.values: dict[str, object] = {}
        namespace = node.get_namespace().rstrip('/')
        self.nodes = [f'{namespace}/{name}' for name in node_names]
        self.clients = {fqn: AsyncParameterClient(node, fqn) for fqn in self.nodes}
        self.loaded: set[str] = set()
        self._loading: set[str] = set()
        self.subscribed: set[str] = set()
        self.refused = 0
        self.accepted = 0
        node.create_subscription(ParameterEvent, PARAMETER_EVENTS, self._on_event,
                                 qos_profile_parameter_events)

    # called in the executor's thread ------------------------------------------------------
    def poll(self) -> None:
        """Load the nodes that are not loaded yet and whose services are up."""
        for fqn, client in self.clients.items():
            if fqn in self.loaded or fqn in self._loading or not client.services_are_ready():
                continue
            self._loading.add(fqn)
            self._work.when_done(client.list_parameters(),
                                 lambda future, fqn=fqn: self._on_list(fqn, future))

    def _on_list(self, fqn: str, future) -> None:
        response = future.result()
        if response is None:
            self._loading.discard(fqn)
            return
        names = list(response.result.names)
        self._work.when_done(self.clients[fqn].get_parameters(names),
                             lambda future: self._on_values(fqn, names, future))

    def _on_values(self, fqn: str, names: list[str], future) -> None:
        self._loading.discard(fqn)
        response = future.result()
        if response is None:
            return
        with self._lock:
            for name, value in zip(names, response.values, strict=True):
                self.values[f'{fqn}.{name}'] = value
        self.loaded.add(fqn)
        self._log(f'parameters of {fqn}: {len(names)} loaded')
        self._publish([f'{fqn}.{name}' for name in names])

    def _on_event(self, event) -> None:
        if event.node not in self.clients:
            return
        changed = []
        with self._lock:
            for parameter in list(event.new_parameters) + list(event.changed_parameters):
                full = f'{event.node}.{parameter.name}'
                self.values[full] = parameter.value
                changed.append(full)
            for parameter in event.deleted_parameters:
                self.values.pop(f'{event.node}.{parameter.name}', None)
        self._publish(changed)

    def _publish(self, names: list[str]) -> None:
        server = self._server()
        if server is None or server.server is None:
            return
        with self._lock:
            out = [to_foxglove(n, self.values[n]) for n in names if n in self.values]
        server.publish_parameters(out)

    # called in SDK threads: return at once --------------------------------------------------
    def get(self, names: list[str]) -> list:
        with self._lock:
            wanted = names or sorted(self.values)
            return [to_foxglove(n, self.values[n]) for n in wanted if n in self.values]

    def set(self, parameters: list) -> list:
        from rcl_interfaces.msg import Parameter as RosParameter

        by_node: dict[str, list[tuple[str, object, object]]] = {}
        answer = []
        for parameter in parameters:
            full = parameter.name
            try:
                fqn, name = split_name(full)
                if fqn not in self.clients:
                    raise ValueError(f'{fqn} is not a node of this twin '
                                     f'({", ".join(self.nodes)})')
                with self._lock:
                    current = self.values.get(full)
                value = from_foxglove(parameter.get_value(),
                                      current.type if current is not None else None)
            except ValueError as error:
                self._refused(full, parameter.get_value(), str(error))
                continue
            by_node.setdefault(fqn, []).append((full, parameter.get_value(), value))
            if current is not None:
                answer.append(to_foxglove(full, current))
        for fqn, items in by_node.items():
            request = [RosParameter(name=split_name(full)[1], value=value)
                       for full, _, value in items]
            self._work.later(lambda fqn=fqn, items=items, request=request:
                             self._work.when_done(
                                 self.clients[fqn].set_parameters(request),
                                 lambda future: self._on_set(items, future)))
        return answer

    def subscribe(self, names: list[str]) -> None:
        with self._lock:
            self.subscribed.update(names)

    def unsubscribe(self, names: list[str]) -> None:
        with self._lock:
            self.subscribed.difference_update(names)

    # results (executor thread) ---------------------------------------------------------------
    def _on_set(self, items: list[tuple[str, object, object]], future) -> None:
        response = future.result()
        results = list(response.results) if response is not None else []
        server = self._server()
        for k, (full, shown, value) in enumerate(items):
            result = results[k] if k < len(results) else None
            if result is not None and result.successful:
                self.accepted += 1
                with self._lock:
                    self.values[full] = value
                if server is not None and server.server is not None:
                    server.remove_status([_status_id(full)])
                self._publish([full])
            else:
                reason = result.reason if result is not None else 'no answer from the node'
                self._refused(full, shown, reason)
                self._publish([full])

    def _refused(self, full: str, value, reason: str) -> None:
        self.refused += 1
        self._log(f'{full} = {value!r} refused: {reason}')
        server = self._server()
        if server is not None and server.server is not None:
            server.publish_status(f'{full} = {value!r} refused: {reason}', 'warning',
                                  _status_id(full))


def _status_id(full: str) -> str:
    return f'parameter {full}'


# --- the node ----------------------------------------------------------------------------------

class LiveBridge:
    """The ``timo_live`` node, its subscriptions, parameter and service clients, and its
    :class:`~timo_live.server.LiveServer`.

    :param context: rclpy context (the process's, for the in-process hand-off).
    :param namespace: the twin's namespace ('' or None: the root).
    :param in_process_roles: the twin roles ('plant', 'controller') running in this process:
        their topics come through :func:`timo_msgs_py.intra.subscribe`.
    :param parameter_overrides: node parameters (``rclpy.parameter.Parameter``).
    :param host, port: override the parameters of the same names.
    """

    def __init__(self, context=None, namespace: str | None = None,
                 in_process_roles: Iterable[str] | None = None,
                 parameter_overrides: list | None = None, host: str | None = None,
                 port: int | None = None) -> None:
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile
        from std_srvs.srv import SetBool, Trigger

        from timo_msgs_py import intra, runtime, topics
        from timo_recorder import cpu_priority
        from timo_recorder.record_node import WALL_STAMPED_TOPICS

        kwargs = {'context': context}
        if namespace:
            kwargs['namespace'] = namespace
        if parameter_overrides:
            kwargs['parameter_overrides'] = parameter_overrides
        self.node = node = Node(NODE_NAME, **kwargs)

        def declare(name, default, description, read_only=True):
            return node.declare_parameter(name, default, ParameterDescriptor(
                description=description, read_only=read_only)).value

        host = host if host is not None else declare(
            'host', DEFAULT_HOST, "address the WebSocket server binds ('127.0.0.1': this "
            "machine only; '0.0.0.0' or an interface address exposes it to the network)")
        port = int(port if port is not None else declare(
            'port', DEFAULT_PORT, 'TCP port of the WebSocket server (0: any free port)'))
        thinning = str(declare('thinning', 'wall', "'wall': at most max_rate_hz messages "
                               'per topic per wall second, the newest (a screen\'s rate '
                               "whatever the loop's speed); 'simulation': the control-rate "
                               'topics on a grid of max_rate_hz of simulation time'))
        if thinning not in THINNINGS:
            raise ValueError(f'thinning = {thinning!r} is not known: must be one of '
                             f'{", ".join(THINNINGS)}')
        max_rate = float(declare('max_rate_hz', DEFAULT_MAX_RATE, 'live rate of the periodic '
                                 'topics, messages a second (of wall time, or of simulation '
                                 'time with thinning:=simulation; 0: every message)'))
        rates = {topic: float(declare(f'topic_rates.{topic}', max_rate,
                                      f'live rate of {topic} (default max_rate_hz; 0: every '
                                      'message)'))
                 for topic in thinned_topics(thinning)}
        for name, rate in {'max_rate_hz': max_rate, **rates}.items():
            if not (rate >= 0.0 and rate < float('inf')):
                raise ValueError(f'{name} = {rate!r} is out of range: must be >= 0 (0: every '
                                 'message)')
        self.thinning = thinning
        backlog = int(declare('message_backlog_size', 1024, 'messages queued per client '
                              'before its oldest is dropped (bounds its memory)'))
        roles = in_process_roles if in_process_roles is not None else declare(
            'in_process_roles', [''], "twin roles ('plant', 'controller') in this process: "
            'their topics come through the intra-process hand-off')
        self.in_process_roles = tuple(r for r in roles if r)
        parameter_nodes = [n for n in declare(
            'parameter_nodes', [topics.PLANT_NODE, topics.CONTROLLER_NODE],
            'nodes (in the namespace) whose parameters are served') if n]
        self.service_timeout = float(declare('service_timeout', 10.0, 'wall s a service call '
                                             'from a client waits for the plant'))
        self.diagnostics_period = float(declare('diagnostics_period', 1.0,
                                                'wall s between diagnostics'))
        self.cpu_priority = cpu_priority.check(str(declare(
            'cpu_priority', 'idle', "'idle' (SCHED_IDLE: only CPU time the loop leaves over) "
            "or 'normal'; applied by live_bridge, not in a process shared with the loop")))
        self.cpu_affinity = runtime.declare_cpu_affinity(node)
        runtime.warn_undeclared(node)

        self._work = _Work()
        self._closed = False
        self._thread: threading.Thread | None = None
        self._executor = None
        self._own_executor = False
        self.parameters = NodeParameters(node, parameter_nodes, lambda: self.server,
                                         self._work, self._info)
        self._service_clients = {
            topics.RESET_SERVICE: (node.create_client(Trigger, topics.RESET_SERVICE), Trigger),
            topics.PAUSE_SERVICE: (node.create_client(SetBool, topics.PAUSE_SERVICE), SetBool),
        }
        services = [ServiceSpec(node.resolve_service_name(name), f'std_srvs/srv/{srv.__name__}',
                                self._service_handler(client, srv))
                    for name, (client, srv) in self._service_clients.items()]
        self.server: LiveServer | None = None
        self.server = LiveServer(host=host, port=port, name=f'timo_live {node.get_namespace()}',
                                 parameters=self.parameters, services=services,
                                 message_backlog_size=backlog)
        self.in_process_topics = topics.in_process_topics(self.in_process_roles)
        self.subscriptions = []
        self.intra_subscriptions = []
        #: wall-thinned topics fed by the hand-off: relative → (resolved, published at start)
        self._intra_arrivals: dict[str, tuple[str, int]] = {}
        for relative, (type_name, topic_qos) in topics.TOPICS.items():
            resolved = node.resolve_topic_name(relative)
            sink = self.server.add_topic(relative, resolved, type_name,
                                         rate_hz=rates.get(relative, 0.0),
                                         wall_stamped=relative in WALL_STAMPED_TOPICS,
                                         is_clock=relative == topics.CLOCK, thinning=thinning)
            received = self.server.held_received(relative)
            if relative in self.in_process_topics:
                if received is not None:
                    self._intra_arrivals[relative] = (
                        resolved, intra.published(resolved, node.context))
                self.intra_subscriptions.append(intra.subscribe(resolved, sink, node.context))
            else:
                qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=READER_DEPTH,
                                 reliability=topic_qos.reliability,
                                 durability=topic_qos.durability)
                callback = sink if received is None else _counting(sink, received)
                self.subscriptions.append(node.create_subscription(
                    _message_class(type_name), relative, callback, qos, raw=True))
        if self.server.flush_interval_s > 0:
            # the wall-rate thinning's clock: in the executor's thread, as the hand-off fills
            # the topics it flushes in the container
            node.create_timer(self.server.flush_interval_s, self.server.flush)
        from diagnostic_msgs.msg import DiagnosticArray
        self._diagnostics = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                  topics.DIAGNOSTICS_QOS)
        self._forward_own_diagnostics = topics.DIAGNOSTICS in self.in_process_topics
        node.create_timer(WORK_PERIOD, self._on_work)
        node.create_timer(RELOAD_PERIOD, self.parameters.poll)
        if self.diagnostics_period > 0:
            node.create_timer(self.diagnostics_period, self._publish_diagnostics)
        self._started = time.monotonic()
        self._info(f'serving {len(topics.TOPICS)} topics on {self.url} ('
                   + ('in-process: ' + ', '.join(self.in_process_topics) + '; '
                      if self.in_process_topics else '')
                   + ', '.join(f'{t} {r:g} Hz' for t, r in rates.items())
                   + (' of wall time, the newest' if thinning == 'wall'
                      else ' of simulation time') + ')')

    # --- addresses ---------------------------------------------------------------------------

    @property
    def url(self) -> str:
        """``ws://host:port`` of the server (the port it really got)."""
        return self.server.url

    @property
    def port(self) -> int:
        return self.server.port

    @property
    def link(self) -> str:
        """``foxglove://open?ds=foxglove-websocket&ds.url=...`` (the desktop app)."""
        return foxglove_link(self.url)

    def address_text(self) -> str:
        """What to print for a user: the address and the links that open it."""
        return address_text(self.url)

    # --- input ---------------------------------------------------------------------------------

    def forward(self, relative: str, data: bytes) -> None:
        """The bridge's one message input: the CDR bytes of one message of ``relative``."""
        self.server.forward(relative, data)

    # --- services ----------------------------------------------------------------------------

    def _service_handler(self, client, srv) -> Callable[[bytes], bytes]:
        from rclpy.serialization import deserialize_message, serialize_message

        def handle(payload: bytes) -> bytes:
            request = deserialize_message(payload, srv.Request)
            done = threading.Event()
            answer: dict = {}

            def call() -> None:
                if not client.service_is_ready():
                    answer['error'] = (f'service {client.srv_name} is not available (is the '
                                       'plant running?)')
                    done.set()
                    return

                def finished(future) -> None:
                    answer['response'] = future.result()
                    done.set()
                self._work.when_done(client.call_async(request), finished)
            self._work.later(call)
            if not done.wait(self.service_timeout):
                raise RuntimeError(f'service {client.srv_name}: no answer within '
                                   f'{self.service_timeout:g} s')
            if 'error' in answer:
                raise RuntimeError(answer['error'])
            if answer.get('response') is None:
                raise RuntimeError(f'service {client.srv_name}: the call failed')
            return serialize_message(answer['response'])
        return handle

    # --- timers ----------------------------------------------------------------------------

    def _on_work(self) -> None:
        self._work.run()

    def stats(self) -> dict:
        """The server's counts plus the parameter counts."""
        from timo_msgs_py import intra
        if self.server is not None:
            for relative, (resolved, base) in self._intra_arrivals.items():
                received = self.server.held_received(relative)
                received[0] = intra.published(resolved, self.node.context) - base
        out = self.server.stats() if self.server is not None else {}
        out.update(parameters_loaded=sorted(self.parameters.loaded),
                   parameters_accepted=self.parameters.accepted,
                   parameters_refused=self.parameters.refused,
                   in_process_topics=list(self.in_process_topics))
        return out

    def _publish_diagnostics(self) -> None:
        from diagnostic_msgs.msg import DiagnosticStatus

        from timo_msgs_py import convert
        if self.server is None:
            return
        stats = self.stats()
        slow = stats['outbox_full_reports']
        values = {
            'url': stats['url'],
            'clients subscribed': stats['subscribed_clients'],
            'messages forwarded': stats['forwarded'],
            'messages thinned out': stats['thinned'],
            'message backlog per client': stats['message_backlog_size'],
            'slow-client reports (outbox full)': sum(slow.values()),
            'in-process topics': ' '.join(stats['in_process_topics']) or '-',
            'parameters refused': stats['parameters_refused'],
        }
        for client_id, client in stats['clients'].items():
            values[f'client {client_id} sent'] = client['sent']
        level = DiagnosticStatus.WARN if slow else DiagnosticStatus.OK
        message = (f'{stats["subscribed_clients"]} client(s); slow clients: '
                   + (', '.join(slow) if slow else 'none'))
        msg = convert.diagnostics_to_msg(
            name=NODE_NAME, hardware_id=self.node.get_fully_qualified_name(), level=level,
            message=message, values=values, stamp_ns=stats['sim_time_ns'])
        self._diagnostics.publish(msg)
        if self._forward_own_diagnostics:
            from rclpy.serialization import serialize_message

            from timo_msgs_py import topics
            self.forward(topics.DIAGNOSTICS, serialize_message(msg))

    def _info(self, text: str) -> None:
        self.node.get_logger().info(text)

    # --- running and stopping ----------------------------------------------------------------

    def spin_in_background(self) -> None:
        """Spin the node in a thread of its own with an executor of its own (the twin's kind,
        :func:`timo_msgs_py.runtime.make_executor`), until :meth:`close`."""
        from timo_msgs_py import runtime
        self._executor = runtime.make_executor()
        self._own_executor = True
        self._executor.add_node(self.node)

        def spin() -> None:
            while not self._closed and self.node.context.ok():
                self._executor.spin_once(timeout_sec=0.05)
        self._thread = threading.Thread(target=spin, name='timo_live', daemon=True)
        self._thread.start()

    def close(self) -> dict:
        """Stop the server and the node; the final counts (also logged).  Call it from the
        thread that spins the node's executor, or after that executor stopped."""
        if self._closed:
            return {}
        stats = self.stats()
        self._closed = True
        if self._thread is not None:
            self._thread.join(timeout=5.0)
        for subscription in self.intra_subscriptions:
            subscription.cancel()
        self._info('closed: ' + summary(stats))
        if self.server is not None:
            self.server.close()
        if self._executor is not None:
            if self._own_executor:
                self._executor.shutdown()
            else:
                self._executor.remove_node(self.node)
        self.node.destroy_node()
        return stats


def summary(stats: dict) -> str:
    """One line of counts for logs."""
    slow = stats.get('outbox_full_reports', {})
    clients = stats.get('clients', {})
    return (f'{stats.get("forwarded", 0)} messages forwarded, {stats.get("thinned", 0)} '
            f'thinned out; sent per client: '
            + (', '.join(f'{k}: {v["sent"]}' for k, v in clients.items()) or 'no client')
            + '; slow-client reports: ' + (', '.join(f'{k} x{v}' for k, v in slow.items())
                                           or 'none'))


def start(node_or_context=None, *, namespace: str | None = None, executor=None,
          in_process_roles: Iterable[str] = (), host: str | None = None,
          port: int | None = None, parameter_overrides: list | None = None,
          announce: Callable[[str], None] | None = print) -> LiveBridge:
    """Start the live bridge in this process; what ``timo twin --live``, ``timo demo --live``
    and the container call.

    :param node_or_context: a node of the twin (its context and namespace are used) or an
        rclpy context (default: the default context).
    :param namespace: the twin's namespace (default: the node's, else the root).
    :param executor: an executor the caller spins (the bridge's node is added to it); None:
        the bridge spins in a thread of its own.  In the one-process container pass the loop's
        executor: the bridge's timers and DDS readers then cost the loop thread only their
        callbacks, and no second thread competes for the GIL.
    :param in_process_roles: the roles of the twin running in this process ('plant',
        'controller'): their topics come through :mod:`timo_msgs_py.intra` (their nodes must
        publish through :class:`timo_msgs_py.intra.Publisher` for that).
    :param host, port: the server's address (default 127.0.0.1:8765; port 0: any free one).
    :param announce: called with the address text (default print; None: quiet).
    :return: the bridge; :meth:`LiveBridge.close` stops it.
    """
    from rclpy.node import Node
    context = node_or_context
    if isinstance(node_or_context, Node):
        context = node_or_context.context
        if namespace is None:
            namespace = node_or_context.get_namespace()
    bridge = LiveBridge(context, namespace, in_process_roles=tuple(in_process_roles),
                        parameter_overrides=parameter_overrides, host=host, port=port)
    if executor is not None:
        executor.add_node(bridge.node)
        bridge._executor = executor
    else:
        bridge.spin_in_background()
    if announce is not None:
        announce(bridge.address_text())
    return bridge


def main(args=None) -> int:
    """``live_bridge [--ros-args ...]``: serve until SIGINT/SIGTERM."""
    import rclpy
    from rclpy.executors import ExternalShutdownException

    from timo_msgs_py import runtime
    from timo_recorder import cpu_priority

    runtime.init(args, signals='flag')
    bridge = None
    try:
        try:
            bridge = LiveBridge()
        except (ValueError, RuntimeError) as error:       # a parameter, a port in use
            print(f'timo_live: error: {error}', file=sys.stderr, flush=True)
            return 2
        applied = cpu_priority.apply(bridge.cpu_priority)
        if runtime.apply_cpu_affinity(bridge.cpu_affinity):
            applied += f', CPU {bridge.cpu_affinity}'
        print(bridge.address_text() + f'\n  (CPU priority {applied})', flush=True)
        runtime.spin(bridge.node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if bridge is not None:
            stats = bridge.close()
            print('timo_live: ' + summary(stats), flush=True)
            print('LIVE_REPORT ' + json.dumps(stats, sort_keys=True, default=str), flush=True)
        rclpy.try_shutdown()
    return 0


if __name__ == '__main__':
    sys.exit(main())
