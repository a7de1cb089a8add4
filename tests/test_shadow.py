"""The shadow twin's core (timo_sim_node.core.shadow) and ``timo shadow`` (no ROS graph).

Oracles, independent of the code under test where they can be:

- the arm itself: an arm without sensor noise is the same model, so an exact shadow's
  innovations are exactly zero, every row (the prediction reproduces the arm's bits);
- the filter's error dynamics: on a healthy noisy arm the innovations' variance and lag-one
  correlation per channel, and the mean of νᵀS⁻¹ν, must be those of the filter's error
  driven by the sensor noise alone (a Lyapunov equation, independent of the Riccati
  solution), with tolerances from the sample size;
- the Riccati equation: P must satisfy it, and the corrected error map (I − LC)A must be
  stable;
- the physics of the free hub: started from a wrong state, the uncorrected prediction's hub
  error grows without bound (the rigid mode integrates it) while the corrected one falls to
  the noise;
- a second implementation: the numpy reference beside the compiled rows; the message stream
  (what the node runs) beside the whole-recording run.

Arms are short (1-3 s of the compiled loop, one seed each); the 60 s runs of ten seeds are in
bench/shadow.py.
"""
from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import numpy as np
import pytest
import yaml

from timo_cli.cli import main as timo
from timo_msgs_py import layout
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import CONFIG_DIR, load_scenario
from timo_sim_node.core import shadow

ARM = CONFIG_DIR / 'shadow_arm.yaml'
EVENT_T = 1.0
PAYLOAD = f't={EVENT_T} tip_mass=3.0'


def arm(duration: float, seed: int = 1, *extra: str) -> object:
    """The example arm (config/shadow_arm.yaml) for ``duration`` s with noise seed ``seed``."""
    return load_scenario(ARM, (f'timo_plant.duration={duration!r}',
                               f'timo_plant.noise_seed={seed}', *extra))


def recording(scenario) -> tuple[np.ndarray, np.ndarray, np.ndarray, dict]:
    """(stamps ns, measurement, applied inputs, record) of a compiled run of ``scenario``."""
    record = run_compiled(scenario)
    stamps = np.rint(record['t'] * 1e9).astype(np.int64)
    inputs = np.column_stack([record['u_applied'], record['gamma1_applied'],
                              record['gamma2_applied']])
    return stamps, record['measurement'], inputs, record


@pytest.fixture(scope='module')
def model() -> shadow.ShadowModel:
    """The shadow of the example arm with the arm's own parameters (events excluded), testing
    from 0.5 s on (the default 4 s waits out the start-up transient of a calibrated model:
    with the exact one there is nothing to wait for, and the runs here are short)."""
    s = arm(1.0)
    return shadow.build_model(s.plant, s.run, s.realism.sensor,
                              shadow.ShadowSettings(settle_time=0.5))


def test_riccati_solution_and_a_stable_corrected_error(model) -> None:
    """P = A (P − P Cᵀ S⁻¹ C P) Aᵀ + Q: residual below 1e-5 of √(P_ii P_jj) (the equation is
    ill-conditioned, its slowest error mode decays by 5e-5 a period; SciPy's solver reaches
    ~6e-7 here), and the innovation covariance that P implies to 1e-10; S positive definite;
    |eig((I − LC)A)| < 1; the band √S_ii at least the sensor's σ_i."""
    a, c, q, p = (model.transition, model.observation, model.process_covariance,
                  model.prior_covariance)
    s = model.innovation_covariance
    right = a @ (p - p @ c.T @ np.linalg.solve(s, c @ p)) @ a.T + q
    scale = np.sqrt(np.outer(np.diag(p), np.diag(p)))
    assert np.max(np.abs(right - p) / scale) < 1e-5
    implied = c @ right @ c.T + model.measurement_covariance
    assert np.max(np.abs(implied - s) / np.sqrt(np.outer(np.diag(s), np.diag(s)))) < 1e-10
    assert np.all(np.linalg.eigvalsh(s) > 0)
    assert model.error_radius < 1.0
    assert np.all(model.innovation_std >= model.noise_sigma)


