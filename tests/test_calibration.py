"""`timo calibrate` and its truth test (issue 20, parts 1-2).

The truth: the "real arm" is the twin itself with hidden plant parameters
(``src/timo_bringup/config/truth_arm.yaml``: each of the seven drawn within ±30 % of the
paper's) and the realism options on (2 ms actuator lags, noise on every channel, three biases,
two quantised channels).  The calibration starts from the paper's values and never reads that
file; the tests compare what it finds with it.

Independent truths used here: the Python :class:`Plant` (the compiled replay must give its
bits), the arm's own exact measurement (``boundary_state_true``: the replay of the arm's
applied inputs with the arm's parameters must give it bit for bit), the hidden parameters, the
sensor σ of the arm's file (holdout RMSE), and the Euler–Bernoulli cantilever frequency.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

from timo_analysis.analysis import write_run_bag
from timo_msgs_py import layout
from timo_offline import calibration as cal
from timo_offline.batch_loop import replay_inputs, run_compiled
from timo_offline.closed_loop import replay_reference
from timo_offline.scenario import CONFIG_DIR, load_scenario
from timo_sim_node.core import PlantParameters, input_hold
from timo_sim_node.core.disturbances import paper_disturbance, scaled

TRUTH_ARM = CONFIG_DIR / 'truth_arm.yaml'
#: The keys of the truth test: the seven physical parameters and a bias on every channel
#: (which sensors are biased is not known to the calibration).
TRUTH_KEYS = cal.PHYSICAL_KEYS + cal.BIAS_KEYS


def _arm_values() -> dict:
    return yaml.safe_load(TRUTH_ARM.read_text())['/**/timo_plant']['ros__parameters']


def _arm(*overrides: str):
    return load_scenario(TRUTH_ARM, overrides)


def _cli(capsys, *args: str) -> tuple[int, str]:
    """``timo calibrate ARGS`` in this process: (exit status, stderr)."""
    from timo_cli.cli import main
    code = main(['calibrate', *args])
    return code, capsys.readouterr().err


def _timo(*args: str, env=None, timeout: float = 300.0) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, '-m', 'timo_cli.cli', *args], capture_output=True,
                          text=True, timeout=timeout, env=env)


# --- the replay ----------------------------------------------------------------------------

@pytest.mark.parametrize('held, segments, steps', [
    ((True, True, True), 20, 1), ((False, False, False), 20, 1),
    ((True, False, True), 13, 2)], ids=['held', 'sampled', 'mixed-N13-Tc2dt'])
def test_compiled_replay_equals_the_python_plant_bit_for_bit(held, segments, steps) -> None:
    """The compiled open-loop entry (batch_loop.replay_inputs) gives the bits of the Python
    Plant fed the same inputs (closed_loop.replay_reference: Plant.advance for held inputs,
    Plant.advance_inputs for sampled ones), with random inputs, a scaled disturbance, the
    paper's initial shape, another grid and Tc = 2Δt."""
    params = PlantParameters(segments=segments)
    scenario = load_scenario(overrides=(f'timo_plant.segments={segments}',
                                        f'timo_plant.control_period={steps * 0.0005!r}',
                                        f'timo_controller.control_period={steps * 0.0005!r}'))
    rows = 400
    inputs = np.random.default_rng(7).normal(0.0, [3.0, 5.0, 1.0], (rows, 3))
    times = np.arange((rows - 1) * steps + 1) * params.time_step
    disturbance = scaled(paper_disturbance, 1.7)
    compiled = replay_inputs(params, scenario.initial_state(), disturbance(times), inputs,
                             held, steps)
    reference = replay_reference(params, scenario.initial_state(), disturbance, inputs, held,
                                 steps)
    assert np.array_equal(compiled, reference)
    assert np.all(np.isfinite(compiled)) and np.ptp(compiled[:, 0]) > 1e-3   # it moved


@pytest.mark.parametrize('options, held', [
    (('timo_plant.tip_force_time_constant=0.002', 'timo_plant.hub_torque_time_constant=0.003',
      'timo_plant.tip_torque_time_constant=0.001'), (False, False, False)),
    (('timo_plant.tip_force_limit=5.0', 'timo_plant.hub_torque_limit=1.0',
      'timo_plant.tip_torque_limit=1.0'), (True, True, True))], ids=['lagged', 'saturated'])
