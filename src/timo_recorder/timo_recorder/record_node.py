"""The recorder node ``timo_recorder``: every twin topic into a rosbag2-compatible MCAP bag.

Run::

    recorder --ros-args -p output:=bags/run1 [-r __ns:=/arm2] [-p topics:='boundary_state command']
    timo record --output bags/run1 [--namespace /arm2] [--domain 61] [--topics boundary_state ...]

It subscribes to every topic of :data:`timo_msgs_py.topics.TOPICS`, or those of the
parameter ``topics`` (relative names, so a namespace moves the recorder with its twin), with
``raw=True``: the serialized CDR bytes go to the file as they came, nothing is decoded on the
hot path but the stamp (8 bytes at a fixed offset, :func:`timo_recorder.bag_writer.cdr_stamp_ns`).
Each reader has the topic's reliability and durability and a history of ``depth`` (100000)
samples, so DDS keeps delivering while Python writes.

Time stamps: ``log_time`` = the message's simulation-time stamp (``header.stamp``, or
``clock`` for rosgraph_msgs/Clock), so a bag's start is t = 0 of the run and its duration the
simulated time; ``publish_time`` = the recorder's receive wall time (ns since the epoch).
``diagnostics`` is the exception: each node stamps it with its own clock (the controller's is
wall time), so it is logged at the latest simulation stamp received before it.

Start and stop: the recorder is started before the twin when a run must be recorded from
t = 0 (give plant and controller ``start_subscribers:=2``: they then wait for it).  SIGINT or
SIGTERM: the recorder keeps taking what DDS still holds until the topics have been quiet for
``drain_idle`` s (at most ``drain_timeout`` s), then finishes the file (summary, indexes,
statistics) and metadata.yaml, and prints the counts per topic and the drops.  A second signal
stops at once (the file is still finished).  SIGKILL leaves the chunks already written
(closed every ``chunk_size`` bytes or ``chunk_interval`` s): ``timo bag repair BAG``.

CPU priority (parameter ``cpu_priority``, default ``idle``): the recorder puts all its
threads under ``SCHED_IDLE`` (:mod:`timo_recorder.cpu_priority`), so it only uses CPU time the
plant and the controller leave over and never delays a lock-step period; ``normal`` keeps the
default policy.  On two cores this is the difference between a loop slowed 1.4x and one
slowed by a few percent (bench/recorder.py).

Drops: rmw "message lost" events (QoS event callbacks; parameter ``message_lost_events``, off
by default under the EventsExecutor, which hangs at the first such event in this rclpy) plus
the samples missing from the stamp sequences of ``boundary_state``, ``command`` and
``clock`` (gaps in the stamps; a re-sent stamp is not a gap).  Both are printed at the end
and stored in metadata.yaml's ``custom_data``.  A recorder that falls behind (starved of
CPU) loses nothing on the reliable topics as long as the writers' histories still hold what
it missed (CONTROL_QOS: 1000 samples, 0.5 s at the control rate); beyond that, and always
for the best-effort ``clock``, what it missed is gone, and counted.
"""
from __future__ import annotations

import importlib
import json
import signal
import sys
import time

from timo_recorder import cpu_priority
from timo_recorder.bag_writer import BagWriter, GapCounter

NODE_NAME = 'timo_recorder'
READER_DEPTH = 100_000
#: Topics with one sample per control period: a gap in their stamps is a lost sample.
GAP_TOPICS = ('boundary_state', 'command', 'clock')
#: Topics stamped by the publishing node's clock rather than the simulation's.
WALL_STAMPED_TOPICS = ('diagnostics',)


def _message_class(type_name: str):
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


def _not_yet(data) -> None:
    raise RuntimeError('recorder callback used before its channel was registered')


def _type_hash(node, topic: str) -> str:
    try:
        for info in node.get_subscriptions_info_by_topic(topic):
            if info.node_name == node.get_name() and info.node_namespace == node.get_namespace():
                return str(info.topic_type_hash)
    except Exception:  # noqa: BLE001 - a distro without type hashes: rosbag2 writes ''
        pass
    return ''


def default_output() -> str:
    return time.strftime('bags/rosbag2_%Y_%m_%d-%H_%M_%S')


