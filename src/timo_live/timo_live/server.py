"""The live view's WebSocket server: twin topics as Foxglove channels (no rclpy node here).

:class:`LiveServer` wraps one ``foxglove-sdk`` WebSocket server (subprotocol
``foxglove.sdk.v1``, the one the Foxglove app, Lichtblick and PlotJuggler's Foxglove-bridge
plugin speak) in a :class:`foxglove.Context` of its own, so that two bridges in one process
(a twin and a player, or tests) never share channels.

* **Channels**: one per topic (:meth:`LiveServer.add_topic`), named by its resolved ROS name
  (``/boundary_state``, ``/arm2/command``) as ``foxglove_bridge`` names them, schema encoding
  ``ros2msg`` with the text of :func:`timo_recorder.bag_writer.message_definition` (the text
  the recorder writes into bags: one source), message encoding ``cdr``: the serialized bytes
  are forwarded as they came, never decoded.
* **Log times** are simulation time, as in the recorder's bags: the message's stamp
  (:func:`timo_recorder.bag_writer.cdr_stamp_ns`, 8 bytes at a fixed offset); wall-stamped
  ``diagnostics`` is logged at the latest simulation stamp seen.  The **Time capability** is
  fed from the ``clock`` channel (``broadcast_time`` of the first forwarded clock of each
  :data:`TIME_PERIOD_NS` = 10 ms of simulation time), so Foxglove's timeline follows
  simulation time.
* **Thinning on the wall clock** (``thinning='wall'``, the default): a topic added with
  ``rate_hz > 0`` holds only its newest message (a ``deque(maxlen=1).append`` as its sink: no
  Python frame in the publisher's thread), and :meth:`LiveServer.flush`, called at the
  highest rate (the bridge's timer), forwards it when ``1/rate_hz`` of *wall* time has passed
  since that topic's previous one: at most ``rate_hz`` messages a second, always the newest,
  whatever the loop's speed (a screen draws ~60 frames a second; in lock-step the loop runs
  several times faster than real time, and a grid of simulation time would put hundreds of
  messages a second per topic on the wire).  The clock too: the server time a client shows
  is the newest stamp, broadcast at each flush that forwards one.
* **Thinning on the simulation-time grid** (``thinning='simulation'``, ``timo play --live
  --live-thinning simulation``): one message per ``1/rate_hz`` of *simulation* time, the first
  whose stamp reaches the next multiple of the period (so a 100 Hz view of a 2 kHz topic
  holds exactly the samples at t = 0, 10 ms, 20 ms, ... and lines up with the 100 Hz
  profiles); a stamp that goes back (a ``reset``) restarts the grid.
* **Each stamp once**: a message whose stamp equals the last one forwarded on its topic (a
  lock-step plant's re-send, a controller's answer to it) is not forwarded again, in either
  thinning, nor with ``rate_hz = 0`` (everything else forwarded); counted as ``repeats``.
* **Slow clients**: ``channel.log`` never waits: the SDK puts each message into a bounded
  per-client queue (``message_backlog_size`` messages, default 1024) and drops that client's
  oldest data message when it is full, so a stalled client costs neither time nor unbounded
  memory.  Control messages (the server time, parameter updates, service answers) have a
  queue of the same bound that is never thinned: a client that stops reading altogether is
  disconnected by the SDK once ``message_backlog_size`` of them wait (with the time at
  100 Hz of simulation time and the default 1024, after ~10 s of simulation time stalled;
  the Foxglove app then reconnects), and its subscriptions end.  foxglove-sdk 0.30.3 does
  not count the data drops (it discards the result of its lossy send and logs "outbox for
  client ADDR full" at most once per 30 s); the server counts
  what it can see: messages sent towards each client's queue (per subscription, exact) and the
  SDK's "outbox full" reports per client address (:meth:`LiveServer.stats`).

:meth:`LiveServer.forward` (``relative topic, bytes``) is the one message input, whatever
feeds it: raw DDS subscriptions, the intra-process hand-off of :mod:`timo_msgs_py.intra`, or
a bag being replayed (:meth:`LiveServer.forward_at`, with the recorded log time).
"""
from __future__ import annotations

