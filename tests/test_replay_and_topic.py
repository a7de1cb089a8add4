"""``timo play`` and ``timo topic list|echo|hz`` against real processes over DDS (no mocks).

Bags are written here with mcap_ros2's writer in rosbag2's layout (``<run>/<run>_0.mcap`` with
the channels' ``offered_qos_profiles`` metadata and a minimal ``metadata.yaml``); the test's
own node subscribes with a deep history and compares what arrives with what was recorded.
"""
from __future__ import annotations

import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml
from graph_support import graph_domain
from rclpy import create_node, spin_once
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from timo_bringup.twin import start_node
from timo_msgs_py import convert, topics
from timo_offline.scenario import PAPER_SCENARIO
from timo_recorder.replay import Bag, parse_offered_qos, qos_from_offered

pytestmark = pytest.mark.ros

TIMO = [sys.executable, '-m', 'timo_cli.cli']
PERIOD_NS = 500_000
SHARE = Path(sys.prefix) / 'share'


# --- bag writing -----------------------------------------------------------------------------

def _msgdef(type_name: str) -> str:
    """The ros2msg schema text of ``pkg/msg/Type`` with its dependencies (rosbag2's form)."""
    def text_of(pkg: str, name: str) -> str:
        return (SHARE / pkg / 'msg' / f'{name}.msg').read_text()

    def deps(pkg: str, text: str) -> list[tuple[str, str]]:
        found = []
        for line in text.splitlines():
            line = line.split('#', 1)[0].strip()
            if not line:
                continue
            field_type = re.sub(r'\[.*\]$', '', line.split()[0])
            if '/' in field_type:
                dep_pkg, dep_name = field_type.split('/')[0], field_type.split('/')[-1]
            elif field_type[:1].isupper():
                dep_pkg, dep_name = pkg, field_type
            else:
                continue
            found.append((dep_pkg, dep_name))
        return found

    pkg, _, name = type_name.split('/')
    main = text_of(pkg, name)
    seen: list[tuple[str, str]] = []
    stack = deps(pkg, main)
    while stack:
        dep = stack.pop(0)
        if dep in seen:
            continue
        seen.append(dep)
        stack += deps(dep[0], text_of(*dep))
    parts = [main] + ['=' * 80 + f'\nMSG: {p}/{n}\n' + text_of(p, n) for p, n in seen]
    return '\n'.join(parts)


def _offered_qos_yaml(qos: QoSProfile) -> str:
    """A QoS as rosbag2 Jazzy writes it in a channel's offered_qos_profiles."""
    infinite = {'sec': 9223372036, 'nsec': 854775807}
    return yaml.safe_dump([{
        'history': qos.history.name.lower(), 'depth': qos.depth,
        'reliability': qos.reliability.name.lower(), 'durability': qos.durability.name.lower(),
        'deadline': infinite, 'lifespan': infinite, 'liveliness': 'automatic',
        'liveliness_lease_duration': infinite, 'avoid_ros_namespace_conventions': False,
    }], sort_keys=False)


def write_bag(directory: Path, messages: list[tuple[str, str, dict, int]]) -> Path:
    """A rosbag2-layout MCAP bag of (topic, type, message dict, log time ns)."""
    from mcap_ros2.writer import Writer
    directory.mkdir(parents=True)
    path = directory / f'{directory.name}_0.mcap'
    counts: dict[str, int] = {}
    with open(path, 'wb') as stream:
        writer = Writer(stream)
        schemas = {}
        for topic, type_name, _, _ in messages:
            if topic in counts:
                continue
            counts[topic] = 0
            schema = schemas.get(type_name) or writer.register_msgdef(type_name,
                                                                      _msgdef(type_name))
            schemas[type_name] = schema
            qos = topics.TOPICS[topic.strip('/')][1]
            # mcap_ros2's writer registers channels without metadata: register ours first.
            writer._channel_ids[topic] = writer._writer.register_channel(
                topic=topic, message_encoding='cdr', schema_id=schema.id,
                metadata={'offered_qos_profiles': _offered_qos_yaml(qos)})
        for topic, type_name, message, log_time in messages:
            writer.write_message(topic, schemas[type_name], message, log_time=log_time)
            counts[topic] += 1
        writer.finish()
    times = [m[3] for m in messages]
    (directory / 'metadata.yaml').write_text(yaml.safe_dump({'rosbag2_bagfile_information': {
        'version': 9, 'storage_identifier': 'mcap', 'relative_file_paths': [path.name],
        'duration': {'nanoseconds': max(times) - min(times)},
        'starting_time': {'nanoseconds_since_epoch': min(times)},
        'message_count': len(messages),
        'topics_with_message_count': [{'topic_metadata': {'name': t, 'type': ty},
                                       'message_count': counts[t]}
                                      for t, ty in {m[0]: m[1] for m in messages}.items()],
    }}, sort_keys=False))
    return directory


