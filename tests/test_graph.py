"""The ROS graph: plant and controller as separate processes over DDS (no mocks).

The oracle is the one-process closed loop of timo_offline.closed_loop: in lock-step the graph
must reproduce it bit for bit, because both drive the same cores with the same calls.
Each test has a DDS domain of its own; processes are started with the same bringup a user runs
(timo_bringup.twin, the installed console scripts) and stopped with SIGINT.
"""
from __future__ import annotations

import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_support import Probe, graph_env, init_rclpy, next_domain_id, shutdown_rclpy
from std_srvs.srv import SetBool, Trigger

from timo_bringup.twin import TwinProcesses, executable, start_node, start_twin, stop_process
from timo_msgs_py import convert, layout, topics
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import PAPER_SCENARIO, load_scenario, set_value

pytestmark = pytest.mark.ros

PERIOD_NS = 500_000


@pytest.fixture()
def domain(tmp_path: Path):
    """A fresh DDS domain for the test and its processes; rclpy initialised in it."""
    domain_id = next_domain_id()
    init_rclpy(domain_id)
    procs = []
    yield domain_id, graph_env(domain_id), procs, tmp_path
    for proc in procs:
        stop_process(proc, timeout=5.0)
    shutdown_rclpy()


def _scenario_file(tmp_path: Path, name: str = 'scenario.yaml', **changes) -> Path:
    """The paper's scenario file with ``section.key`` changes (as a user would edit it)."""
    document = yaml.safe_load(PAPER_SCENARIO.read_text())
    for key, value in changes.items():
        section, name_ = key.split('__')
        set_value(document, section, name_, value)
    path = tmp_path / name
    path.write_text(yaml.safe_dump(document))
    return path


def _reference(path: Path) -> tuple[np.ndarray, np.ndarray]:
    record = run_scenario(load_scenario(path))
    return record['measurement'], np.column_stack([record['u'], record['gamma1'],
                                                   record['gamma2']])


def _launch(probe: Probe, path: Path, env, tmp_path: Path, procs: list,
            namespace: str | None = None, controller_parameters: dict | None = None,
            **plant_parameters):
    """Controller first; once the probe hears its command publisher, the plant, told to wait
    for the controller and the probe: the probe then sees every message from t = 0."""
    controller, _ = start_node('controller', path, namespace,
                               {'start_subscribers': 2, **(controller_parameters or {})},
                               env=env, log_dir=tmp_path / (namespace or 'root').strip('/'))
    procs.append(controller)
    assert probe.spin_until(lambda: probe.command_publishers() > 0, 30.0)
    plant, _ = start_node('plant', path, namespace, {'start_subscribers': 2, **plant_parameters},
                          env=env, log_dir=tmp_path / (namespace or 'root').strip('/'))
    procs.append(plant)
    return TwinProcesses(plant, controller)


def _run_to_end(probe: Probe, duration: float, timeout: float) -> None:
    final = round(duration * 1e9)
    assert probe.spin_until(lambda: final in probe.commands and final in probe.measurements,
                            timeout), (
        f'loop reached only t = {probe.latest_stamp() * 1e-9:.4f} s of {duration} s')


def test_lockstep_paper_scenario_equals_the_in_process_loop(domain) -> None:
    """38000 periods over DDS: every measurement and every command equals the in-process
    closed loop bit for bit (same cores, same calls; floats travel as float64)."""
    _, env, procs, tmp_path = domain
    probe = Probe()
    twin = _launch(probe, PAPER_SCENARIO, env, tmp_path, procs)
    assert Path(executable('plant')[0]).name == 'plant_node'
    _run_to_end(probe, 19.0, timeout=240.0)
    t, measurement, command = probe.arrays()
    reference_measurement, reference_command = _reference(PAPER_SCENARIO)
    assert t.size == 38001
    assert np.array_equal(measurement, reference_measurement)
    assert np.array_equal(command, reference_command)
    assert np.allclose(np.diff(t), 5e-4)
    assert twin.stop() == {'controller': 0, 'plant': 0}