import collections
import logging
import tempfile
import threading
import time
import urllib.parse
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path

from timo_recorder.bag_writer import cdr_stamp_ns, message_definition, stamp_is_first_field

DEFAULT_HOST = '127.0.0.1'
DEFAULT_PORT = 8765
#: Default live rate of the periodic topics: messages per topic per second of wall time
#: (``thinning='wall'``), or per second of simulation time (``'simulation'``).
DEFAULT_MAX_RATE = 60.0
#: The ways to thin a topic (see the module docstring).
THINNINGS = ('wall', 'simulation')
#: Simulation time between two broadcasts of the server time (the Time capability), whatever
#: the clock channel's rate: the SDK queues time messages on each client's control plane and
#: disconnects a client whose control queue is full, so 2 kHz of them would drop a merely slow
#: client within a second.
TIME_PERIOD_NS = 10_000_000
SUBPROTOCOL = 'foxglove.sdk.v1'
#: The SDK logger that reports a client whose queue is full (foxglove-sdk 0.30.3).
SDK_LOSSY_LOGGER = 'foxglove.websocket.connected_client.send_lossy'

Sink = Callable[[bytes], None]


def websocket_url(host: str, port: int) -> str:
    """``ws://host:port`` (an IPv6 host in brackets)."""
    return f'ws://[{host}]:{port}' if ':' in host else f'ws://{host}:{port}'


def foxglove_link(url: str) -> str:
    """The link that opens ``url`` in the Foxglove desktop app."""
    return 'foxglove://open?ds=foxglove-websocket&ds.url=' + urllib.parse.quote(url, safe='')


def foxglove_web_link(url: str) -> str:
    """The same for the Foxglove web app."""
    return ('https://app.foxglove.dev/?ds=foxglove-websocket&ds.url='
            + urllib.parse.quote(url, safe=''))


def address_text(url: str) -> str:
    """What to print for a user: the address and the links that open it."""
    return (f'Foxglove live view: {url}\n'
            f'  open in Foxglove: {foxglove_link(url)}\n'
            f'  or in the browser: {foxglove_web_link(url)}')


def service_definitions(service_type: str) -> tuple[str, str]:
    """The ``ros2msg`` texts of a service's request and response (``pkg/srv/Name``), as
    ``foxglove_bridge`` advertises them: each half of the ``.srv`` file, then its dependencies
    in the recorder's convention (:func:`timo_recorder.bag_writer.message_definition`, fed the
    half through a temporary ``.msg`` file, so that the dependency walk is the recorder's)."""
    from ament_index_python.packages import get_package_share_directory

    package, _, name = service_type.split('/')
    text = (Path(get_package_share_directory(package)) / 'srv' / f'{name}.srv').read_text()
    lines = text.splitlines(keepends=True)
    cut = next(k for k, line in enumerate(lines) if line.strip() == '---')
    halves = (''.join(lines[:cut]), ''.join(lines[cut + 1:]))
    out = []
    with tempfile.TemporaryDirectory() as folder:
        for suffix, half in zip(('_Request', '_Response'), halves, strict=True):
            own = Path(folder) / f'{name}{suffix}.msg'
            own.write_text(half)

            def locate(pkg: str, type_name: str, own=own, own_name=f'{name}{suffix}') -> Path:
                if pkg == package and type_name == own_name:
                    return own
                return Path(get_package_share_directory(pkg)) / 'msg' / f'{type_name}.msg'
            out.append(message_definition(f'{package}/{name}{suffix}', locate))
    return out[0], out[1]


@dataclass
class TopicCounts:
    """Per topic: messages forwarded to the channel, messages thinned out, repeated stamps
    not forwarded again."""

    forwarded: int = 0
    thinned: int = 0
    repeats: int = 0