def test_a_noise_free_arm_is_reproduced_bit_for_bit(model) -> None:
    """An arm without sensor noise (bias and actuator lag kept) is the shadow's own model:
    started at its t = 0, the prediction equals every measurement exactly (ν ≡ 0), with the
    applied inputs held first order (the lag's value at both step ends) and, for an arm
    without actuator lag, with the commands held zero order."""
    quiet = [f'timo_plant.noise_{name}=0.0' for name in layout.MEASUREMENT_FIELDS]
    quiet.append('timo_plant.quantisation_hub_angle=0.0')
    exact = dataclasses.replace(model, bias=np.array(arm(1.0).realism.sensor.bias))
    stamps, y, applied, record = recording(arm(1.0, 1, *quiet))
    run = shadow.run_shadow(exact, stamps, y, applied, 'applied_command')
    assert run.first_order and run.segments == [(0, stamps.size - 1)]
    assert np.array_equal(run.outputs.residual, np.zeros_like(y))
    no_lag = [*quiet] + [f'timo_plant.{n}_time_constant=0.0' for n in layout.COMMAND_FIELDS]
    stamps, y, _, record = recording(arm(1.0, 1, *no_lag))
    commands = np.column_stack([record['u'], record['gamma1'], record['gamma2']])
    run = shadow.run_shadow(exact, stamps, y, commands, 'command')
    assert not run.first_order
    assert np.array_equal(run.outputs.residual, np.zeros_like(y))


def test_innovations_of_a_healthy_arm_have_the_statistics_the_filter_predicts(model) -> None:
    """3 s of the noisy arm (6000 rows).  The filter's error e_{k+1} = A(I − LC) e_k − A L v_k
    driven by the sensor noise v alone (the arm has no process noise) has the covariance P̄ of
    a Lyapunov equation, the innovation C e + v the covariance C P̄ Cᵀ + R and the lag-one
    covariance C A(I − LC) P̄ Cᵀ − C A L R.  Per channel the observed variance of z is within
    8 % of that, the lag-one correlation within 0.06 and |mean z| < 0.1; mean νᵀS⁻¹ν within
    5 % of its prediction.  Where the band is the sensor's, var z ≈ 1; the filter is
    conservative elsewhere (the slope rates, widened by the distributed loads).  No alarm."""
    from scipy.linalg import solve_discrete_lyapunov

    a, c, gain, r = (model.transition, model.observation, model.gain,
                     model.measurement_covariance)
    error_map = a @ (np.eye(a.shape[0]) - gain @ c)
    p = solve_discrete_lyapunov(error_map, a @ gain @ r @ gain.T @ a.T)
    actual = c @ p @ c.T + r
    s = model.innovation_covariance
    variance = np.diag(actual) / np.diag(s)
    correlation = np.diag(c @ error_map @ p @ c.T - c @ a @ gain @ r) / np.diag(actual)
    stamps, y, applied, _ = recording(arm(3.0, 7))
    run = shadow.run_shadow(model, stamps, y, applied, 'applied_command')
    z = run.outputs.normalised[:-1]
    assert np.all(np.abs(z.var(axis=0) / variance - 1.0) < 0.08), (z.var(axis=0), variance)
    lag = np.array([np.corrcoef(z[1:, i], z[:-1, i])[0, 1] for i in range(z.shape[1])])
    assert np.all(np.abs(lag - correlation) < 0.06), (lag, correlation)
    assert np.all(np.abs(z.mean(axis=0)) < 0.1), z.mean(axis=0)
    nis = np.trace(np.linalg.solve(s, actual))
    assert abs(run.outputs.nis[:-1].mean() / nis - 1.0) < 0.05
    assert np.all(variance <= 1.0 + 1e-9)                 # never narrower than claimed
    assert run.alarms == [] and run.first_alarm_t is None


