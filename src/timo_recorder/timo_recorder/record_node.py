"""The recorder node ``timo_recorder``: every twin topic into a rosbag2-compatible MCAP bag.

Run::

    recorder --ros-args -p output:=bags/run1 [-r __ns:=/arm2] [-p topics:='boundary_state command']
    timo record --output bags/run1 [--namespace /arm2] [--domain 61] [--topics boundary_state ...]
    twin_container plant controller recorder --ros-args -p output:=bags/run1   # composed

Input.  It takes every topic of :data:`timo_msgs_py.topics.TOPICS`, or those of the parameter
``topics`` (relative names, so a namespace moves the recorder with its twin), as serialized
CDR bytes, never decoded: with ``raw=True`` DDS subscriptions (each reader with the topic's
reliability and durability and a history of ``depth`` samples, so DDS keeps delivering while
Python is busy), or, in the one-process twin, through the intra-process hand-off
(:mod:`timo_msgs_py.intra`) for the topics whose every publisher is composed with it
(``in_process_roles``): the same bytes, without a DDS delivery (which costs the publishing
loop about 8 µs a message, a third of the composed loop's rate for five messages a period).

Cache, framing and the disk.  Every message goes into a bounded cache (``cache_depth``
messages per topic, the counterpart of ``ros2 bag record --max-cache-size``; in the container
the hand-off's sink is the cache deque's own ``append``, no Python frame).  A timer of the
node (``writer_period``) takes each topic's cached batch and appends it to the bag as the bytes
the nodes made (:meth:`~.bag_writer.BagWriter.write_stamped`: for the fixed-layout topics the
stamps, the re-sends and the MCAP Message records of the whole batch in a few numpy calls, no
Python object or second encoding per message), in the executor's thread: no second Python
thread trades the GIL with the loop for the per-message work.  Closed chunks are sealed (CRC32,
zstd, message indexes) and written in the bag's I/O thread
(:class:`~.bag_writer.BackgroundFile`), whose C calls let go of the GIL, so a slow disk never
stalls the callbacks or, in the container, the loop: while more than ``max_pending_bytes``
wait for the disk, the writer pauses and the caches fill.  A full cache drops its oldest
messages, counted per topic, as rosbag2 counts what its full cache lost.

Time stamps: ``log_time`` = the message's simulation-time stamp (``header.stamp``, or
``clock`` for rosgraph_msgs/Clock), so a bag's start is t = 0 of the run and its duration the
simulated time; ``publish_time`` = ``log_time``.  ``diagnostics`` is
the exception: each node stamps it with its own clock (the controller's is wall time), so it
is logged at the latest simulation stamp received before it.

Start and stop: started alone, the recorder is started before the twin when a run must be
recorded from t = 0 (give plant and controller ``start_subscribers:=2``: they then wait for
it); in the container it exists before the loop starts.  SIGINT or SIGTERM: the recorder
keeps taking what DDS still holds until the topics have been quiet for ``drain_idle`` s (at
most ``drain_timeout`` s), the writer empties the cache, and the file is finished (summary,
indexes, statistics) with metadata.yaml; the counts and losses go to the log and into
metadata.yaml's ``custom_data`` (``timo_recorder.report``, JSON).  A second signal stops at
once (the file is still finished).  SIGKILL leaves the chunks already written (closed every
``chunk_size`` bytes or ``chunk_interval`` s): ``timo bag repair BAG``.

CPU priority (parameter ``cpu_priority``, default ``normal``; alone only): ``idle`` puts all
its threads under ``SCHED_IDLE`` (:mod:`timo_recorder.cpu_priority`), so that it only uses
CPU time the plant and the controller leave over: cheaper for the loop on a quiet machine,
but under CPU contention (two hogs on two cores) such a recorder got no CPU at all, and the
bag held 368 of 38,001 periods.  At ``normal`` it kept up in both layouts under the same
hogs (the loop slows with the machine, and so does what the recorder must take).  In the
container it shares the process's priority (a SCHED_IDLE thread holding the GIL would stall
the loop).

Each stamp once: a lock-step plant re-sends a measurement that is not answered within its
``resend_interval`` (and the controller answers a re-send with its cached command), and a
DDS publication goes to every matched reader, so a re-send also reaches a recorder that has
the stamp already.  Only the reader can tell a re-send from a sample, so the recorder keeps
the first message of a stamp on each topic and counts the repeats (``resends`` per topic in
the report): a lock-step bag holds every period once, whatever the transport did.

Is the bag the run?  The plant announces its run's span in every status (``diagnostics``:
per periodic topic the samples published in this run, :mod:`timo_recorder.completeness`);
the recorder listens to the plant's statuses whatever it records, checks its bag against
the latest at the end (``complete`` and ``completeness`` in the report, the key
``timo_recorder.completeness`` of custom_data) and logs an error with the numbers when
samples are missing, those after its last sample included (what a recorder that fell behind
never heard of).  The same statuses say how the plant applies its inputs (held or lagged
per input, and its stale and fallback periods in real time): the latest is written as
``timo_recorder.inputs`` of custom_data (:func:`timo_msgs_py.topics.inputs_announcement`;
absent when no status said it, e.g. a real arm).  The nodes, at shutdown, wait (at most
:data:`timo_msgs_py.runtime.FLUSH_TIMEOUT_S`) until their reliable readers acknowledged the
end of the run, so a recorder that lags gets the tail and the final status before the
writers are gone.

Losses, counted per topic: messages the full cache refused (``cache_drops``), plus samples
missing from the stamp sequence of every periodic topic (``stamp_gaps``: every topic but
``diagnostics``; a re-sent stamp is not a gap), plus rmw "message lost" events (parameter
``message_lost_events``, off by default under the EventsExecutor, which hangs at the first
such event in this rclpy).  A recorder that falls behind loses nothing on the reliable topics
as long as the writers' histories still hold what it missed (CONTROL_QOS: 1000 samples, 0.5 s
at the control rate); beyond that, and always for the best-effort ``clock``, what it missed is
gone, and counted.  Through the hand-off nothing can be missed but cache drops.

Whole only by the run's end: what the recorder counted lost itself (stamp gaps, cache drops,
lost events) is missing whatever the plant announced, and only the status of the run's end
(finished, or the plant stopped) makes ``complete`` true; the start announcement or any later
status leaves it unknown (None, with the reason), since a status says only what was published
by then.  So at the stop, once the topics are quiet, the drain waits (within
``drain_timeout``) for the end's status while the plant's status writer is there and its last
status said the run was running: a reliable reader that lost one status in a full queue gets
the later ones only when the writer's next heartbeat repairs it.  Statuses still queued when
the bag is closed are read then (the container does not spin its recorder at the end).
"""
from __future__ import annotations

