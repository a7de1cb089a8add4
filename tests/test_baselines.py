"""The baseline controllers (timo_controller_node.core.baselines) on the paper's scenario.

Oracles:

- the plant itself: each baseline closes the loop against ``Plant.advance`` /
  ``Plant.measurement`` (the Python loop) and against the plant's compiled kernel and
  observers (a small compiled loop here, the batch loop's order of operations: sample,
  answer, hold); the energy E of SPEC.md, the tip deflection ω(l) and e = θ − θd are read from
  the plant, not from the controller;
- bit for bit: the Python ``step`` and the compiled ``step`` of each baseline give equal
  commands (``np.array_equal``) over a closed-loop run, the compiled form over the whole 19 s;
- the linear closed loop: the one-period map of the FD model (the shadow twin's
  linearisation) closed by the static laws has every eigenvalue inside the unit circle, for
  the chosen gains and for gains far from them (the laws are dissipative: Morgül 1991; the
  check Marchand & McDevitt 2013 ask for), and the LQG's design reports both of its loops
  stable (separation: A − BK and (I − LC)A).
"""
from __future__ import annotations

import math

import numpy as np
import pytest
from numba import njit

from timo_controller_node.core import baselines
from timo_controller_node.core.baselines import BASELINES as CORE_BASELINES
from timo_controller_node.core.baselines import PDBoundary
from timo_msgs_py import layout
from timo_offline.lqg import LQG, lqg_design
from timo_sim_node.core import Plant, PlantParameters
from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import energy_into, measure_into
from timo_sim_node.core.run import RunSettings

BASELINES = {**CORE_BASELINES, 'lqg': LQG}
THETA_D = math.pi / 3
TC = 5e-4


@njit(cache=True)
def _compiled_loop(step, w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                   dt, steps, dist, beam_m, beam_j, tip_mass, tip_inertia, hub_inertia, x, p,
                   period, meas, cmd, energy):  # pragma: no cover - compiled
    """Sample y_k, answer c_k with ``step``, hold it over ``steps`` plant steps (the batch
    loop's order); E(t_k) into ``energy``."""
    acc = np.zeros((2, w.shape[0]))
    scratch = np.zeros((3, w.shape[0]))
    parts = np.zeros(7)
    count = meas.shape[0]
    for k in range(count):
        y = meas[k]
        measure_into(w, phi, v, phid, hub, z, dz, y)
        energy_into(w, phi, v, phid, hub, dz, beam_m, beam_j, bending, shear, tip_mass,
                    tip_inertia, hub_inertia, scratch, parts)
        total = 0.0 + parts[0]           # left to right, as Python's sum in Plant.energy
        for i in range(1, 7):
            total += parts[i]
        energy[k] = total
        c = cmd[k]
        step(k * period, y, x, p, c)
        if k + 1 < count:
            advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, False,
                    dt, c, dist[k * steps:k * steps + steps + 1], acc)


def _plant(params: PlantParameters | None = None) -> tuple[Plant, RunSettings]:
    p = params or PlantParameters()
    run = RunSettings(time_step=p.time_step)
    return Plant(p, initial=run.initial_state(p), disturbance=run.disturbance_function()), run