def test_open_loop_prediction_drifts_and_the_correction_bounds_it(model) -> None:
    """Started 0.5 s into a run from the link at rest (θ, θ̇ measured; the link is moving),
    the uncorrected model (L = 0) keeps the angular momentum it got wrong, so its hub-angle
    error grows: larger over the last 0.5 s than over the first 0.5 s, beyond 10 σ; corrected,
    the hub-angle residual ends within its band (RMS < 1.5 √S) on every channel."""
    stamps, y, applied, _ = recording(arm(3.0, 3))
    start = 1000                                            # t = 0.5 s
    args = (stamps[start:], y[start:], applied[start:], 'applied_command')
    open_loop = shadow.run_shadow(dataclasses.replace(model, gain=np.zeros_like(model.gain)),
                                  *args)
    corrected = shadow.run_shadow(model, *args)
    theta = open_loop.outputs.residual[:-1, layout.HUB_ANGLE]
    first, last = np.abs(theta[:1000]).mean(), np.abs(theta[-1000:]).mean()
    assert last > 2.0 * first and last > 10 * model.noise_sigma[layout.HUB_ANGLE], (first, last)
    tail = corrected.outputs.residual[-1001:-1]
    rms = np.sqrt((tail ** 2).mean(axis=0))
    assert np.all(rms < 1.5 * model.innovation_std), rms / model.innovation_std


def test_a_payload_step_is_flagged_within_half_a_second(model) -> None:
    """tip_mass 2 → 3 kg at t = 1 s: no alarm before, the first one within 0.5 s after,
    an ERROR among them, on a channel the payload moves (a tip or hub rate)."""
    stamps, y, applied, _ = recording(arm(1.6, 11, f'timo_plant.events={PAYLOAD}'))
    run = shadow.run_shadow(model, stamps, y, applied, 'applied_command')
    assert run.first_alarm_t is not None
    assert EVENT_T < run.first_alarm_t <= EVENT_T + 0.5, run.alarms[:3]
    assert any(a.level == 'ERROR' for a in run.alarms)
    assert run.alarms[0].channel.endswith('_rate')
    before = run.t < EVENT_T
    assert np.all(run.outputs.levels[before] == shadow.OK)


def test_compiled_rows_agree_with_the_numpy_reference(model) -> None:
    """The same 0.3 s across the payload step (the CUSUMs rising) through both backends:
    predictions to 1e-12 of each channel's largest value (sums taken in another order: the
    gain's product, the CUSUM's z²), CUSUMs within the bound those differences imply, the
    same levels and alarms.  The bound: the CUSUM's clamps are 1-Lipschitz, so its error is at
    most the sum over rows of |δ(z²)| ≤ 2|z| δν/√S + (δν/√S)² with δν the predictions'
    difference, plus the rounding of the sums (4 ulp of Σ z²).  (A fixed 1e-9 failed on this
    machine kind with the code of 2026-12-21 as it was: 1.29e-9 on CUSUMs of 240.)"""
    stamps, y, applied, _ = recording(arm(1.15, 11, f'timo_plant.events={PAYLOAD}'))
    rows = slice(1700, None)                               # 0.85 s to the end (a mid-run start)
    model = dataclasses.replace(model, settings=dataclasses.replace(model.settings,
                                                                    settle_time=0.05))
    args = (stamps[rows], y[rows], applied[rows], 'applied_command')
    compiled = shadow.run_shadow(model, *args)
    reference = shadow.run_shadow(model, *args, backend='numpy')
    both = compiled.outputs, reference.outputs
    scale = np.max(np.abs(both[1].predicted), axis=0)
    assert np.max(np.abs(both[0].predicted - both[1].predicted) / scale) < 1e-12
    delta = np.abs(both[0].predicted - both[1].predicted) / model.innovation_std
    z = np.abs(both[1].residual) / model.innovation_std
    bound = np.cumsum(2.0 * z * delta + delta ** 2 + 4 * np.finfo(float).eps * z ** 2, axis=0)
    assert np.all(np.abs(both[0].cusum - both[1].cusum) <= bound + 1e-12)
    assert np.max(bound) < 1e-4 * model.settings.error_threshold    # a bound that binds
    assert np.max(both[0].cusum) > model.settings.error_threshold     # the test did run
    assert np.array_equal(both[0].levels, both[1].levels)
    assert compiled.alarms == reference.alarms