def test_replaying_a_bag_s_applied_inputs_gives_the_arm_s_exact_measurement(
        tmp_path: Path, options, held) -> None:
    """A bag of a run with actuator lags (or saturation), read as a Recording and replayed
    open loop with the arm's own parameters, gives the arm's exact measurement
    (boundary_state_true) bit for bit: the inputs are taken from applied_command, each one
    recognised as held (saturated commands: zero-order hold) or sampled (lagged: the plant
    takes a(t) at the step ends), and noise and bias on the measurement do not enter."""
    scenario = load_scenario(overrides=('timo_plant.duration=0.3',
                                        'timo_plant.noise_tip_slope=0.01',
                                        'timo_plant.bias_hub_angle=0.01', *options))
    record = run_compiled(scenario)
    bag = write_run_bag(tmp_path / 'arm', record)
    recording = cal.load_recording(bag, scenario)
    assert recording.input_topic == 'applied_command' and recording.held == held
    values = cal.scenario_values(scenario)
    values.update({k: 0.0 for k in cal.BIAS_KEYS})
    exact = cal.Replay(scenario, recording.rows).predict(values, recording)
    assert np.array_equal(exact, record['measurement_true'][:recording.rows])
    assert recording.rows == record['t'].size       # an offline record has a(t_K) too


def test_held_or_sampled_inputs_are_told_apart() -> None:
    """input_hold (the one rule of calibration and shadow): a command is always held; an
    applied input equal to the command, saturated at its bound, a stale command held in real
    time (the previous applied value, or a late answer: an earlier command applied a period
    after), or the zero fallback is held; a lag's output (a_k ≠ c_k, ≠ a_{k−1}, no earlier
    command) is sampled; applied inputs without commands are held as the plant announced,
    else sampled."""
    command = np.array([[3.0, 0.5, 2.0], [4.0, 0.6, 2.5], [5.0, 0.7, 3.0], [1.0, 0.8, 3.5],
                        [1.5, 0.9, 4.0]])
    held = command.copy()
    held[:, 0] = np.clip(command[:, 0], -4.5, 4.5)       # saturated at 4.5
    held[2, 1] = held[1, 1]                               # a stale command held
    held[3, 1] = command[2, 1]                            # the late answer, a period after
    held[4, 1] = 0.0                                      # the fallback
    lagged = command[:, 2] * (1.0 - np.exp(-np.arange(1, 6) / 2.0))
    applied = np.column_stack([held[:, 0], held[:, 1], lagged])
    assert list(input_hold.held_inputs(applied, command)) == [True, True, False]
    rule = input_hold.input_hold
    assert rule('applied_command', applied, command).held == (True, True, False)
    assert rule('command').held == (True, True, True)
    assert rule('applied_command', applied).held == (False, False, False)
    assert 'sampled' in rule('applied_command', applied).reasons[0]
    assert rule('applied_command', applied, None, (True, False, True)).held == (
        True, False, True)
    # a later command is no explanation: a_k = c_{k+1} is a lead, not a hold
    early = command.copy()
    early[1, 1] = command[3, 1]
    assert list(input_hold.held_inputs(early, command)) == [True, False, True]
    with pytest.raises(ValueError, match='source'):
        rule('cmd')


def test_modes_match_the_euler_bernoulli_cantilever() -> None:
    """calibration.modes (the natural frequencies of calibration.json) of a clamped hub with
    no payload, a stiff shear and a small rotary inertia (Timoshenko corrections ~1e-5): the
    first mode converges to the Euler–Bernoulli cantilever's (1.8751040687)² √(EI/(ρ l⁴))/2π
    at second order (N = 20 → 40: error down ≥ 3×), within 0.1 % at N = 40."""
    expected = 1.8751040687 ** 2 / (2.0 * math.pi)
    errors = []
    for segments in (20, 40):
        p = PlantParameters(mass_per_length=1.0, tip_mass=0.0, bending_stiffness=1.0,
                            rotary_inertia=1e-6, tip_inertia=0.0, shear_stiffness=1e5,
                            segments=segments, time_step=1e-9, hub_clamped=True)
        errors.append(abs(cal.modes(p)[0] / expected - 1.0))
    assert errors[1] < 1e-3 and errors[0] > 3.0 * errors[1], errors


# --- the truth test ------------------------------------------------------------------------