def _state(k: int) -> dict:
    values = [k * 10.0 + i + 0.25 for i in range(10)]
    stamp = k * PERIOD_NS
    return {'header': {'stamp': {'sec': stamp // 10**9, 'nanosec': stamp % 10**9},
                       'frame_id': ''},
            'name': list(convert._BOUNDARY_NAMES), 'position': values[0::2],
            'velocity': values[1::2], 'effort': []}


def _command(k: int) -> dict:
    stamp = k * PERIOD_NS
    return {'header': {'stamp': {'sec': stamp // 10**9, 'nanosec': stamp % 10**9},
                       'frame_id': ''},
            'name': list(convert.COMMAND_NAMES), 'position': [], 'velocity': [],
            'effort': [-k * 1.0, k + 0.5, k * 2.0]}


def twin_bag(directory: Path, count: int = 200, every: int = 4,
             period_ns: int = PERIOD_NS) -> Path:
    """``count`` boundary_state messages at k·period and a command at every ``every``-th."""
    messages = []
    for k in range(count):
        state = _state(k)
        stamp = k * period_ns
        state['header']['stamp'] = {'sec': stamp // 10**9, 'nanosec': stamp % 10**9}
        messages.append(('/boundary_state', 'sensor_msgs/msg/JointState', state, stamp))
        if k % every == 0:
            command = _command(k)
            command['header']['stamp'] = dict(state['header']['stamp'])
            messages.append(('/command', 'sensor_msgs/msg/JointState', command, stamp + 1000))
    return write_bag(directory, messages)


# --- the test's node -------------------------------------------------------------------------

class Listener:
    """Deep-history subscriptions on boundary_state, command and clock (arrival order)."""

    def __init__(self) -> None:
        self.node = create_node('replay_listener', start_parameter_services=False)
        deep = QoSProfile(depth=100_000, reliability=topics.CONTROL_QOS.reliability)
        clock_qos = QoSProfile(depth=100_000, reliability=topics.CLOCK_QOS.reliability)
        self.states: list[tuple[int, list[float]]] = []
        self.commands: list[tuple[int, list[float]]] = []
        self.clock: list[int] = []
        self.state_times: list[float] = []
        self.subscriptions = {
            'boundary_state': self.node.create_subscription(JointState, topics.BOUNDARY_STATE,
                                                            self._on_state, deep),
            'command': self.node.create_subscription(JointState, topics.COMMAND,
                                                     self._on_command, deep),
            'clock': self.node.create_subscription(Clock, topics.CLOCK, self._on_clock,
                                                   clock_qos)}

    def _on_state(self, msg) -> None:
        values, stamp = convert.measurement_from_msg(msg)
        self.states.append((stamp, values))
        self.state_times.append(time.monotonic())

    def _on_command(self, msg) -> None:
        values, stamp = convert.command_from_msg(msg)
        self.commands.append((stamp, values))

    def _on_clock(self, msg) -> None:
        self.clock.append(msg.clock.sec * 10**9 + msg.clock.nanosec)

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            spin_once(self.node, timeout_sec=0.02)
        return condition()

    def reset(self) -> None:
        self.states.clear()
        self.commands.clear()
        self.clock.clear()
        self.state_times.clear()


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=5.0)


def _play(env, procs, *args, listener: Listener | None = None,
          resume_on: tuple[str, ...] = ('boundary_state', 'command', 'clock')
          ) -> subprocess.Popen:
    """``timo play ... --start-paused``; resumed (SIGUSR1) once ``listener`` has matched the
    player's publishers on ``resume_on`` (the player itself waits for our subscriptions:
    both sides matched, nothing is lost at the start)."""
    proc = subprocess.Popen(TIMO + ['play', *map(str, args), '--quiet', '--start-paused'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            stdin=subprocess.DEVNULL)
    procs.append(proc)
    if listener is not None:
        matched = listener.spin_until(lambda: all(
            listener.subscriptions[name].get_publisher_count() > 0 for name in resume_on), 20.0)
        assert matched, 'the player\'s publishers never showed up'
        proc.send_signal(signal.SIGUSR1)
    return proc


def _finish(listener: Listener, proc: subprocess.Popen, timeout: float = 20.0) -> str:
    assert listener.spin_until(lambda: proc.poll() is not None, timeout), 'timo play hangs'
    out, err = proc.communicate()
    assert proc.returncode == 0, err
    return out


WAIT = ['--wait-for-subscribers', 1, '--wait-topic', 'boundary_state',
        '--wait-topic', 'command', '--wait-topic', 'clock']


# --- tests -----------------------------------------------------------------------------------

def test_bag_reader_and_recorded_qos(tmp_path: Path) -> None:
    """The bag's topics, counts, time range and recorded QoS as the player sees them."""
    bag = Bag(twin_bag(tmp_path / 'run'))
    assert sorted(bag.topics) == ['/boundary_state', '/command']
    assert bag.topics['/boundary_state'].count == 200
    assert bag.topics['/command'].count == 50
    assert bag.topics['/command'].type_name == 'sensor_msgs/msg/JointState'
    assert (bag.start_ns, bag.end_ns) == (0, 199 * PERIOD_NS)
    qos = qos_from_offered(bag.topics['/boundary_state'].offered_qos)
    assert qos.reliability == topics.CONTROL_QOS.reliability
    assert qos.depth == topics.CONTROL_QOS.depth
    # Humble's integer form too.
    humble = parse_offered_qos('- history: 1\n  depth: 1\n  reliability: 2\n  durability: 2\n')
    assert qos_from_offered(humble).reliability == topics.CLOCK_QOS.reliability
    times = [t for _, t, _ in bag.messages()]
    assert times == sorted(times) and len(times) == 250


def test_replay_reproduces_the_recorded_sequence_and_clock(domain) -> None:
    env, procs, tmp_path = domain
    path = twin_bag(tmp_path / 'run')
    listener = Listener()
    out = _finish(listener, _play(env, procs, path, *WAIT, listener=listener))
    assert 'played 250 messages' in out
    assert listener.spin_until(lambda: len(listener.states) >= 200
                               and len(listener.commands) >= 50, 5.0), (
        f'{len(listener.states)} states, {len(listener.commands)} commands; missing states '
        f'{sorted(set(range(0, 200 * PERIOD_NS, PERIOD_NS)) - {s for s, _ in listener.states})}')
    assert listener.states == [(k * PERIOD_NS, [k * 10.0 + i + 0.25 for i in range(10)])
                               for k in range(200)]
    assert listener.commands == [(k * PERIOD_NS, [-k * 1.0, k + 0.5, k * 2.0])
                                 for k in range(0, 200, 4)]
    # /clock follows the recorded (simulation) time: monotone, on the recorded times, covering
    # the range (best effort: allow a few losses).
    recorded = {k * PERIOD_NS for k in range(200)} | {k * PERIOD_NS + 1000
                                                      for k in range(0, 200, 4)}
    clock = listener.clock
    assert clock == sorted(clock)
    assert set(clock) <= recorded
    assert len(clock) >= 0.9 * len(recorded)
    assert clock[0] <= 5 * PERIOD_NS and clock[-1] >= 195 * PERIOD_NS


def test_a_recorded_clock_is_replayed_not_doubled(domain) -> None:
    """A bag with its own /clock: that clock is replayed as recorded and no second clock is
    generated (its values differ from the log times on purpose); --topics filters."""
    env, procs, tmp_path = domain
    messages = []
    for k in range(50):
        stamp = k * PERIOD_NS
        messages.append(('/boundary_state', 'sensor_msgs/msg/JointState', _state(k), stamp))
        value = stamp + 7
        messages.append(('/clock', 'rosgraph_msgs/msg/Clock',
                         {'clock': {'sec': value // 10**9, 'nanosec': value % 10**9}},
                         stamp + 100))
        messages.append(('/command', 'sensor_msgs/msg/JointState', _command(k), stamp + 200))
    path = write_bag(tmp_path / 'clocked', messages)
    listener = Listener()
    out = _finish(listener, _play(env, procs, path, '--clock', '--topics', 'boundary_state',
                                  '/clock', *WAIT[:-4], '--wait-topic', 'clock',
                                  listener=listener, resume_on=('boundary_state', 'clock')))
    assert 'played 100 messages' in out
    assert listener.spin_until(lambda: len(listener.states) >= 50, 5.0)
    assert listener.commands == []                         # filtered out
    assert [s for s, _ in listener.states] == [k * PERIOD_NS for k in range(50)]
    assert listener.clock and set(listener.clock) <= {k * PERIOD_NS + 7 for k in range(50)}
    assert listener.clock == sorted(listener.clock)


def test_rate_and_loop(domain) -> None:
    env, procs, tmp_path = domain
    path = twin_bag(tmp_path / 'slow', count=40, every=40, period_ns=20_000_000)   # 0.78 s
    listener = Listener()
    spans = {}
    for rate in (1, 2):
        listener.reset()
        out = _finish(listener, _play(env, procs, path, '--rate', rate, *WAIT,
                                         listener=listener))
        assert listener.spin_until(lambda: len(listener.states) >= 40, 5.0)
        assert [s for s, _ in listener.states] == [k * 20_000_000 for k in range(40)]
        spans[rate] = listener.state_times[-1] - listener.state_times[0]
        played = float(re.search(r' in ([0-9.]+) s', out).group(1))
        assert abs(played - spans[rate]) < 0.2
    assert 0.65 < spans[1] < 1.3
    assert 1.5 < spans[1] / spans[2] < 2.5
    # --loop: the sequence repeats until the player is stopped.
    listener.reset()
    proc = _play(env, procs, path, '--rate', 8, '--loop', *WAIT, listener=listener)
    assert listener.spin_until(lambda: len(listener.states) >= 100, 15.0)
    proc.send_signal(signal.SIGINT)
    out = _finish(listener, proc, 10.0)
    assert 'interrupted' in out
    stamps = [s for s, _ in listener.states]
    assert stamps == [(k % 40) * 20_000_000 for k in range(len(stamps))]
    # The generated clock jumps back at each loop and is monotone within one.
    assert listener.clock.count(0) >= 2


def _lines_until(proc: subprocess.Popen, pattern: str, timeout: float) -> list[str]:
    """Read proc's stdout in a thread until a line matches ``pattern`` (or timeout)."""
    lines: list[str] = []
    found = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line.rstrip('\n'))
            if re.search(pattern, line):
                found.set()
    threading.Thread(target=read, daemon=True).start()
    found.wait(timeout)
    return lines


def _topic_list(env, *options: str, timeout: float = 20.0) -> str:
    """``timo topic list`` until it shows the plant's topics (discovery may take a while for
    a new participant: a retry as a user would retry)."""
    listing = ''
    deadline = time.monotonic() + timeout
    while '/boundary_state' not in listing and time.monotonic() < deadline:
        listing = subprocess.run(TIMO + ['topic', 'list', *options], env=env,
                                 capture_output=True, text=True, timeout=30).stdout
    return listing


def test_topic_list_echo_hz_on_a_running_twin(domain) -> None:
    env, procs, tmp_path = domain
    plant, _ = start_node('plant', PAPER_SCENARIO, env=env, log_dir=tmp_path)
    procs.append(plant)
    listing = _topic_list(env, '-t')
    lines = listing.splitlines()
    for expected in ('/boundary_state [sensor_msgs/msg/JointState]',
                     '/command [sensor_msgs/msg/JointState]',
                     '/clock [rosgraph_msgs/msg/Clock]',
                     '/diagnostics [diagnostic_msgs/msg/DiagnosticArray]'):
        assert expected in lines, listing
    assert lines == sorted(lines)
    plain = _topic_list(env).splitlines()
    assert '/boundary_state' in plain and all(name.startswith('/') and ' ' not in name
                                              for name in plain)

    # echo and hz wait for messages; the controller starts the loop.
    echo = subprocess.Popen(TIMO + ['topic', 'echo', '/boundary_state', '--once',
                                    '--timeout', '30'],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    hz = subprocess.Popen(TIMO + ['topic', 'hz', '/clock', '--window', '200'], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    procs += [echo, hz]
    # the loop starts once echo and hz are in the graph (so both see it from its start)
    watcher = create_node('topic_watcher')
    try:
        deadline = time.monotonic() + 60.0
        while (watcher.count_subscribers('/boundary_state') < 1
               or watcher.count_subscribers('/clock') < 1):
            assert time.monotonic() < deadline, 'timo topic echo / hz never subscribed'
            spin_once(watcher, timeout_sec=0.05)
    finally:
        watcher.destroy_node()
    controller, _ = start_node('controller', PAPER_SCENARIO, env=env, log_dir=tmp_path)
    procs.append(controller)
    out, err = echo.communicate(timeout=40)
    assert echo.returncode == 0, err
    assert out.rstrip().endswith('---')
    document = yaml.safe_load(out.rstrip()[:-3])
    assert list(document) == ['header', 'name', 'position', 'velocity', 'effort']
    assert document['name'] == list(convert._BOUNDARY_NAMES)
    assert document['name'][0] == 'hub_angle'
    assert len(document['position']) == len(document['velocity']) == 5
    assert '\nname:\n- hub_angle\n- tip_deflection\n' in out
    assert out.startswith('header:\n  stamp:\n    sec: ')

    lines = _lines_until(hz, r'window: \d+', 20.0)
    hz.send_signal(signal.SIGINT)
    hz.wait(timeout=10)
    text = '\n'.join(lines)
    match = re.search(r'average rate: ([0-9.]+)\n\tmin: [0-9.]+s max: [0-9.]+s '
                      r'std dev: [0-9.]+s window: (\d+)', text)
    assert match, text
    assert float(match.group(1)) > 0 and int(match.group(2)) > 0