import collections
import importlib
import json
import sys
import time

from rclpy.node import Node

from timo_recorder import cpu_priority
from timo_recorder.bag_writer import BagWriter, GapCounter
from timo_recorder.completeness import COMPLETENESS_KEY, RunSpans, Segment

NODE_NAME = 'timo_recorder'
READER_DEPTH = 100_000
#: Messages per topic the cache holds before the oldest are dropped: 50 s of a 2 kHz topic
#: (about 20 MB of boundary_state; rosbag2 bounds its cache in bytes, 100 MiB by default).
CACHE_DEPTH = 100_000
#: Topics stamped by the publishing node's clock rather than the simulation's: no gap count.
WALL_STAMPED_TOPICS = ('diagnostics',)
#: How often the recorder writes its caches into the bag, s (parameter ``writer_period``): a
#: timer of the node, so the framing runs in the executor's thread between callbacks (a writer
#: thread of its own traded the GIL with the composed loop's thread: +60 µs a period where
#: the encoding itself cost ~6 µs).
WRITER_PERIOD_S = 0.02
#: Messages written per timer call (parameter ``writer_slice``; 0: all that are cached).
WRITER_SLICE = 0
#: Bytes of closed chunks not yet on the disk above which the writer pauses (the caches then
#: fill, and what they drop is counted): a stalled disk costs memory up to this, no time.
MAX_PENDING_BYTES = 64 * 1024 * 1024


def _message_class(type_name: str):
    package, kind, name = type_name.split('/')
    return getattr(importlib.import_module(f'{package}.{kind}'), name)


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