def test_parameter_files_override(domain) -> None:
    """A scenario file with another tip mass and k1: the graph equals the in-process loop of
    the same file (and differs from the paper's)."""
    _, env, procs, tmp_path = domain
    path = _scenario_file(tmp_path, timo_plant__tip_mass=3.0, timo_plant__duration=0.5,
                          timo_controller__k1=40.0)
    probe = Probe()
    _launch(probe, path, env, tmp_path, procs)
    _run_to_end(probe, 0.5, timeout=60.0)
    _, measurement, command = probe.arrays()
    reference_measurement, reference_command = _reference(path)
    paper_measurement, _ = _reference(_scenario_file(tmp_path, 'paper.yaml',
                                                     timo_plant__duration=0.5))
    assert not np.array_equal(reference_measurement, paper_measurement)
    assert np.array_equal(measurement, reference_measurement)
    assert np.array_equal(command, reference_command)


def test_open_loop_over_the_graph_equals_the_in_process_open_loop(domain) -> None:
    """controller_node with open_loop: every command is zero, and the plant's trajectory is
    the one-process open loop (paper figs. 2-3) bit for bit."""
    _, env, procs, tmp_path = domain
    path = _scenario_file(tmp_path, timo_plant__duration=0.5)
    probe = Probe()
    _launch(probe, path, env, tmp_path, procs, controller_parameters={'open_loop': True})
    _run_to_end(probe, 0.5, timeout=60.0)
    _, measurement, command = probe.arrays()
    record = run_scenario(load_scenario(path), open_loop=True)
    assert np.array_equal(measurement, record['measurement'])
    assert not np.any(command)


def test_invalid_runtime_parameters_are_refused(domain) -> None:
    """Bad values are refused with a reason naming the parameter and the range; the running
    value stays.  A good value is accepted."""
    _, env, procs, tmp_path = domain
    plant, _ = start_node('plant', PAPER_SCENARIO, env=env, log_dir=tmp_path)
    controller, _ = start_node('controller', PAPER_SCENARIO, env=env, log_dir=tmp_path)
    procs += [plant, controller]
    probe = Probe()
    result = probe.set_parameter(topics.PLANT_NODE, 'segments', 1)
    assert not result.successful and 'segments' in result.reason and '2' in result.reason
    assert probe.get_parameter(topics.PLANT_NODE, 'segments') == 20
    result = probe.set_parameter(topics.PLANT_NODE, 'time_step', 0.05)
    assert not result.successful and 'stability bound' in result.reason
    assert probe.get_parameter(topics.PLANT_NODE, 'time_step') == 5e-4
    result = probe.set_parameter(topics.PLANT_NODE, 'mode', 'realtime')
    assert not result.successful                      # read-only
    result = probe.set_parameter(topics.CONTROLLER_NODE, 'k5', 0.0)
    assert not result.successful and 'k5' in result.reason
    assert probe.get_parameter(topics.CONTROLLER_NODE, 'k5') == 1.0
    assert probe.set_parameter(topics.PLANT_NODE, 'tip_mass', 3.0).successful
    assert probe.get_parameter(topics.PLANT_NODE, 'tip_mass') == 3.0


def test_a_diverging_real_time_plant_stops_with_its_error(domain) -> None:
    """A command of 1e300 N (finite, so accepted) blows the state up: the plant says that the
    closed loop diverged, when and with which parameters, and exits with status 4, instead of
    going on (or reporting a silent controller)."""
    from sensor_msgs.msg import JointState

    from timo_sim_node.plant_node import DIVERGED_EXIT_CODE
    _, env, procs, tmp_path = domain
    plant_proc, plant_log = start_node('plant', PAPER_SCENARIO, None, {'mode': 'realtime'},
                                       env=env, log_dir=tmp_path)
    procs.append(plant_proc)
    probe = Probe()
    publisher = probe.node.create_publisher(JointState, topics.COMMAND, topics.CONTROL_QOS)
    assert probe.spin_until(lambda: bool(probe.measurements), 30.0)
    deadline = time.monotonic() + 30.0
    while plant_proc.poll() is None and time.monotonic() < deadline:
        publisher.publish(convert.command_to_msg([1e300, 0.0, 0.0], probe.latest_stamp()))
        probe.spin(0.01)
    assert plant_proc.poll() == DIVERGED_EXIT_CODE, plant_log.read_text()[-2000:]
    text = plant_log.read_text()
    assert 'closed loop diverged at t = ' in text and 'tip_mass = 2.0' in text
    assert 'Traceback' not in text and 'FATAL' not in text
    # nothing non-finite was published
    assert all(all(math.isfinite(v) for v in values) for values in probe.measurements.values())