def run_compiled_baseline(cls: type, params: dict | None = None, duration: float = 19.0,
                          plant_params: PlantParameters | None = None) -> dict:
    """The paper's scenario closed by ``cls.compiled``: t, y (K, 10), c (K, 3), E (K,)."""
    plant, run = _plant(plant_params)
    pp = plant.params
    count = round(duration / TC) + 1
    steps = round(TC / pp.time_step)
    dist = np.ascontiguousarray(
        plant.disturbance(np.arange((count - 1) * steps + 1) * pp.time_step))
    values = baselines.resolve_parameters(cls.parameters, params)
    form = cls.compiled
    x = np.ascontiguousarray(form.initial_state(values, TC), dtype=np.float64)
    if x.size == 0:
        x = np.zeros(1)
    p = np.ascontiguousarray(form.parameter_vector(values, TC), dtype=np.float64)
    out = {'t': np.arange(count) * TC, 'y': np.zeros((count, 10)), 'c': np.zeros((count, 3)),
           'E': np.zeros(count)}
    dz = plant._dz
    beam_m = np.full(plant.z.size, pp.mass_per_length * dz)
    beam_m[0] = beam_m[-1] = 0.5 * pp.mass_per_length * dz
    beam_j = beam_m * (pp.rotary_inertia / pp.mass_per_length)
    _compiled_loop(form.step, plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z,
                   plant._inv_m, plant._inv_j, plant._inv_hub, dz, pp.bending_stiffness,
                   pp.shear_stiffness, pp.time_step, steps, dist, beam_m, beam_j, pp.tip_mass,
                   pp.tip_inertia, pp.hub_inertia, x, p, TC, out['y'], out['c'], out['E'])
    return out


def run_python_baseline(cls: type, params: dict | None = None, duration: float = 19.0
                        ) -> dict:
    """The same loop through ``Plant.advance`` and the Python ``step``."""
    plant, run = _plant()
    count = round(duration / TC) + 1
    controller = cls(baselines.resolve_parameters(cls.parameters, params), TC)
    y_all, c_all, energy = np.zeros((count, 10)), np.zeros((count, 3)), np.zeros(count)
    for k in range(count):
        y = plant.measurement()
        y_all[k] = y
        energy[k] = plant.energy().total
        c = controller.step(k * TC, y)
        c_all[k] = c
        if k + 1 < count:
            plant.advance(run.steps_per_period, c)
    return {'t': np.arange(count) * TC, 'y': y_all, 'c': c_all, 'E': energy}


def _late(run: dict) -> dict[str, float]:
    """Late window [10, 19] s (the report's), early [0, 2] s."""
    t, y = run['t'], run['y']
    late, early = t >= 10.0 - 1e-9, t <= 2.0
    e = y[:, layout.HUB_ANGLE] - THETA_D
    w = y[:, layout.TIP_DEFLECTION]
    return {'tip_rms_late': float(np.sqrt(np.mean(w[late] ** 2))),
            'tip_rms_early': float(np.sqrt(np.mean(w[early] ** 2))),
            'e_final': float(abs(e[-1])), 'e_rms_late': float(np.sqrt(np.mean(e[late] ** 2))),
            'energy_initial': float(run['E'][0]), 'energy_late_max': float(run['E'][late].max())}


@pytest.fixture(scope='module')
def paper_runs() -> dict[str, dict]:
    return {name: run_compiled_baseline(cls) for name, cls in BASELINES.items()}


# --- bit for bit --------------------------------------------------------------------------

@pytest.mark.parametrize('name, duration', [('zero', 2.0), ('pd', 19.0),
                                            ('pd_boundary', 19.0), ('lqg', 3.0)])
def test_python_step_equals_compiled_step_bit_for_bit(name, duration, paper_runs):
    """The Python loop (Plant.advance + step) and the compiled loop (kernel + compiled step)
    give the same measurements and commands, bit for bit: the whole 19 s where the Python
    step is cheap, the first seconds for the LQG (its Python step is ~90 numpy operations a
    period), against the compiled run of the whole 19 s."""
    cls = BASELINES[name]
    python = run_python_baseline(cls, duration=duration)
    compiled = paper_runs[name]
    rows = python['t'].size
    assert np.array_equal(python['c'], compiled['c'][:rows])
    assert np.array_equal(python['y'], compiled['y'][:rows])
    assert np.array_equal(python['E'], compiled['E'][:rows])
    if name != 'zero':
        assert np.any(python['c'] != 0.0)


