"""Replay of recorded bags without ``ros2 bag play``: the logic behind ``timo play``.

A bag is rosbag2's MCAP layout: a directory ``<run>/`` with ``<run>_0.mcap`` (more split files
are read in the order of ``metadata.yaml``'s ``relative_file_paths``, else by name) and
``metadata.yaml``; a single ``.mcap`` file works too.  It is read through
:mod:`timo_recorder.bag_reader`, which checks it first (CRCs, a cut-short end, a foreign or
wrong file): a bag that fails a check is not played at all.  Channels carry rosbag2's
``offered_qos_profiles`` metadata (YAML, Jazzy's string form or Humble's integers); schemas
name the ROS type (``sensor_msgs/msg/JointState``).  The bag is read with the ``mcap`` package
directly, messages are never deserialised: their CDR bytes are published as they were recorded
(``Publisher.publish(bytes)``).

Timing follows the recorded *log times*, which for the twin are simulation times (ns): a
message recorded at log time ``t`` is published at wall time ``start + (t - t0) / rate``.  A
late player publishes at once and catches up, like ``ros2 bag play``.  ``/clock`` (generated:
``rosgraph_msgs/Clock`` with :data:`timo_msgs_py.topics.CLOCK_QOS`) carries the recorded time:
one tick at each distinct log time, and ticks at ``clock_hz`` (interpolated bag time) across
gaps between messages.  A bag that has its own clock topic is replayed as recorded, and no
second clock is generated.
"""
from __future__ import annotations

import importlib
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from timo_recorder.bag_reader import open_bag

CLOCK_TYPE = 'rosgraph_msgs/msg/Clock'
#: rmw's "infinite" duration as rosbag2 writes it in offered_qos_profiles.
_INFINITE_SEC = 9223372036


# --- bag reading -------------------------------------------------------------------------------

@dataclass
class BagTopic:
    """One topic of a bag: its fully qualified name, type, recorded QoS and message count."""

    name: str
    type_name: str
    offered_qos: list[dict] = field(default_factory=list)
    count: int = 0


def parse_offered_qos(text: str | None) -> list[dict]:
    """rosbag2's ``offered_qos_profiles`` channel metadata as a list of dicts ([] if absent)."""
    if not text:
        return []
    try:
        profiles = yaml.safe_load(text)
    except yaml.YAMLError:
        return []
    if isinstance(profiles, dict):
        profiles = [profiles]
    return [p for p in profiles or [] if isinstance(p, dict)]


class Bag:
    """A bag's topics, time range and messages (as (topic, log time ns, CDR bytes)), checked
    as :func:`timo_recorder.bag_reader.open_bag` checks it.

    :raises timo_recorder.bag_reader.BagError: the bag does not pass every check (damaged,
        cut short, foreign, or with a missing or wrong metadata.yaml): one line saying what
        is wrong and where, pointing at ``timo bag repair`` where that helps.
    """

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self._bag = open_bag(path)
        self.files = self._bag.files
        self.topics: dict[str, BagTopic] = {
            name: BagTopic(name, info.type, parse_offered_qos(info.qos_text), info.count)
            for name, info in self._bag.topics.items()}
        self.start_ns: int | None = self._bag.start_ns
        self.end_ns: int | None = self._bag.end_ns
        self.message_count = self._bag.message_count

    @property
    def duration_ns(self) -> int:
        return 0 if self.start_ns is None else self.end_ns - self.start_ns

    def messages(self, topics: Iterable[str] | None = None,
                 start_ns: int | None = None) -> Iterator[tuple[str, int, bytes]]:
        """(topic, log time ns, CDR bytes) in log-time order."""
        wanted = None if topics is None else list(topics)
        for message in self._bag.messages(topics=wanted, start_ns=start_ns):
            yield message.topic, message.log_time_ns, message.data


# --- types and QoS ----------------------------------------------------------------------------

def message_class(type_name: str):
    """The Python class of ``pkg/msg/Type`` (also accepts ``pkg/Type``)."""
    parts = type_name.split('/')
    if len(parts) == 2:
        parts = [parts[0], 'msg', parts[1]]
    if len(parts) != 3 or not all(parts):
        raise ValueError(f'not a ROS message type name: {type_name!r}')
    package, kind, name = parts
    try:
        return getattr(importlib.import_module(f'{package}.{kind}'), name)
    except (ImportError, AttributeError) as error:
        raise ValueError(f'message type {type_name} is not installed ({error})') from error


def _policy(enum, value, names: dict[str, str]):
    if isinstance(value, int):
        return enum(value)
    if isinstance(value, str):
        key = names.get(value.strip().lower().replace('-', '_'))
        if key is not None:
            return getattr(enum, key)
    return None