@dataclass
class _Held:
    """A wall-thinned topic: its newest message, waiting for :meth:`LiveServer.flush`."""

    newest: collections.deque
    log: Callable
    counts: TopicCounts
    stamped: bool
    interval_s: float
    broadcasts_time: bool
    #: messages given to the sink (counted where they arrive: DDS callbacks, or by the caller)
    received: list[int] = field(default_factory=lambda: [0])
    sent_at: float = -1e300
    last_stamp: int = -1


@dataclass
class ClientCounts:
    """Per client: its subscriptions (channel id → forwarded count when it subscribed) and the
    messages sent towards its queue on channels it no longer subscribes to."""

    subscriptions: dict[int, int] = field(default_factory=dict)
    sent_before: int = 0


class _LossyReports(logging.Handler):
    """Counts the SDK's "outbox for client ADDR full" reports, by client address."""

    def __init__(self) -> None:
        super().__init__(logging.INFO)
        self.by_client: dict[str, int] = {}

    def emit(self, record: logging.LogRecord) -> None:
        text = record.getMessage()
        if 'full' in text:
            address = text.split('client', 1)[-1].split()[0] if 'client' in text else '?'
            self.by_client[address] = self.by_client.get(address, 0) + 1


_lossy_reports = _LossyReports()


def _watch_lossy_reports() -> None:
    sdk_logger = logging.getLogger(SDK_LOSSY_LOGGER)
    if _lossy_reports not in sdk_logger.handlers:
        sdk_logger.addHandler(_lossy_reports)
        sdk_logger.setLevel(logging.INFO)
        sdk_logger.propagate = False


@dataclass
class ServiceSpec:
    """A service to offer: its resolved name, type (``pkg/srv/Name``) and handler
    (``request CDR bytes → response CDR bytes``; an exception becomes the client's
    serviceCallFailure with its text)."""

    name: str
    type_name: str
    handler: Callable[[bytes], bytes]


class ParameterBackend:
    """What the server asks about parameters (the bridge implements it); every method is
    called in an SDK thread and must return at once."""

    def get(self, names: list[str]) -> list:
        return []

    def set(self, parameters: list) -> list:
        return []

    def subscribe(self, names: list[str]) -> None:
        pass

    def unsubscribe(self, names: list[str]) -> None:
        pass