def test_the_message_stream_gives_the_recording_run_bit_for_bit(model) -> None:
    """Messages as a graph delivers them (each input after the measurement it answers,
    commands as well as applied inputs, a re-sent measurement, an input ahead of its
    measurement) give every row of :func:`run_shadow` exactly, and the same alarms; a stream
    of commands only decides on 'command'."""
    from timo_sim_node.core import input_hold

    stamps, y, applied, record = recording(arm(1.3, 5, f'timo_plant.events={PAYLOAD}'))
    commands = np.column_stack([record['u'], record['gamma1'], record['gamma2']])
    # the arm lags every input: the bag's commands do not explain its applied inputs
    hold = input_hold.input_hold('applied_command', applied, commands)
    assert hold.none_held
    offline = shadow.run_shadow(model, stamps, y, applied, 'applied_command', hold=hold)
    stream = shadow.ShadowStream(model)
    rows = []
    for k, stamp in enumerate(stamps.tolist()):
        if k % 97 == 5:                                    # the input before the measurement
            stream.add_input('applied_command', stamp, applied[k])
            stream.add_measurement(stamp, y[k])
        else:
            stream.add_measurement(stamp, y[k])
            rows += stream.poll()
            stream.add_input('command', stamp, commands[k])
            stream.add_input('applied_command', stamp, applied[k])
        rows += stream.poll()
        if k % 200 == 3:
            stream.add_measurement(stamp, y[k])            # a re-send of a row already run
            rows += stream.poll()
    assert stream.source == 'applied_command' and stream.restarts == 0
    # the same hold, judged online from the first value a lag moved (t = Tc)
    assert tuple(stream.shadow.first_order_inputs) == offline.first_order_inputs
    assert stream.hold.held == offline.hold.held
    assert {t for t, _ in stream.hold_changes} == {int(stamps[1])}
    assert stream.dropped == len(range(3, stamps.size, 200))
    assert [r.stamp_ns for r in rows] == stamps.tolist()
    for name in ('predicted', 'residual', 'normalised', 'cusum', 'levels'):
        assert np.array_equal(np.array([getattr(r, name) for r in rows]),
                              getattr(offline.outputs, name)), name
    assert stream.alarms == offline.alarms and stream.alarms
    commanded = shadow.ShadowStream(model)
    for k in range(3):
        commanded.add_measurement(int(stamps[k]), y[k])
        commanded.add_input('command', int(stamps[k]), commands[k])
        commanded.poll()
    assert commanded.source == 'command' and commanded.rows_run == 3


def test_a_gap_restarts_the_stream_from_rest_with_a_settle_time(model) -> None:
    """A measurement lost for good: once GAP_ROWS later ones are there the stream restarts
    at the next row (from rest, the hub measured) and runs what it buffered, without test for
    settle_time; a measurement of t = 0 after later ones (the arm reset) restarts it."""
    stamps, y, applied, _ = recording(arm(0.3, 2))
    stream = shadow.ShadowStream(model)
    lost = 100
    rows = []
    for k, stamp in enumerate(stamps[:-1].tolist()):
        if k != lost:
            stream.add_measurement(stamp, y[k])
        stream.add_input('applied_command', stamp, applied[k])
        rows += stream.poll()
    assert stream.restarts == 1
    assert [r.stamp_ns for r in rows] == [s for k, s in enumerate(stamps[:-1].tolist())
                                          if k != lost]
    after = rows[lost:]
    assert all(np.all(r.cusum == 0.0) for r in after)      # settling, 0.1 s < 0.5 s
    rest = after[0].predicted                               # the link straight, the hub measured
    assert rest[layout.TIP_DEFLECTION] == 0.0 and rest[layout.TIP_ROTATION] == 0.0
    assert rest[layout.TIP_SLOPE] == model.bias[layout.TIP_SLOPE]
    assert rest[layout.HUB_ANGLE] == pytest.approx(y[lost + 1, layout.HUB_ANGLE], abs=1e-15)
    stream.add_measurement(0, y[0])
    stream.add_input('applied_command', 0, applied[0])
    assert [r.stamp_ns for r in stream.poll()] == [0] and stream.restarts == 2