def test_malformed_commands_are_refused_and_counted(domain) -> None:
    """The test plays the controller: a NaN command and a short command are refused (counted
    in diagnostics); the valid command that follows is the only one integrated."""
    from sensor_msgs.msg import JointState

    from timo_sim_node.core import Plant, PlantParameters, paper_initial_state
    _, env, procs, tmp_path = domain
    plant_proc, _ = start_node('plant', PAPER_SCENARIO, env=env, log_dir=tmp_path)
    procs.append(plant_proc)
    probe = Probe()
    publisher = probe.node.create_publisher(JointState, topics.COMMAND, topics.CONTROL_QOS)
    assert probe.spin_until(lambda: 0 in probe.measurements, 30.0)
    bad_nan = convert.command_to_msg([math.nan, 0.0, 0.0], 0)
    bad_short = JointState(name=convert.COMMAND_NAMES[:2], effort=[1.0, 2.0])
    bad_short.header.stamp.sec = 0
    for bad in (bad_nan, bad_short):
        publisher.publish(bad)
    probe.spin(0.3)
    assert PERIOD_NS not in probe.measurements          # nothing integrated
    good = [0.5, -0.2, 0.1]
    publisher.publish(convert.command_to_msg(good, 0))
    assert probe.spin_until(lambda: PERIOD_NS in probe.measurements, 10.0)
    reference = Plant(PlantParameters(), paper_initial_state(PlantParameters()), 'paper')
    reference.advance(1, good)
    assert probe.measurements[PERIOD_NS] == reference.measurement().tolist()
    assert probe.spin_until(lambda: (probe.last_diagnostics(topics.PLANT_NODE) or
                                     (0, '', {}))[2].get('refused_commands') == '2', 5.0)


def _kill_controller_and_restart(probe: Probe, twin, env, tmp_path, expect: str) -> None:
    """SIGKILL the controller mid-run, see the plant report it, start a new one, see the
    loop move again."""
    assert probe.spin_until(lambda: probe.latest_stamp() > 1000 * PERIOD_NS, 30.0)
    twin.controller.send_signal(signal.SIGKILL)
    twin.controller.wait()
    # 'controller silent' comes from the status timer as soon as the silence passes the
    # time-out; the count comes from the loop (in real time the fallback's first period), so
    # beside busy CPUs a status can say the first before the second: wait for both
    def reported() -> bool:
        level, message, values = (probe.last_diagnostics(topics.PLANT_NODE)
                                  or (b'\x00', '', {}))
        return message == 'controller silent' and int(values.get(expect, 0)) > 0
    assert probe.spin_until(reported, 15.0), probe.last_diagnostics(topics.PLANT_NODE)
    level, _, values = probe.last_diagnostics(topics.PLANT_NODE)
    assert level == b'\x02' and int(values[expect]) > 0
    stopped_at = probe.latest_stamp()
    restarted = time.monotonic()
    twin.controller, _ = start_node('controller', PAPER_SCENARIO, env=env,
                                    log_dir=tmp_path / 'restart')
    assert probe.spin_until(lambda: probe.latest_stamp() > stopped_at + 500 * PERIOD_NS, 60.0)
    print(f'loop resumed {time.monotonic() - restarted:.1f} s after the restart')
    # In real time the stamps advance without a controller too (zero-input fallback), so
    # this is the check that the new controller is heard: its start-up and discovery under a
    # loaded suite can take several seconds, the diagnostics come at 1 Hz.
    assert probe.spin_until(lambda: probe.last_diagnostics(topics.PLANT_NODE)[1]
                            != 'controller silent', 30.0)


