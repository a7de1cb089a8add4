"""The twin's own bags replay bit for bit with its own parameters, whatever was recorded
(issue 24, part 2).

The truth is the bag's exact measurement: ``boundary_state_true`` (with a sensor model) or
``boundary_state`` (without).  A bag is read by :func:`timo_offline.calibration.load_recording`
and replayed with the scenario's own values (biases 0, no delay: the exact measurement);
``np.array_equal`` over the recording's rows.  Two ROS runs serve every case:

- **lock-step, realism on** (noise on two channels, a bias, a quantised hub angle, tip force
  and hub torque saturated at low limits; no actuator lag), composed with the in-container
  recorder (``timo twin --record``: every topic, so command and applied_command both) and
  two separate recorders beside it (``timo record --topics``): command only, applied_command
  only;
- **real time, realism off**, plant and controller as processes, the controller SIGSTOPped
  (proven) from t = 0.1 s to t = 0.3 s of the plant's clock (2 s of wall time at real-time
  factor 0.1) with controller_timeout 0.5 s: the first 0.5 s of the stop are stale periods
  and the rest fallback, whatever the load (at factor 1 and a 0.05 s time-out, beside two
  CPU hogs the controller never answered within the time-out: 1000 fallback periods, 0
  stale):
  stale periods, then the zero fallback, then stale answers again; recorded by a recorder of
  command only and one of command and applied_command.  The bags' metadata announces the
  stale and fallback periods; applied_command (published every real-time period) replays
  exactly; the command-only bag cannot (it does not say what was held), and the calibration
  refuses it.

Actuator lags are left out: a lag's output is sampled (applied_command carries its value at
the period's start), and a sampled input replays exactly only at one plant step per period.
"""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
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
from timo_msgs_py import topics
from timo_offline.scenario import PAPER_SCENARIO

pytestmark = [pytest.mark.ros, pytest.mark.slow]

#: A namespace of this test process (foreign endpoints on the host never match it).
NS = f'/replay{os.getpid()}'
TC_NS = 500_000
#: Realism of the lock-step run: noise on two channels, a bias, a quantised channel, two
#: inputs saturated (the paper's commands reach 4.5 N and 28 N m; |γ2| stays below 1.3).
REALISM = {'noise_hub_angle': 2e-4, 'noise_tip_deflection': 1e-4, 'bias_tip_slope': 1e-3,
           'quantisation_hub_angle': 1e-4, 'tip_force_limit': 2.0, 'hub_torque_limit': 1.0}
LOCKSTEP_S = 0.3
REALTIME_S = 0.5
#: The real-time controller is stopped between these plant clock stamps (ns).
STOP_AT, RESUME_AT = 200 * TC_NS, 600 * TC_NS


def _timo(*args: str) -> list[str]:
    exe = Path(sys.executable).parent / 'timo'
    assert exe.is_file(), f'{exe} is not installed'
    return [str(exe), *args]


def _recorder(bag: Path, names: tuple[str, ...], env: dict, log: Path) -> subprocess.Popen:
    """``timo record --topics NAMES`` in the test's namespace, once it records."""
    proc = subprocess.Popen(_timo('record', '--namespace', NS, '--output', str(bag),
                                  '--topics', *names),
                            stdout=open(log, 'w'), stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL)
    assert wait_for_text(log, 'recording', 60.0, proc), log.read_text()
    return proc


def _stop_recorders(recorders: list[subprocess.Popen]) -> None:
    for proc in recorders:
        assert stop_process(proc, timeout=60.0) == 0


def _overrides(values: dict) -> tuple[str, ...]:
    return tuple(f'timo_plant.{key}={value}' for key, value in values.items())


