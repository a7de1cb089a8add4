"""The compiled batch loop (timo_offline.batch_loop) against the Python loop, bit for bit.

Oracle: :func:`timo_offline.closed_loop.run_scenario`, the Python reference the ROS graph is
tested against, run on the same scenario.  Every array of the record must be *equal*
(``np.array_equal``, NaN = NaN for the open loop's e and ζ), not close: the compiled loop keeps
the Python operation order.  The compiled ports are also checked piece by piece against the
Python code they port (the controller's ``update``, the plant's ``measurement`` and
``energy``) on random inputs, where one reordered operation or an ``x * x`` for CPython's
``x ** 2`` shows up as unequal bits.
"""
from __future__ import annotations

import math
import subprocess
import sys

import numpy as np
import pytest

from timo_controller_node.core import ControllerGains, ControllerState, update
from timo_controller_node.core.compiled import gains_vector, update_into
from timo_offline.batch_loop import run_compiled
from timo_offline.closed_loop import ARRAY_DOCS, DIVERGENCE_BOUND, Diverged, run_scenario
from timo_offline.scenario import load_scenario
from timo_sim_node.core import Plant, PlantParameters
from timo_sim_node.core.disturbances import paper_disturbance
from timo_sim_node.core.observers import energy_into, measure_into


def _run_both(overrides: tuple[str, ...], open_loop: bool = False):
    scenario = load_scenario(overrides=overrides)
    return (run_scenario(scenario, open_loop=open_loop),
            run_compiled(scenario, open_loop=open_loop))


def _assert_records_equal(reference: dict, compiled: dict) -> None:
    assert set(compiled) == set(reference) == set(ARRAY_DOCS)
    for name, value in reference.items():
        other = compiled[name]
        assert other.shape == value.shape and other.dtype == value.dtype, name
        assert np.array_equal(value, other, equal_nan=value.dtype.kind == 'f'), name


CASES = {
    'paper scenario (19 s)': ((), False),
    'open loop (19 s)': ((), True),
    'clamped hub': (('timo_plant.hub_clamped=true', 'timo_plant.duration=2.0'), False),
    'N = 13': (('timo_plant.segments=13', 'timo_plant.duration=2.0'), False),
    'Tc = 2 dt': (('timo_plant.control_period=0.001', 'timo_controller.control_period=0.001',
                   'timo_plant.duration=4.0', 'timo_plant.profile_decimation=7'), False),
    'non-zero initial estimates': (
        ('timo_controller.k_hat0=1.5', 'timo_controller.m_hat0=0.5',
         'timo_controller.ei_hat0=3.0', 'timo_controller.j_hat0=0.05',
         'timo_controller.ih_hat0=0.7', 'timo_controller.d1_hat0=0.2',
         'timo_controller.d2_hat0=0.1', 'timo_controller.d3_hat0=0.3',
         'timo_plant.duration=3.0'), False),
    'disturbance scaled by 0.5, rest shape': (
        ('timo_plant.disturbance_scale=0.5', 'timo_plant.initial_shape=rest',
         'timo_plant.duration=2.0'), False),
    # realism options (timo_sim_node.core.realism): each alone, then all at once
    'saturation (u at 2 N, γ1 and γ2 at 1 N m)': (
        ('timo_plant.tip_force_limit=2.0', 'timo_plant.hub_torque_limit=1.0',
         'timo_plant.tip_torque_limit=1.0', 'timo_plant.duration=2.0'), False),
    'lags, Tc = 2 dt': (
        ('timo_plant.tip_force_time_constant=0.003', 'timo_plant.hub_torque_time_constant=0.01',
         'timo_plant.control_period=0.001', 'timo_controller.control_period=0.001',
         'timo_plant.duration=2.0'), False),
    'sensor noise, bias, quantisation, delay': (
        ('timo_plant.noise_hub_angle=1.0e-4', 'timo_plant.noise_tip_slope_rate=0.05',
         'timo_plant.noise_tip_rotation_rate=0.01', 'timo_plant.bias_tip_deflection=0.001',
         'timo_plant.quantisation_hub_angle=0.0001', 'timo_plant.sensor_delay=2',
         'timo_plant.noise_seed=5', 'timo_plant.duration=2.0'), False),
    'events: payload, disturbance step, two at one instant': (
        ('timo_plant.events=t=0.5 tip_mass=3.0 tip_inertia=0.15; t=1.0 '
         'disturbance_scale=2.0; t=1.0 hub_inertia=1.2 shear_stiffness=2.5',
         'timo_plant.duration=2.0'), False),
    'every option, lag and limit on one input, Tc = 2 dt': (
        ('timo_plant.hub_torque_limit=1.0', 'timo_plant.hub_torque_time_constant=0.004',
         'timo_plant.tip_torque_limit=1.0', 'timo_plant.noise_tip_deflection=1.0e-4',
         'timo_plant.quantisation_tip_rotation=1.0e-4', 'timo_plant.sensor_delay=1',
         'timo_plant.events=t=0.6 tip_mass=2.5', 'timo_plant.control_period=0.001',
         'timo_controller.control_period=0.001', 'timo_plant.duration=1.2'), False),
    'every option, open loop': (
        ('timo_plant.tip_force_limit=0.1', 'timo_plant.tip_force_time_constant=0.01',
         'timo_plant.noise_hub_angle=1.0e-3', 'timo_plant.sensor_delay=3',
         'timo_plant.events=t=0.5 disturbance_scale=3.0', 'timo_plant.duration=1.0'), True),
}