def test_killed_controller_is_reported_and_a_new_one_resumes_lockstep(domain) -> None:
    _, env, procs, tmp_path = domain
    probe = Probe()
    twin = start_twin(PAPER_SCENARIO, env=env, log_dir=tmp_path,
                      plant_parameters={'controller_timeout': 0.5, 'resend_interval': 0.2})
    procs += [twin.plant]
    try:
        _kill_controller_and_restart(probe, twin, env, tmp_path, 'controller_silences')
        level, _, values = probe.last_diagnostics(topics.PLANT_NODE)
        assert int(values['resends']) > 0
    finally:
        stop_process(twin.controller)


def test_killed_controller_is_reported_and_a_new_one_resumes_realtime(domain) -> None:
    _, env, procs, tmp_path = domain
    probe = Probe()
    # a run long enough that it is still going when the new controller is matched
    path = _scenario_file(tmp_path, timo_plant__duration=300.0)
    twin = start_twin(path, env=env, log_dir=tmp_path, mode='realtime',
                      plant_parameters={'controller_timeout': 0.3})
    procs += [twin.plant]
    try:
        _kill_controller_and_restart(probe, twin, env, tmp_path, 'fallback_periods')
    finally:
        stop_process(twin.controller)


def test_realtime_mode_paced_and_converging(domain) -> None:
    """3 s at real-time factor 1: paced by the wall clock (never ahead of it, and behind it
    by no more than the stalls it reports: a loaded machine may stall the plant, and its
    schedule then restarts instead of bursting), stale commands counted and reported, and
    the tip deflection still falls."""
    _, env, procs, tmp_path = domain
    path = _scenario_file(tmp_path, timo_plant__duration=3.0)
    probe = Probe()
    _launch(probe, path, env, tmp_path, procs, mode='realtime')
    assert probe.spin_until(lambda: len(probe.measurements) > 0, 30.0)
    start = time.monotonic()
    assert probe.spin_until(lambda: round(3.0e9) in probe.measurements, 60.0)
    wall = time.monotonic() - start
    assert probe.spin_until(lambda: (probe.last_diagnostics(topics.PLANT_NODE) or (
        0, '', {}))[2].get('finished') == 'True', 30.0)
    level, message, values = probe.last_diagnostics(topics.PLANT_NODE)
    skipped = float(values['schedule_skipped_s'])
    # ahead by at most the first measurement's trip to the probe; behind by the stalls (the
    # last period's own lateness below the restart threshold, and the probe's reaction)
    assert 2.5 < wall < 3.0 + skipped + 1.5, (wall, skipped, values['schedule_restarts'])
    periods = int(values['periods_done'])
    stale = int(values['stale_commands'])
    answered = int(values['answered'])
    assert periods == 6000 and stale + answered + int(values['fallback_periods']) == periods
    print(f'realtime: {stale} stale of {periods} ({stale / periods:.1%}), wall {wall:.2f} s')
    stamps = np.array(sorted(probe.measurements))
    w = np.array([probe.measurements[s][layout.TIP_DEFLECTION] for s in stamps])
    t = stamps * 1e-9
    early = np.sqrt(np.mean(w[t < 1.0] ** 2))
    late = np.sqrt(np.mean(w[t >= 2.0] ** 2))
    assert late < 0.5 * early