def _truth_checks(document: dict, truth: dict, noise: dict, accuracy: float) -> None:
    """The issue's criteria.  With noise: every CI covers the truth, every "well" parameter
    within ``accuracy``, holdout RMSE ≤ 1.2 σ; without (``noise`` empty, the intervals shrink
    to round-off): every parameter within ``accuracy``.  Both: the first three natural
    frequencies within 1 %."""
    for key in cal.PHYSICAL_KEYS:
        entry = document['parameters'][f'timo_plant.{key}']
        error = abs(entry['estimate'] / truth[key] - 1.0)
        if noise:
            low, high = entry['ci95']
            assert low <= truth[key] <= high, (key, entry, truth[key])
            assert entry['constrained'] == 'weak' or error <= accuracy, (key, entry)
        else:
            assert error <= accuracy, (key, entry)
    fitted = np.array(document['natural_frequencies']['fitted'][:3])
    true_modes = cal.modes(load_scenario(overrides=tuple(
        f'timo_plant.{k}={truth[k]!r}' for k in cal.PHYSICAL_KEYS)).plant)[:3]
    assert np.all(np.abs(fitted / true_modes - 1.0) <= 0.01), (fitted, true_modes)
    if noise:
        after = document['holdout_rmse']['after']
        for channel in layout.MEASUREMENT_FIELDS:
            assert after[channel] <= 1.2 * noise[channel], (channel, after[channel])


def test_truth_without_noise_is_found_to_0_1_percent(tmp_path: Path, capsys) -> None:
    """The truth arm without sensor noise, bias or quantisation (lags kept) and with its
    disturbance 1.3× the paper's, 1 s written offline: from the paper's values (up to 26 %
    off, disturbance_scale 1.0) the continuation finds the seven and the disturbance scale
    within 0.1 % (measured: ~1e-14), and the first three modes within 1 %; calibrated.yaml
    reads back (the nodes' rules) as the paper's scenario with the fitted values."""
    quiet = [f'timo_plant.{k}=0.0' for k in _arm_values() if k.startswith(
        ('noise_', 'bias_', 'quantisation_')) and k != 'noise_seed']
    bag = write_run_bag(tmp_path / 'clean', run_compiled(_arm(
        'timo_plant.duration=1.0', 'timo_plant.disturbance_scale=1.3', *quiet)))
    out = tmp_path / 'out'
    code, err = _cli(capsys, str(bag), '--out', str(out), '--quiet', '--no-plots',
                     '--params', ','.join(cal.PHYSICAL_KEYS + (cal.SCALE_KEY,)))
    assert code == 0, err
    document = json.loads((out / 'calibration.json').read_text())
    truth = _arm_values()
    _truth_checks(document, truth, {}, 1e-3)
    scale = document['parameters']['timo_plant.disturbance_scale']
    assert scale['prior'] == 1.0 and scale['estimate'] == pytest.approx(1.3, rel=1e-3)
    calibrated = load_scenario(out / 'calibrated.yaml')
    for key in cal.PHYSICAL_KEYS:
        assert getattr(calibrated.plant, key) == document['parameters'][
            f'timo_plant.{key}']['estimate']
    assert calibrated.disturbance_scale == scale['estimate']


