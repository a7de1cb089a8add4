"""A truth test like a real arm (issue 24, parts 1, 3, 4 and 5): the arm publishes its
measurement and the commands it was sent, nothing of its actuators.

The arm is ``config/truth_arm_command.yaml``: the twin with the seven hidden parameters of
``truth_arm.yaml`` (each within ±30 % of the paper's), no actuator model (so no
``applied_command``), white noise on five channels and none on the other five, a biased tip
slope and a quantised hub angle.  It is recorded over ROS the way an arm's data arrive:
``timo record --topics boundary_state command clock`` beside ``timo twin``.  The calibration
starts from the paper's values and never reads the arm's file.

Independent truths: the hidden parameters and bias (every estimate within 2× its 95 %
half-width: |z| ≤ 3.92), the arm's sensor σ (√(σ² + q²/12) on the noisy channels), the twin's
own bag (replayed bit for bit: a fitted bias of exactly 0), a payload step the shadow must see
and a healthy run it must not alarm on, and an unmodelled 5 ms actuator lag (a misfit).
"""
from __future__ import annotations

import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_support import graph_env, next_domain_id, wait_for_text

from timo_analysis.analysis import load_bag, write_run_bag
from timo_bringup.twin import stop_process
from timo_msgs_py import layout
from timo_offline import calibration as cal
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import CONFIG_DIR, load_scenario

ARM = CONFIG_DIR / 'truth_arm_command.yaml'
KEYS = cal.PHYSICAL_KEYS + cal.BIAS_KEYS
NS = f'/cmdarm{os.getpid()}'
FIT_S = 2.0
EVENT_T = 5.0


def _arm_values() -> dict:
    return yaml.safe_load(ARM.read_text())['/**/timo_plant']['ros__parameters']


def _arm(duration: float, seed: int, *extra: str):
    return load_scenario(ARM, (f'timo_plant.duration={duration!r}',
                               f'timo_plant.noise_seed={seed}', *extra))


def _timo(*args: str) -> list[str]:
    return [str(Path(sys.executable).parent / 'timo'), *args]


def _z(key: str, entry: dict, truth: float) -> float:
    """(estimate − truth) / sd, sd = the 95 % half-width / 1.96 (on ln p for the physical
    parameters, whose intervals are exp of a symmetric one)."""
    low, high = entry['ci95']
    if key in cal.PHYSICAL_KEYS:
        sd = (math.log(high) - math.log(low)) / 2.0 / 1.96
        return (math.log(entry['estimate']) - math.log(truth)) / sd
    sd = (high - low) / 2.0 / 1.96
    error = entry['estimate'] - truth
    return error / sd if sd > 0.0 else (0.0 if error == 0.0 else math.inf)


@pytest.fixture(scope='module')
def arm_bag(tmp_path_factory) -> Path:
    """2 s of the arm recorded over ROS by a recorder beside the twin, of only
    boundary_state, command and clock (t = 0 waits for it: start_subscribers 2)."""
    tmp = tmp_path_factory.mktemp('command_arm')
    env = graph_env(next_domain_id())
    bag = tmp / 'arm'
    log = tmp / 'record.log'
    recorder = subprocess.Popen(_timo('record', '--namespace', NS, '--output', str(bag),
                                      '--topics', 'boundary_state', 'command', 'clock'),
                                stdout=open(log, 'w'), stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL)
    try:
        assert wait_for_text(log, 'recording', 60.0, recorder), log.read_text()
        twin = subprocess.run(
            _timo('twin', '--scenario', str(ARM), '--namespace', NS, '--quiet', '--timeout',
                  '120', '--set', f'timo_plant.duration={FIT_S!r}',
                  '--set', 'timo_plant.start_subscribers=2',
                  '--set', 'timo_controller.start_subscribers=2'),
            env=env, capture_output=True, text=True, timeout=240)
        assert twin.returncode == 0, twin.stdout[-3000:] + twin.stderr[-3000:]
    finally:
        assert stop_process(recorder, timeout=60.0) == 0, log.read_text()
    return bag