def test_lqg_state_is_the_compiled_state_names():
    """``state()`` after a step is x[:3] of the compiled state under its state_names."""
    plant, _ = _plant()
    controller = LQG({}, TC)
    form = LQG.compiled
    x = form.initial_state({}, TC)
    p = form.parameter_vector({}, TC)
    u = np.zeros(3)
    for k in range(5):
        y = plant.measurement()
        c = controller.step(k * TC, y)
        form.step(k * TC, y, x, p, u)
        assert np.array_equal(np.array(c), u)
        assert list(controller.state()) == list(form.state_names)
        assert np.array_equal(np.array(list(controller.state().values())), x[:3])
        plant.advance(1, c)
    controller.reset()
    assert np.array_equal(controller.estimate, form.initial_state({}, TC))


# --- the paper's scenario -------------------------------------------------------------------

def test_zero_is_the_open_loop(paper_runs):
    """The open loop: no command, θ drifts away from θd (the free hub under d3) and the link
    keeps ringing: the reference the others are read against."""
    run = paper_runs['zero']
    m = _late(run)
    assert np.all(run['c'] == 0.0)
    assert m['e_rms_late'] > 0.1
    assert m['tip_rms_late'] > 0.2


def test_hub_pd_holds_the_hub_and_keeps_the_energy_bounded(paper_runs):
    """Hub PD: θ → θd within the disturbance's forced response (|e| late ≤ 5e-3 rad, from 0.1).
    It damps the link only through the hub (K = 2 N, a weak coupling): the energy does not
    grow (late mean within 10 % of the first half's, every value within 1.3 E(0); the
    disturbances keep putting work in) and the tip does not settle (no better than the open
    loop: what pd_boundary adds is the tip damping)."""
    run = paper_runs['pd']
    m = _late(run)
    assert m['e_final'] < 2e-3 and m['e_rms_late'] < 5e-3
    energy, late = run['E'], run['t'] >= 10.0 - 1e-9
    assert energy[late].mean() < 1.1 * energy[~late].mean()
    assert m['energy_late_max'] < 1.3 * m['energy_initial']
    assert m['tip_rms_late'] > 0.5 * _late(paper_runs['zero'])['tip_rms_late']


@pytest.mark.parametrize('name', ['pd_boundary', 'lqg'])
def test_boundary_baselines_stabilise_the_paper_scenario(name, paper_runs):
    """pd_boundary and lqg: the energy decays from its start (late E within 5 % of E(0), its
    late mean within 3 %: pd_boundary keeps ~1.7 %, in the FD grid's high modes that the tip
    damping hardly reaches), the tip deflection late is a few mm at most (< 1 % of its early
    RMS), θ → θd (|e(19)| < 2e-3 rad from 0.1), and the inputs stay bounded (u_m = 20 N is
    the paper's scale: peaks within a few times that)."""
    run = paper_runs[name]
    m = _late(run)
    assert m['energy_late_max'] < 0.05 * m['energy_initial']
    assert run['E'][run['t'] >= 10.0 - 1e-9].mean() < 0.03 * m['energy_initial']
    assert m['tip_rms_late'] < 0.01 * m['tip_rms_early']
    assert m['tip_rms_late'] < 3e-3
    assert m['e_final'] < 2e-3 and m['e_rms_late'] < 2e-3
    assert np.all(np.isfinite(run['c'])) and np.abs(run['c']).max() < 100.0


def test_documented_numbers(paper_runs):
    """The late tip RMS and |e(19)| the docstrings and the README quote (3 digits)."""
    got = {name: _late(run) for name, run in paper_runs.items()}
    assert f"{got['pd_boundary']['tip_rms_late']:.3e}" == '1.384e-03'
    assert f"{got['pd_boundary']['e_final']:.3e}" == '3.179e-04'
    assert f"{got['lqg']['tip_rms_late']:.3e}" == '3.354e-04'
    assert f"{got['lqg']['e_final']:.3e}" == '7.195e-04'


# --- the linear closed loop -----------------------------------------------------------------

