"""The recorder: real processes over DDS, the bag read back with mcap-ros2-support (not ours).

One short lock-step run (0.5 s) is recorded once for the module: the recorder is started
first, then controller and plant with start_subscribers = 2 (they wait for it), so the bag
holds the run from t = 0.  The oracle is the in-process closed loop (bit for bit).
A second, longer run is SIGKILLed mid-way to check what is left and its repair.
"""
from __future__ import annotations

import os
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_support import (
    TimeProbe,
    graph_env,
    init_rclpy,
    next_domain_id,
    resume,
    shutdown_rclpy,
    stop_proven,
    wait_for_text,
)

from timo_bringup.twin import start_node, stop_process
from timo_msgs_py import convert, topics
from timo_offline.scenario import PAPER_SCENARIO
from timo_recorder import bag_writer
from timo_recorder.bag_reader import format_info, open_bag
from timo_recorder.record_node import read_report

DURATION = 0.5
PERIODS = 1000
TC_NS = 500_000
#: A namespace of this test process: DDS domains are shared with whatever else runs on the
#: host, a namespace keeps foreign endpoints from matching (and from counting as the plant's
#: start_subscribers).
NS = f'/rec{os.getpid()}'


def _exe(name: str) -> str:
    found = shutil.which(name) or str(Path(sys.executable).parent / name)
    assert Path(found).is_file(), f'{name} is not installed'
    return found


def _start_recorder(output: Path, env, log: Path, **params) -> subprocess.Popen:
    cmd = [_exe('recorder'), '--ros-args', '-r', f'__ns:={NS}', '-p', f'output:={output}']
    for key, value in params.items():
        cmd += ['-p', f'{key}:={value}']
    proc = subprocess.Popen(cmd, stdout=open(log, 'w'), stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL)
    assert wait_for_text(log, 'recording', 30.0, proc), log.read_text()
    return proc


def _start_twin(tmp: Path, env, duration: float, listeners: int = 1):
    # start_listeners: t = 0 waits until the recorder is matched on every topic (the clock's
    # reader included), as `timo demo` does; otherwise the first samples may go unrecorded
    # (and, with a listening probe, until the probe is: TimeProbe(listens=True)).
    wait = {'start_subscribers': 2, 'start_listeners': listeners}
    controller, _ = start_node('controller', PAPER_SCENARIO, NS, wait,
                               env=env, log_dir=tmp)
    plant, plant_log = start_node('plant', PAPER_SCENARIO, NS,
                                  {**wait, 'duration': duration},
                                  env=env, log_dir=tmp)
    return controller, plant, plant_log


def _report(bag: Path) -> dict:
    """The recorder's report, from the bag's metadata.yaml (custom_data)."""
    return read_report(bag)


@dataclass
class Twin:
    """What a ``during`` hook of :func:`_recorded_run` acts on: the three processes, the
    plant's log and a :class:`graph_support.TimeProbe` of the run (clock, plant status)."""

    plant: subprocess.Popen
    controller: subprocess.Popen
    recorder: subprocess.Popen
    plant_log: Path
    probe: TimeProbe


def _recorded_run(tmp: Path, bag: Path, duration: float, during=None,
                  run_timeout: float = 60.0, stop_timeout: float = 20.0,
                  environment: dict | None = None, recorder_params: dict | None = None) -> dict:
    """Record a lock-step run of ``duration`` s into ``bag`` (recorder first, then the twin);
    ``during(twin)`` runs while it goes (a :class:`Twin`; this process then joins the graph
    with a probe that takes no part in the loop); ``environment``: variables to set (a value)
    or remove (None) for all three processes.  ``recorder_params``: more recorder parameters.
    Returns the recorder's report, once the plant said the run finished (or, when ``during``
    stopped the plant, once it is gone)."""
    tmp.mkdir(parents=True, exist_ok=True)
    domain = next_domain_id()
    env = graph_env(domain)
    for name, value in (environment or {}).items():
        if value is None:
            env.pop(name, None)
        else:
            env[name] = value
    probe = None
    if during is not None:               # there from t = 0, taking no part in the loop
        init_rclpy(domain)
        probe = TimeProbe(NS, listens=True)
    recorder = _start_recorder(bag, env, tmp / 'recorder.log', **(recorder_params or {}))
    # a recorder of only some topics does not listen to all the telemetry: t = 0 waits for
    # its boundary_state reader only; a probe is waited for (it must see the run from t = 0)
    listeners = (0 if (recorder_params or {}).get('topics') else 1) + (probe is not None)
    controller, plant, plant_log = _start_twin(tmp, env, duration, listeners)
    try:
        if during is not None:
            during(Twin(plant, controller, recorder, plant_log, probe))
        assert wait_for_text(plant_log, 'run finished', run_timeout, plant) \
            or plant.poll() is not None, plant_log.read_text()
        recorder.send_signal(signal.SIGINT)
        assert recorder.wait(timeout=stop_timeout) == 0
    finally:
        for proc in (recorder, controller, plant):
            resume(proc)
            stop_process(proc, timeout=5.0)
        if probe is not None:
            probe.destroy()
            shutdown_rclpy()
    return _report(bag)