class Recorder:
    """The node and its bag; :meth:`finish` closes the bag and returns the report."""

    def __init__(self, context=None, namespace: str | None = None,
                 parameter_overrides=None) -> None:
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.node import Node
        from rclpy.qos import HistoryPolicy, QoSProfile

        from timo_msgs_py import runtime, topics

        kwargs = {'context': context, 'start_parameter_services': False}
        if namespace:
            kwargs['namespace'] = namespace
        if parameter_overrides:
            kwargs['parameter_overrides'] = parameter_overrides
        self.node = node = Node(NODE_NAME, **kwargs)
        output = node.declare_parameter('output', '').value or default_output()
        chunk_size = int(node.declare_parameter('chunk_size', 1 << 20).value)
        chunk_interval = float(node.declare_parameter('chunk_interval', 1.0).value)
        self.drain_idle = float(node.declare_parameter('drain_idle', 0.3).value)
        self.drain_timeout = float(node.declare_parameter('drain_timeout', 5.0).value)
        depth = int(node.declare_parameter('depth', READER_DEPTH).value)
        self.cpu_priority = cpu_priority.check(
            str(node.declare_parameter('cpu_priority', 'idle').value))
        self.cpu_affinity = runtime.declare_cpu_affinity(node)
        selected = topic_selection(node.declare_parameter('topics', '', ParameterDescriptor(
            description="the twin topics to record, relative names ('boundary_state command' "
            "or a string array; '': all of them, as ros2 bag record -a)", read_only=True,
            dynamic_typing=True)).value)
        # rmw message-lost events: off by default under the EventsExecutor, because with it
        # this rclpy hangs the process at the first lost event (seen here in a 20000-message
        # flood); on with TIMO_EXECUTOR=single.  Stamp gaps are counted either way.
        import os
        watch_lost = bool(node.declare_parameter(
            'message_lost_events', os.environ.get('TIMO_EXECUTOR', 'events') == 'single').value)
        self.bag = BagWriter(output, chunk_size=chunk_size, chunk_interval=chunk_interval,
                             custom_data={
                                 'timo_recorder.log_time': 'simulation time (message stamp)',
                                 'timo_recorder.publish_time': 'receive wall time'})
        self.lost_events = 0
        self.lost_by_topic: dict[str, int] = {}
        self.gaps: dict[str, GapCounter] = {}
        self._sim_now = [0, time.monotonic()]
        self.subscriptions = []
        try:
            from rclpy.event_handler import SubscriptionEventCallbacks
        except ImportError:                                   # older rclpy
            from rclpy.qos_event import SubscriptionEventCallbacks
        for relative, (type_name, topic_qos) in topics.TOPICS.items():
            if relative not in selected:
                continue
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                             reliability=topic_qos.reliability,
                             durability=topic_qos.durability)
            resolved = node.resolve_topic_name(relative)
            gap = GapCounter() if relative in GAP_TOPICS else None
            if gap is not None:
                self.gaps[relative] = gap
            callbacks = SubscriptionEventCallbacks(
                message_lost=lambda info, topic=resolved: self._on_lost(topic, info))
            subscription = node.create_subscription(
                _message_class(type_name), relative, _not_yet, qos, raw=True,
                event_callbacks=callbacks if watch_lost else None)
            # The channel records the type hash as rosbag2 does (topic_type_hash); the
            # subscription knows it (it is in the local graph at once).  The callback is set
            # before the node is spun.
            channel = self.bag.add_topic(resolved, type_name, topic_qos,
                                         type_hash=_type_hash(node, resolved))
            subscription.callback = self._callback(channel, gap,
                                                    relative in WALL_STAMPED_TOPICS)
            self.subscriptions.append(subscription)
        self.output = self.bag.directory

    def _callback(self, channel: int, gap: GapCounter | None, wall_stamped: bool):
        write = self.bag.write
        clock = time.time_ns
        monotonic = time.monotonic
        now = self._sim_now                    # [latest simulation stamp seen, last arrival]

        if wall_stamped:
            # diagnostics: stamped by each node's own clock (wall time for the controller):
            # logged at the simulation time of its arrival instead, so the bag's time line
            # stays the simulation's.
            def on_message(data: bytes) -> None:
                write(channel, data, now[0], clock())
                now[1] = monotonic()
        elif gap is None:
            def on_message(data: bytes) -> None:
                stamp = write(channel, data, None, clock())
                if stamp > now[0]:
                    now[0] = stamp
                now[1] = monotonic()
        else:
            add = gap.add

            def on_message(data: bytes) -> None:
                stamp = write(channel, data, None, clock())
                add(stamp)
                if stamp > now[0]:
                    now[0] = stamp
                now[1] = monotonic()
        return on_message

    @property
    def last_message(self) -> float:
        """Monotonic time of the last message received."""
        return self._sim_now[1]

    def _on_lost(self, topic: str, info) -> None:
        lost = int(getattr(info, 'total_count_change', 1) or 1)
        self.lost_events += lost
        self.lost_by_topic[topic] = self.lost_by_topic.get(topic, 0) + lost

    def finish(self) -> dict:
        """Close the bag (summary, metadata.yaml); the report: path, counts, drops."""
        gaps = {topic: counter.missing() for topic, counter in self.gaps.items()}
        self.bag.custom_data.update({
            'timo_recorder.messages_lost_events': str(self.lost_events),
            'timo_recorder.stamp_gaps': json.dumps(gaps, sort_keys=True),
        })
        self.bag.close()
        return {'output': str(self.bag.directory), 'file': str(self.bag.path),
                'message_count': self.bag.message_count, 'counts': self.bag.counts(),
                'lost_events': self.lost_events, 'lost_by_topic': dict(self.lost_by_topic),
                'stamp_gaps': gaps, 'drops': self.lost_events + sum(gaps.values())}


