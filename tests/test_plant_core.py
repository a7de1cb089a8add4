"""Plant core (timo_sim_node.core): invariants, convergence orders, kernel agreement, errors.

The oracles are independent of the code under test: the continuous energy balance of SPEC.md,
the exact quadratic invariant of velocity Verlet, Richardson-style convergence against finer
grids and steps, a second implementation (numpy reference, linear model matrices).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from energy_support import advance_with_work

from timo_msgs_py import layout
from timo_sim_node.core import (
    Plant,
    PlantParameters,
    linear_model,
    natural_frequencies,
    paper_initial_state,
    rest_state,
    stable_time_step,
)
from timo_sim_node.core.disturbances import from_function

PAPER = PlantParameters()
ZERO = np.zeros(3)


@pytest.mark.parametrize('params', [
    PAPER,
    PAPER.replace(tip_mass=0.0, tip_inertia=0.0),
    PAPER.replace(hub_clamped=True),
], ids=['paper', 'no-payload', 'clamped-hub'])
def test_energy_conserved_without_input(params: PlantParameters) -> None:
    """With u = γ = d = 0, E is constant up to the leapfrog bound, Ẽ up to round-off.

    Bound: in mass-normalised modal coordinates E − Ẽ = Σ Δt² ω_k⁴ x_k² / 8 ∈ [0, r E] with
    r = (ω_max Δt)² / 4, and Ẽ is exactly invariant, so |E(t) − E(0)| ≤ r/(1 − r) E(0).
    """
    plant = Plant(params, disturbance='zero')
    e0 = plant.energy().total
    m0 = plant.modified_energy()
    r = (2.0 / stable_time_step(params) * params.time_step) ** 2 / 4.0
    bound = r / (1.0 - r) * e0
    worst = 0.0
    worst_modified = 0.0
    for _ in range(38):                       # 38 x 1000 steps = the 19 s scenario
        plant.advance(1000, ZERO)
        worst = max(worst, abs(plant.energy().total - e0))
        worst_modified = max(worst_modified, abs(plant.modified_energy() - m0))
    assert plant.time == pytest.approx(19.0)
    assert worst <= bound
    assert worst_modified <= 1e-12 * e0


def _power_balance_residual(dt: float) -> tuple[float, float]:
    """max_k |E_k − E_0 − W_k| and Σ|ΔW| for the paper's disturbances plus smooth inputs.

    W_k sums, step by step, the work of the held command plus the step-averaged disturbance
    over the boundary displacements: (u + d̄1) Δy(l) + (γ2 + d̄2) Δφ(l) + (γ1 + d̄3) Δθ, the
    discrete form of ∫ [ẏ(l)(u + d1) + φ̇(l)(γ2 + d2) + θ̇(γ1 + d3)] dt.
    """
    params = PAPER.replace(time_step=dt)
    plant = Plant(params, disturbance='paper')
    e0 = plant.energy().total
    work = 0.0
    total = 0.0
    residual = 0.0
    steps = round(2.0 / dt)
    for _ in range(steps):
        t = plant.time
        command = np.array([0.5 * math.sin(3.0 * t), 0.3 * math.cos(2.0 * t), 0.2 * math.sin(t)])
        step_work = advance_with_work(plant, command)
        work += step_work
        total += abs(step_work)
        residual = max(residual, abs(plant.energy().total - e0 - work))
    return residual, total


def test_power_balance_with_inputs_and_disturbances() -> None:
    """dE/dt = ẏ(l)(u+d1) + φ̇(l)(γ2+d2) + θ̇(γ1+d3) holds to second order in Δt."""
    coarse, total = _power_balance_residual(1e-3)
    fine, _ = _power_balance_residual(0.5e-3)
    assert coarse < 1e-3 * total
    assert 3.0 < coarse / fine < 5.0


def _smooth_forcing(t: float) -> np.ndarray:
    """Commands that start from zero with four vanishing derivatives (a smooth solution)."""
    s = math.sin(math.pi * min(t, 1.0) / 2.0) ** 5
    return np.array([0.4 * s, 0.6 * s, -0.3 * s])


def _run_smooth(segments: int, dt: float, duration: float = 1.0) -> np.ndarray:
    params = PAPER.replace(segments=segments, time_step=dt)
    plant = Plant(params, initial=rest_state(params), disturbance='zero')
    for _ in range(round(duration / dt)):
        plant.advance(1, _smooth_forcing(plant.time))
    m = plant.measurement()
    return m[[layout.HUB_ANGLE, layout.TIP_DEFLECTION, layout.TIP_ROTATION]]


def test_spatial_order_two() -> None:
    """Error of θ, ω(l), φ(l) at t = 1 s against N = 640 falls as dz² (fit 2 ± 0.2)."""
    dt = 5e-5
    reference = _run_smooth(640, dt)
    grids = [10, 20, 40, 80]
    errors = np.array([np.abs(_run_smooth(n, dt) - reference) for n in grids])
    dz = 1.0 / np.array(grids)
    for column in range(errors.shape[1]):
        slope = np.polyfit(np.log(dz), np.log(errors[:, column]), 1)[0]
        assert slope == pytest.approx(2.0, abs=0.2), (column, errors[:, column])


def test_temporal_order_two() -> None:
    """Error at t = 1 s against Δt/64 falls as Δt² (velocity Verlet; fit 2 ± 0.2)."""
    def run(dt: float) -> np.ndarray:
        params = PAPER.replace(time_step=dt)
        plant = Plant(params, disturbance='paper')
        plant.advance(round(1.0 / dt), np.array([0.2, -0.1, 0.05]))
        return np.concatenate([plant.w, plant.phi, plant.hub])

    base = 2e-3
    reference = run(base / 64)
    steps = base / np.array([1, 2, 4, 8])
    errors = [np.max(np.abs(run(dt) - reference)) for dt in steps]
    slope = np.polyfit(np.log(steps), np.log(errors), 1)[0]
    assert slope == pytest.approx(2.0, abs=0.2), errors


def test_numba_matches_numpy_reference() -> None:
    """Compiled kernel and numpy reference agree to 1e-12 over 1000 steps (paper state)."""
    compiled = Plant(PAPER, disturbance='paper', backend='numba')
    plain = Plant(PAPER, disturbance='paper', backend='numpy')
    for k in range(10):
        command = np.array([0.3 * k, -0.2, 0.1 * k])
        compiled.advance(100, command)
        plain.advance(100, command)
    for name in ('w', 'phi', 'v', 'phid', 'hub'):
        a, b = getattr(compiled, name), getattr(plain, name)
        assert np.max(np.abs(a - b)) <= 1e-12 * max(1.0, np.max(np.abs(b))), name


def test_splitting_a_call_gives_the_same_bits() -> None:
    """advance(n) equals n calls of advance(1) bit for bit (what the lock-step node does)."""
    whole = Plant(PAPER)
    parts = Plant(PAPER)
    command = np.array([0.7, -0.3, 0.2])
    whole.advance(200, command)
    for _ in range(200):
        parts.advance(1, command)
    assert np.array_equal(whole.measurement(), parts.measurement())
    assert np.array_equal(whole.w, parts.w) and np.array_equal(whole.v, parts.v)


def test_warm_up_loads_the_kernel_and_leaves_the_state() -> None:
    """warm_up() compiles or loads the kernel (a fresh interpreter has no signature before it,
    one after) and leaves state, clock and the following trajectory bit for bit unchanged."""
    import subprocess
    import sys
    code = ('from timo_sim_node.core import Plant, PlantParameters, kernel\n'
            'plant = Plant(PlantParameters())\n'
            'before = len(kernel.advance.signatures)\n'
            'plant.warm_up()\n'
            'print(before, len(kernel.advance.signatures))\n')
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, check=True)
    assert out.stdout.split() == ['0', '1'], out.stdout + out.stderr
    warmed, cold = Plant(PAPER), Plant(PAPER)
    command = np.array([0.4, 0.1, -0.2])
    warmed.advance(37, command)
    cold.advance(37, command)
    snapshot = [getattr(warmed, name).copy() for name in ('w', 'phi', 'v', 'phid', 'hub')]
    warmed.warm_up()
    assert warmed.step_index == 37
    for name, kept in zip(('w', 'phi', 'v', 'phid', 'hub'), snapshot, strict=True):
        assert np.array_equal(getattr(warmed, name), kept), name
    warmed.advance(50, command)
    cold.advance(50, command)
    assert np.array_equal(warmed.measurement(), cold.measurement())


def test_paper_open_loop_scenario_is_finite() -> None:
    """The 38000-step open-loop paper scenario runs without NaN and stays near its energy."""
    plant = Plant(PAPER, disturbance='paper')
    plant.advance(38000, ZERO)
    assert plant.time == pytest.approx(19.0)
    assert np.all(np.isfinite(plant.measurement()))
    assert np.all(np.isfinite(plant.w)) and np.all(np.isfinite(plant.phi))
    assert 0.0 < plant.energy().total < 100.0


def test_linear_model_matches_kernel() -> None:
    """A, B, E, C of linear_model reproduce the reference accelerations and measurement."""
    from timo_sim_node.core import reference
    rng = np.random.default_rng(7)
    params = PAPER.replace(segments=8)
    plant = Plant(params)
    n = params.segments
    plant.w[1:] = rng.normal(size=n)
    plant.phi[1:] = rng.normal(size=n)
    plant.v[1:] = rng.normal(size=n)
    plant.phid[1:] = rng.normal(size=n)
    plant.hub[:] = rng.normal(size=2)
    command, dist = np.array([0.3, -0.7, 0.2]), np.array([0.1, 0.4, -0.5])
    model = linear_model(params)
    wdot = plant.deflection_rate()
    x = np.concatenate([plant.w[1:], plant.phi[1:], plant.hub[:1], wdot[1:], plant.phid[1:],
                        plant.hub[1:]])
    xdot = model.A @ x + model.B @ command + model.E @ dist
    ay, aphi, ath = reference.accelerations(
        plant.w, plant.phi, params.segment_length, params.bending_stiffness,
        params.shear_stiffness, plant._inv_m, plant._inv_j, plant._inv_hub, False,
        command[0] + dist[0], command[2] + dist[1], command[1] + dist[2])
    size = 2 * n + 1
    # ω̈ = ÿ − z θ̈
    np.testing.assert_allclose(xdot[size:size + n], ay[1:] - plant.z[1:] * ath, rtol=1e-10,
                               atol=1e-10)
    np.testing.assert_allclose(xdot[size + n:size + 2 * n], aphi[1:], rtol=1e-10, atol=1e-10)
    assert xdot[-1] == pytest.approx(ath, rel=1e-10)
    np.testing.assert_allclose(model.C @ x, plant.measurement(), rtol=1e-12, atol=1e-12)


def test_rigid_rotation_is_the_only_zero_mode() -> None:
    """Free hub: one zero frequency (rigid rotation); clamped hub: none."""
    free = natural_frequencies(PAPER)
    clamped = natural_frequencies(PAPER.replace(hub_clamped=True))
    assert free[0] < 1e-6 * free[-1] and free[1] > 1.0
    assert clamped[0] > 1e-3 * clamped[-1]


def test_measurement_of_the_initial_shape() -> None:
    """ω = φ = z/(2l): ω'(l) = φ'(l) = 1/(2l), ω(l) = φ(l) = 1/2, the stencil is exact."""
    m = Plant(PAPER).measurement()
    assert m[layout.HUB_ANGLE] == pytest.approx(math.pi / 3 + 0.1)
    assert m[layout.TIP_DEFLECTION] == pytest.approx(0.5)
    assert m[layout.TIP_SLOPE] == pytest.approx(0.5)
    assert m[layout.TIP_ROTATION] == pytest.approx(0.5)
    assert m[layout.TIP_ROTATION_SLOPE] == pytest.approx(0.5)
    assert np.all(m[1::2] == 0.0)


def test_user_disturbance_function_is_applied() -> None:
    """A user d(t) enters like the command it adds to: d1 = 1 N equals u = 1 N."""
    disturbed = Plant(PAPER, disturbance=from_function(lambda t: (1.0, 0.0, 0.0)))
    commanded = Plant(PAPER, disturbance='zero')
    disturbed.advance(100, ZERO)
    commanded.advance(100, np.array([1.0, 0.0, 0.0]))
    np.testing.assert_allclose(disturbed.measurement(), commanded.measurement(), rtol=1e-13,
                               atol=1e-15)


@pytest.mark.parametrize('name, value, allowed', [
    ('mass_per_length', 0.0, '> 0'),
    ('bending_stiffness', -10.0, '> 0'),
    ('shear_stiffness', 0.0, '> 0'),
    ('rotary_inertia', -1.0, '> 0'),
    ('length', 0.0, '> 0'),
    ('hub_inertia', 0.0, '> 0'),
    ('tip_mass', -2.0, '>= 0'),
    ('tip_inertia', -0.1, '>= 0'),
    ('segments', 1, '>= 2'),
    ('time_step', 0.0, '> 0'),
    ('time_step', -1e-3, '> 0'),
    ('mass_per_length', float('nan'), 'finite'),
])
def test_bad_parameters_are_named(name: str, value: float, allowed: str) -> None:
    with pytest.raises(ValueError) as info:
        PlantParameters(**{name: value})
    message = str(info.value)
    assert message.startswith(f'{name} = ') and repr(value) in message and allowed in message


def test_unstable_time_step_names_the_bound() -> None:
    bound = stable_time_step(PAPER)
    with pytest.raises(ValueError, match=r'time_step = 0\.02 s is out of range: must be in '
                                         rf'\(0, {bound:.6g}\) s'):
        PlantParameters(time_step=0.02)
    PlantParameters(time_step=0.99 * bound)      # just inside: accepted


def test_bad_command_is_refused_and_state_kept() -> None:
    plant = Plant(PAPER)
    before = plant.measurement()
    for bad in ([float('nan'), 0.0, 0.0], [0.0, float('inf'), 0.0], [1.0, 2.0]):
        with pytest.raises(ValueError):
            plant.advance(1, bad)
    assert np.array_equal(plant.measurement(), before) and plant.step_index == 0


def test_initial_state_must_respect_the_clamp() -> None:
    params = PAPER
    shape = paper_initial_state(params)
    bad = type(shape)(shape.deflection + 1.0, shape.rotation, shape.deflection_rate,
                      shape.rotation_rate, shape.hub_angle)
    with pytest.raises(ValueError, match='clamp'):
        Plant(params, initial=bad)


def test_stability_bound_of_a_large_grid_is_gershgorin_in_linear_time() -> None:
    """Beyond the dense eigen-solve, ω_max is Gershgorin's bound on D^{-1/2} S D^{-1/2}: from
    the sparse S it equals the bound from the dense S (N = 500, 1001 unknowns), it bounds the
    exact ω_max from above, and N = 100000 (a dense S would need 320 GB) gives a value that
    scales like the grid (ω_max ∝ N for the shear-dominated top of the spectrum)."""
    from timo_sim_node.core import discretisation

    p = PlantParameters(segments=500, time_step=1e-6)
    s, d = discretisation.stiffness_and_mass(p)
    scale = 1.0 / np.sqrt(d)
    dense = np.sqrt(np.max(np.sum(np.abs(scale[:, None] * s * scale[None, :]), axis=1)))
    assert discretisation.max_frequency(p) == pytest.approx(dense, rel=1e-12)
    assert discretisation.max_frequency(p) >= discretisation.natural_frequencies(p)[-1]
    big = PlantParameters(segments=100_000, time_step=1e-9)
    ten = PlantParameters(segments=10_000, time_step=1e-8)
    ratio = discretisation.max_frequency(big) / discretisation.max_frequency(ten)
    assert ratio == pytest.approx(10.0, rel=1e-3)