@pytest.fixture(scope='module')
def recorded(tmp_path_factory):
    """(bag directory, recorder report) of one recorded 0.5 s lock-step run."""
    tmp = tmp_path_factory.mktemp('recorded')
    bag = tmp / 'run1'
    return bag, _recorded_run(tmp, bag, DURATION)


def _reference(duration: float = DURATION):
    from timo_offline.closed_loop import run_scenario
    from timo_offline.scenario import load_scenario
    record = run_scenario(load_scenario(overrides=(f'timo_plant.duration={duration}',)))
    return record['measurement'], np.column_stack([record['u'], record['gamma1'],
                                                   record['gamma2']])


def _decoded(path: Path, topic_names=None):
    """(channel, message, decoded) in log-time order, decoded by mcap-ros2-support."""
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(
                topics=topic_names, log_time_order=True):
            yield channel, message, decoded


def _mcap(bag: Path) -> Path:
    return bag / f'{bag.name}_0.mcap'


@pytest.mark.ros
def test_bag_holds_exactly_what_the_nodes_published(recorded) -> None:
    """Decoded by mcap-ros2-support: every boundary_state and command of the run, in order,
    bit-equal to the in-process loop; log_time = the simulation stamp."""
    bag, _ = recorded
    measurements, commands, stamps = [], [], {f'{NS}/boundary_state': [], f'{NS}/command': []}
    for channel, message, decoded in _decoded(_mcap(bag), list(stamps)):
        if channel.topic == f'{NS}/boundary_state':
            values, stamp = convert.measurement_from_msg(decoded)
            measurements.append(values)
        else:
            values, stamp = convert.command_from_msg(decoded)
            commands.append(values)
        assert message.log_time == stamp
        stamps[channel.topic].append(stamp)
    reference_measurement, reference_command = _reference()
    assert np.array_equal(np.array(measurements), reference_measurement)
    assert np.array_equal(np.array(commands), reference_command)
    for topic_stamps in stamps.values():
        assert topic_stamps == [k * 500_000 for k in range(PERIODS + 1)]


@pytest.mark.ros
def test_schemas_channels_statistics_and_metadata_follow_rosbag2(recorded) -> None:
    from mcap.reader import make_reader
    bag, _ = recorded
    with open(_mcap(bag), 'rb') as stream:
        reader = make_reader(stream)
        header = reader.get_header()
        summary = reader.get_summary()
        counted: dict[int, int] = {}
        for _, channel, _ in reader.iter_messages():
            counted[channel.id] = counted.get(channel.id, 0) + 1
    assert header.profile == 'ros2'
    schemas = {s.name: s for s in summary.schemas.values()}
    assert set(schemas) == {t for t, _ in topics.TOPICS.values()}
    for schema in schemas.values():
        assert schema.encoding == 'ros2msg'
    joint_state = schemas['sensor_msgs/msg/JointState'].data.decode()
    assert joint_state.startswith(Path(bag_writer._default_msg_locator(
        'sensor_msgs', 'JointState')).read_text())
    assert '\n' + '=' * 80 + '\nMSG: std_msgs/Header\n' in joint_state
    assert '\n' + '=' * 80 + '\nMSG: builtin_interfaces/Time\n' in joint_state
    assert joint_state.count('MSG: builtin_interfaces/Time') == 1
    assert all(c.message_encoding == 'cdr' for c in summary.channels.values())
    assert {c.compression for c in summary.chunk_indexes} == {'zstd'}
    assert all(c.message_index_offsets for c in summary.chunk_indexes)
    assert summary.statistics.channel_message_counts == counted
    assert summary.statistics.message_count == sum(counted.values())
    by_topic = {}
    for channel in summary.channels.values():
        relative = channel.topic[len(NS) + 1:]
        _, qos = topics.TOPICS[relative]
        profiles = yaml.safe_load(channel.metadata['offered_qos_profiles'])
        assert profiles == [bag_writer.qos_dict(qos)]
        assert profiles[0]['depth'] == qos.depth
        assert profiles[0]['reliability'] == qos.reliability.name.lower()
        assert profiles[0]['durability'] == qos.durability.name.lower()
        assert profiles[0]['history'] == 'keep_last'
        assert channel.metadata['topic_type_hash'].startswith('RIHS01_')
        by_topic[channel.topic] = (profiles, summary.statistics.channel_message_counts[channel.id],
                                   summary.schemas[channel.schema_id].name)
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9 and info['storage_identifier'] == 'mcap'
    assert info['ros_distro'] == 'jazzy'
    assert info['relative_file_paths'] == [_mcap(bag).name]
    assert info['message_count'] == summary.statistics.message_count
    assert info['starting_time']['nanoseconds_since_epoch'] == 0
    assert info['duration']['nanoseconds'] == round(DURATION * 1e9)
    assert info['files'][0]['message_count'] == summary.statistics.message_count
    for entry in info['topics_with_message_count']:
        meta = entry['topic_metadata']
        if entry['message_count'] == 0 and meta['name'] not in by_topic:
            continue        # a topic with no message (a realism option off) has no MCAP channel
        profiles, count, type_name = by_topic[meta['name']]
        assert meta['serialization_format'] == 'cdr'
        assert meta['type'] == type_name
        assert meta['offered_qos_profiles'] == profiles
        assert entry['message_count'] == count