def print_report(report: dict, stream=sys.stdout) -> None:
    print(f"timo_recorder: wrote {report['message_count']} messages to {report['output']}",
          file=stream)
    width = max((len(t) for t in report['counts']), default=0)
    for topic, count in report['counts'].items():
        print(f'  {topic:<{width}}  {count}', file=stream)
    print(f"timo_recorder: drops: {report['drops']} (message-lost events "
          f"{report['lost_events']}, stamp gaps {report['stamp_gaps']})", file=stream)
    print('RECORDER_REPORT ' + json.dumps(report, sort_keys=True), file=stream, flush=True)


def topic_selection(value: object) -> tuple[str, ...]:
    """The relative names of the ``topics`` parameter: a string of names separated by commas
    or spaces, or a list of them; a leading '/' is dropped; empty: every twin topic."""
    from timo_msgs_py import topics
    values = [value] if isinstance(value, str) else value
    if not (isinstance(values, (list, tuple)) and all(isinstance(v, str) for v in values)):
        raise ValueError(f'topics = {value!r} must be a string or a list of strings')
    names = [name.lstrip('/') for v in values for name in v.replace(',', ' ').split()]
    unknown = [name for name in names if name not in topics.TOPICS]
    if unknown:
        raise ValueError(f'topics = {unknown} not known: the twin topics are '
                         f'{", ".join(topics.TOPICS)}')
    return tuple(dict.fromkeys(names)) or tuple(topics.TOPICS)


def main(args=None) -> int:
    """``recorder [--ros-args ...]``: record until SIGINT/SIGTERM."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    from timo_msgs_py import runtime

    runtime.init(args, signal_handler_options=SignalHandlerOptions.NO)
    stop = {'requests': 0}

    def on_signal(signum, frame) -> None:
        stop['requests'] += 1

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    recorder = None
    executor = None
    try:
        try:
            recorder = Recorder()
        except ValueError as error:                     # a parameter out of its range
            print(f'timo_recorder: error: {error}', file=sys.stderr, flush=True)
            return 2
        # The twin's executor (timo_msgs_py.runtime: EventsExecutor unless TIMO_EXECUTOR says
        # otherwise); spun here rather than by runtime.spin so that a signal first drains
        # what DDS still holds instead of shutting the context down at once.
        executor = runtime.make_executor()
        executor.add_node(recorder.node)
        applied = cpu_priority.apply(recorder.cpu_priority)
        if runtime.apply_cpu_affinity(recorder.cpu_affinity):
            applied += f', CPU {recorder.cpu_affinity}'
        print(f'timo_recorder: recording {len(recorder.subscriptions)} topics to '
              f'{recorder.output} (CPU priority {applied}; {runtime.middleware_setup})',
              flush=True)
        while not stop['requests'] and rclpy.ok():
            executor.spin_once(timeout_sec=0.1)
        drain_start = time.monotonic()
        deadline = drain_start + recorder.drain_timeout
        while (stop['requests'] < 2 and rclpy.ok() and time.monotonic() < deadline
               and time.monotonic() - max(recorder.last_message, drain_start)
               < recorder.drain_idle):
            executor.spin_once(timeout_sec=0.05)
    finally:
        report = recorder.finish() if recorder is not None else None
        if executor is not None:
            executor.shutdown()
        if recorder is not None:
            recorder.node.destroy_node()
        rclpy.try_shutdown()
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if report is not None:
        print_report(report)
    return 0


if __name__ == '__main__':
    sys.exit(main())