def test_bad_settings_and_models_are_refused_with_the_parameter_named(tmp_path: Path) -> None:
    """Each refusal names the parameter (or the file) and what is allowed."""
    for changes, text in (({'warn_threshold': -1.0}, 'shadow_warn_threshold = -1.0'),
                          ({'error_threshold': 10.0}, 'must be >= shadow_warn_threshold'),
                          ({'variance_ratio': 1.0}, 'shadow_variance_ratio = 1.0'),
                          ({'input_hold': 'linear'}, "shadow_input_hold = 'linear'"),
                          ({'channels': 'tip_angle'}, "['tip_angle'] not known"),
                          ({'tip_force_noise': 0.0, 'hub_torque_noise': 0.0,
                            'tip_torque_noise': 0.0, 'distributed_force_noise': 0.0,
                            'distributed_moment_noise': 0.0}, 'at least one process noise')):
        with pytest.raises(ValueError, match=text.replace('[', r'\[').replace(']', r'\]')):
            shadow.ShadowSettings(**changes)
    s = load_scenario()                                  # the paper's: no sensor noise
    with pytest.raises(ValueError, match='noise_hub_angle = 0.0: the shadow twin needs'):
        shadow.build_model(s.plant, s.run, s.realism.sensor, shadow.ShadowSettings())
    delayed = load_scenario(ARM, ('timo_plant.sensor_delay=2',))
    with pytest.raises(ValueError, match='sensor_delay = 2 is not modelled'):
        shadow.build_model(delayed.plant, delayed.run, delayed.realism.sensor,
                           shadow.ShadowSettings())
    big = load_scenario(ARM, ('timo_plant.segments=100', 'timo_plant.time_step=0.0001',
                              'timo_plant.control_period=0.0001', 'timo_controller.'
                              'control_period=0.0001'))
    with pytest.raises(ValueError, match='segments = 100 is out of range for the shadow'):
        shadow.build_model(big.plant, big.run, big.realism.sensor, shadow.ShadowSettings())
    for content, text in (('{', 'not JSON'), ('{"rmse": {}}', 'has no "noise_sigma"'),
                          ('{"noise_sigma": {"hub_angle": 1e-5}}',
                           'noise_sigma.hub_angle_rate = None')):
        path = tmp_path / 'calibration.json'
        path.write_text(content)
        with pytest.raises(ValueError, match=f'{path}: {text}'):
            shadow.read_calibration_noise(path)
    with pytest.raises(ValueError, match='no such calibration file'):
        shadow.read_calibration_noise(tmp_path / 'missing.json')


# --- timo shadow: bag in, shadow.json and plots out ---------------------------------------

@pytest.fixture(scope='module')
def bags(tmp_path_factory) -> dict[str, Path]:
    """The example arm recorded as bags (the bags the graph would record): 1.6 s healthy and
    1.6 s with the payload step at 1 s; the shadow's model file (the arm's parameters without
    the event, testing from 0.5 s) and a calibration.json with the sensor's σ."""
    from timo_analysis.analysis import write_run_bag

    root = tmp_path_factory.mktemp('shadow')
    healthy = arm(1.6, 21)
    out = {'healthy': write_run_bag(root / 'healthy', run_compiled(healthy)),
           'payload': write_run_bag(root / 'payload', run_compiled(
               arm(1.6, 22, f'timo_plant.events={PAYLOAD}')))}
    out['model'] = root / 'model.yaml'
    document = healthy.to_yaml_dict()                    # testing from 0.5 s on (see model)
    document['/**/timo_plant']['ros__parameters']['shadow_settle_time'] = 0.5
    out['model'].write_text(yaml.safe_dump(document))
    sigma = shadow.noise_levels(healthy.realism.sensor)
    out['calibration'] = root / 'calibration.json'
    out['calibration'].write_text(json.dumps({
        'parameters': {}, 'noise_sigma': dict(zip(layout.MEASUREMENT_FIELDS,
                                                  sigma.tolist(), strict=True))}))
    return out