@pytest.mark.ros
def test_counts_equal_what_was_published_and_nothing_is_dropped(recorded) -> None:
    bag, report = recorded
    counts = report['counts']
    for name in ('boundary_state', 'command', 'disturbance', 'controller_state', 'clock'):
        assert counts[f'{NS}/{name}'] == PERIODS + 1, name
    for name in ('deflection_profile', 'rotation_profile', 'energy', 'link_marker'):
        assert counts[f'{NS}/{name}'] == PERIODS // 20 + 1, name          # profile_decimation 20
    assert counts[f'{NS}/diagnostics'] >= 1
    assert report['drops'] == 0 and report['lost_events'] == 0
    assert report['complete'] is True and report['completeness']['span'] == 'finished'
    check = report['completeness']
    assert check['expected']['boundary_state'] == check['expected']['command'] == PERIODS + 1
    assert check['expected']['energy'] == PERIODS // 20 + 1
    assert report['stamp_gaps'] == {name: 0 for name in topics.TOPICS}
    assert report['cache_drops'] == {name: 0 for name in topics.TOPICS}
    with open_bag(bag) as reader:
        summary = reader.summary()
        # topics that got no message (the realism options are off) have no MCAP channel
        assert {t: i.count for t, i in summary.topics.items()} == {
            t: c for t, c in counts.items() if c}
        assert summary.has_summary and summary.duration_ns == round(DURATION * 1e9)
        times = [m.log_time_ns for m in reader.messages()]
        assert times == sorted(times) and len(times) == sum(counts.values())


@pytest.mark.ros
def test_bag_info_prints_the_ros2_bag_info_layout(recorded) -> None:
    bag, report = recorded
    out = subprocess.run([_exe('timo'), 'bag', 'info', str(bag)], capture_output=True,
                         text=True, check=True).stdout
    for label in ('Files:', 'Bag size:', 'Storage id:        mcap', 'Duration:          0.5',
                  'Start:', 'End:', f"Messages:          {report['message_count']}"):
        assert label in out, out
    line = next(li for li in out.splitlines() if f'Topic: {NS}/boundary_state ' in li)
    first = next(li for li in out.splitlines() if 'Topic: ' in li)
    assert first.startswith(f'Topic information: Topic: {NS}/')        # channel order of the file
    assert line.split('Topic: ', 1)[1].startswith(f'{NS}/boundary_state ')
    assert [part.strip() for part in line.split('|')][1:] == [
        'Type: sensor_msgs/msg/JointState', 'Count: 1001', 'Serialization Format: cdr']
    with open_bag(_mcap(bag)) as reader:                    # the bare file opens too
        bare = format_info(reader.summary()).splitlines()

    def same(lines):
        return [li for li in lines if not li.startswith('Bag size:')]   # + metadata.yaml
    assert same(out.rstrip('\n').splitlines()) == same(bare)