def test_truth_arm_recorded_over_ros(tmp_path: Path, capsys) -> None:
    """End to end, the issue's truth test: the truth arm recorded over ROS
    (`timo twin --record`, composed, lock-step, 2 s), calibrated with `timo calibrate` from the
    paper's values (seven parameters and ten biases), a holdout run of the same arm
    (another noise seed, θd = 0.9 rad: another manoeuvre) written offline.  Every parameter's
    95 % CI covers the truth, every "well" one is within 2 %, the first three modes within
    1 %, holdout RMSE ≤ 1.2 × the arm's noise σ on every channel; calibration.json has the
    issue's schema keyed by MEASUREMENT_FIELDS; report.md and its figures are there; and
    `timo twin` runs calibrated.yaml as is."""
    from graph_support import graph_env, next_domain_id

    env = graph_env(next_domain_id())
    bag = tmp_path / 'arm'
    recorded = _timo('twin', '--scenario', str(TRUTH_ARM), '--set', 'timo_plant.duration=2.0',
                     '--record', str(bag), '--quiet', '--log-dir', str(tmp_path / 'logs'),
                     env=env, timeout=240.0)
    assert recorded.returncode == 0, recorded.stdout + recorded.stderr
    holdout = write_run_bag(tmp_path / 'holdout', run_compiled(_arm(
        'timo_plant.duration=2.0', 'timo_plant.noise_seed=2',
        'timo_controller.theta_desired=0.9')))
    out = tmp_path / 'calibration'
    code, err = _cli(capsys, str(bag), '--holdout', str(holdout), '--out', str(out),
                     '--params', ','.join(TRUTH_KEYS))
    assert code == 0, err
    assert 'first window' in err and 'reweighted' in err          # progress, stage by stage
    document = json.loads((out / 'calibration.json').read_text())
    truth = _arm_values()
    noise = {c: truth[f'noise_{c}'] for c in layout.MEASUREMENT_FIELDS}
    _truth_checks(document, truth, noise, 0.02)
    # the schema the shadow twin reads
    assert set(document) >= {'parameters', 'rmse', 'holdout_rmse', 'noise_sigma',
                             'natural_frequencies'}
    assert list(document['parameters']) == [f'timo_plant.{k}' for k in TRUTH_KEYS]
    for entry in document['parameters'].values():
        assert set(entry) >= {'estimate', 'ci95', 'prior', 'constrained'}
        assert entry['constrained'] in ('well', 'weak') and len(entry['ci95']) == 2
    assert document['parameters']['timo_plant.tip_mass']['prior'] == 2.0
    for name in ('rmse', 'noise_sigma'):
        assert list(document[name]) == list(layout.MEASUREMENT_FIELDS)
    assert set(document['holdout_rmse']) == {'before', 'after'}
    assert set(document['natural_frequencies']) >= {'prior', 'fitted'}
    for channel in layout.MEASUREMENT_FIELDS:     # the estimated σ is the arm's noise
        sigma = document['noise_sigma'][channel]
        assert noise[channel] * 0.9 <= sigma <= noise[channel] * 1.2, (channel, sigma)
    for key, value in (('bias_hub_angle', 2e-3), ('bias_tip_deflection', 5e-4)):
        low, high = document['parameters'][f'timo_plant.{key}']['ci95']
        assert low <= value <= high
    report = (out / 'report.md').read_text()
    assert 'Correlation matrix' in report
    for figure in ('measured_vs_predicted', 'residuals', 'residual_autocorrelation',
                   'holdout_measured_vs_predicted', 'correlation'):
        assert (out / f'{figure}.png').stat().st_size > 10_000 and f'{figure}.png' in report
    again = _timo('twin', '--scenario', str(out / 'calibrated.yaml'), '--set',
                  'timo_plant.duration=0.05', '--quiet', '--json', '--log-dir',
                  str(tmp_path / 'logs2'), env=env, timeout=120.0)
    assert again.returncode == 0, again.stdout + again.stderr
    assert json.loads(again.stdout)['completed']


def test_the_same_recording_gives_the_same_numbers() -> None:
    """Calibrating the same recording twice gives the same estimates, intervals, noise σ and
    frequencies bit for bit (seeded starts, one BLAS thread; only the timings differ)."""
    record = run_compiled(_arm('timo_plant.duration=0.25'))
    inputs = np.column_stack([record['u_applied'], record['gamma1_applied'],
                              record['gamma2_applied']])
    recording = cal.Recording('arm', record['measurement'], inputs, (False, False, False),
                              'applied_command', 0.0005)
    first, second = (cal.calibrate([recording], load_scenario()) for _ in range(2))
    for key in cal.PHYSICAL_KEYS:
        a, b = first.parameters[key], second.parameters[key]
        assert (a.estimate, a.ci95, a.constrained) == (b.estimate, b.ci95, b.constrained)
    assert np.array_equal(first.noise_sigma, second.noise_sigma)
    assert np.array_equal(first.frequencies, second.frequencies)
    assert np.array_equal(first.correlation, second.correlation)


# --- more keys, weak parameters --------------------------------------------------------------

def test_sensor_delay_is_estimated_first(tmp_path: Path) -> None:
    """A sensor that delays boundary_state by 3 periods (plus noise σ 1e-5 on every channel):
    with sensor_delay among the keys, the delay found on the first window (from a prior of 0)
    is 3, its neighbours refitted on the whole run fit worse (its interval [3, 3]), it is
    written into the calibrated scenario, and the physical parameters come out within 0.1 %
    (measured 6e-7)."""
    noise = [f'timo_plant.noise_{c}=1.0e-5' for c in layout.MEASUREMENT_FIELDS]
    scenario = _arm('timo_plant.duration=1.0', 'timo_plant.sensor_delay=3', *noise, *(
        f'timo_plant.{k}=0.0' for k in _arm_values() if k.startswith(('bias_',
                                                                        'quantisation_'))))
    recording = cal.load_recording(write_run_bag(tmp_path / 'delayed', run_compiled(scenario)),
                                   scenario)
    result = cal.calibrate([recording], load_scenario(), cal.PHYSICAL_KEYS + (cal.DELAY_KEY,))
    delay = result.parameters[cal.DELAY_KEY]
    assert (delay.estimate, delay.ci95, delay.constrained) == (3.0, (3.0, 3.0), 'well')
    assert result.calibrated.realism.sensor.delay == 3
    truth = _arm_values()
    for key in cal.PHYSICAL_KEYS:
        assert result.parameters[key].estimate == pytest.approx(truth[key], rel=1e-3)