def test_timo_shadow_flags_the_payload_and_writes_json_and_plots(bags, tmp_path, capsys) -> None:
    """The payload bag: exit 0, shadow.json with the issue's keys (first_alarm_t within 0.5 s
    of the event, alarms with t, level, channel; residual_rms per channel), the PNG;
    with --fail-on-alarm exit 3; the healthy bag: no alarm, residual RMS within 1.5 bands."""
    out = tmp_path / 'payload'
    assert timo(['shadow', str(bags['payload']), '--scenario', str(bags['model']), '--out',
                 str(out)]) == 0
    printed = capsys.readouterr().out
    assert 'first alarm at t = 1.0' in printed
    summary = json.loads((out / 'shadow.json').read_text())
    assert EVENT_T < summary['first_alarm_t'] <= EVENT_T + 0.5
    assert summary['alarms'][0]['t'] == summary['first_alarm_t']
    assert {tuple(sorted(a)) for a in summary['alarms']} == {('channel', 'level', 't')}
    assert {a['level'] for a in summary['alarms']} <= {'WARN', 'ERROR'}
    assert set(summary['residual_rms']) == set(layout.MEASUREMENT_FIELDS)
    assert summary['input_source'] == 'applied_command' and summary['rows_run'] == 3201
    assert (out / 'residuals.png').read_bytes()[:8] == b'\x89PNG\r\n\x1a\n'
    assert timo(['shadow', str(bags['payload']), '--scenario', str(bags['model']), '--out',
                 str(tmp_path / 'again'), '--no-plots', '--fail-on-alarm']) == 3
    healthy = tmp_path / 'healthy'
    assert timo(['shadow', str(bags['healthy']), '--scenario', str(bags['model']), '--out',
                 str(healthy), '--no-plots', '--fail-on-alarm']) == 0
    summary = json.loads((healthy / 'shadow.json').read_text())
    assert summary['first_alarm_t'] is None and summary['alarms'] == []
    ratio = [summary['residual_rms'][n] / summary['innovation_std'][n]
             for n in layout.MEASUREMENT_FIELDS]
    assert max(ratio) < 1.5, ratio


def test_calibration_noise_replaces_the_sensor_keys(bags, tmp_path) -> None:
    """calibration.json's noise_sigma is what sets R: the sensor's own σ in it gives the
    residuals of the sensor keys bit for bit; the same σ doubled widens every band (√S
    grows) and the payload is still flagged."""
    from timo_analysis.shadow import shadow_bag

    plain = shadow_bag(bags['payload'], bags['model'], tmp_path / 'a', plots=False)
    calibrated = shadow_bag(bags['payload'], bags['model'], tmp_path / 'b',
                            calibration=bags['calibration'], plots=False)
    assert np.array_equal(plain.run.outputs.residual, calibrated.run.outputs.residual)
    doubled = json.loads(bags['calibration'].read_text())
    doubled['noise_sigma'] = {k: 2 * v for k, v in doubled['noise_sigma'].items()}
    path = tmp_path / 'doubled.json'
    path.write_text(json.dumps(doubled))
    wide = shadow_bag(bags['payload'], bags['model'], tmp_path / 'c', calibration=path,
                      plots=False)
    assert np.all(wide.run.model.innovation_std > plain.run.model.innovation_std)
    assert wide.summary['first_alarm_t'] is not None