class TopicCache:
    """The bounded cache of one topic between its producer (DDS callbacks or the in-process
    hand-off, in the executor's thread) and the writer thread: a ``deque(maxlen=depth)``, whose
    ``append`` is the producer's whole cost.  A full deque drops its oldest message; the drops
    are counted exactly as given - written - still cached."""

    def __init__(self, depth: int) -> None:
        self.items: collections.deque = collections.deque(maxlen=depth)
        self.given = 0                 # DDS arrivals (the hand-off counts in timo_msgs_py.intra)
        self.written = 0

    def dropped(self, given: int) -> int:
        return given - self.written - len(self.items)


class RecorderNode(Node):
    """The recorder (see the module docstring); :meth:`finish` closes the bag (idempotent)."""

    def __init__(self, in_process_roles: tuple[str, ...] | list[str] = (), **kwargs) -> None:
        from rcl_interfaces.msg import ParameterDescriptor
        from rclpy.qos import HistoryPolicy, QoSProfile

        from timo_msgs_py import intra, runtime, topics

        super().__init__(NODE_NAME, **kwargs)
        output = self.declare_parameter('output', '').value or default_output()
        chunk_size = int(self.declare_parameter('chunk_size', 1 << 18).value)
        chunk_interval = float(self.declare_parameter('chunk_interval', 1.0).value)
        compression = str(self.declare_parameter('compression', 'zstd').value)
        cache_depth = int(self.declare_parameter('cache_depth', CACHE_DEPTH).value)
        self.writer_period = float(self.declare_parameter('writer_period', WRITER_PERIOD_S).value)
        self.writer_slice = int(self.declare_parameter('writer_slice', WRITER_SLICE).value)
        if not 0.0 < self.writer_period <= 1.0 or self.writer_slice < 0:
            raise ValueError(f'writer_period = {self.writer_period} s and writer_slice = '
                             f'{self.writer_slice} are out of range: (0, 1] s and >= 0')
        self.drain_idle = float(self.declare_parameter('drain_idle', 0.3).value)
        self.drain_timeout = float(self.declare_parameter('drain_timeout', 5.0).value)
        depth = int(self.declare_parameter('depth', READER_DEPTH).value)
        self.cpu_priority = cpu_priority.check(
            str(self.declare_parameter('cpu_priority', 'normal').value))
        self.cpu_affinity = runtime.declare_cpu_affinity(self)
        selected = topic_selection(self.declare_parameter('topics', '', ParameterDescriptor(
            description="the twin topics to record, relative names ('boundary_state command' "
            "or a string array; '': all of them, as ros2 bag record -a)", read_only=True,
            dynamic_typing=True)).value)
        if cache_depth < 1:
            raise ValueError(f'cache_depth = {cache_depth} is out of range: must be >= 1')
        # rmw message-lost events: off by default under the EventsExecutor, because with it
        # this rclpy hangs the process at the first lost event (seen here in a 20000-message
        # flood); on with TIMO_EXECUTOR=single.  Stamp gaps are counted either way.
        import os
        watch_lost = bool(self.declare_parameter(
            'message_lost_events', os.environ.get('TIMO_EXECUTOR', 'events') == 'single').value)
        self.in_process_roles = tuple(in_process_roles)
        self.max_pending = int(self.declare_parameter('max_pending_bytes',
                                                      MAX_PENDING_BYTES).value)
        runtime.warn_undeclared(self)
        self.bag = BagWriter(output, chunk_size=chunk_size, chunk_interval=chunk_interval,
                             compression=compression, background_io=True, custom_data={
                                 'timo_recorder.log_time': 'simulation time (message stamp)'})
        self.output = self.bag.directory
        self.lost_events = 0
        self.lost_by_topic: dict[str, int] = {}
        self._topics: list[str] = []
        self._caches: list[TopicCache] = []
        self._tapped: list[int | None] = []     # intra.published() at subscription, or None
        self._gaps: list[GapCounter | None] = []
        self._wall_stamped: list[bool] = []
        #: Per channel: how many messages repeated the stamp of the one before (re-sends:
        #: written once).
        self.resends: list[int] = []
        self._sim_now = 0                     # the latest simulation stamp written
        self._last_arrival = time.monotonic()
        self._first_arrival = False
        #: The longest wall time between two messages taken over DDS (a stalled recorder).
        self.longest_pause_s = 0.0
        self.subscriptions_dds = []
        self._intra = []
        tapped = set(topics.in_process_topics(self.in_process_roles))
        selected_topics = [name for name in topics.TOPICS if name in selected]
        try:
            from rclpy.event_handler import SubscriptionEventCallbacks
        except ImportError:                                   # older rclpy
            from rclpy.qos_event import SubscriptionEventCallbacks
        for relative in selected_topics:
            type_name, topic_qos = topics.TOPICS[relative]
            resolved = self.resolve_topic_name(relative)
            cache = TopicCache(cache_depth)
            wall = relative in WALL_STAMPED_TOPICS
            gap = None if wall or relative in topics.IRREGULAR else GapCounter()
            if relative in tapped:
                self._tapped.append(intra.published(resolved, self.context))
                self._intra.append(intra.subscribe(resolved, cache.items.append, self.context))
                type_hash = ''
            else:
                self._tapped.append(None)
                qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                                 reliability=topic_qos.reliability,
                                 durability=topic_qos.durability)
                callbacks = SubscriptionEventCallbacks(
                    message_lost=lambda info, topic=resolved: self._on_lost(topic, info))
                self.subscriptions_dds.append(self.create_subscription(
                    _message_class(type_name), relative, self._arrival(cache), qos, raw=True,
                    event_callbacks=callbacks if watch_lost else None))
                type_hash = _type_hash(self, resolved)
            # The channel records the type hash as rosbag2 does (topic_type_hash) where this
            # node has a subscription that knows it.
            self.bag.add_topic(resolved, type_name, topic_qos, type_hash=type_hash)
            self._topics.append(resolved)
            self._caches.append(cache)
            self._wall_stamped.append(wall)
            self._gaps.append(gap)
            self.resends.append(0)
        # The plant's statuses announce the run's span (timo_recorder.completeness): heard
        # whatever topics are recorded, so the bag can say what it misses after its last sample.
        from diagnostic_msgs.msg import DiagnosticArray
        self.spans = RunSpans()
        #: The plant's latest word on how it applies its inputs (topics.inputs_announcement),
        #: written into metadata.yaml (topics.INPUTS_METADATA_KEY); None: none came.
        self.inputs_announced: dict | None = None
        self._status_subscription = self.create_subscription(
            DiagnosticArray, topics.DIAGNOSTICS, self._on_status, topics.DIAGNOSTICS_QOS)
        self.error: str | None = None
        self._channels = self._encoders()
        self._timer = self.create_timer(self.writer_period, self._write_cached)
        self._finished_report: dict | None = None
        self.get_logger().info(
            f'recording {len(selected_topics)} topics to {self.output} ('
            + (f'{len(self._intra)} in-process, ' if self.in_process_roles else '')
            + f'{len(self.subscriptions_dds)} over DDS; cache {cache_depth} messages a topic)')

    @property
    def topic_count(self) -> int:
        return len(self._topics)

    def _arrival(self, cache: TopicCache):
        monotonic = time.monotonic
        append = cache.items.append

        def on_message(data: bytes) -> None:
            now = monotonic()
            if now - self._last_arrival > self.longest_pause_s and self._first_arrival:
                self.longest_pause_s = now - self._last_arrival
            self._last_arrival = now
            self._first_arrival = True
            cache.given += 1
            append(data)
        return on_message

    @property
    def last_message(self) -> float:
        """Monotonic time of the last message received over DDS."""
        return self._last_arrival

    def _on_status(self, message) -> None:
        from timo_msgs_py import topics
        for status in message.status:
            if status.name == topics.PLANT_NODE:
                values = {kv.key: kv.value for kv in status.values}
                self.spans.observe(values)
                announced = topics.inputs_announcement(values)
                if announced is not None:
                    self.inputs_announced = announced

    def _take_statuses(self) -> None:
        """Read the plant's statuses still queued in the status reader (the container stops
        its recorder without spinning it again: the plant's final status is there)."""
        _take_all(self._status_subscription, self._on_status)

    def _take_queued(self) -> None:
        """Take what each DDS reader still holds, without an executor: a sample that arrived
        while no executor was waiting on the reader (the container's loop executor shut down,
        the recorder's own not yet listening) raises no event for an EventsExecutor added
        later, so the run's last ``link_marker`` stayed unread in every composed bag."""
        for subscription in self.subscriptions_dds:
            _take_all(subscription, subscription.callback)

    def _plant_announces(self) -> bool:
        """A plant's status writer (its node, in this namespace) is still matched."""
        from timo_msgs_py import topics
        try:
            return any(info.node_name == topics.PLANT_NODE for info in
                       self.get_publishers_info_by_topic(
                           self.resolve_topic_name(topics.DIAGNOSTICS)))
        except Exception:  # noqa: BLE001 - a context shut down: nothing to wait for
            return False

    def _on_lost(self, topic: str, info) -> None:
        lost = int(getattr(info, 'total_count_change', 1) or 1)
        self.lost_events += lost
        self.lost_by_topic[topic] = self.lost_by_topic.get(topic, 0) + lost

    # --- the writer thread -----------------------------------------------------------------

    def _encoders(self) -> list:
        """Per channel: what :meth:`_write_cached` needs, bound once."""
        bag = self.bag
        return [(k, cache.items, cache, bag.stamped(k) and not self._wall_stamped[k],
                 self._gaps[k])
                for k, cache in enumerate(self._caches)]

    def _write_cached(self, everything: bool = False) -> None:
        """Write the cached messages into the bag (at most ``writer_slice`` a topic and call
        unless ``everything``), in the executor's thread, a topic's batch at a time: the bag
        frames the batch's bytes as they are (:meth:`~.bag_writer.BagWriter.write_stamped`:
        stamps read, re-sends dropped and counted, records framed, all in numpy), the stamp
        segments take the batch's stamps at once, and the chunks are sealed and go to the disk
        in the bag's I/O thread.  While more than ``max_pending_bytes`` wait for the disk,
        nothing is written (the caches fill and count what they drop); a write error (a full
        disk) ends the recording, what was written kept."""
        bag = self.bag
        if self.error is not None:
            for cache in self._caches:
                cache.items.clear()
            return
        if bag.io_error is not None:
            self._fail(bag.io_error)
            return
        if not everything and bag.pending_bytes > self.max_pending:
            return
        budget = self.writer_slice if not everything else 0
        try:
            for k, items, cache, stamped, gap in self._channels:
                if not items:
                    continue
                if budget and len(items) > budget:
                    pop = items.popleft
                    batch = [pop() for _ in range(budget)]
                else:                # the sinks append in this thread: nothing comes between
                    batch = list(items)
                    items.clear()
                if stamped:
                    done = bag.write_stamped(k, batch, self._sim_now)
                    self.resends[k] += done.repeats
                    if gap is not None and done.stamps.size:
                        gap.add_many(done.stamps, done.steps)
                    if done.last is not None and done.last > self._sim_now:
                        self._sim_now = done.last
                else:
                    bag.write_batch(k, batch, self._sim_now)
                cache.written += len(batch)
            bag.tick()
        except (OSError, RuntimeError) as error:
            self._fail(error)

    def _fail(self, error: Exception) -> None:
        """A write failed (a full disk): the recording stops at once and the bag is finished
        with what reached the disk (summary, metadata.yaml with the report); the nodes it
        records are not touched.  :attr:`finished` is then true (``recorder`` exits 1)."""
        self.error = f'writing {self.bag.path} failed: {error}'
        self.get_logger().error(f'{self.error}; the recording stops, the bag is finished with '
                                'what reached the disk')
        for cache in self._caches:
            cache.items.clear()
        self.finish()

    @property
    def finished(self) -> bool:
        """The bag is closed (:meth:`finish` ran: at the end, or after a write error)."""
        return self._finished_report is not None

    # --- the end -----------------------------------------------------------------------------

    def drain(self, executor) -> None:
        """Keep taking what DDS still holds until the topics are quiet for ``drain_idle`` s
        and, while the plant's status writer is there, the status of the run's end has come
        if the run was running (:meth:`RunSpans.end_pending`: a reliable reader that lost a
        status in a full queue gets the later ones only at the writer's next heartbeat, ~3 s);
        at most ``drain_timeout`` s; a second signal stops at once."""
        from timo_msgs_py import runtime
        if not self.subscriptions_dds:
            return
        signals = runtime.signals_received
        start = time.monotonic()
        deadline = start + self.drain_timeout
        waiting = False
        while runtime.signals_received <= max(signals, 1) and self.context.ok():
            now = time.monotonic()
            if now >= deadline:
                break
            if now - max(self.last_message, start) >= self.drain_idle:
                if not (self.spans.end_pending() and self._plant_announces()):
                    break
                if not waiting:
                    waiting = True
                    self.get_logger().info(
                        'the topics are quiet; waiting for the plant\'s end-of-run status '
                        f'(its last here: t = {self.spans.last_status_sim_s or "?"} s; at '
                        f'most {deadline - now:.1f} s more)')
            executor.spin_once(timeout_sec=0.05)
        self._take_queued()

    def finish(self) -> dict:
        """Stop taking messages, let the writer empty the cache, close the bag (summary,
        metadata.yaml with the report in custom_data) and log the report; idempotent."""
        if self._finished_report is not None:
            return self._finished_report
        for handle in self._intra:
            handle.cancel()
        self._timer.cancel()
        self._write_cached(everything=True)
        from timo_msgs_py import intra
        # keyed by relative name (the twin's topic names), as the counts are by full name
        relative = [topic.rsplit('/', 1)[-1] for topic in self._topics]
        # a topic taken through the hand-off misses nothing but what its cache drops (its
        # stamps' gaps are those drops, counted once, as cache drops)
        gaps = {name: (0 if gap is None or base is not None else gap.missing())
                for name, gap, base in zip(relative, self._gaps, self._tapped, strict=True)}
        cache_drops = {}
        for name, topic, cache, base in zip(relative, self._topics, self._caches, self._tapped,
                                            strict=True):
            given = cache.given if base is None else intra.published(topic, self.context) - base
            cache_drops[name] = cache.dropped(given)
        counts = self.bag.counts()
        resends = dict(zip(relative, self.resends, strict=True))
        self._take_statuses()
        dropped = {name: cache_drops[name] + self.lost_by_topic.get(topic, 0)
                   for name, topic in zip(relative, self._topics, strict=True)}
        completeness = self.spans.check({
            name: [Segment(*segment) for segment in gap.segments]
            for name, gap in zip(relative, self._gaps, strict=True) if gap is not None},
            gaps=gaps, dropped=dropped)
        report = {'output': str(self.bag.directory), 'file': str(self.bag.path),
                  'message_count': self.bag.message_count, 'counts': counts,
                  'lost_events': self.lost_events, 'lost_by_topic': dict(self.lost_by_topic),
                  'stamp_gaps': gaps, 'cache_drops': cache_drops, 'resends': resends,
                  'drops': self.lost_events + sum(gaps.values()) + sum(cache_drops.values()),
                  'in_process_topics': len(self._intra), 'error': self.error,
                  'longest_pause_s': round(self.longest_pause_s, 6),
                  'complete': completeness['complete'], 'completeness': completeness}
        self.bag.custom_data.update({
            COMPLETENESS_KEY: json.dumps(completeness, sort_keys=True),
            'timo_recorder.messages_lost_events': str(self.lost_events),
            'timo_recorder.stamp_gaps': json.dumps(gaps, sort_keys=True),
            'timo_recorder.cache_drops': json.dumps(cache_drops, sort_keys=True),
            'timo_recorder.report': json.dumps(report, sort_keys=True),
        })
        if self.inputs_announced is not None:
            from timo_msgs_py.topics import INPUTS_METADATA_KEY
            self.bag.custom_data[INPUTS_METADATA_KEY] = json.dumps(
                self.inputs_announced, sort_keys=True)
        try:
            self.bag.close()
        except OSError as error:
            self.error = self.error or f'writing {self.bag.path} failed: {error}'
        if self.error:
            report['error'] = self.error
            saved = self.bag.saved_counts
            if saved is not None:               # finished where it stops: a readable bag
                report['error'] += (f'; the bag was finished with the {sum(saved.values())} '
                                    'messages that reached the disk')
                report['encoded_counts'] = counts
                report['counts'] = counts = saved
                report['message_count'] = sum(saved.values())
                self.bag.custom_data['timo_recorder.report'] = json.dumps(report,
                                                                           sort_keys=True)
                try:
                    self.bag.write_saved_metadata()
                except OSError:
                    pass                        # the first metadata.yaml stays
            else:
                report['error'] += '; the bag needs `timo bag repair`'
        self._finished_report = report
        log = self.get_logger()
        log.info(f"wrote {report['message_count']} messages to {report['output']}: "
                 + ', '.join(f'{t.rsplit("/", 1)[-1]} {n}' for t, n in counts.items()))
        if 'encoded_counts' in report:
            lost = {t: n - counts.get(t, 0) for t, n in report['encoded_counts'].items()}
            log.warning(f'encoded and lost to the failed write: {sum(lost.values())} ('
                        + ', '.join(f'{t.rsplit("/", 1)[-1]} {n}' for t, n in lost.items()
                                    if n) + ')')
        losses = {name: gaps[name] + cache_drops[name] + self.lost_by_topic.get(topic, 0)
                  for name, topic in zip(relative, self._topics, strict=True)}
        (log.warning if report['drops'] else log.info)(
            f"drops: {report['drops']}"
            + (' (' + ', '.join(f'{t} {n}' for t, n in losses.items() if n)
               + ')' if report['drops'] else ''))
        if completeness['complete'] is False:
            log.error(f"{completeness['reason']}: the recorder fell behind the run and lost "
                      'them (the report in metadata.yaml has the numbers)')
        elif completeness['complete'] is None:
            log.warning(completeness['reason'])
        if self.error:
            log.error(report['error'])
        return report

    def destroy_node(self) -> None:
        self.finish()
        super().destroy_node()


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