@pytest.fixture(scope='module')
def lockstep_bags(tmp_path_factory) -> dict[str, Path]:
    """One lock-step run with realism on: the in-container recorder's bag ('both') and those
    of two separate recorders ('command', 'applied')."""
    tmp = tmp_path_factory.mktemp('lockstep')
    env = graph_env(next_domain_id())
    bags = {name: tmp / name for name in ('command', 'applied', 'both')}
    recorders = [
        _recorder(bags['command'], ('boundary_state', 'boundary_state_true', 'command',
                                    'clock'), env, tmp / 'command.log'),
        _recorder(bags['applied'], ('boundary_state', 'boundary_state_true',
                                    'applied_command', 'clock'), env, tmp / 'applied.log')]
    try:
        # t = 0 waits for the controller and both recorders on boundary_state (the container's
        # recorder takes it in process), and for the plant and one recorder on command
        settings = {'duration': LOCKSTEP_S, 'start_subscribers': 3, **REALISM}
        result = subprocess.run(
            _timo('twin', '--namespace', NS, '--record', str(bags['both']), '--quiet',
                  '--timeout', '120', *sum((['--set', o] for o in _overrides(settings)), []),
                  '--set', 'timo_controller.start_subscribers=2'),
            env=env, capture_output=True, text=True, timeout=180)
        assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    finally:
        _stop_recorders(recorders)
    return bags


@pytest.fixture(scope='module')
def realtime_bags(tmp_path_factory) -> dict[str, Path]:
    """One real-time run without realism whose controller is stopped for a known span:
    bags of command only ('command') and of both inputs ('both')."""
    tmp = tmp_path_factory.mktemp('realtime')
    domain = next_domain_id()
    env = graph_env(domain)
    bags = {name: tmp / name for name in ('command', 'both')}
    recorders = [
        _recorder(bags['command'], ('boundary_state', 'command', 'clock'), env,
                  tmp / 'command.log'),
        _recorder(bags['both'], ('boundary_state', 'command', 'applied_command', 'clock'),
                  env, tmp / 'both.log')]
    init_rclpy(domain)
    # t = 0 waits for the probe too (start_listeners): on a loaded machine its clock reader
    # can match after a 0.5 s real-time run has begun, and the stall is placed by its clock
    probe = TimeProbe(NS, listens=True)
    procs = []
    try:
        controller, _ = start_node('controller', PAPER_SCENARIO, NS,
                                   {'start_subscribers': 3, 'start_listeners': 1}, env=env,
                                   log_dir=tmp)
        procs.append(controller)
        plant, plant_log = start_node(
            'plant', PAPER_SCENARIO, NS,
            {'mode': 'realtime', 'duration': REALTIME_S, 'start_subscribers': 3,
             'controller_timeout': 0.5, 'real_time_factor': 0.1, 'start_listeners': 1},
            env=env, log_dir=tmp)
        procs.append(plant)
        assert probe.wait_for_stamp(STOP_AT, 120.0), plant_log.read_text()
        stop_proven(controller)
        try:
            assert probe.wait_for_stamp(RESUME_AT, 60.0), plant_log.read_text()
        finally:
            resume(controller)
        assert wait_for_text(plant_log, 'run finished', 60.0, plant), plant_log.read_text()
    finally:
        for proc in procs:
            resume(proc)
            stop_process(proc, timeout=20.0)
        probe.destroy()
        shutdown_rclpy()
        _stop_recorders(recorders)
    return bags


def _exact_replay(bag: Path, overrides: tuple[str, ...]):
    """(recording, replayed exact y (R, 10), the bag's exact measurement (R, 10))."""
    from timo_analysis.analysis import load_bag
    from timo_offline import calibration as cal
    from timo_offline.scenario import load_scenario

    scenario = load_scenario(PAPER_SCENARIO, overrides)
    recording = cal.load_recording(bag, scenario)
    values = cal.scenario_values(scenario)
    for key in values:
        if key.startswith('bias_') or key == 'sensor_delay':
            values[key] = 0.0
    rows = recording.rows
    replayed = cal.Replay(scenario, rows).exact(values, recording, rows)
    run = load_bag(bag)
    name = (topics.BOUNDARY_STATE_TRUE if topics.BOUNDARY_STATE_TRUE in run
            else topics.BOUNDARY_STATE)
    truth = run[name]
    assert np.array_equal(truth.stamp_ns, np.arange(len(truth)) * TC_NS), name
    y = np.empty((len(truth), 10))
    y[:, 0::2], y[:, 1::2] = truth.position, truth.velocity
    return recording, replayed, y[:rows]


