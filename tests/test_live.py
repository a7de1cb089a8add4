"""The live view (timo_live): a real WebSocket client speaking ``foxglove.sdk.v1`` to the bridge.

The client (:class:`timo_live.probe_client.ProbeClient`, on the ``websockets`` package) is what
Foxglove or PlotJuggler would be.  The bridge runs as the installed ``live_bridge`` executable
(as ``ros2 run timo_live live_bridge``) beside plant and controller processes started with the
twin's bringup, lock-step, each test in a DDS domain of its own; the oracle for message
content is a DDS probe of the same run (every boundary_state and command it heard).  The
in-process hand-off is tested with a node publishing through :class:`timo_msgs_py.intra.
Publisher` in the test process; ``timo play --live`` with a bag written for the test.
"""
from __future__ import annotations

import math
import re
import resource
import shutil
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest
from graph_support import Probe, graph_domain
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger

from timo_bringup.twin import start_node
from timo_live.probe_client import ProbeClient
from timo_live.server import LiveServer, service_definitions
from timo_msgs_py import convert, topics
from timo_offline.scenario import PAPER_SCENARIO
from timo_recorder.bag_writer import BagWriter, message_definition

PERIOD_NS = 500_000
URL = re.compile(r'Foxglove live view: (ws://\S+)')


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=5.0)


def _state(stamp_ns: int) -> JointState:
    msg = JointState()
    convert.measurement_to_msg([stamp_ns * 1e-9 + k for k in range(10)], stamp_ns, msg)
    return msg


def _clock(stamp_ns: int) -> Clock:
    return convert.clock_to_msg(stamp_ns, Clock())


def _bridge_executable() -> str:
    found = shutil.which('live_bridge') or str(Path(sys.executable).parent / 'live_bridge')
    assert Path(found).is_file(), 'live_bridge is not installed (make setup)'
    return found


def start_bridge(env, tmp_path: Path, procs: list, **parameters) -> tuple[subprocess.Popen,
                                                                          Path, str]:
    """The ``live_bridge`` executable on port 0; its process, log and URL."""
    cmd = [_bridge_executable(), '--ros-args', '-p', 'port:=0']
    for key, value in parameters.items():
        cmd += ['-p', f'{key}:={value}']
    log = tmp_path / 'live_bridge.log'
    proc = subprocess.Popen(cmd, stdout=open(log, 'w'), stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL)
    procs.append(proc)
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        found = URL.search(log.read_text(errors='replace'))
        if found:
            return proc, log, found.group(1)
        assert proc.poll() is None, log.read_text()
        time.sleep(0.05)
    raise AssertionError(f'no address in the bridge log: {log.read_text()}')


def connect(url: str, channels: int = len(topics.TOPICS), **kwargs) -> ProbeClient:
    client = ProbeClient(url, **kwargs)
    assert client.wait(lambda: len(client.channels) >= channels and client.server_info
                       is not None, 30.0), client.channels
    return client


def launch_twin(probe: Probe, env, tmp_path: Path, procs: list, readers: int,
                **plant_parameters) -> None:
    """Controller first, then the plant told to wait for ``readers`` boundary_state readers
    (controller, probe, bridge) and for a listener on every telemetry topic (the bridge)."""
    controller, _ = start_node('controller', PAPER_SCENARIO, None, {'start_subscribers': readers},
                               env=env, log_dir=tmp_path)
    procs.append(controller)
    assert probe.spin_until(lambda: probe.command_publishers() > 0, 30.0)
    plant, _ = start_node('plant', PAPER_SCENARIO, None,
                          {'start_subscribers': readers, 'start_listeners': 1,
                           **plant_parameters}, env=env, log_dir=tmp_path)
    procs.append(plant)


def _rss_mb() -> float:
    with open('/proc/self/statm') as statm:
        return int(statm.read().split()[1]) * resource.getpagesize() / 1e6


# --- the server alone ---------------------------------------------------------------------------

