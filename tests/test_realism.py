"""Realism options (timo_sim_node.core.realism) in the plant core and the offline loops.

Oracles, independent of the code under test where they can be:

- today's loop, written out here (``Plant.measurement`` → ``laws.update`` → ``Plant.advance``):
  with every option off, or given as zero, both offline loops give its arrays bit for bit;
- the bounds themselves, the commanded input where it is inside them, and a bare plant fed
  the applied inputs (it must reproduce the run);
- the analytic first-order step response c (1 − e^{−t/τ});
- numpy's seeded generator (same seed, same bits) and the sample statistics of the published
  noise against σ and the bias, with tolerances from the sample size;
- the stream without delay, shifted by k periods; whole multiples of the quantisation step;
- SPEC.md's energy at fixed state (a tip-mass jump ΔM at ẏ(l) adds ½ ΔM ẏ(l)²) and its power
  balance dE/dt = ẏ(l)(u + d1) + φ̇(l)(γ2 + d2) + θ̇(γ1 + d3) across an event.

Runs are short (0.5-2 s of simulated time; the noise statistics take the paper's 19 s of
the compiled open loop).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import yaml
from energy_support import advance_with_work

from timo_controller_node.core import initial_state, update
from timo_msgs_py import layout
from timo_offline.batch_loop import run_compiled
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import CONFIG_DIR, load_scenario
from timo_offline.sweep import load_sweep, points, run_sweep
from timo_sim_node.core import Plant, PlantParameters
from timo_sim_node.core.disturbances import paper_disturbance
from timo_sim_node.core.realism import (
    KEYS,
    ActuatorModel,
    Actuators,
    Realism,
    ScheduledEvent,
    apply_event,
    parse_events,
)

PAPER_SATURATED = CONFIG_DIR / 'paper_saturated.yaml'
SHORT = 'timo_plant.duration=2.0'
HALF = 'timo_plant.duration=0.5'
#: Every realism key with its value that means "off".
OFF = tuple(f'timo_plant.{key}={default!r}' for key, (default, _) in KEYS.items())


def _todays_loop(overrides: tuple[str, ...]) -> dict[str, np.ndarray]:
    """The closed loop as it was before the realism options: y_k = Plant.measurement(),
    c_k = update(estimates, y_k), Plant.advance(Tc/Δt, c_k)."""
    scenario = load_scenario(overrides=overrides)
    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.run.disturbance_function())
    gains = scenario.gains
    state = initial_state(gains)
    count = scenario.periods + 1
    rows: dict[str, list] = {name: [] for name in ('measurement', 'command', 'estimates',
                                                   'disturbance', 'energy')}
    for k in range(count):
        y = plant.measurement()
        c, new_state, _ = update(state, y, gains, scenario.control_period)
        for name, value in (('measurement', y), ('command', c), ('estimates', state),
                            ('disturbance', plant.last_disturbance),
                            ('energy', plant.energy().total)):
            rows[name].append(np.array(value, dtype=np.float64))
        state = new_state
        if k + 1 < count:
            plant.advance(scenario.steps_per_period, c)
    return {name: np.array(values) for name, values in rows.items()}


@pytest.mark.parametrize('given', ['absent', 'given as zero'])
@pytest.mark.parametrize('loop', [run_scenario, run_compiled], ids=['python', 'compiled'])
def test_options_off_reproduce_todays_loop_bit_for_bit(loop, given: str) -> None:
    """No noise, no limits, no events (the default, or every key given with its 'off' value):
    the record equals today's loop bit for bit, the exact measurement is the given one, the
    applied input is the command, and there are no events."""
    overrides = (SHORT,) + (OFF if given != 'absent' else ())
    record = loop(load_scenario(overrides=overrides))
    today = _todays_loop((SHORT,))
    command = np.column_stack([record['u'], record['gamma1'], record['gamma2']])
    estimates = np.column_stack([record['K_hat'], record['M_hat'], record['EI_hat'],
                                 record['J_hat'], record['Ih_hat'], record['D_hat']])
    assert np.array_equal(record['measurement'], today['measurement'])
    assert np.array_equal(command, today['command'])
    assert np.array_equal(estimates, today['estimates'])
    assert np.array_equal(record['disturbance'], today['disturbance'])
    assert np.array_equal(record['energy'], today['energy'])
    assert np.array_equal(record['measurement_true'], record['measurement'])
    assert np.array_equal(record['w_tip'], today['measurement'][:, layout.TIP_DEFLECTION])
    for name in ('u', 'gamma1', 'gamma2'):
        assert np.array_equal(record[f'{name}_applied'], record[name])
    assert record['event_t'].shape == (0,) and record['event_values'].shape == (0, 8)
    assert 'tip_force_limit' not in str(record['scenario_yaml'])


def test_keys_given_as_zero_are_the_paper_scenario() -> None:
    assert load_scenario(overrides=OFF) == load_scenario()
    assert not load_scenario(overrides=OFF).realism.enabled


# --- actuators -----------------------------------------------------------------------------

@pytest.fixture(scope='module')
def saturated() -> dict[str, np.ndarray]:
    return run_scenario(load_scenario(PAPER_SATURATED, (SHORT,)))


def test_paper_saturated_file_holds_the_papers_bounds() -> None:
    scenario = load_scenario(PAPER_SATURATED)
    assert scenario.realism.actuator == ActuatorModel(limits=(20.0, 1.0, 1.0))
    assert scenario.plant == PlantParameters() and scenario.gains == load_scenario().gains


def test_applied_input_never_exceeds_its_bound_and_is_the_command_inside(saturated) -> None:
    """|applied| <= bound always; applied = commanded where |commanded| <= bound, = ±bound
    beyond (the paper's γ1 starts at −28 N m, so γ1 and γ2 saturate)."""
    for name, bound in (('u', 20.0), ('gamma1', 1.0), ('gamma2', 1.0)):
        commanded, applied = saturated[name], saturated[f'{name}_applied']
        assert np.all(np.abs(applied) <= bound), name
        inside = np.abs(commanded) <= bound
        assert np.array_equal(applied[inside], commanded[inside]), name
        assert np.array_equal(applied[~inside], np.sign(commanded[~inside]) * bound), name
    assert np.count_nonzero(np.abs(saturated['gamma1']) > 1.0) > 100
    assert np.count_nonzero(np.abs(saturated['gamma2']) > 1.0) > 10


def test_the_plant_receives_the_applied_input_not_the_command(saturated) -> None:
    """A bare plant driven with the record's applied inputs retraces the run bit for bit;
    driven with the commands it does not."""
    scenario = load_scenario(PAPER_SATURATED, (SHORT,))
    applied = np.column_stack([saturated['u_applied'], saturated['gamma1_applied'],
                               saturated['gamma2_applied']])
    commanded = np.column_stack([saturated['u'], saturated['gamma1'], saturated['gamma2']])
    for inputs, same in ((applied, True), (commanded, False)):
        plant = Plant(scenario.plant, scenario.initial_state(),
                      scenario.run.disturbance_function())
        rows = [plant.measurement()]
        for c in inputs[:-1]:
            plant.advance(scenario.steps_per_period, c)
            rows.append(plant.measurement())
        assert np.array_equal(np.array(rows), saturated['measurement']) == same


class _PlantStub:
    """Stands in for the plant: keeps the inputs the actuators hand it, step end by step end."""

    def __init__(self) -> None:
        self.held: list[list[float]] = []
        self.varying: list[np.ndarray] = []

    def advance(self, steps: int, command) -> None:
        self.held.append(list(command))

    def advance_inputs(self, steps: int, rows) -> None:
        self.varying.append(np.array(rows))


def test_lagged_input_follows_the_first_order_step_response() -> None:
    """A step of the command at t = 0 through τ ȧ + a = c: the applied input at t_k and the
    inputs handed to the plant at every step end t are c (1 − e^{−t/τ}) (relative 1e-12); an
    input without lag is the command; a saturated lag tends to the bound, never beyond."""
    dt, steps = 0.5e-3, 4                                    # Tc = 2 ms, 4 steps a period
    taus = (0.02, 0.005, 0.0)
    step = (1.5, -0.8, 0.3)
    actuators = Actuators(ActuatorModel(time_constants=taus), dt)
    plant = _PlantStub()
    applied = [actuators.advance(plant, steps, step) for _ in range(200)]
    period_times = np.arange(200) * steps * dt
    step_times = period_times[:, None] + np.arange(steps + 1) * dt
    inputs = np.array(plant.varying)                         # (periods, steps + 1, 3)
    for i, (tau, c) in enumerate(zip(taus, step, strict=True)):
        if tau == 0.0:
            assert all(a[i] == c for a in applied) and np.all(inputs[:, :, i] == c)
            continue
        np.testing.assert_allclose([a[i] for a in applied],
                                   c * (1 - np.exp(-period_times / tau)), rtol=1e-12, atol=1e-15)
        np.testing.assert_allclose(inputs[:, :, i], c * (1 - np.exp(-step_times / tau)),
                                   rtol=1e-12, atol=1e-15)
    limited = Actuators(ActuatorModel(limits=(1.0, 0.0, 0.0), time_constants=(0.01, 0, 0)), dt)
    values = [limited.advance(_PlantStub(), 1, (5.0, 0.0, 0.0))[0] for _ in range(400)]
    np.testing.assert_allclose(values, 1.0 - np.exp(-np.arange(400) * dt / 0.01), rtol=1e-12)
    assert max(values) < 1.0 and limited.saturated == [400, 0, 0]


def test_lag_in_the_loop_is_the_exact_discretisation_of_its_ode() -> None:
    """In a closed loop with a lag on γ1 (Tc = Δt), the recorded applied γ1 obeys
    a_{k+1} = c_k + (a_k − c_k) e^{−Tc/τ} with the recorded commands, from a_0 = 0."""
    tau = 0.01
    record = run_scenario(load_scenario(overrides=(
        HALF, f'timo_plant.hub_torque_time_constant={tau}')))
    c, a = record['gamma1'], record['gamma1_applied']
    factor = math.exp(-0.5e-3 / tau)
    assert a[0] == 0.0 and c[0] < -20.0
    np.testing.assert_allclose(a[1:], c[:-1] + (a[:-1] - c[:-1]) * factor, rtol=0, atol=1e-13)
    assert np.array_equal(record['u_applied'], record['u'])


# --- sensor --------------------------------------------------------------------------------

NOISE = ('timo_plant.noise_hub_angle=1.0e-3', 'timo_plant.noise_tip_deflection=2.0e-4',
         'timo_plant.noise_tip_slope_rate=0.05')


def test_same_seed_same_bits_another_seed_other_bits() -> None:
    runs = {seed: run_scenario(load_scenario(overrides=(HALF, *NOISE,
                                                        f'timo_plant.noise_seed={seed}')))
            for seed in (3, 4)}
    again = run_scenario(load_scenario(overrides=(HALF, *NOISE, 'timo_plant.noise_seed=3')))
    for name in ('measurement', 'measurement_true', 'u', 'J_hat'):
        assert np.array_equal(runs[3][name], again[name]), name
    assert not np.array_equal(runs[3]['measurement'], runs[4]['measurement'])
    column = layout.TIP_DEFLECTION
    assert not np.any(runs[3]['measurement'][:, column] == runs[4]['measurement'][:, column])


def test_published_noise_has_the_given_mean_and_standard_deviation() -> None:
    """Over the paper's 19 s (38001 samples, open loop): published − exact has, per channel,
    the bias as mean (within 5 σ/√n) and σ as standard deviation (within 5 σ/√(2n)); a
    channel with a bias and no noise is shifted by the bias alone; no correlation from one
    period to the next (|r1| < 5/√n)."""
    sigma = {'hub_angle': 1.0e-3, 'tip_deflection_rate': 0.02, 'tip_rotation_slope': 0.3}
    bias = {'hub_angle': 2.0e-3, 'tip_deflection_rate': -0.01, 'tip_slope': 0.05}
    overrides = [f'timo_plant.noise_{k}={v!r}' for k, v in sigma.items()] + [
        f'timo_plant.bias_{k}={v!r}' for k, v in bias.items()] + ['timo_plant.noise_seed=11']
    record = run_compiled(load_scenario(overrides=tuple(overrides)), open_loop=True)
    error = record['measurement'] - record['measurement_true']
    n = error.shape[0]
    assert n == 38001
    for name in layout.MEASUREMENT_FIELDS:
        column = error[:, layout.MEASUREMENT_FIELDS.index(name)]
        s, b = sigma.get(name, 0.0), bias.get(name, 0.0)
        if s == 0.0:
            np.testing.assert_allclose(column, b, rtol=0, atol=1e-12)
            continue
        assert abs(column.mean() - b) < 5 * s / math.sqrt(n), name
        assert abs(column.std(ddof=1) - s) < 5 * s / math.sqrt(2 * n), name
        centred = column - column.mean()
        r1 = float(np.dot(centred[1:], centred[:-1]) / np.dot(centred, centred))
        assert abs(r1) < 5 / math.sqrt(n), name


def test_a_delay_of_k_shifts_the_measurement_stream_by_k_periods() -> None:
    """Open loop (the plant does not depend on the sensor), same seed: the stream with delay
    3 is the undelayed one shifted by 3 periods, its first 3 samples the first one."""
    base = (HALF, *NOISE, 'timo_plant.noise_seed=2')
    now = run_scenario(load_scenario(overrides=base), open_loop=True)
    late = run_scenario(load_scenario(overrides=(*base, 'timo_plant.sensor_delay=3')),
                        open_loop=True)
    assert np.array_equal(now['measurement_true'], late['measurement_true'])
    assert np.array_equal(late['measurement'][3:], now['measurement'][:-3])
    assert np.array_equal(late['measurement'][:3], np.repeat(now['measurement'][:1], 3, 0))
    assert not np.array_equal(now['measurement'], now['measurement_true'])


def test_quantised_values_are_whole_multiples_of_the_step() -> None:
    """q = 2^-12 rad on θ (exact in binary) and q = 1e-3 m on ω(l) with a bias: every
    published value is a whole multiple of its step, within q/2 of exact + bias; a channel
    with a bias alone is shifted by it, one without options is exact."""
    q_theta, q_w, b_w = 2.0 ** -12, 1.0e-3, 3.0e-4
    record = run_scenario(load_scenario(overrides=(
        HALF, f'timo_plant.quantisation_hub_angle={q_theta!r}',
        f'timo_plant.quantisation_tip_deflection={q_w!r}',
        f'timo_plant.bias_tip_deflection={b_w!r}', 'timo_plant.bias_tip_slope=0.05')))
    shift = record['measurement'] - record['measurement_true']      # a bias alone: shifted
    np.testing.assert_allclose(shift[:, layout.TIP_SLOPE], 0.05, rtol=0, atol=1e-12)
    assert np.all(shift[:, layout.TIP_SLOPE_RATE] == 0.0)
    theta = record['measurement'][:, layout.HUB_ANGLE]
    ratio = theta / q_theta
    assert np.array_equal(ratio, np.round(ratio))
    w = record['measurement'][:, layout.TIP_DEFLECTION]
    assert np.all(np.abs(w / q_w - np.round(w / q_w)) < 1e-9)
    assert np.all(np.abs(theta - record['measurement_true'][:, layout.HUB_ANGLE])
                  <= q_theta / 2)
    exact_w = record['measurement_true'][:, layout.TIP_DEFLECTION] + b_w
    assert np.all(np.abs(w - exact_w) <= q_w / 2 + 1e-15)
    assert np.unique(w).size > 20                   # not all one level


# --- events --------------------------------------------------------------------------------

def test_an_event_changes_the_parameter_at_exactly_its_time() -> None:
    """A payload picked up at t = 0.25 s (M 2 → 3 kg, J 0.1 → 0.15 kg m²): every row before
    it equals the run without the event; at its row the state (the measurement) is the same
    and the energy is higher by exactly ½ ΔM ẏ(l)² + ½ ΔJ φ̇(l)²; from the next row on the
    plant moves differently."""
    event = 'timo_plant.events=t=0.25 tip_mass=3.0 tip_inertia=0.15'
    with_event = run_scenario(load_scenario(overrides=(HALF, event)))
    without = run_scenario(load_scenario(overrides=(HALF,)))
    k = 500                                          # t = 0.25 s at Tc = 0.5 ms
    assert with_event['t'][k] == 0.25
    for name in ('measurement', 'u', 'gamma1', 'J_hat', 'energy', 'disturbance'):
        assert np.array_equal(with_event[name][:k], without[name][:k]), name
    assert np.array_equal(with_event['measurement'][k], without['measurement'][k])
    y = without['measurement'][k]
    tip_velocity = y[layout.TIP_DEFLECTION_RATE] + 1.0 * y[layout.HUB_ANGLE_RATE]   # ẏ(l)
    jump = 0.5 * 1.0 * tip_velocity ** 2 + 0.5 * 0.05 * y[layout.TIP_ROTATION_RATE] ** 2
    assert jump > 1e-4
    assert with_event['energy'][k] - without['energy'][k] == pytest.approx(jump, rel=1e-12,
                                                                           abs=1e-15)
    assert not np.array_equal(with_event['measurement'][k + 1], without['measurement'][k + 1])
    assert with_event['event_t'].tolist() == [0.25]
    names = list(with_event['event_parameters'])
    assert with_event['event_values'][0, names.index('tip_mass')] == 3.0
    assert with_event['event_values_before'][0, names.index('tip_inertia')] == 0.1


def test_a_disturbance_step_acts_from_its_instant() -> None:
    """disturbance_scale 1 → 2 at t = 0.25 s: d(t_k) is eqs. (61)-(62) before, twice them
    from that row on."""
    record = run_scenario(load_scenario(overrides=(
        HALF, 'timo_plant.events=t=0.25 disturbance_scale=2.0')))
    t, d = record['t'], record['disturbance']
    before = t < 0.25
    np.testing.assert_allclose(d[before], paper_disturbance(t[before]), rtol=1e-15, atol=0)
    np.testing.assert_allclose(d[~before], 2.0 * paper_disturbance(t[~before]), rtol=1e-15,
                               atol=0)


def test_the_energy_balance_holds_across_an_event() -> None:
    """Inputs, the paper's disturbances and a payload event at t = 1 s: the energy E_k − E_0
    equals the work of inputs and disturbances (SPEC.md's power balance, summed step by step)
    plus the jump ½ ΔM ẏ(l)² + ½ ΔJ φ̇(l)² at the event, to the scheme's accuracy (the same
    residual as without the event); the event itself changes E by exactly that jump and
    leaves the state as it was."""
    dt = 1e-3
    params = PlantParameters(time_step=dt)

    def residual(with_event: bool) -> tuple[float, float]:
        plant = Plant(params, disturbance='paper')
        e0 = plant.energy().total
        work = total = worst = jump_sum = 0.0
        for k in range(2000):
            if with_event and k == 1000:
                state = [a.copy() for a in (plant.w, plant.phi, plant.v, plant.phid, plant.hub)]
                before = plant.energy().total
                jump = 0.5 * 1.0 * plant.v[-1] ** 2 + 0.5 * 0.05 * plant.phid[-1] ** 2
                apply_event(plant, ScheduledEvent(1000, parse_events('t=1.0 tip_mass=3.0 '
                                                                     'tip_inertia=0.15')[0],
                                                  params, 1.0, params.replace(
                                                      tip_mass=3.0, tip_inertia=0.15), 1.0),
                            'paper')
                assert all(np.array_equal(a, b) for a, b in zip(
                    state, (plant.w, plant.phi, plant.v, plant.phid, plant.hub), strict=True))
                assert plant.energy().total - before == pytest.approx(jump, rel=1e-12)
                jump_sum += jump
            t = plant.time
            command = np.array([0.5 * math.sin(3 * t), 0.3 * math.cos(2 * t), 0.2 * math.sin(t)])
            step_work = advance_with_work(plant, command)
            work += step_work
            total += abs(step_work)
            worst = max(worst, abs(plant.energy().total - e0 - work - jump_sum))
        return worst, total

    event, total = residual(True)
    plain, _ = residual(False)
    assert event < 1e-3 * total
    assert event < 3 * plain


@pytest.mark.parametrize('text, message', [
    ('t=0.2501 tip_mass=3.0', 'whole number'),
    ('tip_mass=3.0', 'starts with its time'),
    ('t=1.0 length=2.0', "'length' cannot change"),
    ('t=1.0 tip_mass=-1.0', 'tip_mass = -1.0 is out of range'),
    ('t=30.0 tip_mass=3.0', 'after the end'),
    ('t=1.0 mass_per_length=1.0e-9', 'stability bound'),
    ('t=1.0 disturbance_scale=-2.0', 'disturbance_scale = -2.0 is out of range'),
    ('t=1.0', 'at least one'),
    ('t=1.0 tip_mass=heavy', 'is not a number'),
])
def test_bad_events_are_named(text: str, message: str) -> None:
    with pytest.raises(ValueError, match='events') as error:
        load_scenario(overrides=(f'timo_plant.events={text}',))
    assert message in str(error.value)


@pytest.mark.parametrize('override, message', [
    # the plant node's descriptors refuse first, with rclpy's text (the loader's tables)
    ('timo_plant.tip_force_limit=-1.0', 'Parameter tip_force_limit out of range'),
    ('timo_plant.noise_tip_slope=small', 'noise_tip_slope'),
    ('timo_plant.sensor_delay=-1', 'Parameter sensor_delay out of range'),
    ('timo_plant.sensor_delay=1.5', 'sensor_delay'),
    ('timo_plant.quantisation_hub_angle=.nan', 'quantisation_hub_angle'),
])
def test_bad_realism_values_are_named(override: str, message: str) -> None:
    with pytest.raises(ValueError) as error:
        load_scenario(overrides=(override,))
    assert message in str(error.value)


def test_realism_values_read_as_the_node_reads_them() -> None:
    """``1e-3`` is a double to rcl's YAML parser (and so to the node), though not to
    PyYAML: the loader takes it as the node would."""
    scenario = load_scenario(overrides=('timo_plant.noise_tip_slope=1e-3',))
    assert scenario.realism.values()['noise_tip_slope'] == 1e-3


def test_events_in_a_file_as_a_list_or_a_string_are_the_same(tmp_path: Path) -> None:
    events = ['t=10.0 tip_mass=3.0 tip_inertia=0.15', 't=12.0 disturbance_scale=2.0']
    paths = []
    for name, value in (('list', events), ('string', '; '.join(events))):
        path = tmp_path / f'{name}.yaml'
        path.write_text(yaml.safe_dump({'/**/timo_plant': {'ros__parameters': {
            'events': value}}}))
        paths.append(path)
    first, second = (load_scenario(p) for p in paths)
    assert first == second and len(first.realism.events) == 2
    # the canonical text a scenario writes reads back to the same events
    text = first.to_yaml_dict()['/**/timo_plant']['ros__parameters']['events']
    assert Realism.from_values({'events': text}) == first.realism


def test_timo_sweep_sweeps_a_noise_level(tmp_path: Path) -> None:
    """A sweep over σ of ω̇(l): one row per value, each equal to the Python loop's metrics of
    that σ (the sweep runs the compiled loop), and a noisier sensor moves the tip RMS (noise
    on ω(l) itself would not: the laws (11)-(13) never read ω(l))."""
    from timo_analysis.report import metrics_from_arrays
    path = tmp_path / 'noise.sweep.yaml'
    path.write_text(
        'base:\n  set: [timo_plant.duration=0.5, timo_plant.noise_seed=1]\n'
        'grid:\n  timo_plant.noise_tip_deflection_rate: [0.0, 1.0e-2]\nstability: false\n')
    rows = run_sweep(load_sweep(path), tmp_path / 'out', serial=True, quiet=True).rows
    assert [r['timo_plant.noise_tip_deflection_rate'] for r in rows] == [0.0, 1.0e-2]
    for row in rows:
        sigma = row['timo_plant.noise_tip_deflection_rate']
        record = run_scenario(load_scenario(overrides=(
            'timo_plant.duration=0.5', 'timo_plant.noise_seed=1',
            f'timo_plant.noise_tip_deflection_rate={sigma!r}')))
        metrics = metrics_from_arrays(record, theta_desired=math.pi / 3)
        assert row['status'] == 'ok'
        assert all(row[name] == value for name, value in metrics.items())
    assert rows[0]['tip_deflection_rms_late'] != rows[1]['tip_deflection_rms_late']
    # a relative draw takes the base's realism value (a scenario file lists only those on)
    path.write_text('base:\n  set: [timo_plant.noise_hub_angle=1.0e-3]\nrandom:\n'
                    '  timo_plant.noise_hub_angle: {relative: 0.5}\nsamples: 4\n')
    draws = [p.params['timo_plant.noise_hub_angle'] for p in points(load_sweep(path))]
    assert all(0.5e-3 <= d <= 1.5e-3 for d in draws) and len(set(draws)) == 4