def _assert_exact(recording, replayed, truth, periods: int) -> None:
    assert recording.rows == periods + 1, recording.rows
    bad = np.flatnonzero(np.any(replayed != truth, axis=1))
    assert bad.size == 0, (f'{bad.size} rows differ, first {bad[:5]}: max |Δ| '
                           f'{np.nanmax(np.abs(replayed - truth)):.3g}; hold {recording.hold}')


@pytest.mark.parametrize('which, topic', [('command', 'command'),
                                          ('applied', 'applied_command'),
                                          ('both', 'applied_command')])
def test_a_lockstep_bag_with_realism_replays_bit_for_bit(lockstep_bags, which, topic) -> None:
    """Lock-step, sensor model and saturation on: whichever inputs the bag holds, from the
    separate recorder or the in-container one, the replay with the twin's own values equals
    boundary_state_true on every row; the bag announces a lock-step plant holding every
    input, never stale."""
    from timo_analysis.analysis import load_bag

    bag = lockstep_bags[which]
    announced = load_bag(bag).inputs_announced
    assert announced == {'hold': ['held'] * 3, 'mode': 'lockstep', 'stale_periods': 0,
                         'fallback_periods': 0}, announced
    recording, replayed, truth = _exact_replay(bag, _overrides(
        {'duration': LOCKSTEP_S, **REALISM}))
    assert recording.input_topic == topic
    assert recording.held == (True, True, True)
    _assert_exact(recording, replayed, truth, round(LOCKSTEP_S * 1e9) // TC_NS)
    # the realism was on: the measurement is not the exact one, the hub torque saturated
    run = load_bag(bag)
    y = np.empty_like(truth)
    y[:, 0::2] = run[topics.BOUNDARY_STATE].position[:truth.shape[0]]
    y[:, 1::2] = run[topics.BOUNDARY_STATE].velocity[:truth.shape[0]]
    assert not np.array_equal(y, truth)
    assert np.max(np.abs(recording.inputs[:, 1][np.isfinite(recording.inputs[:, 1])])) == 1.0


def test_a_realtime_bag_with_stale_periods_replays_its_applied_command(realtime_bags) -> None:
    """Real time, the controller stopped for 0.2 s of the plant's clock: the bags announce
    stale and fallback periods; the bag with applied_command (what the plant held in every
    period) replays boundary_state bit for bit, its applied inputs held (explained by the
    commands: stale ones, the zero fallback)."""
    from timo_analysis.analysis import load_bag

    bag = realtime_bags['both']
    announced = load_bag(bag).inputs_announced
    assert announced is not None and announced['mode'] == 'realtime', announced
    assert announced['stale_periods'] > 0 and announced['fallback_periods'] > 0, announced
    recording, replayed, truth = _exact_replay(bag, _overrides({'duration': REALTIME_S}))
    assert recording.input_topic == 'applied_command'
    assert recording.held == (True, True, True), recording.hold
    # the fallback periods are in the inputs: rows of exact zeros while the controller slept
    assert np.count_nonzero(np.all(recording.inputs == 0.0, axis=1)) > 0
    _assert_exact(recording, replayed, truth, round(REALTIME_S * 1e9) // TC_NS)


def test_a_realtime_bag_of_commands_alone_refuses_to_replay_the_stale_periods(
        realtime_bags) -> None:
    """The same run recorded without applied_command: the metadata announces the stale and
    fallback periods, and the calibration refuses the recording (the commands stop while
    the controller slept, and what the plant held then is not in the bag) instead of
    replaying the wrong input; a note naming the announced periods is what remains of a run
    with stale periods but no silence (timo_offline.calibration.recording_from_run)."""
    from timo_analysis.analysis import load_bag
    from timo_offline import calibration as cal
    from timo_offline.scenario import load_scenario

    bag = realtime_bags['command']
    announced = load_bag(bag).inputs_announced
    assert announced['stale_periods'] > 0 and announced['fallback_periods'] > 0, announced
    scenario = load_scenario(PAPER_SCENARIO, _overrides({'duration': REALTIME_S}))
    with pytest.raises(cal.CalibrationError, match='command has no'):
        cal.load_recording(bag, scenario)