def test_server_thins_on_the_simulation_time_grid_with_the_recorders_schema() -> None:
    """thinning='simulation': 2001 samples 0.5 ms apart (1 s of simulation) thinned to
    100 Hz reach the client as exactly the 101 samples on the 10 ms grid, bytes untouched, log
    time = stamp; a second topic at 0 Hz passes whole, each stamp once (every clock is sent
    twice here, as a re-send would be); the clock channel feeds the server time; a stamp that
    goes back (a reset) restarts the grid; channel schemas are the recorder's text, service
    schemas the halves of the .srv file."""
    server = LiveServer(host='127.0.0.1', port=0)
    try:
        server.add_topic('boundary_state', '/boundary_state', 'sensor_msgs/msg/JointState',
                         rate_hz=100.0, thinning='simulation')
        server.add_topic('clock', '/clock', 'rosgraph_msgs/msg/Clock', rate_hz=0.0,
                         is_clock=True, thinning='simulation')
        client = connect(server.url, channels=2)
        schema = client.channel_by_topic('/boundary_state')
        assert schema['schema'] == message_definition('sensor_msgs/msg/JointState')
        assert (schema['schemaEncoding'], schema['encoding']) == ('ros2msg', 'cdr')
        subs = client.subscribe()
        assert client.wait(lambda: len(server.stats()['clients']) == 1
                           and server.stats()['subscribed_clients'] == 1, 20.0)
        sent = {}
        for k in range(2001):
            stamp = k * PERIOD_NS
            sent[stamp] = serialize_message(_state(stamp))
            server.forward('boundary_state', sent[stamp])
            server.forward('clock', serialize_message(_clock(stamp)))
            server.forward('clock', serialize_message(_clock(stamp)))      # a repeat
        for k in range(3):                                   # a reset: t = 0 again
            server.forward('boundary_state', serialize_message(_state(k * PERIOD_NS)))
        got = client.messages
        assert client.wait(lambda: len(got[subs['/boundary_state']]) == 102
                           and len(got[subs['/clock']]) == 2001, 30.0), len(
            got[subs['/boundary_state']])
        kept = got[subs['/boundary_state']]
        assert [t for t, _ in kept[:101]] == [k * 10_000_000 for k in range(101)]
        assert all(data == sent[t] for t, data in kept[:101])
        assert kept[101][0] == 0                             # the grid restarted
        assert client.wait(lambda: client.times and client.times[-1] == 1_000_000_000, 20.0)
        counts = server.stats()['topics']
        assert counts['boundary_state'] == {'forwarded': 102, 'thinned': 2001 + 3 - 102,
                                            'repeats': 0}
        assert counts['clock'] == {'forwarded': 2001, 'thinned': 0, 'repeats': 2001}
        assert server.stats()['clients'][next(iter(server.stats()['clients']))]['sent'] == (
            102 + 2001)
        client.close()
    finally:
        server.close()
    request, response = service_definitions('std_srvs/srv/SetBool')
    assert request.split('#')[0].split() == ['bool', 'data']
    assert response.split()[:2] == ['bool', 'success']


def test_server_thins_on_the_wall_clock_to_the_newest_sample() -> None:
    """thinning='wall' at 60 Hz, flushed at given wall times (no real clock involved): a
    flush forwards each topic's newest message if 1/60 s passed since its previous one, never
    an older one, never a stamp twice; between flushes nothing goes out; the server time is
    the newest clock forwarded.  Over any run the count forwarded is at most the rate times
    the wall time it spans, plus one."""
    server = LiveServer(host='127.0.0.1', port=0)
    try:
        feed = server.add_topic('boundary_state', '/boundary_state',
                                'sensor_msgs/msg/JointState', rate_hz=60.0)
        clock = server.add_topic('clock', '/clock', 'rosgraph_msgs/msg/Clock', rate_hz=60.0,
                                 is_clock=True)
        assert server.flush_interval_s == 1 / 60
        client = connect(server.url, channels=2)
        subs = client.subscribe()
        assert client.wait(lambda: server.stats()['subscribed_clients'] == 1, 20.0)
        sent = {}
        k = 0

        def publish(count: int) -> int:
            nonlocal k
            for _ in range(count):
                stamp = k * PERIOD_NS
                sent[stamp] = serialize_message(_state(stamp))
                feed(sent[stamp])
                clock(serialize_message(_clock(stamp)))
                k += 1
            return (k - 1) * PERIOD_NS                   # the newest stamp

        newest = [publish(100)]
        assert server.flush(now=0.0) == 2                # the newest of each topic
        publish(100)
        assert server.flush(now=0.010) == 0              # 10 ms < 1/60 s: nothing
        newest.append(publish(100))
        assert server.flush(now=0.017) == 2              # not the one of 10 ms, the newest
        feed(sent[newest[-1]])                           # a repeat of the stamp forwarded
        assert server.flush(now=0.040) == 0
        wall = [0.017]
        for step in range(1, 40):                        # 2 kHz of samples, flushed at 1 kHz
            publish(2)
            if server.flush(now=0.017 + step * 0.001):
                wall.append(0.017 + step * 0.001)
        newest.append(publish(1))
        server.flush(now=1.0)
        got = client.messages[subs['/boundary_state']]
        forwarded = server.stats()['topics']['boundary_state']['forwarded']
        assert client.wait(lambda: len(got) == forwarded, 20.0), (len(got), forwarded)
        stamps = [t for t, _ in got]
        assert stamps[:2] == newest[:2] and stamps[-1] == newest[-1]
        assert stamps == sorted(set(stamps))             # each stamp once, in order
        assert all(data == sent[t] for t, data in got)
        assert forwarded - 2 <= (wall[-1] - wall[0]) * 60 + 1   # the 40 ms of fast flushes
        assert server.stats()['topics']['boundary_state']['repeats'] == 1
        assert client.wait(lambda: client.times and client.times[-1] == newest[-1], 20.0)
        client.close()
    finally:
        server.close()