def test_timo_shadow_refuses_bad_input_with_one_line(bags, tmp_path, capsys) -> None:
    """A scenario without sensor noise or with a bad shadow key: exit 2; a broken
    calibration.json: exit 2; a bag of an open loop (no inputs recorded): exit 1; each one
    line naming what is wrong."""
    from timo_analysis.analysis import write_run_bag

    cases = [
        (['--scenario', str(CONFIG_DIR / 'paper_scenario.yaml')], 2, 'noise_hub_angle = 0.0'),
        (['--scenario', str(bags['model']), '--set', 'timo_plant.shadow_settle_time=-1.0'],
         2, 'shadow_settle_time'),
        (['--scenario', str(bags['model']), '--calibration', str(tmp_path / 'none.json')],
         2, 'no such calibration file'),
    ]
    for extra, code, text in cases:
        assert timo(['shadow', str(bags['healthy']), '--out', str(tmp_path / 'x'), *extra]
                    ) == code
        err = capsys.readouterr().err
        assert text in err and err.startswith('timo shadow: ') and err.count('\n') == 1, err
    open_loop = run_compiled(arm(0.2), open_loop=True)
    bag = write_run_bag(tmp_path / 'open', {**open_loop, 'u_applied': open_loop['u'],
                                            'gamma1_applied': open_loop['gamma1'],
                                            'gamma2_applied': open_loop['gamma2']})
    assert timo(['shadow', str(bag), '--scenario', str(bags['model']), '--out',
                 str(tmp_path / 'y')]) == 1
    assert 'no command messages' in capsys.readouterr().err


def test_no_test_within_settle_time_of_a_start(model) -> None:
    """The CUSUMs stay 0 for the first settle_time of a run (1000 rows of 0.5 s), then run."""
    stamps, y, applied, _ = recording(arm(0.7, 4))
    run = shadow.run_shadow(model, stamps, y, applied, 'applied_command')
    assert model.settle_rows == math.ceil(0.5 / 5e-4 - 1e-9) == 1000
    assert np.all(run.outputs.cusum[:1000] == 0.0) and not run.tested[:1000].any()
    assert np.any(run.outputs.cusum[1000:-1] > 0.0) and run.tested[1000:].all()


@pytest.mark.parametrize('case, lag', [('commands only', False), ('applied, lagged', True),
                                       ('applied, saturated', False)])
def test_timo_shadow_and_the_node_hold_the_inputs_alike(tmp_path, case, lag) -> None:
    """The hold of ``timo shadow`` (the whole bag: timo_sim_node.core.input_hold) and of the
    message stream the node runs (judged as the messages come) agree, per input, on the same
    bag: an arm recorded with commands only (zero order), an arm whose actuators lag every
    input (applied_command and command: first order), an arm that saturates its inputs
    without lag (both topics: zero order, the saturated values explained)."""
    from timo_analysis.analysis import load_bag, write_run_bag
    from timo_analysis.shadow import shadow_bag

    extra = ['timo_plant.tip_force_limit=2.0', 'timo_plant.hub_torque_limit=1.0'] \
        if case == 'applied, saturated' else []
    if not lag:
        extra += [f'timo_plant.{n}_time_constant=0.0' for n in layout.COMMAND_FIELDS]
    scenario = arm(0.3, 3, *extra)
    record = run_compiled(scenario)
    names = ['boundary_state', 'command', 'clock']
    if case != 'commands only':
        names.append('applied_command')
    bag = write_run_bag(tmp_path / 'bag', record, topics=names)
    settings = ['timo_plant.duration=0.3', 'timo_plant.noise_seed=3', *extra]
    report = shadow_bag(bag, ARM, tmp_path / 'out', overrides=settings, plots=False)
    offline = report.summary
    expected = 'first_order' if lag else 'zero_order'
    assert offline['input_hold'] == expected, offline['input_hold_reasons']
    assert set(offline['input_hold_per_input'].values()) == {expected}
    stream = shadow.ShadowStream(report.run.model)
    run = load_bag(bag)
    arrays = run.arrays()
    y = arrays['measurement']
    stamps = run['boundary_state'].stamp_ns.tolist()
    for k, stamp in enumerate(stamps):
        stream.add_measurement(stamp, y[k])
        stream.poll()
        stream.add_input('command', stamp, [arrays[n][k] for n in ('u', 'gamma1', 'gamma2')])
        if case != 'commands only' and k < len(stamps) - 1:
            stream.add_input('applied_command', stamp, [arrays[f'{n}_applied'][k] for n in (
                'u', 'gamma1', 'gamma2')])
        stream.poll()
    assert stream.source == offline['input_source']
    assert shadow.hold_per_input(stream.shadow.first_order_inputs) == \
        offline['input_hold_per_input']
    assert stream.rows_run >= len(stamps) - 2