def _duration(value):
    from rclpy.duration import Duration
    if not isinstance(value, dict):
        return None
    sec, nsec = int(value.get('sec', 0)), int(value.get('nsec', value.get('nanosec', 0)))
    if sec >= _INFINITE_SEC or (sec == 0 and nsec == 0):
        return None
    return Duration(seconds=sec, nanoseconds=nsec)


def qos_from_offered(profiles: list[dict]):
    """One publisher QoS from a topic's recorded offers, adapted like rosbag2's player: reliable
    or transient-local only if every offer was; the deepest history; deadline, lifespan and
    liveliness when all offers agree.  ``None`` if there are no offers."""
    from rclpy.qos import (
        DurabilityPolicy,
        HistoryPolicy,
        LivelinessPolicy,
        QoSProfile,
        ReliabilityPolicy,
    )
    if not profiles:
        return None
    reliability = [_policy(ReliabilityPolicy, p.get('reliability'),
                           {'reliable': 'RELIABLE', 'best_effort': 'BEST_EFFORT',
                            'system_default': 'SYSTEM_DEFAULT'}) for p in profiles]
    durability = [_policy(DurabilityPolicy, p.get('durability'),
                          {'volatile': 'VOLATILE', 'transient_local': 'TRANSIENT_LOCAL',
                           'system_default': 'SYSTEM_DEFAULT'}) for p in profiles]
    history = [_policy(HistoryPolicy, p.get('history'),
                       {'keep_last': 'KEEP_LAST', 'keep_all': 'KEEP_ALL',
                        'system_default': 'SYSTEM_DEFAULT'}) for p in profiles]
    depths = [int(p.get('depth') or 0) for p in profiles]
    qos = QoSProfile(depth=max(max(depths), 1))
    qos.reliability = (ReliabilityPolicy.RELIABLE
                       if all(r == ReliabilityPolicy.RELIABLE for r in reliability)
                       else ReliabilityPolicy.BEST_EFFORT)
    qos.durability = (DurabilityPolicy.TRANSIENT_LOCAL
                      if all(d == DurabilityPolicy.TRANSIENT_LOCAL for d in durability)
                      else DurabilityPolicy.VOLATILE)
    if all(h == HistoryPolicy.KEEP_ALL for h in history):
        qos.history = HistoryPolicy.KEEP_ALL
    first = profiles[0]
    if all(p.get('deadline') == first.get('deadline') for p in profiles):
        if (deadline := _duration(first.get('deadline'))) is not None:
            qos.deadline = deadline
    if all(p.get('lifespan') == first.get('lifespan') for p in profiles):
        if (lifespan := _duration(first.get('lifespan'))) is not None:
            qos.lifespan = lifespan
    liveliness = [_policy(LivelinessPolicy, p.get('liveliness'),
                          {'automatic': 'AUTOMATIC', 'manual_by_topic': 'MANUAL_BY_TOPIC',
                           'system_default': 'SYSTEM_DEFAULT'}) for p in profiles]
    if liveliness[0] is not None and all(v == liveliness[0] for v in liveliness):
        qos.liveliness = liveliness[0]
        if (lease := _duration(first.get('liveliness_lease_duration'))) is not None:
            qos.liveliness_lease_duration = lease
    return qos


def qos_for_topic(topic: BagTopic):
    """The recorded QoS, else the twin's QoS of that topic (by its last name component), else
    reliable keep-last 10."""
    from rclpy.qos import QoSProfile

    from timo_msgs_py import topics
    qos = qos_from_offered(topic.offered_qos)
    if qos is not None:
        return qos
    known = topics.TOPICS.get(topic.name.rstrip('/').rsplit('/', 1)[-1])
    if known is not None and known[0] == topic.type_name:
        return known[1]
    return QoSProfile(depth=10)


def normalize_namespace(namespace: str | None) -> str:
    """'' for none, else ``/a/b`` (a leading slash, no trailing one)."""
    if not namespace or namespace.strip('/') == '':
        return ''
    return '/' + namespace.strip('/')


def absolute(name: str) -> str:
    return name if name.startswith('/') else '/' + name


# --- the player --------------------------------------------------------------------------------

@dataclass
class PlayStats:
    messages: int = 0
    clock_ticks: int = 0
    loops: int = 0
    wall_s: float = 0.0
    interrupted: bool = False
    bag_time_ns: int | None = None
    first_publish: float | None = None    # time.monotonic() of the first message published
    last_publish: float | None = None

    @property
    def span_s(self) -> float:
        """Wall seconds from the first message published to the last."""
        if self.first_publish is None:
            return 0.0
        return self.last_publish - self.first_publish