def _static_gain(cls: type, params: dict) -> np.ndarray:
    """G (3, 10) with c = G (y − θd e_θ) for a static law, read from its Python step."""
    controller = cls(baselines.resolve_parameters(cls.parameters, params), TC)
    base = np.zeros(10)
    base[layout.HUB_ANGLE] = controller.theta_desired
    c0 = np.array(controller.step(0.0, base))
    gain = np.zeros((3, 10))
    for i in range(10):
        y = base.copy()
        y[i] += 1.0
        gain[:, i] = np.array(controller.step(0.0, y)) - c0
    assert np.array_equal(c0, np.zeros(3))
    return gain


@pytest.mark.parametrize('cls, params', [
    (PDBoundary, {}),
    (PDBoundary, {'c1': 100.0, 'c2': 10.0}),
    (PDBoundary, {'c1': 0.5, 'c2': 0.05, 'kp': 10.0, 'kd': 5.0}),
    (baselines.HubPD, {}),
])
def test_static_laws_are_stable_on_the_linear_model(cls, params):
    """The one-period map A + B G C of the FD model (shadow twin's linearisation, exact for
    this linear model) closed by the law has no growing mode (θ − θd included): spectral
    radius < 1 for pd_boundary, for the chosen gains and far from them; ≤ 1 + 1e-12 for the
    hub PD, which leaves the flexible modes whose hub torque K dz Σγ vanishes undamped
    (|λ| = 1 to round-off: the tip is what must be damped)."""
    design = lqg_design({}, TC)            # its model: A, B, C of the shadow's linearisation
    closed = design.transition + design.inputs @ _static_gain(cls, params) @ design.observation
    radius = np.max(np.abs(np.linalg.eigvals(closed)))
    if cls is PDBoundary:
        assert radius < 1.0
    else:
        assert radius <= 1.0 + 1e-12


def test_lqg_design_is_stable_and_knows_the_plant():
    """Both loops of the LQG are stable (separation principle), and a design on another
    nominal plant is another design (it reads its plant keys)."""
    design = lqg_design({}, TC)
    assert design.regulator_radius < 1.0 and design.observer_radius < 1.0
    other = lqg_design({'tip_mass': 1.0}, TC)
    assert not np.array_equal(other.h, design.h)
    assert LQG.compiled.state_size({}) == design.state_size == 82


# --- parameters -----------------------------------------------------------------------------

@pytest.mark.parametrize('cls, name, value, text', [
    (PDBoundary, 'c1', -1.0, 'c1 = -1.0 is out of range: must be in [0, 1e+06] N s/m'),
    (PDBoundary, 'kq', 1.0, 'kq is not a parameter of this controller'),
    (baselines.HubPD, 'kp', math.nan, 'kp = nan is not a finite number'),
    (LQG, 'segments', 2.5, 'segments = 2.5 is out of range for the LQG'),
])
def test_bad_parameters_are_refused_with_their_name(cls, name, value, text):
    with pytest.raises(ValueError, match='^' + text.replace('[', r'\[').replace('+', r'\+')):
        cls({name: value}, TC)


def test_every_baseline_declares_what_the_plugin_api_reads():
    """Specs with default/low/high/unit/description, a compiled form with its four parts, a
    parameter vector of size >= 1, the state size the initial state has."""
    for cls in BASELINES.values():
        assert cls.__doc__ and len(cls.__doc__) > 200
        for entry in cls.parameters.values():
            assert set(entry) == {'default', 'low', 'high', 'unit', 'description'}
            assert entry['low'] <= entry['default'] <= entry['high']
        form = cls.compiled
        values = baselines.resolve_parameters(cls.parameters, {})
        assert form.parameter_vector(values, TC).size >= 1
        assert form.initial_state(values, TC).shape == (form.state_size(values),)
        assert hasattr(form.step, 'py_func')


@pytest.mark.parametrize('name', sorted(BASELINES))
def test_short_names_are_entry_points(name):
    """``zero``, ``pd``, ``pd_boundary``, ``lqg`` in the ``timo.controllers`` group load the
    classes (through the plug-in API's loader and its shape checks)."""
    from timo_controller_node.plugins import load_controller

    assert load_controller(name) is BASELINES[name]
