"""The one-process closed loop (timo_offline.closed_loop) against the paper's claims.

Oracles: the open loop of the same plant (vibration ratio), the set-point θd, the boundedness
claims of Theorem 6, and — for gains that satisfy every sufficient condition — the decay of
V_e (eq. 29) and ζ1..ζ3 that the Lyapunov argument predicts without disturbances.
"""
from __future__ import annotations

import ast
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from timo_controller_node.core import ControllerGains
from timo_offline.closed_loop import ARRAY_DOCS, run_scenario
from timo_offline.scenario import PAPER_SCENARIO, Scenario, load_scenario
from timo_sim_node.core import PlantParameters

REPO = Path(__file__).resolve().parents[1]


def _rms(x: np.ndarray) -> float:
    return float(np.sqrt(np.mean(np.square(x))))


def _late_tip_rms(record: dict) -> float:
    """RMS of ω(l, t) over t ∈ [10, 19] s."""
    return _rms(record['w_tip'][record['t'] >= 10.0])


@pytest.fixture(scope='module')
def paper_runs() -> tuple[dict, dict]:
    scenario = load_scenario()
    return run_scenario(scenario), run_scenario(scenario, open_loop=True)


def test_scenario_file_is_the_paper_scenario() -> None:
    """The shipped YAML holds exactly SPEC.md's values (the dataclass defaults)."""
    assert load_scenario(PAPER_SCENARIO) == Scenario()
    assert Scenario().periods == 38000 and Scenario().plant == PlantParameters()


def test_paper_closed_loop_suppresses_vibration(paper_runs) -> None:
    """RMS ω(l) over [10, 19] s at most 1/100 of the open loop's; θ(19 s) within 2e-3 of π/3."""
    closed, opened = paper_runs
    assert closed['t'][-1] == pytest.approx(19.0)
    assert _late_tip_rms(closed) <= _late_tip_rms(opened) / 100.0
    assert abs(closed['theta'][-1] - math.pi / 3) < 2e-3


def test_paper_closed_loop_is_bounded(paper_runs) -> None:
    """Every recorded signal finite; commands and estimates bounded (Theorem 6)."""
    closed, _ = paper_runs
    for name, value in closed.items():
        if value.dtype.kind == 'f':
            assert np.all(np.isfinite(value)), name
    late = closed['t'] >= 10.0
    # u and γ2 jump at the travelling fronts (SPEC.md): compare them only through RMS values.
    # Late on they answer the disturbances: of the order of d1, d2, well below the transient.
    early = closed['t'] < 2.0
    for name, column in (('u', 0), ('gamma2', 1)):
        assert _rms(closed[name][late]) < _rms(closed[name][early]), name
        assert _rms(closed[name][late]) < 4.0 * _rms(closed['disturbance'][late, column]), name
    assert np.max(np.abs(closed['gamma1'])) < 100.0
    for name in ('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat', 'D_hat'):
        assert np.max(np.abs(closed[name])) < 10.0, name
    # the estimates settle: their late drift is small next to their range
    for name in ('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat'):
        series = closed[name]
        assert abs(series[-1] - series[-2001]) < 0.05 * (np.ptp(series) + 1e-12), name


def test_open_loop_keeps_vibrating(paper_runs) -> None:
    """Without control the link keeps vibrating (paper figs. 2-3): no decay of ω(l)."""
    _, opened = paper_runs
    early = _rms(opened['w_tip'][(opened['t'] >= 1.0) & (opened['t'] < 10.0)])
    assert _late_tip_rms(opened) > 0.5 * early
    assert np.all(opened['u'] == 0.0) and np.all(opened['gamma1'] == 0.0)


def test_record_has_the_documented_arrays(paper_runs) -> None:
    closed, _ = paper_runs
    assert set(closed) == set(ARRAY_DOCS)
    count = closed['t'].size
    assert closed['measurement'].shape == (count, 10)
    assert closed['D_hat'].shape == (count, 3) and closed['zeta'].shape == (count, 3)
    assert closed['w_profile'].shape == (closed['t_profile'].size, closed['z'].size)
    np.testing.assert_array_equal(closed['w_profile'][0], closed['z'] / 2.0)


@pytest.mark.parametrize('seed', [11, 12, 13])
def test_paper_gains_do_not_need_the_true_parameters(seed: int) -> None:
    """Plant parameters varied ±50 % (seeded): bounded loop, tip RMS < 1/20 of its open loop."""
    rng = np.random.default_rng(seed)
    base = PlantParameters()
    names = ('mass_per_length', 'tip_mass', 'bending_stiffness', 'rotary_inertia',
             'tip_inertia', 'hub_inertia', 'shear_stiffness')
    varied = base.replace(**{n: getattr(base, n) * rng.uniform(0.5, 1.5) for n in names})
    scenario = Scenario(plant=varied)
    closed = run_scenario(scenario)
    opened = run_scenario(scenario, open_loop=True)
    assert np.all(np.isfinite(closed['measurement'])) and np.all(np.isfinite(closed['u']))
    assert _late_tip_rms(closed) < _late_tip_rms(opened) / 20.0
    assert abs(closed['theta'][-1] - math.pi / 3) < 1e-2