def test_pause_resume_and_reset_services(domain) -> None:
    """pause holds the loop, resume continues it, reset starts it again from t = 0 and the
    restarted run equals the reference (the controller resets when time goes back)."""
    _, env, procs, tmp_path = domain
    probe = Probe()
    twin = start_twin(PAPER_SCENARIO, env=env, log_dir=tmp_path)
    procs += [twin.plant, twin.controller]
    assert probe.spin_until(lambda: probe.latest_stamp() > 500 * PERIOD_NS, 30.0)
    assert probe.call(SetBool, '/' + topics.PAUSE_SERVICE, SetBool.Request(data=True)).success
    probe.spin(0.2)
    held = probe.latest_stamp()
    probe.spin(0.5)
    assert probe.latest_stamp() == held
    assert probe.call(SetBool, '/' + topics.PAUSE_SERVICE, SetBool.Request(data=False)).success
    assert probe.spin_until(lambda: probe.latest_stamp() > held + 100 * PERIOD_NS, 10.0)
    # pause, forget the first run, reset (y_0 is published at once and answered, but held),
    # resume: the second run is recorded from its first sample
    assert probe.call(SetBool, '/' + topics.PAUSE_SERVICE, SetBool.Request(data=True)).success
    probe.spin(0.2)
    probe.measurements.clear()
    probe.commands.clear()
    assert probe.call(Trigger, '/' + topics.RESET_SERVICE, Trigger.Request()).success
    assert probe.call(SetBool, '/' + topics.PAUSE_SERVICE, SetBool.Request(data=False)).success
    assert probe.spin_until(lambda: 300 * PERIOD_NS in probe.commands, 20.0)
    assert probe.call(SetBool, '/' + topics.PAUSE_SERVICE, SetBool.Request(data=True)).success
    stamps = [s for s in sorted(probe.commands) if s <= 300 * PERIOD_NS]
    reference_measurement, reference_command = _reference(_scenario_file(
        tmp_path, timo_plant__duration=0.15))
    assert stamps == [k * PERIOD_NS for k in range(301)]
    assert np.array_equal(np.array([probe.measurements[s] for s in stamps]),
                          reference_measurement)
    assert np.array_equal(np.array([probe.commands[s] for s in stamps]), reference_command)


def test_two_namespaced_twins_run_side_by_side(domain) -> None:
    """/arm1 and /arm2 in one domain with different θd: no cross-talk, each equals its own
    in-process reference."""
    _, env, procs, tmp_path = domain
    first = _scenario_file(tmp_path, 'arm1.yaml', timo_plant__duration=0.5)
    second = _scenario_file(tmp_path, 'arm2.yaml', timo_plant__duration=0.5,
                            timo_controller__theta_desired=0.5)
    probes = {'/arm1': Probe('/arm1'), '/arm2': Probe('/arm2')}
    for namespace, path in (('/arm1', first), ('/arm2', second)):
        _launch(probes[namespace], path, env, tmp_path, procs, namespace)
    final = round(0.5e9)
    for probe in probes.values():
        assert probe.spin_until(lambda p=probe: final in p.commands and final in p.measurements,
                                60.0)
    # spin the other one too, so that late cross-talk would show up
    for probe in probes.values():
        probe.spin(0.2)
    for namespace, path in (('/arm1', first), ('/arm2', second)):
        _, measurement, command = probes[namespace].arrays()
        reference_measurement, reference_command = _reference(path)
        assert measurement.shape == reference_measurement.shape
        assert np.array_equal(measurement, reference_measurement), namespace
        assert np.array_equal(command, reference_command), namespace


@pytest.mark.parametrize('order', [['--layout', 'processes'],
                                   ['--layout', 'processes', '--controller-first'],
                                   ['--layout', 'composed']],
                         ids=['processes-plant-first', 'processes-controller-first', 'composed'])
def test_timo_twin_bringup(domain, order) -> None:
    """`timo twin` starts both nodes (two processes in either order, or composed in its own
    process), waits for the end, stops them cleanly (exit 0)."""
    import json
    import subprocess
    import sys
    _, env, _, tmp_path = domain
    result = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'twin', '--set', 'timo_plant.duration=0.3',
         '--json', '--quiet', '--log-dir', str(tmp_path), *order],
        capture_output=True, text=True, timeout=120, env=env)
    assert result.returncode == 0, result.stdout + result.stderr
    report = json.loads(result.stdout)
    expected = ({'container': 0} if 'composed' in order
                else {'plant': 0, 'controller': 0})
    assert report['completed'] and report['exit_codes'] == expected
    assert report['layout'] == order[1]
    assert report['final_time_s'] == pytest.approx(0.3)