@pytest.mark.parametrize('name', list(CASES))
def test_compiled_loop_equals_python_loop(name: str) -> None:
    """Every array of the record is bit for bit the Python loop's."""
    overrides, open_loop = CASES[name]
    reference, compiled = _run_both(overrides, open_loop)
    _assert_records_equal(reference, compiled)


def test_compiled_loop_equals_python_loop_with_projection() -> None:
    """With the projection on, Ĵ is held at 0 where the paper's laws make it negative (the
    paper scenario's Ĵ < 0 for t in [1, 17.5] ms), and both loops agree bit for bit."""
    overrides = ('timo_controller.project_inertia_estimates=true', 'timo_plant.duration=1.0')
    reference, compiled = _run_both(overrides)
    _assert_records_equal(reference, compiled)
    free = run_compiled(load_scenario(overrides=('timo_plant.duration=1.0',)))
    assert free['J_hat'].min() < 0.0                     # the laws alone go negative ...
    assert compiled['J_hat'].min() == 0.0                # ... the projection holds it at 0
    assert not np.array_equal(free['u'], compiled['u'])


def test_disturbance_scale_multiplies_the_paper_disturbance() -> None:
    """d(t) of a run with disturbance_scale = 0.5 is 0.5 × eqs. (61)-(62) at t_k (by hand)."""
    record = run_compiled(load_scenario(overrides=('timo_plant.disturbance_scale=0.5',
                                                   'timo_plant.duration=0.5')))
    t = record['t']
    d1 = 0.25 * (np.sin(10 * np.pi * t) + np.cos(3 * np.pi * t))
    np.testing.assert_allclose(record['disturbance'][:, 0], 0.5 * d1, rtol=0, atol=1e-15)
    np.testing.assert_allclose(record['disturbance'][:, 2], 0.5 * np.cos(3 * np.pi * t),
                               rtol=0, atol=1e-15)


def test_compiled_controller_equals_update_on_random_inputs() -> None:
    """update_into gives update's command, estimates and diagnostics, bit for bit, for random
    gains, estimates and measurements (projection off and on)."""
    rng = np.random.default_rng(5)
    for trial in range(400):
        gains = ControllerGains(
            **{k: float(rng.uniform(0.1, 300)) for k in ('k1', 'k2', 'k3', 'k4', 'k5')},
            adaptation_gain1=tuple(rng.uniform(0.1, 3, 2)),
            adaptation_gain2=tuple(rng.uniform(0.1, 3, 2)),
            chi1=float(rng.uniform(0.001, 1)), chi2=float(rng.uniform(0.001, 1)),
            chi3=float(rng.uniform(0.001, 1)), iota1=float(rng.uniform(0.001, 1)),
            iota2=float(rng.uniform(0.001, 1)), iota3=float(rng.uniform(0.001, 1)),
            theta_desired=float(rng.normal()), link_length=float(rng.uniform(0.2, 3)),
            project_inertia_estimates=bool(trial % 2))
        state = ControllerState(*(float(x) for x in rng.normal(0, 2, 8)))
        y = rng.normal(0, 3, 10) * np.exp(rng.uniform(-5, 2, 10))
        period = float(rng.uniform(1e-4, 1e-2))
        command, new_state, diag = update(state, y, gains, period)
        s = np.array(state)
        c = np.empty(3)
        d = np.empty(4)
        update_into(s, y, gains_vector(gains), period, c, d)
        assert np.array_equal(c, np.array(command)), trial
        assert np.array_equal(s, np.array(new_state)), trial
        assert np.array_equal(d, np.array(diag)), trial