class Player:
    """Publishes a bag's messages on their topics, timed by the recorded log times.

    Create it (publishers are made at once), then :meth:`run` it in the thread that owns the
    node; nothing needs spinning for publishing.  ``clock``: 'auto' generates ``/clock`` unless
    the bag's own clock topic is replayed, 'on' the same (with a note if the bag has one),
    'off' never generates one.
    """

    def __init__(self, node, bag: Bag, *, rate: float = 1.0, loop: bool = False,
                 topics: Iterable[str] | None = None, clock: str = 'auto',
                 clock_hz: float = 40.0, namespace: str | None = None,
                 start_paused: bool = False, paused: threading.Event | None = None,
                 start_offset_s: float = 0.0,
                 wait_for_subscribers: int = 0, wait_topics: Iterable[str] | None = None,
                 progress: Callable[[PlayStats, int, str], None] | None = None,
                 log: Callable[[str], None] | None = None,
                 tap: Callable[[str, int, bytes], None] | None = None) -> None:
        from timo_msgs_py import topics as twin_topics

        if rate <= 0:
            raise ValueError(f'rate must be > 0, not {rate}')
        self.node = node
        self.bag = bag
        self.rate = rate
        self.loop = loop
        self.clock_hz = clock_hz
        self.start_offset_ns = round(start_offset_s * 1e9)
        self.wait_for_subscribers = wait_for_subscribers
        self.progress = progress
        self.log = log or (lambda text: print(text, file=sys.stderr, flush=True))
        self.namespace = normalize_namespace(namespace)
        if topics:
            wanted = [absolute(t) for t in topics]
            unknown = [t for t in wanted if t not in bag.topics]
            if unknown:
                raise ValueError(f'not in the bag: {", ".join(unknown)} '
                                 f'(it has {", ".join(sorted(bag.topics))})')
        else:
            wanted = list(bag.topics)
        self.selected = wanted
        self.publishers = {}
        for name in self.selected:
            topic = bag.topics[name]
            self.publishers[name] = node.create_publisher(
                message_class(topic.type_name), self.namespace + name, qos_for_topic(topic))
        bag_has_clock = any(bag.topics[name].type_name == CLOCK_TYPE for name in self.selected)
        if clock == 'on' and bag_has_clock:
            self.log('timo play: the bag has its own clock topic; replaying it, '
                     'not generating a second /clock')
        self.clock_publisher = None
        if clock in ('auto', 'on') and not bag_has_clock:
            from rosgraph_msgs.msg import Clock
            self._clock_msg = Clock()
            self.clock_publisher = node.create_publisher(
                Clock, self.namespace + '/' + twin_topics.CLOCK, twin_topics.CLOCK_QOS)
        # Waitable: the played topics (bag names) and the generated clock (as /clock).
        self._waitable = dict(self.publishers)
        if self.clock_publisher is not None:
            self._waitable.setdefault('/' + twin_topics.CLOCK, self.clock_publisher)
        self.wait_topics = [absolute(t) for t in (wait_topics or [])]
        for name in self.wait_topics:
            if name not in self._waitable:
                raise ValueError(f'--wait-topic {name}: not a played topic '
                                 f'(played: {", ".join(sorted(self._waitable))})')
        self.paused = paused if paused is not None else threading.Event()
        if start_paused:
            self.paused.set()
        self._last_clock_ns: int | None = None
        self._last_clock_wall = 0
        self.match_settle_s = 0.25
        #: Called with (bag topic, log time ns, CDR bytes) after each message is published
        #: (``timo play --live`` forwards the bag to Foxglove through it).
        self.tap = tap

    # pause / resume (SIGUSR1, or Enter on a terminal, toggles)
    def toggle_pause(self) -> None:
        _toggle(self.paused)

    def _publish_clock(self, bag_ns: int, stats: PlayStats) -> None:
        if self.clock_publisher is None or bag_ns == self._last_clock_ns:
            return
        self._clock_msg.clock.sec, self._clock_msg.clock.nanosec = divmod(bag_ns, 1_000_000_000)
        self.clock_publisher.publish(self._clock_msg)
        self._last_clock_ns = bag_ns
        self._last_clock_wall = time.monotonic_ns()
        stats.clock_ticks += 1

    def _first_topic(self) -> str | None:
        for name, _, _ in self.bag.messages(self.selected):
            return name
        return None

    def wait_for_matches(self, ok: Callable[[], bool]) -> bool:
        """Block until each wait topic (default: the first played one) has enough
        subscriptions."""
        if self.wait_for_subscribers <= 0:
            return True
        names = self.wait_topics or [n for n in [self._first_topic()] if n]
        for name in names:
            publisher = self._waitable[name]
            self.log(f'timo play: waiting for {self.wait_for_subscribers} subscription(s) on '
                     f'{publisher.topic_name}')
            while publisher.get_subscription_count() < self.wait_for_subscribers:
                if not ok():
                    return False
                time.sleep(0.01)
        # Matching is not symmetric: the subscriber's side may match this publisher a little
        # later, and what it receives before that is lost.  A short settle covers it (a
        # subscriber that must not lose a sample: --start-paused, resume once it sees us).
        time.sleep(self.match_settle_s)
        return True

    def run(self, ok: Callable[[], bool] | None = None) -> PlayStats:
        """Play (each loop) until the end, or until ``ok()`` turns false (Ctrl-C)."""
        ok = ok or self.node.context.ok
        stats = PlayStats()
        begin = time.monotonic()
        try:
            if not self.wait_for_matches(ok):
                stats.interrupted = True
                return stats
            while True:
                if not self._play_once(stats, ok):
                    stats.interrupted = True
                    break
                stats.loops += 1
                if not self.loop:
                    break
        except KeyboardInterrupt:
            stats.interrupted = True
        stats.wall_s = time.monotonic() - begin
        return stats

    def _play_once(self, stats: PlayStats, ok: Callable[[], bool]) -> bool:
        if self.bag.start_ns is None:
            return True
        t0 = self.bag.start_ns + self.start_offset_ns
        wall0 = time.monotonic_ns()
        clock_period_ns = round(1e9 / self.clock_hz) if self.clock_hz > 0 else 0
        last_progress = 0.0
        self._last_clock_ns = None

        def wall_target(bag_ns: int) -> int:
            return wall0 + round((bag_ns - t0) / self.rate)

        ticking = self.clock_publisher is not None and clock_period_ns > 0
        self._last_clock_wall = wall0
        for name, log_time, data in self.bag.messages(self.selected, start_ns=t0):
            # Wait until the message is due, ticking the clock across gaps at clock_hz and
            # honouring pause (a pause shifts the time base by its length).
            while True:
                if not ok():
                    return False
                if self.paused.is_set():
                    paused_at = time.monotonic_ns()
                    self._report(stats, log_time, '[PAUSED] ')
                    while self.paused.is_set():
                        if not ok():
                            return False
                        time.sleep(0.02)
                    wall0 += time.monotonic_ns() - paused_at
                now = time.monotonic_ns()
                due = wall_target(log_time)
                if now >= due:
                    break
                # A gap longer than the clock period: interpolated ticks at clock_hz.
                if ticking and now - self._last_clock_wall >= clock_period_ns:
                    bag_now = t0 + round((now - wall0) * self.rate)
                    if self._last_clock_ns is None or bag_now > self._last_clock_ns:
                        self._publish_clock(min(bag_now, log_time), stats)
                    self._last_clock_wall = now
                wake = min(due, self._last_clock_wall + clock_period_ns) if ticking else due
                time.sleep(min(max(wake - time.monotonic_ns(), 0) * 1e-9, 0.05))
            self._publish_clock(log_time, stats)
            self.publishers[name].publish(data)
            if self.tap is not None:
                self.tap(name, log_time, data)
            stats.messages += 1
            stats.bag_time_ns = log_time
            wall = time.monotonic()
            if stats.first_publish is None:
                stats.first_publish = wall
            stats.last_publish = wall
            if self.progress is not None:
                if wall - last_progress >= 0.2:
                    last_progress = wall
                    self._report(stats, log_time, '[RUNNING]')
        return True

    def _report(self, stats: PlayStats, bag_ns: int, state: str) -> None:
        if self.progress is not None:
            self.progress(stats, bag_ns, state)

    def flush(self, timeout_s: float = 2.0) -> bool:
        """Wait until reliable subscribers acknowledged everything published (so that exiting
        right after the last message loses nothing)."""
        from rclpy.duration import Duration
        from rclpy.qos import ReliabilityPolicy
        done = True
        deadline = time.monotonic() + timeout_s
        for publisher in self.publishers.values():
            if publisher.qos_profile.reliability != ReliabilityPolicy.RELIABLE:
                continue
            left = max(deadline - time.monotonic(), 0.0)
            done = publisher.wait_for_all_acked(Duration(nanoseconds=round(left * 1e9))) and done
        return done


def _toggle(event: threading.Event) -> None:
    if event.is_set():
        event.clear()
    else:
        event.set()


def install_pause_toggle(paused: threading.Event, keys: bool = True) -> None:
    """SIGUSR1 toggles ``paused``; on a terminal (``keys``), so does Enter.  Install it first
    thing, so that an early SIGUSR1 cannot kill the process."""
    if hasattr(signal, 'SIGUSR1'):
        signal.signal(signal.SIGUSR1, lambda *_: _toggle(paused))
    if keys and sys.stdin is not None and sys.stdin.isatty():
        def read() -> None:
            for _ in sys.stdin:
                _toggle(paused)
        threading.Thread(target=read, daemon=True, name='timo-play-keys').start()