@pytest.fixture(scope='module')
def calibration(arm_bag, tmp_path_factory) -> Path:
    """``timo calibrate`` of the recorded bag: the seven and a bias on every channel."""
    out = tmp_path_factory.mktemp('command_cal') / 'calibration'
    result = subprocess.run(_timo('calibrate', str(arm_bag), '--out', str(out), '--no-plots',
                                  '--params', ','.join(KEYS)),
                            capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout + result.stderr
    return out


def test_a_command_only_arm_is_calibrated_with_honest_intervals(arm_bag, calibration
                                                                 ) -> None:
    """The bag holds only what was asked for; its commands are replayed held (the plant's
    zero-order hold); the fit explains every channel (fit 'ok'); every estimate, the seven
    and the ten biases, lies within 2× its 95 % half-width of the truth; the noise levels
    are the sensor's (the noisy channels' σ, the quantised one's √(σ² + q²/12)), not the
    residual's."""
    run = load_bag(arm_bag)
    assert set(run.topics) == {'boundary_state', 'command', 'clock'}, run.topics
    assert len(run['boundary_state']) == round(FIT_S / 5e-4) + 1
    document = json.loads((calibration / 'calibration.json').read_text())
    assert document['inputs'][0]['topic'] == 'command'
    assert document['inputs'][0]['held'] == dict.fromkeys(layout.COMMAND_FIELDS, True)
    assert document.get('fit', 'ok') == 'ok', document.get('misfit')
    truth = _arm_values()
    z = {}
    for key in KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        z[key] = _z(key, entry, float(truth.get(key, 0.0)))
    assert max(abs(v) for v in z.values()) <= 2.0 * 1.96, z
    for key in cal.PHYSICAL_KEYS:                  # the exact channels pin the physics
        entry = document['parameters'][f'timo_plant.{key}']
        assert entry['estimate'] == pytest.approx(truth[key], rel=1e-6), key
    for channel in layout.MEASUREMENT_FIELDS:
        sigma = math.hypot(truth.get(f'noise_{channel}', 0.0),
                           truth.get(f'quantisation_{channel}', 0.0) / math.sqrt(12.0))
        level = document['noise_sigma'][channel]
        if sigma > 0.0:
            assert 0.9 * sigma <= level <= 1.2 * sigma, (channel, level, sigma)
        else:          # exact: the data's own floor, which the model's residual stays below
            assert 0.0 < level and document['rmse'][channel] <= level, (channel, level)


def test_the_shadow_on_that_calibration_sees_a_payload_and_passes_a_healthy_run(
        calibration, tmp_path) -> None:
    """``timo shadow --calibration DIR`` on other runs of the arm (command only, written
    offline: the graph's bag bit for bit): no alarm on 8 s of a healthy run (another noise
    seed, θd = 0.9 rad: another manoeuvre); a +50 % tip mass at t = 5 s alarms within
    0.5 s, never before."""
    truth = _arm(1.0, 1).plant
    runs = {'healthy': _arm(8.0, 2, 'timo_controller.theta_desired=0.9'),
            'payload': _arm(6.0, 3, f'timo_plant.events=t={EVENT_T} '
                                    f'tip_mass={1.5 * truth.tip_mass!r}')}
    verdicts = {}
    for name, scenario in runs.items():
        bag = write_run_bag(tmp_path / name, run_compiled(scenario),
                            topics=('boundary_state', 'command', 'clock'))
        out = tmp_path / f'shadow_{name}'
        result = subprocess.run(_timo('shadow', str(bag), '--out', str(out), '--no-plots',
                                      '--fail-on-alarm', '--calibration', str(calibration)),
                                capture_output=True, text=True, timeout=300)
        verdicts[name] = (result.returncode, json.loads((out / 'shadow.json').read_text()),
                          result.stderr)
    code, healthy, err = verdicts['healthy']
    assert code == 0 and healthy['alarms'] == [], (healthy['alarms'][:3], err)
    assert healthy['input_source'] == 'command' and healthy['input_hold'] == 'zero_order'
    code, payload, err = verdicts['payload']
    first = payload['first_alarm_t']
    assert code == 3 and first is not None and EVENT_T <= first <= EVENT_T + 0.5, (first, err)
    assert all(alarm['t'] >= EVENT_T for alarm in payload['alarms'])


def test_an_unmodelled_lag_on_a_command_only_bag_is_a_misfit(tmp_path) -> None:
    """The arm with a 5 ms lag on each actuator, recorded without applied_command: replayed
    held through a model without lag, the residuals are far above the data's noise level;
    the calibration says 'misfit' with the channels and their factors (each > 3), and no
    parameter is 'well'."""
    lag = tuple(f'timo_plant.{name}_time_constant=0.005'
                for name in ('tip_force', 'hub_torque', 'tip_torque'))
    bag = write_run_bag(tmp_path / 'lagged', run_compiled(_arm(1.0, 1, *lag)),
                        topics=('boundary_state', 'command', 'clock'))
    prior = load_scenario(overrides=('timo_plant.duration=1.0',))
    recording = cal.load_recording(bag, prior)
    assert recording.held == (True, True, True)
    result = cal.calibrate([recording], prior, KEYS)
    assert result.fit == 'misfit', result.residual_rms / result.data_noise
    assert len(result.misfit) >= 3 and min(result.misfit.values()) > cal.MISFIT_FACTOR
    ratio = result.residual_rms / result.data_noise
    for name, factor in result.misfit.items():
        assert factor == ratio[layout.MEASUREMENT_FIELDS.index(name)]
    assert all(p.constrained != 'well' for p in result.parameters.values())
    # the same arm without the lag: no misfit (the negative control of the test above)
    clean = write_run_bag(tmp_path / 'clean', run_compiled(_arm(1.0, 1)),
                          topics=('boundary_state', 'command', 'clock'))
    result = cal.calibrate([cal.load_recording(clean, prior)], prior, KEYS)
    assert result.fit == 'ok' and result.misfit == {}, result.residual_rms / result.data_noise


def test_the_twins_own_command_only_bag_replays_exactly(tmp_path) -> None:
    """The issue's first try: the paper's scenario (no realism) as a bag of command only,
    calibrated with only a tip-slope bias free, from its own parameters: the replay is the
    bag bit for bit, so the RMSE is exactly 0 on every channel and the bias exactly 0 (it
    was 7.3e-4 'well' when commands were replayed as sampled signals)."""
    scenario = load_scenario(overrides=('timo_plant.duration=1.0',))
    bag = write_run_bag(tmp_path / 'twin', run_compiled(scenario),
                        topics=('boundary_state', 'command', 'clock'))
    result = cal.calibrate([cal.load_recording(bag, scenario)], scenario, ('bias_tip_slope',))
    assert np.all(result.rmse == 0.0), result.rmse
    assert result.parameters['bias_tip_slope'].estimate == 0.0
    assert result.fit == 'ok'


def _recording(measurement: np.ndarray) -> cal.Recording:
    inputs = np.zeros((measurement.shape[0], layout.COMMAND_SIZE))
    return cal.Recording('synthetic', measurement, inputs, (True, True, True), 'command', 5e-4)


def test_noise_levels_come_from_the_data_and_its_resolution() -> None:
    """sensor_noise on synthetic channels of known noise: white noise σ is found within
    5 %; a channel quantised at q (offset by a bias, slow: most second differences are 0, so
    the MAD alone says 0) gets the rounding error's q/√12; a constant channel (no noise, no
    curvature) gets EXACT_FLOOR; a smooth noise-free channel gets its curvature's level,
    below any noise the data could show; quantum() finds q and nothing on the others."""
    rng = np.random.default_rng(4)
    rows = 20_000
    t = np.arange(rows) * 5e-4
    y = np.zeros((rows, layout.MEASUREMENT_SIZE))
    q = 2.0 ** -12
    y[:, 0] = np.sin(2 * np.pi * 0.5 * t) + rng.normal(0.0, 1e-3, rows)      # white noise
    y[:, 1] = q * np.rint(0.01 * np.sin(2 * np.pi * 0.2 * t) / q) + 3.3e-3   # quantised
    y[:, 2] = 0.25                                                           # constant
    y[:, 3] = np.sin(2 * np.pi * 3.0 * t)                                    # smooth, exact
    y[:, 4:] = rng.normal(0.0, 1.0, (rows, layout.MEASUREMENT_SIZE - 4))
    recording = _recording(y)
    level = cal.sensor_noise([recording])
    found = cal.quantum([recording])
    assert found[1] == pytest.approx(q, rel=1e-9) and found[0] == found[2] == found[3] == 0.0
    assert level[0] == pytest.approx(1e-3, rel=0.05)
    assert level[1] == pytest.approx(q / math.sqrt(12.0), rel=1e-9)
    assert level[2] == cal.EXACT_FLOOR
    curvature = (2 * np.pi * 3.0 * 5e-4) ** 2          # |Δ²y| ≤ (ω Tc)² for a unit sine
    assert 0.0 < level[3] < curvature
    assert np.allclose(level[4:], 1.0, rtol=0.05)