def test_compiled_observers_equal_plant_methods_on_random_states() -> None:
    """measure_into and energy_into give Plant.measurement and Plant.energy bit for bit on
    random states of random plants (N from 2 to 60)."""
    rng = np.random.default_rng(7)
    for trial in range(300):
        n = int(rng.integers(2, 61))
        params = PlantParameters(segments=n, tip_mass=float(rng.uniform(0, 3)),
                                 tip_inertia=float(rng.uniform(0, 0.3)),
                                 hub_inertia=float(rng.uniform(0.2, 3)),
                                 shear_stiffness=float(rng.uniform(1, 4)),
                                 bending_stiffness=float(rng.uniform(5, 15)),
                                 time_step=1e-5)
        plant = Plant(params)
        for array in (plant.w, plant.phi, plant.v, plant.phid):
            array[1:] = rng.normal(0, 1, n) * np.exp(rng.uniform(-6, 3, n))
        plant.hub[:] = rng.normal(0, 2, 2)
        out = np.empty(10)
        measure_into(plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z,
                     params.segment_length, out)
        assert np.array_equal(out, plant.measurement()), trial
        dz = params.segment_length
        beam_m = np.full(n + 1, params.mass_per_length * dz)
        beam_m[0] = beam_m[-1] = 0.5 * params.mass_per_length * dz
        beam_j = beam_m * (params.rotary_inertia / params.mass_per_length)
        parts = np.empty(7)
        energy_into(plant.w, plant.phi, plant.v, plant.phid, plant.hub, dz, beam_m, beam_j,
                    params.bending_stiffness, params.shear_stiffness, params.tip_mass,
                    params.tip_inertia, params.hub_inertia, np.empty((3, n + 1)), parts)
        assert np.array_equal(parts, np.array(plant.energy())), trial


def test_python_float_square_is_not_x_times_x() -> None:
    """Why energy_into calls the C library's pow: CPython's float ** 2 differs from x * x
    in the last bit for some values (so the bit-for-bit tests above can fail)."""
    rng = np.random.default_rng(3)
    xs = (rng.standard_normal(20000) * np.exp(rng.uniform(-30, 30, 20000))).tolist()
    assert any(x ** 2 != x * x for x in xs)


def test_diverging_run_stops_with_the_same_reason_in_both_loops() -> None:
    """tip_mass = 0 with the paper's gains blows up within milliseconds: both loops raise
    Diverged at the same row, naming when, what and the changed parameter, with the same
    partial record (rows 0..k)."""
    scenario = load_scenario(overrides=('timo_plant.tip_mass=0.0',))
    with pytest.raises(Diverged) as python_error:
        run_scenario(scenario)
    with pytest.raises(Diverged) as compiled_error:
        run_compiled(scenario)
    a, b = python_error.value, compiled_error.value
    assert a.reason == b.reason and a.period == b.period and a.quantity == b.quantity
    assert 'timo_plant.tip_mass=0.0' in a.reason and f't = {a.time:.6g} s' in a.reason
    assert a.time < 0.1 and not abs(a.value) <= DIVERGENCE_BOUND
    _assert_records_equal(a.record, b.record)
    assert a.record['t'].size == a.period + 1