def test_shear_and_rotary_inertia_are_weak_for_a_slender_link() -> None:
    """A slender link (r = √(Iρ/ρ) = 1 cm: l/h = 29 for a rectangular section, beyond the
    l/h ≈ 19 where the evidence for Euler–Bernoulli and Timoshenko switches) driven gently
    (smooth torque and force pulses from rest, no disturbance): shear and rotary inertia
    barely change its low modes, so shear_stiffness and rotary_inertia come out "weak", with
    that reason; rotary inertia is not bounded by the data (its profile-likelihood interval
    reaches the bound), while the bending stiffness, tip and hub inertias stay "well" and
    within 2 %."""
    r = 0.01
    base = (f'timo_plant.rotary_inertia={0.1 * r * r!r}',
            f'timo_plant.shear_stiffness={10.0 * 0.32 / (r * r)!r}', 'timo_plant.segments=6',
            'timo_plant.time_step=2.5e-05', 'timo_plant.control_period=0.001',
            'timo_controller.control_period=0.001', 'timo_plant.initial_shape=rest',
            'timo_plant.duration=1.5', 'timo_plant.disturbance=zero')
    prior = load_scenario(overrides=base)
    truth = {'mass_per_length': 0.09, 'tip_mass': 1.8, 'bending_stiffness': 11.0,
             'rotary_inertia': 1.2e-5, 'tip_inertia': 0.11, 'hub_inertia': 0.9,
             'shear_stiffness': 2.56e4}
    arm = cal.with_values(prior, truth)
    t = np.arange(prior.periods + 1) * prior.control_period

    def pulse(start: float, width: float) -> np.ndarray:
        x = np.clip((t - start) / width, 0.0, 1.0)
        return 0.5 * (1.0 - np.cos(2.0 * np.pi * x))
    inputs = np.column_stack([2.0 * pulse(0.1, 0.6) - 1.5 * pulse(0.8, 0.5),
                              3.0 * pulse(0.0, 0.7) - 2.0 * pulse(0.8, 0.6),
                              0.5 * pulse(0.2, 0.7)])
    sampled = (False, False, False)
    exact = replay_inputs(arm.plant, arm.initial_state(), np.zeros(((t.size - 1) * 40 + 1, 3)),
                          inputs, sampled, 40)
    sigma = np.array([1e-4, 1e-3, 1e-4, 1e-3, 1e-4, 1e-2, 1e-4, 1e-3, 1e-4, 1e-2])
    measured = exact + sigma * np.random.default_rng(3).standard_normal(exact.shape)
    recording = cal.Recording('slender', measured, inputs, sampled, 'applied_command', 0.001)
    result = cal.calibrate([recording], prior)
    assert cal.slenderness(arm.plant)[1] > 19.0
    for key in ('shear_stiffness', 'rotary_inertia'):
        p = result.parameters[key]
        assert p.constrained == 'weak' and 'slender link' in p.why, (key, p)
    assert result.parameters['rotary_inertia'].profile_open
    for key in ('bending_stiffness', 'tip_inertia', 'hub_inertia'):
        p = result.parameters[key]
        assert p.constrained == 'well' and abs(p.estimate / truth[key] - 1) < 0.02, (key, p)