def test_a_stalled_client_costs_bounded_memory_and_is_reported() -> None:
    """A client that subscribes and then never reads: 200,000 messages of 1 kB (200 MB) are
    forwarded while it stalls; the process grows by far less (the SDK's per-client queue of
    ``message_backlog_size`` messages drops the oldest), forwarding stays cheap, the SDK's
    "outbox full" report is counted, and a reading client still gets the newest messages."""
    server = LiveServer(host='127.0.0.1', port=0, message_backlog_size=64)
    try:
        sink = server.add_topic('boundary_state', '/boundary_state',
                                'sensor_msgs/msg/JointState')
        stalled = connect(server.url, channels=1)
        stalled.subscribe()
        assert stalled.wait(lambda: server.stats()['subscribed_clients'] == 1, 20.0)
        stalled.stall()
        reader = connect(server.url, channels=1, keep=False)
        reader_subs = reader.subscribe()
        assert reader.wait(lambda: server.stats()['subscribed_clients'] == 2, 20.0)
        # trailing bytes: still CDR; a stamp of its own each (a repeated one is not forwarded)
        payload = bytearray(serialize_message(_state(0)) + bytes(1000))
        stamp_at = struct.Struct('<iI').pack_into
        before = _rss_mb()
        start = time.perf_counter()
        for k in range(200_000):
            stamp_at(payload, 4, k // 2000, (k % 2000) * PERIOD_NS)
            sink(bytes(payload))
        per_message_us = (time.perf_counter() - start) / 200_000 * 1e6
        growth = _rss_mb() - before
        assert growth < 40.0, f'RSS grew {growth:.1f} MB for 200 MB forwarded'
        assert per_message_us < 50.0
        assert server.stats()['outbox_full_reports'], 'the SDK did not report a full outbox'
        sub_id = reader_subs['/boundary_state']
        assert reader.wait(lambda: reader.counts[sub_id] > 1000, 30.0)
        reader.close()
        stalled.close()
    finally:
        server.close()


# --- against a running twin ---------------------------------------------------------------------

@pytest.mark.ros
def test_a_client_sees_the_running_twin(domain) -> None:
    """Lock-step, 1 s of simulation, thinned on the wall clock: serverInfo lists the
    capabilities, the channels are the twin's topics with the recorder's schema text; every
    periodic topic reaches the client at most at its wall rate (60 Hz default, command 20 Hz
    by its own parameter: the bridge's counts against its lifetime), each stamp once and in
    order, log time = stamp, decoding to what the DDS probe heard at that stamp, and the
    newest sample (t = 1 s) of each in the end; the server time follows the clock to t = 1 s."""
    env, procs, tmp_path = domain
    # Normal priority: the test is about content; under SCHED_IDLE on a loaded machine the
    # bridge may be starved past its readers' depth.
    started = time.monotonic()
    _, log, url = start_bridge(env, tmp_path, procs, cpu_priority='normal',
                               **{'topic_rates.command': 20.0})
    probe = Probe()
    client = connect(url)
    assert {'parameters', 'parametersSubscribe', 'services', 'time'} <= set(
        client.server_info['capabilities'])
    assert {c['topic'] for c in client.channels.values()} == {
        '/' + name for name in topics.TOPICS}
    for name, (type_name, _) in topics.TOPICS.items():
        channel = client.channel_by_topic('/' + name)
        assert channel['schemaName'] == type_name
        assert channel['schema'] == message_definition(type_name)
        assert (channel['schemaEncoding'], channel['encoding']) == ('ros2msg', 'cdr')
    subs = client.subscribe()
    launch_twin(probe, env, tmp_path, procs, readers=3, duration=1.0)
    final = 1_000_000_000
    assert probe.spin_until(lambda: final in probe.commands and final in probe.measurements,
                            120.0), f'loop reached t = {probe.latest_stamp() * 1e-9} s'
    got = client.messages
    # The marker is the last message of a period: once its final one is in, all are.
    assert client.wait(lambda: any(t == final for t, _ in got[subs['/command']])
                       and any(t == final for t, _ in got[subs['/boundary_state']])
                       and any(t == final for t, _ in got[subs['/link_marker']]), 20.0)
    lifetime = time.monotonic() - started
    for topic, rate, oracle, decode in (
            ('/boundary_state', 60.0, probe.measurements, convert.measurement_from_msg),
            ('/command', 20.0, probe.commands, convert.command_from_msg)):
        stamps = [t for t, _ in got[subs[topic]]]
        assert stamps == sorted(set(stamps)) and stamps[-1] == final, topic
        assert len(stamps) <= lifetime * rate + 1, (topic, len(stamps), lifetime)
        for log_time, data in got[subs[topic]]:
            values, stamp = decode(deserialize_message(data, JointState))
            assert stamp == log_time
            assert values == oracle[stamp]
    for topic in ('/deflection_profile', '/clock', '/controller_state'):
        stamps = [t for t, _ in got[subs[topic]]]
        assert stamps == sorted(set(stamps)) and len(stamps) <= lifetime * 60.0 + 1, topic
    assert client.wait(lambda: client.times and max(client.times) == final, 20.0)
    assert client.times == sorted(client.times)
    assert got[subs['/diagnostics']], 'no diagnostics forwarded'
    client.close()
    assert f'serving {len(topics.TOPICS)} topics' in log.read_text()


@pytest.mark.ros
def test_parameters_and_services_from_a_client(domain) -> None:
    """Parameters as foxglove_bridge names them: setting /timo_controller.theta_desired from
    the client changes the node's parameter (read back over ROS) and the subscribed client
    sees it; a refused gain (k1 = -1) comes back as a status with the node's reason and the
    gain stays; a change made over ROS reaches the client; pause stops the loop and resume
    restarts it; reset takes the plant back to t = 0.  The bridge runs at normal priority
    here: at its default SCHED_IDLE a busy machine (another job on both cores) starved it past
    its 10 s service time-out; what is tested is the protocol, not the priority."""
    env, procs, tmp_path = domain
    _, log, url = start_bridge(env, tmp_path, procs, cpu_priority='normal')
    probe = Probe()
    client = connect(url)
    launch_twin(probe, env, tmp_path, procs, readers=3, duration=30.0)
    theta, k1, k2 = ('/timo_controller.theta_desired', '/timo_controller.k1',
                     '/timo_controller.k2')

    def names() -> set[str]:
        return {p['name'] for p in client.get_parameters([])}
    assert client.wait(lambda: {theta, k1, '/timo_plant.duration'} <= names(), 30.0), names()
    assert next(p for p in client.get_parameters([k1]))['value'] == 50.0
    client.subscribe_parameters([theta, k1, k2])
    client.sync()                    # the subscription is in place before the first change

    client.set_parameters([{'name': theta, 'value': 0.8, 'type': 'float64'}])
    assert probe.spin_until(lambda: probe.get_parameter(topics.CONTROLLER_NODE,
                                                        'theta_desired') == 0.8, 30.0)
    assert client.wait(lambda: client.updated_value(theta) == 0.8, 20.0)

    client.set_parameters([{'name': k1, 'value': -1.0, 'type': 'float64'}])
    assert client.wait(lambda: any(k1 in s['message'] and 'refused' in s['message']
                                   for s in client.statuses), 30.0), client.statuses
    reason = next(s['message'] for s in client.statuses if k1 in s['message'])
    assert 'k1' in reason.split('refused:', 1)[1]              # the node's own text
    assert probe.get_parameter(topics.CONTROLLER_NODE, 'k1') == 50.0

    assert probe.set_parameter(topics.CONTROLLER_NODE, 'k2', 81.0).successful
    assert client.wait(lambda: client.updated_value(k2) == 81.0, 30.0)

    assert probe.spin_until(lambda: probe.latest_stamp() > 0.2e9, 60.0)
    paused = deserialize_message(client.call_service(
        '/pause', serialize_message(SetBool.Request(data=True))), SetBool.Response)
    assert paused.success
    probe.spin(0.3)
    held = probe.latest_stamp()
    probe.spin(0.7)
    assert probe.latest_stamp() == held, 'the loop went on while paused'
    assert deserialize_message(client.call_service(
        '/pause', serialize_message(SetBool.Request(data=False))), SetBool.Response).success
    assert probe.spin_until(lambda: probe.latest_stamp() > held, 30.0)

    duplicates = probe.duplicates
    reset = deserialize_message(client.call_service(
        '/reset', serialize_message(Trigger.Request())), Trigger.Response)
    assert reset.success
    # Back at t = 0: the stamps the probe already holds come again.
    assert probe.spin_until(lambda: probe.duplicates > duplicates + 10, 20.0)
    client.close()


@pytest.mark.ros
def test_in_process_handoff_feeds_the_bridge_without_a_dds_reader(domain) -> None:
    """A node in this process publishing boundary_state and clock through intra.Publisher; a
    bridge started in the same process with in_process_roles=('plant',) has no DDS reader on
    those topics and still forwards them (thinned on the wall clock, bytes as published,
    the newest in the end, at most 60 a second of the bridge's life)."""
    import rclpy

    from timo_live.bridge import start
    from timo_msgs_py import intra
    node = rclpy.create_node('timo_plant')
    state = intra.Publisher(node, JointState, topics.BOUNDARY_STATE, topics.CONTROL_QOS)
    clock = intra.Publisher(node, Clock, topics.CLOCK, topics.CLOCK_QOS)
    bridge = start(node, in_process_roles=('plant',), port=0, announce=None)
    try:
        assert set(bridge.in_process_topics) == set(topics.in_process_topics(('plant',)))
        for topic in ('/boundary_state', '/clock'):
            readers = [info.node_name for info in node.get_subscriptions_info_by_topic(topic)]
            assert 'timo_live' not in readers, (topic, readers)
        client = connect(bridge.url)
        subs = client.subscribe(['/boundary_state', '/clock'])
        assert client.wait(lambda: bridge.stats()['subscribed_clients'] == 1, 20.0)
        started = time.monotonic()
        sent = {}
        for k in range(2001):
            stamp = k * PERIOD_NS
            sent[stamp] = serialize_message(_state(stamp))
            state.publish_bytes(sent[stamp])
            clock.publish_bytes(convert.clock_to_cdr(stamp))
        got = client.messages[subs['/boundary_state']]
        assert client.wait(lambda: got and got[-1][0] == 1_000_000_000 and client.times
                           and client.times[-1] == 1_000_000_000, 30.0), len(got)
        lifetime = time.monotonic() - started
        assert all(data == sent[t] for t, data in got)
        assert [t for t, _ in got] == sorted({t for t, _ in got})
        counts = bridge.stats()['topics']['boundary_state']
        assert counts['forwarded'] == len(got) <= lifetime * 60.0 + 1
        assert counts['forwarded'] + counts['thinned'] == 2001
        client.close()
    finally:
        bridge.close()
        node.destroy_node()


@pytest.mark.ros
def test_a_client_that_never_reads_does_not_slow_the_loop(domain) -> None:
    """The loop's rate (simulation seconds per wall second, from the DDS probe) while a client
    subscribed to every channel (everything forwarded, max_rate_hz 0) has stopped reading is
    within the allowance of the rate before it connected, the bridge reports the slow client,
    and its memory (RSS) stays bounded while it keeps forwarding.  The allowance is 4: on two
    cores shared with other twins (or CPU hogs, make test-stress) the rate of one 2-3 s window
    moved by 1.5-2x from the next with nothing changed here; a client able to hold the loop
    would stop it (rate ~0), and bench/live.py measures the real cost."""
    env, procs, tmp_path = domain
    # A data queue of 4096 fills within 0.2 s at the ~40k messages/s forwarded here; the
    # control queue of the same bound (server time at 100 Hz of simulation time, ~300/s in
    # lock-step) would take >10 s, after which the SDK disconnects the client (a backlog of
    # 64 did that inside the measurement on a CI machine).
    # (normal priority: at its default SCHED_IDLE two CPU hogs starve it of its diagnostics)
    bridge, _, url = start_bridge(env, tmp_path, procs, max_rate_hz=0.0,
                                  message_backlog_size=4096,
                                  diagnostics_period=0.5, cpu_priority='normal')
    probe = Probe()
    launch_twin(probe, env, tmp_path, procs, readers=3, duration=60.0)
    assert probe.spin_until(lambda: probe.latest_stamp() > 0.5e9, 60.0)

    def rate(seconds: float) -> float:
        start_wall, start_sim = time.monotonic(), probe.latest_stamp()
        probe.spin(seconds)
        return (probe.latest_stamp() - start_sim) * 1e-9 / (time.monotonic() - start_wall)

    def rss_mb() -> float:
        text = Path(f'/proc/{bridge.pid}/status').read_text()
        return int(re.search(r'VmRSS:\s+(\d+)', text).group(1)) / 1e3

    def live_status() -> dict:
        """The bridge's first diagnostics published after this call (a loaded machine can
        delay them by seconds)."""
        entries = probe.diagnostics.setdefault('timo_live', [])
        count = len(entries)
        assert probe.spin_until(lambda: len(entries) > count, 20.0), 'no timo_live diagnostics'
        return entries[-1][2]

    before = rate(2.0)
    # a small receive buffer: the kernel takes in a few kB before TCP pushes back, so the
    # SDK's queue fills after a few thousand messages however slowly the loop runs
    client = connect(url, receive_buffer=4096)
    client.subscribe()
    deadline = time.monotonic() + 30.0
    while live_status()['clients subscribed'] != '1':
        assert time.monotonic() < deadline, 'the bridge never saw the client subscribe'
    client.stall()
    # the stalled client's queue fills, which the SDK reports: waited for, however slowly the
    # loop runs on this machine
    deadline = time.monotonic() + 120.0
    while int(live_status()['slow-client reports (outbox full)']) < 1:
        assert time.monotonic() < deadline, 'the stalled client never filled its queue'
    rss_start = rss_mb()
    sent_start = sum(int(v) for k, v in live_status().items() if k.endswith(' sent'))
    during = rate(3.0)
    rss_growth = rss_mb() - rss_start
    status = live_status()
    sent = sum(int(v) for k, v in status.items() if k.endswith(' sent')) - sent_start
    assert during >= before / 4.0, (before, during)
    assert sent > 3000, status
    assert rss_growth < 20.0, (rss_growth, sent)
    client.close()


@pytest.mark.ros
@pytest.mark.parametrize('stop_signal', [signal.SIGINT, signal.SIGTERM])
def test_the_bridge_stops_cleanly_on_a_signal_while_forwarding(domain, stop_signal) -> None:
    """SIGINT or SIGTERM reaching live_bridge while it forwards everything (max_rate_hz 0, so the
    signal lands in a subscription callback as often as not) ends it with status 0, its
    report, and no FATAL or traceback in its log (rclpy's own handlers raised
    KeyboardInterrupt inside the callback: "[FATAL] Exception in 'subscriptions' callback")."""
    env, procs, tmp_path = domain
    bridge, log, url = start_bridge(env, tmp_path, procs, max_rate_hz=0.0,
                                    cpu_priority='normal')
    probe = Probe()
    launch_twin(probe, env, tmp_path, procs, readers=3, duration=60.0)
    assert probe.spin_until(lambda: probe.latest_stamp() > 0.3e9, 60.0)
    bridge.send_signal(stop_signal)
    assert bridge.wait(timeout=20.0) == 0
    text = log.read_text()
    assert 'LIVE_REPORT' in text, text
    assert 'FATAL' not in text and 'Traceback' not in text, text


# --- timo play --live -------------------------------------------------------------------------

@pytest.mark.ros
def test_play_live_serves_a_bag_with_its_simulation_time(domain) -> None:
    """A bag of 1 s of boundary_state and clock (0.5 ms apart) and wall-stamped diagnostics,
    played with ``timo play --live --live-thinning simulation --live-rate 100``: the client
    gets boundary_state on the 10 ms grid of simulation time with the recorded bytes and log
    times, and the server time follows the bag's clock."""
    env, procs, tmp_path = domain
    bag = BagWriter(tmp_path / 'run')
    state_id = bag.add_topic('/boundary_state', 'sensor_msgs/msg/JointState',
                             topics.CONTROL_QOS)
    clock_id = bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock', topics.CLOCK_QOS)
    recorded = {}
    for k in range(2001):
        stamp = k * PERIOD_NS
        recorded[stamp] = serialize_message(_state(stamp))
        bag.write(state_id, recorded[stamp])
        bag.write(clock_id, serialize_message(_clock(stamp)))
    bag.close()
    timo = shutil.which('timo') or str(Path(sys.executable).parent / 'timo')
    log = tmp_path / 'play.log'
    proc = subprocess.Popen([timo, 'play', str(bag.directory), '--live', '--live-port', '0',
                             '--live-thinning', 'simulation', '--live-rate', '100',
                             '--start-paused', '--quiet'], stdout=open(log, 'w'),
                            stderr=subprocess.STDOUT, env=env, stdin=subprocess.DEVNULL)
    procs.append(proc)
    assert _wait_text(log, URL, 30.0, proc), log.read_text()
    client = connect(URL.search(log.read_text()).group(1), channels=2)
    subs = client.subscribe()
    client.sync()                                    # the server took the subscription
    proc.send_signal(signal.SIGUSR1)                 # resume
    got = client.messages[subs['/boundary_state']]
    assert client.wait(lambda: len(got) == 101, 20.0), len(got)
    assert [t for t, _ in got] == [k * 10_000_000 for k in range(101)]
    assert all(data == recorded[t] for t, data in got)
    assert client.wait(lambda: client.times and client.times[-1] == 1_000_000_000, 20.0)
    assert proc.wait(timeout=20.0) == 0
    client.close()
    assert math.isclose(len(client.messages[subs['/clock']]), 101, rel_tol=0.1)


def _wait_text(path: Path, pattern: re.Pattern, timeout: float, proc) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and pattern.search(path.read_text(errors='replace')):
            return True
        if proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False



def test_live_layout_shows_the_twin_the_parameters_and_the_services() -> None:
    """foxglove/timo_live_layout.json: the bag layout's plots (θ, e, ω(l), φ(l), u, γ1, γ2, the
    estimates, energy), the 3-D link, diagnostics, plus a Parameters panel and Call Service
    panels for the plant's pause and reset; every topic it names is a twin topic, every
    service a plant service, every panel placed once."""
    import json

    repo = Path(__file__).resolve().parents[1]
    layout = json.loads((repo / 'foxglove' / 'timo_live_layout.json').read_text())
    config = layout['configById']
    kinds = {key.split('!')[0] for key in config}
    assert {'Plot', '3D', 'RawMessages', 'DiagnosticSummary', 'Parameters',
            'CallService'} <= kinds
    paths = {p['value'] for panel in config.values() for p in panel.get('paths', [])}
    assert {'/boundary_state.position[0]', '/controller_state.position[8]',
            '/boundary_state.position[1]', '/boundary_state.position[3]', '/command.effort[0]',
            '/command.effort[1]', '/command.effort[2]', '/controller_state.position[0]',
            '/energy.position[0]', '/boundary_state_true.position[1]',
            '/applied_command.effort[0]'} <= paths                    # the realism topics too
    assert any(panel.get('topicPath') == '/events' for panel in config.values())
    named = {re.split(r'[.\[]', p, maxsplit=1)[0].lstrip('/') for p in paths}
    assert named <= set(topics.TOPICS)
    assert {panel['serviceName'] for panel in config.values() if 'serviceName' in panel} == {
        '/' + topics.PAUSE_SERVICE, '/' + topics.RESET_SERVICE}
    assert any('/link_marker' in panel.get('topics', {}) for panel in config.values())

    def leaves(node):
        return [node] if isinstance(node, str) else leaves(node['first']) + leaves(
            node['second'])
    assert sorted(leaves(layout['layout'])) == sorted(config)