def test_an_event_that_diverges_stops_both_loops_at_the_same_row() -> None:
    """A payload dropped to tip_mass = 0 at t = 0.5 s (with noise and saturation on) makes
    the paper's loop diverge after the event: both loops stop at the same row with the same
    reason and partial record, whose events are the one applied."""
    scenario = load_scenario(overrides=(
        'timo_plant.events=t=0.5 tip_mass=0.0', 'timo_plant.noise_tip_deflection=1.0e-4',
        'timo_plant.tip_torque_limit=1.0', 'timo_plant.duration=2.0'))
    with pytest.raises(Diverged) as python_error:
        run_scenario(scenario)
    with pytest.raises(Diverged) as compiled_error:
        run_compiled(scenario)
    a, b = python_error.value, compiled_error.value
    assert a.reason == b.reason and a.period == b.period and a.time > 0.5
    _assert_records_equal(a.record, b.record)
    assert a.record['event_t'].tolist() == [0.5]


def test_bad_gains_diverge_with_a_reason_not_an_overflow() -> None:
    """A hub gain of the wrong size (k2 = 1e5 with Tc = 0.5 ms: the sampled hub loop is
    unstable) ends as Diverged naming k2, in both loops."""
    scenario = load_scenario(overrides=('timo_controller.k2=100000.0',
                                        'timo_plant.duration=2.0'))
    reasons = []
    for run in (run_scenario, run_compiled):
        with pytest.raises(Diverged) as error:
            run(scenario)
        reasons.append(error.value.reason)
    assert reasons[0] == reasons[1] and 'timo_controller.k2=100000.0' in reasons[0]


@pytest.mark.parametrize('loop', ['compiled', 'python'])
def test_timo_sim_reports_divergence_in_one_line(tmp_path, loop: str) -> None:
    """timo sim on a diverging scenario: exit status 4 (as the nodes), one line naming the time
    and the parameter, no traceback; the rows up to the divergence are written."""
    out = tmp_path / 'run.npz'
    done = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'sim', '--loop', loop, '--quiet',
         '--set', 'timo_plant.tip_mass=0.0', '--out', str(out)],
        capture_output=True, text=True, timeout=120)
    assert done.returncode == 4
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and 'Traceback' not in done.stderr
    assert lines[0].startswith('timo sim: diverged at t = ') and 'tip_mass=0.0' in lines[0]
    with np.load(out) as record:
        assert 0 < record['t'].size < 100


def test_timo_sim_compiled_and_python_write_the_same_npz(tmp_path) -> None:
    """timo sim's default (compiled) and --loop python write equal arrays."""
    paths = {}
    for loop in ('compiled', 'python'):
        paths[loop] = tmp_path / f'{loop}.npz'
        subprocess.run([sys.executable, '-m', 'timo_cli.cli', 'sim', '--loop', loop,
                        '--quiet', '--set', 'timo_plant.duration=1.0', '--out',
                        str(paths[loop])], check=True, capture_output=True, timeout=120)
    with np.load(paths['compiled']) as a, np.load(paths['python']) as b:
        for name in ARRAY_DOCS:
            assert np.array_equal(a[name], b[name], equal_nan=a[name].dtype.kind == 'f'), name


def test_paper_disturbance_sampled_alone_or_in_an_array_is_the_same() -> None:
    """The premise of sampling the disturbance once per run: numpy's sin/cos give a time's
    value whether it is computed alone or inside a long array."""
    t = np.arange(38001) * 0.5e-3
    whole = paper_disturbance(t)
    pieces = np.concatenate([paper_disturbance(t[i:i + 2])[:1] for i in range(0, 38000, 97)])
    assert np.array_equal(whole[0:38000:97], pieces)


@pytest.mark.parametrize('value', ['-1.0', '.nan', 'true'])
def test_bad_disturbance_scale_is_named(value: str) -> None:
    """disturbance_scale must be a finite float >= 0: the loader refuses it as the plant
    node's descriptor does (its range, its type), the run core with its own rule."""
    with pytest.raises(ValueError, match=r"disturbance_scale out of range Min: 0.0, Max: "
                                         r"1000000.0|parameter 'disturbance_scale' to 'True' "
                                         r"of type 'BOOL', expecting type 'DOUBLE'"):
        load_scenario(overrides=(f'timo_plant.disturbance_scale={value}',))
    from timo_sim_node.core.run import RunSettings
    with pytest.raises(ValueError, match=r'disturbance_scale = .* is out of range: must be a '
                                         r'finite float >= 0'):
        RunSettings(disturbance_scale={'-1.0': -1.0, '.nan': math.nan, 'true': True}[value])