@pytest.mark.parametrize('guess', [0.5, 2.0], ids=['jacobian-too-narrow', 'jacobian-too-wide'])
def test_profile_interval_of_a_linear_model_is_exact(guess: float) -> None:
    """For a model linear in its parameters the cost is exactly quadratic and the
    profile-likelihood interval is, analytically, x_i ± q·sd_i: the search finds it to 1e-9
    on both sides whether the covariance it starts from is too small or too large (the
    interval's ends are the crossing of √Δχ², not the middle of the last bracket, which was up
    to half the interval short)."""
    from types import SimpleNamespace

    rng = np.random.default_rng(5)
    a = rng.normal(size=(300, 3))
    a[:, 1] += 0.8 * a[:, 0]                                  # correlated parameters
    b = a @ np.array([0.3, -0.2, 0.1]) + rng.normal(size=300)

    class Linear:
        @staticmethod
        def bounds():
            return np.full(3, -10.0), np.full(3, 10.0)

        @staticmethod
        def fit_fixed(x0, index, value, max_nfev):
            keep = np.arange(3) != index
            x = np.empty(3)
            x[index] = value
            x[keep] = np.linalg.lstsq(a[:, keep], b - a[:, index] * value, rcond=None)[0]
            r = a @ x - b
            return SimpleNamespace(x=x, cost=0.5 * float(r @ r))

    x = np.linalg.lstsq(a, b, rcond=None)[0]
    r = a @ x - b
    cost = 0.5 * float(r @ r)
    s2 = 2.0 * cost / (300 - 3)
    cov = s2 * np.linalg.inv(a.T @ a)
    for i in range(3):
        half = 1.96 * math.sqrt(cov[i, i])
        low, high, opened = cal._profile_interval(Linear(), x, guess * cov, i, 1.96, cost, s2)
        assert not opened
        assert low == pytest.approx(x[i] - half, abs=1e-9 * half)
        assert high == pytest.approx(x[i] + half, abs=1e-9 * half)


# --- bad input -------------------------------------------------------------------------------

@pytest.fixture(scope='module')
def small_bag(tmp_path_factory) -> Path:
    """A 0.02 s closed-loop bag of the paper's scenario."""
    return write_run_bag(tmp_path_factory.mktemp('small') / 'bag',
                         run_compiled(load_scenario(overrides=('timo_plant.duration=0.02',))))


def test_bad_keys_and_outputs_are_refused_before_anything_runs(tmp_path: Path, small_bag,
                                                               capsys) -> None:
    """An unknown or repeated key, a scenario value a fitted key cannot start from, and an
    --out holding an earlier calibration are refused with one line naming the parameter or
    option and what is allowed (exit 2); the earlier calibration is left as it was."""
    out = str(tmp_path / 'out')
    code, err = _cli(capsys, str(small_bag), '--out', out, '--params', 'tip_mas')
    assert code == 2 and "'tip_mas' cannot be calibrated" in err and "'tip_mass'" in err
    assert 'bias_<channel>' in err and 'sensor_delay' in err
    code, err = _cli(capsys, str(small_bag), '--out', out, '--params', 'tip_mass,tip_mass')
    assert code == 2 and "'tip_mass' is given twice" in err
    code, err = _cli(capsys, str(small_bag), '--out', out, '--params', 'tip_mass',
                         '--set', 'timo_plant.tip_mass=0.0')
    assert code == 2 and 'timo_plant.tip_mass = 0.0' in err and '> 0' in err
    earlier = tmp_path / 'earlier'
    earlier.mkdir()
    (earlier / 'calibration.json').write_text('{"kept": true}')
    code, err = _cli(capsys, str(small_bag), '--out', str(earlier))
    assert code == 2 and 'earlier calibration' in err and '--overwrite' in err
    assert (earlier / 'calibration.json').read_text() == '{"kept": true}'
    assert not (tmp_path / 'out').exists()


def test_bags_that_cannot_be_calibrated_are_refused(tmp_path: Path, small_bag,
                                                    capsys) -> None:
    """A bag without inputs, a bag on another control period than the scenario's, a bag
    whose plant changed (events) and a missing bag: one line each naming the bag and why
    (exit 2; a bag that is not there or not whole: exit 1, as every bag reader)."""
    record = run_compiled(load_scenario(overrides=('timo_plant.duration=0.02',)))
    no_inputs = write_run_bag(tmp_path / 'plant_only', record, controller=False)
    out = str(tmp_path / 'out')
    code, err = _cli(capsys, str(no_inputs), '--out', out)
    assert code == 2 and 'neither applied_command nor command' in err
    code, err = _cli(capsys, str(small_bag), '--out', out, '--set',
                         'timo_plant.control_period=0.001', '--set',
                         'timo_controller.control_period=0.001')
    assert code == 2 and "control_period = 0.001 s" in err and 'not on the grid' in err
    events = write_run_bag(tmp_path / 'events', run_compiled(load_scenario(overrides=(
        'timo_plant.duration=0.02', 'timo_plant.events=t=0.01 tip_mass=3.0'))))
    code, err = _cli(capsys, str(events), '--out', out)
    assert code == 2 and 'events at t = 0.01 s' in err
    code, err = _cli(capsys, str(tmp_path / 'nowhere'), '--out', out)
    assert code == 1 and 'nowhere' in err
    assert not (tmp_path / 'out').exists()