@pytest.mark.ros
def test_sigkill_leaves_readable_chunks_and_repair_completes_the_file(tmp_path) -> None:
    from mcap.reader import make_reader
    from mcap.records import Message
    from mcap.stream_reader import StreamReader
    env = graph_env(next_domain_id())
    bag = tmp_path / 'killed'
    recorder = _start_recorder(bag, env, tmp_path / 'recorder.log', chunk_interval=0.2,
                               chunk_size=65536)
    controller, plant, _ = _start_twin(tmp_path, env, 30.0)
    mcap_path = _mcap(bag)
    try:
        deadline = time.monotonic() + 40
        while time.monotonic() < deadline and (not mcap_path.exists()
                                               or mcap_path.stat().st_size < 200_000):
            time.sleep(0.05)
        assert mcap_path.stat().st_size >= 200_000
        recorder.send_signal(signal.SIGKILL)
        recorder.wait()
    finally:
        for proc in (recorder, controller, plant):
            stop_process(proc, timeout=5.0)
    assert not (bag / 'metadata.yaml').exists()
    recoverable = 0
    with open(mcap_path, 'rb') as stream:
        try:
            for record in StreamReader(stream).records:
                recoverable += isinstance(record, Message)
        except Exception:  # noqa: BLE001 - the torn end of the file
            pass
    assert recoverable > 1000
    with open(mcap_path, 'rb') as stream:
        with pytest.raises(Exception):  # noqa: B017 - any reader error: no summary, torn end
            make_reader(stream).get_summary()
    result = subprocess.run([_exe('timo'), 'bag', 'repair', str(bag)], capture_output=True,
                            text=True)
    assert result.returncode == 0, result.stderr
    with open(mcap_path, 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics.message_count == recoverable
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['message_count'] == recoverable
    assert sum(t['message_count'] for t in info['topics_with_message_count']) == recoverable
    stamps = [m.log_time_ns for m in open_bag(bag).messages(topics=[f'{NS}/boundary_state'])]
    assert stamps == [k * 500_000 for k in range(len(stamps))]     # a gap-free prefix


def _stamps(bag: Path, name: str) -> list[int]:
    with open_bag(bag) as reader:
        return [m.log_time_ns for m in reader.messages(topics=[f'{NS}/{name}'])]


def _stall_recorder(periods: int):
    """A ``during`` hook: once the recorder holds the first 100 periods, stop it (proven
    stopped), let the loop run ``periods`` periods on (read off its clock), then stop the
    controller too (proven: the lock-step loop waits for its answer) until the probe has the
    plant's next status (its 1 Hz timer's, with the loop's period count: published while the
    recorder is stopped, after those periods), and resume both: a status is always published
    into the stopped recorder's queue, full or not, whenever the timer ticks."""
    def stall(twin: Twin) -> None:
        assert twin.probe.wait_for_stamp(100 * TC_NS, 60.0), (twin.probe.latest,
                                                              twin.plant_log.read_text())
        stop_proven(twin.recorder)
        stopped_at = twin.probe.latest
        assert twin.probe.wait_for_stamp(stopped_at + periods * TC_NS, 60.0), \
            twin.plant_log.read_text()
        stop_proven(twin.controller)
        after = stopped_at // TC_NS + periods
        assert twin.probe.spin_until(
            lambda: int(twin.probe.plant.get('periods_done', -1)) >= after, 60.0), \
            (twin.probe.plant, twin.plant_log.read_text())
        resume(twin.recorder)
        resume(twin.controller)
    return stall


#: The negative control's sizing: Fast DDS's built-in one (this test process names the twin's
#: profile for its children: not for these).
BUILTIN_SIZING = {'FASTDDS_BUILTIN_TRANSPORTS': 'DEFAULT', 'FASTRTPS_DEFAULT_PROFILES_FILE': None}


@pytest.mark.ros
def test_a_stopped_recorder_loses_no_clock_with_the_twins_fast_dds_sizing(tmp_path) -> None:
    """timo_msgs_py.fastdds: with the twin's shared-memory segment, port queue and health
    check, a recorder stopped (SIGSTOP, proven in /proc) while the loop runs 300 periods on
    (about 1,700 messages: read off the loop's clock, not the wall's, so a slow machine makes
    the stall longer, never shorter) and the plant publishes a status finds all of them
    waiting, the best-effort /clock included: no drop, every period once, the bag complete
    against the plant's span.  The negative control is
    :func:`test_a_recorder_with_fast_dds_builtin_sizing_loses_clock_and_says_so`."""
    report = _recorded_run(tmp_path / 'twin', tmp_path / 'twin' / 'stopped', 1.0,
                           during=_stall_recorder(300), run_timeout=120.0, stop_timeout=60.0)
    assert report['drops'] == 0, report
    assert report['complete'] is True, report['completeness']
    for name in ('boundary_state', 'command', 'disturbance', 'controller_state', 'clock'):
        assert _stamps(tmp_path / 'twin' / 'stopped', name) == [
            k * TC_NS for k in range(2001)], name


@pytest.mark.ros
def test_a_recorder_with_fast_dds_builtin_sizing_loses_clock_and_says_so(tmp_path) -> None:
    """The negative control of the test above, the same stall with Fast DDS's built-in sizing
    (FASTDDS_BUILTIN_TRANSPORTS=DEFAULT, which the twin leaves to the user): the stall
    overflows the recorder's 512-descriptor port queue (after ~90 periods), so it loses clock
    messages, counted, and the plant's status published in the stall (the reliable topics are
    repaired from the writers' histories, 1000 deep, but a reliable reader delivers nothing of
    a writer past a lost sample until that writer's next heartbeat, ~3 s, repairs it: the
    end's status comes that late).  Every time: the recorder calls the bag incomplete (never
    complete, whatever status it holds: issue 24 saw complete true with only the start's), its
    missing clock samples are the gaps it counted, the reliable topics miss nothing, and its
    drain waited for the end's status (``span`` finished)."""
    bag = tmp_path / 'builtin' / 'stopped'
    report = _recorded_run(tmp_path / 'builtin', bag, 1.0, during=_stall_recorder(300),
                           run_timeout=120.0, stop_timeout=60.0, environment=BUILTIN_SIZING,
                           recorder_params={'drain_timeout': 30.0})
    check = report['completeness']
    assert report['stamp_gaps']['clock'] > 100, report
    assert report['complete'] is False, check
    assert check['missing']['clock'] == report['stamp_gaps']['clock'], check
    for name in ('boundary_state', 'command', 'disturbance', 'controller_state'):
        assert check['missing'][name] == 0, name
    assert check['span'] == 'finished' and check['expected']['boundary_state'] == 2001, check


@pytest.mark.ros
def test_a_recorder_that_falls_behind_for_good_says_what_it_lost(tmp_path) -> None:
    """The recorder is stopped (SIGSTOP, proven) after the first 100 periods of a 3 s run and
    stays stopped until plant and controller are gone: 5,900 periods, about 35,000 messages,
    more than its shared-memory port queue (16384) and the writers' histories hold.  When
    it runs again it writes what reached it, and its report does not call the bag whole:
    either the plant's final status reached it and the missing counts add up with what it
    holds to every period of the run, or the span is stale and it says so, with the most
    that may be missing from the run's planned length.  `timo report`'s input check calls it
    incomplete with those numbers."""
    from timo_analysis.analysis import load_bag

    bag = tmp_path / 'behind'

    def fall_behind(twin: Twin) -> None:
        assert twin.probe.wait_for_stamp(100 * TC_NS, 60.0)
        stop_proven(twin.recorder)
        assert wait_for_text(twin.plant_log, 'run finished', 120.0, twin.plant), \
            twin.plant_log.read_text()
        for proc in (twin.controller, twin.plant):
            stop_process(proc, timeout=30.0)      # they wait for its acks at most 2 s
        resume(twin.recorder)

    report = _recorded_run(tmp_path, bag, 3.0, during=fall_behind, stop_timeout=60.0)
    periods = 6001
    check = report['completeness']
    counts = {topic.rsplit('/', 1)[1]: count for topic, count in report['counts'].items()}
    assert report['complete'] is not True, check
    assert counts['boundary_state'] < periods
    if check['span'] == 'finished':
        assert report['complete'] is False
        for name in ('boundary_state', 'command', 'clock', 'disturbance'):
            assert counts[name] + check['missing'][name] == periods, name
    else:
        assert check['span'] == 'stale'
        assert 'stopped reaching the recorder' in check['reason']
        for name in ('boundary_state', 'command', 'clock', 'disturbance'):
            assert counts[name] + check['missing_at_most'][name] == periods, name
    stamps = _stamps(bag, 'boundary_state')
    assert stamps == sorted(set(stamps))                         # each stamp once
    verdict = load_bag(bag).input_check()
    assert not verdict.complete
    assert any(w.startswith('the recorder: ') for w in verdict.warnings), verdict.warnings


@pytest.mark.ros
def test_a_lock_step_bag_holds_each_stamp_once_when_the_controller_is_slow(tmp_path) -> None:
    """The controller is stopped (SIGSTOP, proven) mid-run until the plant has re-sent the
    pending measurement twice (its own count, in its status), then resumed: it answers the
    measurement and each re-send (its cached command), so both topics carry repeated stamps
    on the wire.  The bag holds every period once, equal to the in-process loop bit for bit;
    the recorder counts the repeats, and its counts, the MCAP summary and metadata.yaml all
    say periods + 1."""
    bag = tmp_path / 'slow'

    def slow_controller(twin: Twin) -> None:
        assert twin.probe.wait_for_stamp(100 * TC_NS, 60.0)
        stop_proven(twin.controller)
        assert twin.probe.spin_until(lambda: int(twin.probe.plant.get('resends', 0)) >= 2,
                                     60.0), twin.probe.plant
        resume(twin.controller)

    duration, periods = 2.0, 4000       # the stop comes long before the end of the run
    report = _recorded_run(tmp_path, bag, duration, during=slow_controller)
    assert report['resends']['boundary_state'] >= 2, report['resends']
    # the controller answers what it takes of the re-sends queued while it was stopped: beside
    # load it has taken two as one (1 repeated command against 2 measurements: 2 of 13 runs
    # of the stop of 2026-12-21, 1 fresh clone of 2026-12-25); one repeat on the wire is what
    # the recorder's dedupe needs to be shown
    assert report['resends']['command'] >= 1, report['resends']
    assert report['complete'] is True and report['drops'] == 0, report
    reference_measurement, _ = _reference(duration)
    with open_bag(bag) as reader:
        summary = {topic.rsplit('/', 1)[1]: info.count
                   for topic, info in reader.summary().topics.items()}
        measurements = [convert.measurement_from_cdr(m.data)[0]
                        for m in reader.messages(topics=[f'{NS}/boundary_state'])]
    assert np.array_equal(np.array(measurements), reference_measurement)
    info = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    in_metadata = {t['topic_metadata']['name'].rsplit('/', 1)[1]: t['message_count']
                   for t in info['topics_with_message_count']}
    for name in ('boundary_state', 'command', 'controller_state', 'disturbance', 'clock'):
        assert _stamps(bag, name) == [k * TC_NS for k in range(periods + 1)], name
        assert summary[name] == in_metadata[name] == periods + 1, name
        assert report['counts'][f'{NS}/{name}'] == periods + 1, name


def _thread_policies(pid: int) -> set[int]:
    policies = set()
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            policies.add(os.sched_getscheduler(int(tid)))
        except ProcessLookupError:                                   # a thread that ended
            pass
    return policies


def _set_policies(pid: int, policy: int) -> None:
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            os.sched_setscheduler(int(tid), policy, os.sched_param(0))
        except (ProcessLookupError, PermissionError):   # ended; or not ours to raise
            pass


@pytest.mark.ros
@pytest.mark.skipif(not hasattr(os, 'SCHED_IDLE'), reason='SCHED_IDLE is Linux only')
def test_cpu_priority_normal_by_default_idle_on_request_bad_value_named(tmp_path) -> None:
    """Every thread of a running recorder (DDS's included) is SCHED_OTHER by default and
    SCHED_IDLE with cpu_priority:=idle; a value out of the choices is refused by name."""
    env = graph_env(next_domain_id())
    seen = {}
    for value in ('idle', 'normal'):
        log = tmp_path / f'{value}.log'
        params = {'cpu_priority': value} if value == 'idle' else {}
        recorder = _start_recorder(tmp_path / value, env, log, **params)
        try:
            # the priority is applied after the node is made ('recording' is logged before)
            assert wait_for_text(log, 'CPU priority', 30.0, recorder), log.read_text()
            seen[value] = _thread_policies(recorder.pid)
            assert len(os.listdir(f'/proc/{recorder.pid}/task')) > 3      # rmw/DDS threads
        finally:
            # seen: back to normal, so that an idle recorder beside busy CPUs (make
            # test-stress) gets the CPU to stop; SCHED_IDLE runs only when nothing else would
            _set_policies(recorder.pid, os.SCHED_OTHER)
            recorder.send_signal(signal.SIGINT)
            assert recorder.wait(timeout=60) == 0
            stop_process(recorder, timeout=5.0)
        assert f'CPU priority {"SCHED_IDLE" if value == "idle" else "normal"}' in log.read_text()
    assert seen == {'idle': {os.SCHED_IDLE}, 'normal': {os.SCHED_OTHER}}
    bad = subprocess.run([_exe('recorder'), '--ros-args', '-r', f'__ns:={NS}', '-p',
                          f'output:={tmp_path / "bad"}', '-p', 'cpu_priority:=fast'],
                         env=env, capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2
    assert "cpu_priority = 'fast' is not allowed: must be one of idle, normal" in bad.stderr
    assert not (tmp_path / 'bad').exists()


@pytest.mark.ros
def test_topics_parameter_records_only_the_named_topics(tmp_path) -> None:
    """``topics:='boundary_state, /command'`` (as ``ros2 bag record /a /b``): the bag and its
    metadata hold those two, complete; an unknown name is refused, naming the twin topics."""
    bag = tmp_path / 'two'
    report = _recorded_run(tmp_path, bag, DURATION,
                           recorder_params={'topics': "'boundary_state, /command'"})
    assert report['drops'] == 0
    assert set(report['counts']) == {f'{NS}/boundary_state', f'{NS}/command'}
    with open_bag(bag) as reader:     # every period once (a slow start may add re-sends)
        for name in ('boundary_state', 'command'):
            stamps = {m.log_time_ns for m in reader.messages(topics=[f'{NS}/{name}'])}
            assert stamps == {k * 500_000 for k in range(PERIODS + 1)}, name
    assert set(report['stamp_gaps']) == {'boundary_state', 'command'}
    assert set(report['cache_drops']) == {'boundary_state', 'command'}
    metadata = yaml.safe_load((bag / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert sorted(t['topic_metadata']['name'] for t in metadata['topics_with_message_count']) \
        == [f'{NS}/boundary_state', f'{NS}/command']
    with open_bag(bag) as reader:
        assert sorted(reader.summary().topics) == [f'{NS}/boundary_state', f'{NS}/command']
    bad = subprocess.run([_exe('recorder'), '--ros-args', '-r', f'__ns:={NS}', '-p',
                          f'output:={tmp_path / "bad"}', '-p', 'topics:=command tip'],
                         env=graph_env(next_domain_id()), capture_output=True, text=True,
                         timeout=60)
    assert bad.returncode == 2
    assert "topics = ['tip'] not known: the twin topics are boundary_state, command" \
        in bad.stderr
    assert not (tmp_path / 'bad').exists()


# --- the ROS-free parts -----------------------------------------------------------------------

def test_message_definition_parses_with_mcap_ros2_and_decodes_our_bytes(tmp_path) -> None:
    """Writer → mcap-ros2-support's decoder, no ROS graph: a hand-made CDR JointState."""
    names = [b'a', b'bc']
    body = struct.pack('<iI', 3, 250)                                  # header.stamp
    body += struct.pack('<I', 4) + b'hub\x00'                          # header.frame_id
    body += struct.pack('<I', len(names))
    for n in names:
        body += struct.pack('<I', len(n) + 1) + n + b'\x00' + b'\x00' * ((-len(n) - 1) % 4)
    body += b'\x00' * ((-len(body)) % 4)
    body += struct.pack('<I', 2)
    body += b'\x00' * ((-len(body)) % 8) + struct.pack('<2d', 1.5, -2.0)   # align 8
    body += struct.pack('<I', 0) + struct.pack('<I', 0)
    data = b'\x00\x01\x00\x00' + body
    assert bag_writer.cdr_stamp_ns(data) == 3_000_000_250
    with bag_writer.BagWriter(tmp_path / 'unit') as writer:
        channel = writer.add_topic('/js', 'sensor_msgs/msg/JointState', topics.CONTROL_QOS)
        assert writer.stamped(channel)
        writer.write(channel, data)
    ((_, message, decoded),) = list(_decoded(tmp_path / 'unit' / 'unit_0.mcap'))
    # log time = the stamp; the bag's writer sets publish time = log time
    assert message.log_time == message.publish_time == 3_000_000_250
    assert list(decoded.name) == ['a', 'bc']
    assert list(decoded.position) == [1.5, -2.0]
    assert decoded.header.frame_id == 'hub'


def test_qos_text_and_gaps() -> None:
    text = bag_writer.qos_yaml([bag_writer.qos_dict(topics.CLOCK_QOS)])
    assert text.splitlines()[0] == '- history: keep_last'
    assert yaml.safe_load(text)[0]['reliability'] == 'best_effort'
    assert yaml.safe_load(text)[0]['deadline'] == {'sec': 0, 'nsec': 0}
    gaps = bag_writer.GapCounter()
    for stamp in (0, 5, 10, 10, 25, 30):
        gaps.add(stamp)
    assert gaps.missing() == 2
    assert bag_writer.stamp_is_first_field(
        bag_writer.message_definition('rosgraph_msgs/msg/Clock'), 'rosgraph_msgs/msg/Clock')
    assert bag_writer.stamp_is_first_field(
        bag_writer.message_definition('diagnostic_msgs/msg/DiagnosticArray'),
        'diagnostic_msgs/msg/DiagnosticArray')


os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)


def test_topic_selection_reads_strings_and_lists() -> None:
    from timo_recorder.record_node import topic_selection
    assert topic_selection('') == tuple(topics.TOPICS)
    assert topic_selection('clock, /boundary_state command') == ('clock', 'boundary_state',
                                                                 'command')
    assert topic_selection(['energy', 'energy clock']) == ('energy', 'clock')
    with pytest.raises(ValueError, match=r"topics = \['tip'\] not known"):
        topic_selection('tip')
    with pytest.raises(ValueError, match='must be a string or a list of strings'):
        topic_selection(3)


def _mount_namespaces() -> str | None:
    """Why a private tmpfs cannot be mounted here (None: it can)."""
    if os.geteuid() != 0:
        return 'needs root (a tmpfs in a mount namespace of its own)'
    probe = subprocess.run(['unshare', '-m', '--propagation', 'private', 'sh', '-c',
                            'mount -t tmpfs -o size=1m timo_probe /mnt'],
                           capture_output=True, text=True)
    return None if probe.returncode == 0 else f'unshare/mount failed: {probe.stderr.strip()}'


def test_a_full_disk_stops_the_recording_with_a_finished_bag_and_the_loop_goes_on(tmp_path):
    """A real full disk: the composed twin (plant, controller, recorder in one process)
    records a 3 s run onto a 5 MiB tmpfs (mounted in a mount namespace of its own; the
    recorder holds 4 MiB of it for the summary).  The disk fills after about a second:
    the recorder says so and stops, the bag is finished where it stopped (summary and
    metadata.yaml: every reader takes it without repair, the first messages in order), the
    loop runs to its end (every command heard by a probe over DDS), the container exits 1."""
    from graph_support import Probe, init_rclpy, shutdown_rclpy

    from timo_bringup.twin import container_command, popen
    reason = _mount_namespaces()
    if reason:
        pytest.skip(f'full-disk test: {reason}')
    from timo_recorder.bag_writer import RESERVE_NAME
    disk, kept = tmp_path / 'disk', tmp_path / 'kept'
    disk.mkdir()
    domain_id = next_domain_id()
    env = graph_env(domain_id)
    init_rclpy(domain_id)
    try:
        probe = Probe(NS)
        cmd = container_command(
            ['plant', 'controller', 'recorder'], PAPER_SCENARIO, NS,
            {'timo_plant': {'duration': 3.0, 'start_subscribers': 2},
             'timo_controller': {'start_subscribers': 2},
             'timo_recorder': {'output': str(disk / 'bag')}}, tmp_path)
        # the tmpfs lives as long as the namespace: the bag is copied out before it goes
        script = ('mount -t tmpfs -o size=5m timo_full "$0" || exit 99; "$@"; code=$?; '
                  f'df -k "$0" | tail -1 > {tmp_path}/df.txt; cp -a "$0/bag" {kept}; '
                  'exit $code')
        log = tmp_path / 'container.log'
        proc = popen(['unshare', '-m', '--propagation', 'private', 'sh', '-c', script,
                      str(disk), *cmd], open(log, 'w'), env)
        final = 3_000_000_000
        assert probe.spin_until(lambda: final in probe.commands, 120.0), log.read_text()
        # the run is over: stop the container as a user would (the shell then copies the bag)
        children = Path(f'/proc/{proc.pid}/task/{proc.pid}/children').read_text().split()
        assert len(children) == 1, children
        os.kill(int(children[0]), signal.SIGINT)
        code = proc.wait(timeout=60.0)
    finally:
        shutdown_rclpy()
    text = log.read_text()
    assert code == 1, text
    assert 'No space left on device' in text and 'finished with the' in text, text
    report = read_report(kept)
    assert 'No space left on device' in report['error']
    saved = report['counts'][f'{NS}/boundary_state']
    assert 0 < saved < 6001 and report['encoded_counts'][f'{NS}/boundary_state'] >= saved
    with open_bag(kept) as bag:                            # strict: every check passes
        stamps = [m.log_time_ns for m in bag.messages() if m.topic == f'{NS}/boundary_state']
    assert stamps == [k * 500_000 for k in range(saved)]
    assert not (kept / RESERVE_NAME).exists()