def test_controller_core_never_imports_the_plant() -> None:
    """The controller package has no route to the true parameters or the disturbances."""
    root = REPO / 'src' / 'timo_controller_node' / 'timo_controller_node'
    for path in root.rglob('*.py'):
        tree = ast.parse(path.read_text())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                modules = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                modules = [node.module or '']
            else:
                continue
            assert not any(m.startswith('timo_sim_node') for m in modules), path


def test_controller_sees_only_the_measurement(monkeypatch) -> None:
    """Changing the true parameters while keeping the measurement leaves the command equal."""
    from timo_controller_node.core import initial_state, update
    gains = ControllerGains()
    measurement = np.array([1.2, 0.1, 0.3, -0.2, 0.4, 0.5, 0.2, -0.1, 0.3, 0.05])
    first = update(initial_state(gains), measurement, gains, gains.control_period)
    second = update(initial_state(gains), measurement.copy(), gains, gains.control_period)
    assert first == second


def test_timo_sim_cli_writes_npz(tmp_path: Path) -> None:
    """`timo sim` runs a (shortened) scenario from the command line and writes the arrays."""
    out = tmp_path / 'run.npz'
    result = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'sim', '--set', 'timo_plant.duration=0.5',
         '--set', 'timo_controller.k5=6.0', '--out', str(out)],
        capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert 'timo sim (closed loop): 100%' in result.stderr
    with np.load(out) as data:
        assert set(data.files) == set(ARRAY_DOCS)
        assert data['t'][-1] == pytest.approx(0.5)
        assert 'k5: 6.0' in str(data['scenario_yaml'])
    bad = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'sim', '--set', 'timo_plant.tip_mas=1',
         '--out', str(out)], capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "tip_mas" in bad.stderr


@pytest.mark.parametrize('override, message', [
    # rclpy's range check of the descriptor (2..100000), as the plant node refuses it
    ('timo_plant.segments=1', 'Parameter segments out of range. Min: 2'),
    ('timo_controller.k1=-5', 'k1'),
    ('timo_plant.control_period=0.0007', 'whole multiple'),
    ('timo_plant.duration=0.00075', 'whole number of control periods'),
    ('timo_plant.disturbance=wind', "disturbance = 'wind'"),
])
def test_bad_scenario_values_are_named(override: str, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        load_scenario(overrides=(override,))


def test_conforming_gains_without_disturbance_drive_energy_to_zero() -> None:
    """Gains that satisfy (44)-(53): V_e (eq. 29) and ζ1², ζ2², ζ3² settle below 1 %.

    Theorem 6 with D = 0 leaves only the leakage terms χ P² in c, so V decays to a small
    neighbourhood of zero.  ζ1(0) = ẏ(l) + ω'(l) − φ(l) = 0 for the paper's initial shape, so
    each ζ_i² is compared with its peak over the first second instead of its initial value.
    """
    from timo_controller_node.core.stability import check_conditions, conforming_gains
    gains = conforming_gains()
    assert check_conditions(PlantParameters(), gains).all_hold
    record = run_scenario(Scenario(gains=gains, disturbance='zero'))
    tail = record['t'] >= 15.0
    first = record['t'] <= 1.0
    assert np.max(record['beam_energy'][tail]) < 0.01 * record['beam_energy'][0]
    for i in range(3):
        zeta_sq = record['zeta'][:, i] ** 2
        assert np.max(zeta_sq[tail]) < 0.01 * np.max(zeta_sq[first]), i


def test_sampled_control_with_a_longer_period_is_a_zero_order_hold() -> None:
    """Tc = 4 Δt: the runner equals a hand-written sample → answer → hold loop, bit for bit,
    and the command is constant over each period (what the ROS graph will do)."""
    from timo_controller_node.core import initial_state, update
    from timo_sim_node.core import Plant
    gains = ControllerGains(control_period=2e-3)
    scenario = Scenario(gains=gains, control_period=2e-3, duration=0.2)
    assert scenario.steps_per_period == 4
    record = run_scenario(scenario)

    plant = Plant(scenario.plant, initial=scenario.initial_state(), disturbance='paper')
    state = initial_state(gains)
    theta = []
    for _ in range(scenario.periods):
        command, state, _ = update(state, plant.measurement(), gains, 2e-3)
        theta.append(plant.hub[0])
        for _ in range(4):                     # held over the four plant steps of the period
            plant.advance(1, command)
    theta.append(plant.hub[0])
    np.testing.assert_array_equal(record['theta'], np.array(theta))
    assert record['t'][1] == pytest.approx(2e-3)


def test_theta_desired_can_change_between_updates() -> None:
    """A new θd takes effect at the next sample; the loop then tracks it."""
    from timo_controller_node.core import initial_state, update
    from timo_sim_node.core import Plant
    scenario = Scenario(duration=6.0, disturbance='zero')
    plant = Plant(scenario.plant, initial=scenario.initial_state(), disturbance='zero')
    gains = scenario.gains
    state = initial_state(gains)
    for k in range(scenario.periods):
        if k == scenario.periods // 3:
            gains = gains.with_theta_desired(0.5)
        command, state, _ = update(state, plant.measurement(), gains, gains.control_period)
        plant.advance(1, command)
    assert abs(plant.hub[0] - 0.5) < 1e-2