class LiveServer:
    """One Foxglove WebSocket server and its channels.

    :param host: address to bind (``127.0.0.1``: this machine only; ``0.0.0.0`` exposes it).
    :param port: TCP port (0: any free one; :attr:`port` tells which).
    :param name: server name shown by clients.
    :param parameters: a :class:`ParameterBackend` (adds the Parameters capability), or None.
    :param services: services to offer (adds the Services capability).
    :param message_backlog_size: messages queued per client before its oldest is dropped.
    :param time_from_any: broadcast the time from every forwarded stamp (a bag without a clock
        topic) instead of from the ``clock`` channel only.
    """

    def __init__(self, *, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 name: str = 'timo_live', parameters: ParameterBackend | None = None,
                 services: Iterable[ServiceSpec] = (), message_backlog_size: int = 1024,
                 time_from_any: bool = False) -> None:
        import foxglove
        from foxglove import MessageSchema, Schema, Service, ServiceSchema
        from foxglove.websocket import Capability

        self._foxglove = foxglove
        self._schema = Schema
        self.context = foxglove.Context()
        self.counts: dict[str, TopicCounts] = {}
        self.clients: dict[int, ClientCounts] = {}
        self.sinks: dict[str, Sink] = {}
        self.channels: dict[str, object] = {}
        self._channel_topic: dict[int, str] = {}
        self._lock = threading.Lock()
        #: [latest simulation stamp forwarded] (the log time of wall-stamped topics).
        self._now = [0]
        self._time_grid = [0, -1]       # [next time broadcast due, last stamp broadcast]
        self._held: list[_Held] = []    # the wall-thinned topics, flushed by flush()
        self.flush_interval_s = 0.0     # 1 / the highest wall rate (0: nothing to flush)
        self._flusher: threading.Thread | None = None
        self._flusher_stop = threading.Event()
        self.time_from_any = time_from_any
        self.message_backlog_size = int(message_backlog_size)
        capabilities = [Capability.Time]
        if parameters is not None:
            capabilities.append(Capability.Parameters)
        sdk_services = []
        for spec in services:
            request, response = service_definitions(spec.type_name)
            sdk_services.append(Service(spec.name, schema=ServiceSchema(
                spec.type_name,
                request=MessageSchema(encoding='cdr', schema=Schema(
                    name=spec.type_name + '_Request', encoding='ros2msg',
                    data=request.encode())),
                response=MessageSchema(encoding='cdr', schema=Schema(
                    name=spec.type_name + '_Response', encoding='ros2msg',
                    data=response.encode()))),
                handler=_service_handler(spec.handler)))
        if sdk_services:
            capabilities.append(Capability.Services)
        self.parameters = parameters
        _watch_lossy_reports()
        self.server = foxglove.start_server(
            name=name, host=host, port=port, capabilities=capabilities,
            server_listener=_Listener(self), supported_encodings=['cdr'],
            services=sdk_services or None, context=self.context,
            message_backlog_size=self.message_backlog_size)
        self.host = host
        self.port: int = self.server.port
        self.url = websocket_url(host, self.port)

    # --- channels --------------------------------------------------------------------------

    def add_topic(self, relative: str, resolved: str, type_name: str,
                  rate_hz: float = 0.0, wall_stamped: bool = False,
                  is_clock: bool = False, thinning: str = 'wall') -> Sink:
        """Advertise ``resolved`` (type ``pkg/msg/Type``) and return its sink
        ``sink(data: bytes)``, also reachable as ``forward(relative, data)``.

        :param rate_hz: thin to this rate (0: forward everything, each stamp once).
        :param wall_stamped: log at the latest simulation stamp instead of the message's own.
        :param is_clock: broadcast the forwarded stamps as the server time.
        :param thinning: ``'wall'`` (at most ``rate_hz`` a wall second, the newest; the caller
            calls :meth:`flush`) or ``'simulation'`` (one per ``1/rate_hz`` of simulation time).
        """
        if thinning not in THINNINGS:
            raise ValueError(f'thinning = {thinning!r} is not known: must be one of '
                             f'{", ".join(THINNINGS)}')
        definition = message_definition(type_name)
        channel = self._foxglove.Channel(
            resolved, message_encoding='cdr', context=self.context,
            schema=self._schema(name=type_name, encoding='ros2msg', data=definition.encode()))
        stamped = stamp_is_first_field(definition, type_name) and not wall_stamped
        counts = self.counts.setdefault(relative, TopicCounts())
        self.channels[relative] = channel
        self._channel_topic[channel.id()] = relative
        broadcasts_time = is_clock or (self.time_from_any and stamped)
        if rate_hz > 0 and thinning == 'wall':
            held = _Held(collections.deque(maxlen=1), channel.base.log, counts, stamped,
                         1.0 / rate_hz, broadcasts_time)
            self._held.append(held)
            self.flush_interval_s = min(self.flush_interval_s or held.interval_s,
                                        held.interval_s)
            sink = held.newest.append
        else:
            sink = self._sink(channel.base.log, counts, stamped,
                              round(1e9 / rate_hz) if rate_hz > 0 else 0, broadcasts_time)
        self.sinks[relative] = sink
        return sink

    def held_received(self, relative: str) -> list[int] | None:
        """The arrival counter of a wall-thinned topic (``[n]``, for a caller whose callback
        counts what it gives the sink), None for another topic."""
        sink = self.sinks.get(relative)
        return next((h.received for h in self._held if h.newest.append == sink), None)

    def flush(self, now: float | None = None) -> int:
        """Forward the newest message of each wall-thinned topic whose interval has passed
        since its previous one (never a stamp twice); returns how many went out.  Call it at
        least every :attr:`flush_interval_s` (the bridge's timer does, in the executor's
        thread: the sinks are filled in the same process)."""
        now = time.monotonic() if now is None else now
        sim_now = self._now
        sent = 0
        newest_clock = None
        for held in self._held:
            if not held.newest or now - held.sent_at < held.interval_s * 0.999:
                continue
            data = held.newest.pop()
            if held.stamped:
                stamp = cdr_stamp_ns(data)
                if stamp is None:
                    stamp = sim_now[0]
                elif stamp == held.last_stamp:
                    held.counts.repeats += 1
                    continue
                if stamp > sim_now[0]:
                    sim_now[0] = stamp
            else:
                stamp = sim_now[0]
            held.log(data, stamp)
            held.last_stamp = stamp
            held.sent_at = now
            held.counts.forwarded += 1
            sent += 1
            if held.broadcasts_time:
                newest_clock = stamp
        if newest_clock is not None and self.server is not None:
            self.server.broadcast_time(newest_clock)
        return sent

    def flush_in_background(self) -> None:
        """Call :meth:`flush` from a thread of its own every :attr:`flush_interval_s` until
        :meth:`close` (for a process with no executor to time it: ``timo play --live``)."""
        if self.flush_interval_s <= 0 or self._flusher is not None:
            return
        stop = self._flusher_stop = threading.Event()

        def run() -> None:
            while not stop.wait(self.flush_interval_s):
                self.flush()
        self._flusher = threading.Thread(target=run, name='timo_live-flush', daemon=True)
        self._flusher.start()

    def _sink(self, log, counts: TopicCounts, stamped: bool, period: int,
              broadcasts_time: bool) -> Sink:
        now = self._now
        stamp_of = cdr_stamp_ns
        broadcast = self.server.broadcast_time
        time_grid = self._time_grid
        grid = [0, -1]                  # [next stamp due, last stamp kept]

        def sink(data: bytes) -> None:
            if stamped:
                stamp = stamp_of(data)
                if stamp is None:
                    stamp = now[0]
                elif stamp == grid[1]:                        # the stamp just forwarded
                    counts.repeats += 1
                    return
                elif period:
                    if stamp >= grid[0] or stamp < grid[1]:   # due, or time went back (reset)
                        grid[0] = (stamp // period + 1) * period
                    else:
                        counts.thinned += 1
                        return
                grid[1] = stamp
                if stamp > now[0]:
                    now[0] = stamp
            else:
                stamp = now[0]
            log(data, stamp)
            counts.forwarded += 1
            if broadcasts_time and (stamp >= time_grid[0] or stamp < time_grid[1]):
                time_grid[0] = (stamp // TIME_PERIOD_NS + 1) * TIME_PERIOD_NS
                time_grid[1] = stamp
                broadcast(stamp)
        return sink

    def forward(self, relative: str, data: bytes) -> None:
        """Forward the CDR bytes of one message of ``relative`` (a twin topic name)."""
        sink = self.sinks.get(relative)
        if sink is not None:
            sink(data)

    def forward_at(self, relative: str, data: bytes, log_time: int) -> None:
        """Forward a message logged at ``log_time`` (ns, a bag's log time) instead of its
        stamp: what a replayed wall-stamped message needs; others carry the same stamp."""
        if log_time > self._now[0]:
            self._now[0] = log_time
        self.forward(relative, data)

    # --- clients -------------------------------------------------------------------------------

    def _on_subscribe(self, client_id: int, channel_id: int) -> None:
        topic = self._channel_topic.get(channel_id)
        if topic is None:
            return
        with self._lock:
            client = self.clients.setdefault(client_id, ClientCounts())
            client.subscriptions[channel_id] = self.counts[topic].forwarded

    def _on_unsubscribe(self, client_id: int, channel_id: int) -> None:
        with self._lock:
            client = self.clients.get(client_id)
            topic = self._channel_topic.get(channel_id)
            if client is None or channel_id not in client.subscriptions or topic is None:
                return
            client.sent_before += self.counts[topic].forwarded - client.subscriptions.pop(
                channel_id)

    def sent_to(self, client: ClientCounts) -> int:
        """Messages sent towards the client's queue (what it receives unless it is dropped)."""
        return client.sent_before + sum(
            self.counts[self._channel_topic[channel_id]].forwarded - at
            for channel_id, at in client.subscriptions.items())

    def stats(self) -> dict:
        """Counts for diagnostics and logs: per topic, per client, the SDK's slow-client
        reports, and the bound of each client's queue."""
        with self._lock:
            clients = {client_id: {'subscriptions': len(c.subscriptions),
                                   'sent': self.sent_to(c)}
                       for client_id, c in self.clients.items()}
        for held in self._held:                  # what the newest replaced, not forwarded
            held.counts.thinned = max(0, held.received[0] - held.counts.forwarded
                                      - held.counts.repeats - len(held.newest))
        return {
            'url': self.url,
            'forwarded': sum(c.forwarded for c in self.counts.values()),
            'thinned': sum(c.thinned for c in self.counts.values()),
            'repeats': sum(c.repeats for c in self.counts.values()),
            'topics': {t: {'forwarded': c.forwarded, 'thinned': c.thinned,
                           'repeats': c.repeats}
                       for t, c in self.counts.items()},
            'clients': clients,
            'subscribed_clients': sum(1 for c in clients.values() if c['subscriptions']),
            'outbox_full_reports': dict(_lossy_reports.by_client),
            'message_backlog_size': self.message_backlog_size,
            'sim_time_ns': self._now[0],
        }

    # --- parameters and status ---------------------------------------------------------------

    def publish_parameters(self, parameters: list) -> None:
        """Send parameter values to the clients subscribed to them."""
        if parameters:
            self.server.publish_parameter_values(parameters)

    def publish_status(self, message: str, level: str = 'warning', status_id: str | None = None
                       ) -> None:
        """A status message to every client ('info', 'warning' or 'error')."""
        from foxglove import StatusLevel
        self.server.publish_status(message, {'info': StatusLevel.Info,
                                             'warning': StatusLevel.Warning,
                                             'error': StatusLevel.Error}[level], status_id)

    def remove_status(self, ids: list[str]) -> None:
        self.server.remove_status(ids)

    def close(self, timeout: float = 2.0) -> None:
        """Stop the server (clients are disconnected); safe to call twice.  The SDK's stop
        waits for each client's closing handshake, which took 45 s for a client that stopped
        reading: it is given ``timeout`` s in a thread of its own, then left to finish."""
        self._flusher_stop.set()
        if self._flusher is not None:
            self._flusher.join(timeout)
            self.flush()                        # the newest of each topic, as it stopped
        server, self.server = self.server, None
        self.sinks = {}
        if server is not None:
            stopper = threading.Thread(target=server.stop, name='timo_live-stop', daemon=True)
            stopper.start()
            stopper.join(timeout)


def _service_handler(handler: Callable[[bytes], bytes]):
    def call(request) -> bytes:
        return handler(bytes(request.payload))
    return call


class _Listener:
    """The SDK's server listener: subscriptions for the counts, parameters for the backend.
    Called in SDK threads; every method returns at once (a blocking parameter callback was
    seen here to hold other clients' requests for as long)."""

    def __init__(self, server: LiveServer) -> None:
        self._server = server

    def on_subscribe(self, client, channel) -> None:
        self._server._on_subscribe(client.id, channel.id)

    def on_unsubscribe(self, client, channel) -> None:
        self._server._on_unsubscribe(client.id, channel.id)

    def on_client_advertise(self, client, channel) -> None:
        pass

    def on_client_unadvertise(self, client, client_channel_id) -> None:
        pass

    def on_message_data(self, client, client_channel_id, data) -> None:
        pass

    def on_get_parameters(self, client, param_names, request_id=None) -> list:
        backend = self._server.parameters
        return backend.get(list(param_names)) if backend is not None else []

    def on_set_parameters(self, client, parameters, request_id=None) -> list:
        backend = self._server.parameters
        return backend.set(list(parameters)) if backend is not None else []

    def on_parameters_subscribe(self, param_names) -> None:
        if self._server.parameters is not None:
            self._server.parameters.subscribe(list(param_names))

    def on_parameters_unsubscribe(self, param_names) -> None:
        if self._server.parameters is not None:
            self._server.parameters.unsubscribe(list(param_names))