def _take_all(subscription, handle) -> None:
    """Pass every message still queued in ``subscription``'s reader to ``handle``, without an
    executor (as rclpy's ``wait_for_message`` takes); a reader already gone gives nothing."""
    try:
        with subscription.handle:
            while (taken := subscription.handle.take_message(
                    subscription.msg_type, subscription.raw)) is not None:
                handle(taken[0])
    except Exception:  # noqa: BLE001 - a reader already gone: the bag has what came
        pass


def read_report(bag) -> dict:
    """The report a recorder left in the bag's metadata.yaml (``timo_recorder.report``)."""
    import yaml

    from timo_recorder.bag_writer import bag_paths
    directory, _ = bag_paths(bag)
    info = yaml.safe_load((directory / 'metadata.yaml').read_text())
    return json.loads(info['rosbag2_bagfile_information']['custom_data']['timo_recorder.report'])


def main(args=None) -> int:
    """``recorder [--ros-args ...]``: record until SIGINT/SIGTERM; 0, 2 for a parameter out
    of range, 1 if the bag could not be written completely (a full disk)."""
    import rclpy

    from timo_msgs_py import runtime

    runtime.init(args, signals='flag')
    recorder = None
    executor = None
    try:
        try:
            recorder = RecorderNode()
        except (ValueError, FileExistsError) as error:     # a parameter out of its range
            rclpy.logging.get_logger(NODE_NAME).error(str(error))
            return 2
        # The twin's executor (timo_msgs_py.runtime: EventsExecutor unless TIMO_EXECUTOR says
        # otherwise), shared by spin and drain.
        executor = runtime.make_executor()
        executor.add_node(recorder)
        applied = cpu_priority.apply(recorder.cpu_priority)
        if runtime.apply_cpu_affinity(recorder.cpu_affinity):
            applied += f', CPU {recorder.cpu_affinity}'
        recorder.get_logger().info(f'CPU priority {applied}; {runtime.middleware_setup}')
        runtime.spin([recorder], executor=executor, until=lambda: recorder.finished)
        if not recorder.finished:
            recorder.drain(executor)
    finally:
        report = recorder.finish() if recorder is not None else None
        if executor is not None:
            executor.shutdown()
        if recorder is not None:
            recorder.destroy_node()
        rclpy.try_shutdown()
    return 1 if report is not None and report['error'] else 0


if __name__ == '__main__':
    sys.exit(main())
