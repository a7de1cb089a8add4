"""The paper's sufficient conditions (44)-(53), the bounds of (54)-(60), and the linearised
closed loop. Expected numbers are worked out by hand from the printed formulas; the compiled
search of the free constants is compared with the Python reference search, and its SLSQP with
SciPy's C SLSQP (the code it ports)."""
import dataclasses
import json
import math
import types

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from timo_controller_node.core import slsqp_compiled
from timo_controller_node.core.gains import PAPER_GAINS, ControllerGains
from timo_controller_node.core.laws import ControllerState
from timo_controller_node.core.stability import (
    PAPER_PLANT,
    PlantConstants,
    check_conditions,
    closed_loop_eigenvalues,
    conforming_gains,
    search_free_constants,
)
from timo_msgs_py import layout

# Fixed free constants for hand checks.
FREE = {'beta': 0.01, 'mu': 0.25, 'delta1': 300.0, 'delta2': 10.0, 'delta3': 0.05,
        'delta4': 4.0, 'delta5': 0.02}
GAINS_800 = ControllerGains(k3=800.0, k5=10.0)


def test_paper_gains_fail_44():
    """SPEC.md: the paper's k5 = 1 < EI/2 = 5, so (44) fails with margin 1 − 5 = −4."""
    report = check_conditions(PAPER_PLANT, PAPER_GAINS)
    cond = report.condition('k5 - EI/2')
    assert cond.equation == '(44)' and cond.expression == 'k5 - EI/2 > 0'
    assert cond.value == -4.0 and not cond.holds and not cond.depends_on_free_constants
    assert report.condition('k1 - K/2').value == 49.0
    assert not report.all_hold
    assert report.decay_rate is None and report.c is None and report.ultimate_bound_v is None
    assert json.loads(json.dumps(report.to_dict())) == report.to_dict()


def test_conditions_by_hand_at_fixed_free_constants():
    """Paper plant (ρ=0.1, l=1, EI=10, Iρ=1, K=2), k3 = 800, k5 = 10, FREE:
    σ1 = 1 − 0.01·0.1/2 = 0.9995; σ2 = 1 − 0.01·2/0.05 − 0.01·2/2 = 0.59;
    σ3 = 5 − 0.01/2 = 4.995; σ4 = 5 − 0.05 − 0.25·0.01·10/0.02 = 3.7;
    σ5 = 0.0005 − 0.0001 = 0.0004; σ6 = 0.005 − 0.0025 = 0.0025;
    σ7 = 0.05 − 0.001 − 0.06 + 0.025 − 0.0005 = 0.0135;
    σ8 (printed) = 0.01 − 0.01·0.75/4 − 2/300; (45) 1 − 0.01 = 0.99, 800 − 600 = 200;
    β1 = 2·0.01·max(0.2, 1.25, 1 + 0.25 + 1.4)/0.1 = 0.53, λ1 = 0.47."""
    r = check_conditions(PAPER_PLANT, GAINS_800, free_constants=FREE)
    expected = {
        'k1 - K/2': 49.0, 'k5 - EI/2': 5.0, 'k4 - beta*rho*l*delta2': 0.99,
        'k3 - K*delta1': 200.0, 'sigma1': 0.9995, 'sigma2': 0.59, 'sigma3': 4.995,
        'sigma4': 3.7, 'sigma5': 0.0004, 'sigma6': 0.0025, 'sigma7': 0.0135,
        'sigma8': 0.01 - 0.001875 - 2 / 300, 'lambda1': 0.47,
    }
    assert [c.name for c in r.conditions] == list(expected)
    for name, value in expected.items():
        assert r.condition(name).value == pytest.approx(value, rel=1e-12), name
    assert r.all_hold
    assert r.beta1 == pytest.approx(0.53) and r.lambda2 == pytest.approx(1.53)
    # λ3 = min(2σ5/ρ = 0.008, 2σ6/Iρ = 0.005, 2σ7/EI = 0.0027, 2σ8/K = 0.00145833,
    #          49, 100, 160, (1600 − 1200)/801, χ = ι = 0.01) = 2σ8/K.
    lam3 = 0.01 - 0.001875 - 2 / 300
    assert r.lambda3 == pytest.approx(lam3) and r.lambda3_limiting_term == '2*sigma8/K'
    assert r.decay_rate == pytest.approx(lam3 / 1.53)
    # c = [ι(D1² + D2² + D3²) + χ1(K² + M²) + χ2(EI² + J²) + χ3 Ih²]/2
    #   = [0.01·1.5 + 0.01·8 + 0.01·100.01 + 0.01·1]/2 = 0.55255
    assert r.c == pytest.approx(0.55255)
    v_inf = 0.55255 / (lam3 / 1.53)
    assert r.ultimate_bound_v == pytest.approx(v_inf)
    assert r.ultimate_bound_deflection == pytest.approx(math.sqrt(28 / (10 * 0.47) * v_inf))
    assert r.ultimate_bound_rotation == pytest.approx(math.sqrt(2 / (10 * 0.47) * v_inf))
    assert r.ultimate_bound_angle_error == pytest.approx(math.sqrt(2 / (801 * 0.47) * v_inf))


def test_sigma8_variants():
    """Printed (53) lacks K in β|1−μ|/δ4; the K-consistent form 0.01 − 0.00375 − 2/300 < 0."""
    r = check_conditions(PAPER_PLANT, GAINS_800, free_constants=FREE,
                         sigma8_variant='consistent')
    assert r.condition('sigma8').value == pytest.approx(0.01 - 0.00375 - 2 / 300)
    assert not r.condition('sigma8').holds and not r.all_hold
    with pytest.raises(ValueError, match='sigma8_variant'):
        check_conditions(PAPER_PLANT, GAINS_800, free_constants=FREE, sigma8_variant='x')


def test_conforming_gains_satisfy_every_condition():
    g = conforming_gains()
    assert (g.k1, g.k3, g.k4, g.k5) == (50.0, 800.0, 1.0, 10.0)
    r = check_conditions(PAPER_PLANT, g)          # (its speed: bench/sweep.py, not a test)
    assert r.all_hold and r.worst_relative_margin > 0
    assert 0 < r.decay_rate < math.inf and 0 < r.c < math.inf
    assert 0 < r.lambda1 < 1 and r.lambda2 == pytest.approx(2 - r.lambda1)
    for bound in (r.ultimate_bound_v, r.ultimate_bound_deflection, r.ultimate_bound_rotation,
                  r.ultimate_bound_angle_error):
        assert 0 < bound < math.inf
    d = r.to_dict()
    assert json.loads(json.dumps(d)) == d
    assert {c['name'] for c in d['conditions']} >= {'sigma1', 'sigma8', 'lambda1'}


def test_search_is_deterministic_and_finds_the_hand_feasible_region():
    a = check_conditions(PAPER_PLANT, GAINS_800, seed=3)
    b = check_conditions(PAPER_PLANT, GAINS_800, seed=3)
    assert a.to_dict() == b.to_dict()
    # k3 = 300 > 2/0.0165·K ≈ 243 (see conforming_gains): feasible, though not by much.
    assert check_conditions(PAPER_PLANT, ControllerGains(k3=300.0, k5=10.0)).all_hold
    # The paper's k3 = 200 cannot meet (45) and (53) together whatever β, μ, δ are.
    r = check_conditions(PAPER_PLANT, ControllerGains(k5=10.0))
    assert not r.all_hold and r.condition('k5 - EI/2').holds


# --- the compiled search against the reference -----------------------------------------------

def _with_delta2_rule(plant: PlantConstants, gains: ControllerGains, free: dict,
                      worst: float) -> dict:
    """The reference's free constants with the compiled search's rule for δ2 where the
    conditions cannot all hold: δ2 = √(2 k4/(β ρ)), where (45) k4 − βρlδ2 and σ5 (50), the only
    conditions with δ2, have equal margins."""
    if worst > 1e-6:
        return free
    delta2 = math.sqrt(2 * gains.k4 / (free['beta'] * plant.mass_per_length))
    return {**free, 'delta2': min(max(delta2, 1e-6), 1e6)}


def _log_uniform(low: float, high: float):
    return st.floats(math.log(low), math.log(high)).map(math.exp)


_PLANTS = st.builds(
    lambda factors, length: PlantConstants(
        **{name: getattr(PAPER_PLANT, name) * f for name, f in factors.items()}, length=length),
    st.fixed_dictionaries({name: st.floats(0.5, 1.5) for name in (
        'mass_per_length', 'tip_mass', 'bending_stiffness', 'rotary_inertia', 'tip_inertia',
        'hub_inertia', 'shear_stiffness')}),
    st.floats(0.5, 1.5))
_GAINS = st.builds(ControllerGains, k1=_log_uniform(0.5, 200.0), k3=_log_uniform(50.0, 3000.0),
                   k4=_log_uniform(0.1, 20.0), k5=_log_uniform(0.5, 40.0))


@settings(max_examples=12, deadline=None)
@given(plant=_PLANTS, gains=_GAINS)
def test_compiled_search_gives_the_reference_verdicts(plant, gains):
    """On random plants (±50 %, l in [0.5, 1.5]) and gains (k1, k3, k4, k5 over decades): the
    compiled search's verdict of every condition equals the Python reference search's with
    the δ2 rule, ``all_hold`` equals the plain reference's, and the worst margins agree.

    (Without the δ2 rule the reference's verdicts of (45)/(50) on failing sets are not a
    property of the inputs: on 120 such random sets a one-ulp change of its exp changed those
    of 7 sets and a second BLAS thread those of 11; with the rule, none.)"""
    compiled = check_conditions(plant, gains)
    free, worst = search_free_constants(plant, gains, backend='python')
    reference = check_conditions(plant, gains, free_constants=free)
    ruled = check_conditions(plant, gains,
                             free_constants=_with_delta2_rule(plant, gains, free, worst))
    assert [c.holds for c in compiled.conditions] == [c.holds for c in ruled.conditions]
    assert compiled.all_hold == reference.all_hold
    assert compiled.worst_relative_margin == pytest.approx(ruled.worst_relative_margin, abs=1e-3)
    assert (compiled.decay_rate is None) == (reference.decay_rate is None)


def test_compiled_search_is_deterministic_and_ignores_the_blas_threads():
    """The compiled search calls no BLAS: one or two OpenBLAS threads give the same bits (the
    reference's SLSQP ends elsewhere with two, see the README's sweep verdicts)."""
    from threadpoolctl import threadpool_limits

    gains = ControllerGains(k3=100.0)
    with threadpool_limits(limits=1, user_api='blas'):
        one = search_free_constants(PAPER_PLANT, gains)
    with threadpool_limits(limits=2, user_api='blas'):
        two = search_free_constants(PAPER_PLANT, gains)
    assert one == two == search_free_constants(PAPER_PLANT, gains)
    assert one[1] < 0            # k3 = 100 cannot satisfy (45) and (53): the δ2 rule applies
    free = one[0]
    # (45) k4 − βρlδ2 and σ5 (50) at the rule's δ2: the same relative margin
    r = check_conditions(PAPER_PLANT, gains, free_constants=free)
    assert r.condition('k4 - beta*rho*l*delta2').relative_margin == pytest.approx(
        r.condition('sigma5').relative_margin, rel=1e-12)


def _drive(step, state, n, m, fun, grad, cons, jac, x0, low, high, int_type):
    """The loop of scipy's _minimize_slsqp around one step function (SciPy's C or ours)."""
    x = np.clip(x0.copy(), low, high)
    xl, xu = np.full(n, low), np.full(n, high)
    mult = np.zeros(m + 2 * n + 2)
    c = np.zeros((m, n), order='F')
    d = np.zeros(m)
    work = np.zeros(slsqp_compiled.buffer_size(n, m))
    indices = np.zeros(m + 2 * n + 2, dtype=int_type)
    fx, g = fun(x), grad(x)
    c[:], d[:] = jac(x), cons(x)
    augmented = False
    while True:
        mode = step(state, fx, g, c, d, x, mult, xl, xu, work, indices)
        augmented |= mode[1]
        if mode[0] == 1:
            fx, d[:] = fun(x), cons(x)
        if mode[0] == -1:
            g, c[:] = grad(x), jac(x)
        if abs(mode[0]) != 1:
            return x, mode[0], augmented


def _scipy_step(state, fx, g, c, d, x, mult, xl, xu, work, indices):
    from scipy.optimize._slsqplib import slsqp  # SciPy's C SLSQP: the code ported

    slsqp(state, fx, g, c, d, x, mult, xl, xu, work, indices)
    return state['mode'], state['h4'] != 1.0


def _compiled_step(state, fx, g, c, d, x, mult, xl, xu, work, indices):
    sd, si = state
    slsqp_compiled.slsqp_step(sd, si, fx, g, c.ravel(order='F'), d, x, mult, xl, xu, work,
                              indices)
    return si[slsqp_compiled.SI_MODE], sd[slsqp_compiled.SD_H4] != 1.0


def test_compiled_slsqp_steps_as_scipys_c_slsqp():
    """The port of SciPy 1.17's SLSQP against SciPy's own C code, driven by the same loop on
    random problems: (a) a smooth convex objective with nonlinear inequality constraints and
    bounds, (b) a distance to a point subject to being inside several balls (mostly not
    intersecting: the linearised subproblem is inconsistent and the augmented branch runs).
    Exit modes agree and the end points agree to 1e-6 (the two sum in other orders: the
    paths agree to rounding, not to the bit)."""
    rng = np.random.default_rng(0)
    agree = augmented = 0
    for trial in range(120):
        n, m = int(rng.integers(2, 8)), int(rng.integers(1, 12))
        if trial % 2 == 0:
            q = rng.normal(size=(n, n))
            hess, lin = q @ q.T + 0.5 * np.eye(n), rng.normal(size=n)
            a, b, w = rng.normal(size=(m, n)), rng.normal(size=m) - 1.0, 0.3 * rng.normal(
                size=(m, n))

            def fun(x, hess=hess, lin=lin):
                return 0.5 * x @ hess @ x + lin @ x + 0.1 * np.sum(np.cos(x))

            def grad(x, hess=hess, lin=lin):
                return hess @ x + lin - 0.1 * np.sin(x)

            def cons(x, a=a, b=b, w=w):
                return a @ x - b + 0.2 * np.sin(w @ x)

            def jac(x, a=a, w=w):
                return a + 0.2 * np.cos(w @ x)[:, None] * w
        else:
            centres, radii = 2.0 * rng.normal(size=(m, n)), rng.uniform(0.3, 1.5, m)
            target = rng.normal(size=n)

            def fun(x, target=target):
                return float(np.sum((x - target) ** 2))

            def grad(x, target=target):
                return 2 * (x - target)

            def cons(x, centres=centres, radii=radii):
                return radii**2 - np.sum((x[None, :] - centres) ** 2, axis=1)

            def jac(x, centres=centres):
                return -2 * (x[None, :] - centres)
        x0 = 2.0 * rng.normal(size=n)
        state = {'acc': 1e-10, 'alpha': 0.0, 'f0': 0.0, 'gs': 0.0, 'h1': 0.0, 'h2': 0.0,
                 'h3': 0.0, 'h4': 0.0, 't': 0.0, 't0': 0.0, 'tol': 1e-9, 'exact': 0,
                 'inconsistent': 0, 'reset': 0, 'iter': 0, 'itermax': 100, 'line': 0,
                 'm': m, 'meq': 0, 'mode': 0, 'n': n}
        theirs = _drive(_scipy_step, state, n, m, fun, grad, cons, jac, x0, -4.0, 4.0,
                        np.int32)
        ours = _drive(_compiled_step, slsqp_compiled.new_state(n, m, 1e-10, 100), n, m, fun,
                      grad, cons, jac, x0, -4.0, 4.0, np.int64)
        augmented += theirs[2] and ours[2]
        agree += theirs[1] == ours[1] and bool(np.allclose(theirs[0], ours[0], atol=1e-6))
    assert augmented >= 40                 # the inconsistent-linearisation branch was run
    assert agree >= 117                    # a borderline line-search test may branch apart


def test_plant_duck_typing():
    """A mapping or any object with the plant's attribute names is accepted."""
    fields = dataclasses.asdict(PAPER_PLANT)
    ref = check_conditions(PAPER_PLANT, GAINS_800, free_constants=FREE).to_dict()
    assert check_conditions(fields, GAINS_800, free_constants=FREE).to_dict() == ref
    obj = types.SimpleNamespace(**fields, extra='ignored')
    assert check_conditions(obj, GAINS_800, free_constants=FREE).to_dict() == ref
    with pytest.raises(ValueError, match='tip_mass'):
        PlantConstants(tip_mass=-1.0)


# --- linearised closed loop -------------------------------------------------------------


def _hand_model(ih: float = 1.0, m: float = 2.0):
    """States x = [θ − θd, θ̇, v, z]: a rigid hub Ih θ̈ = γ1; a tip mass M v̇ = u whose v is
    measured as ω̇(l); an unseen, unforced z. ζ1 = v + l θ̇ couples the hub into u but u does
    not act on the hub, so A_cl is block-triangular and its eigenvalues are those of the
    blocks."""
    a = np.zeros((4, 4))
    a[0, 1] = 1.0
    b = np.zeros((4, 3))
    b[1, layout.HUB_TORQUE] = 1.0 / ih
    b[2, layout.TIP_FORCE] = 1.0 / m
    c = np.zeros((10, 4))
    c[layout.HUB_ANGLE, 0] = 1.0
    c[layout.HUB_ANGLE_RATE, 1] = 1.0
    c[layout.TIP_DEFLECTION_RATE, 2] = 1.0
    return types.SimpleNamespace(A=a, B=b, C=c)


def test_closed_loop_eigenvalues_analytic():
    """Hub: Ih ë + (k2 + Îh + k4 + D̂3) ė + (k2 + k3 + D̂3) e = 0 (eqs. 10, 12 linearised).
    Paper gains, Îh = D̂ = 0, Ih = 1: s² + 81 s + 280 = 0, s = (−81 ± √5441)/2.
    Tip: M v̇ = −k1 (v + l θ̇): eigenvalue −k1/M = −25. z: one trivial 0."""
    spec = closed_loop_eigenvalues(_hand_model(), PAPER_GAINS)
    root = math.sqrt(81.0**2 - 4 * 280.0)
    expected = [0.0, (-81 + root) / 2, -25.0, (-81 - root) / 2]
    np.testing.assert_allclose(spec.eigenvalues.real, expected, atol=1e-9)
    np.testing.assert_allclose(spec.eigenvalues.imag, 0.0, atol=1e-9)
    assert spec.n_trivial == 1
    assert spec.decay_rate == pytest.approx((81 - root) / 2)
    assert json.loads(json.dumps(spec.to_dict())) == spec.to_dict()


def test_closed_loop_eigenvalues_with_frozen_estimates():
    """Îh = 0.5, D̂3 = 0.2, D̂1 = 3: hub s² + 81.7 s + 280.2 = 0 with Ih = 1;
    tip −(50 + 3)/2 = −26.5."""
    est = ControllerState(0.0, 0.0, 0.0, 0.0, 0.5, 3.0, 0.0, 0.2)
    spec = closed_loop_eigenvalues(_hand_model(), PAPER_GAINS, est)
    b, k = 80 + 0.5 + 1 + 0.2, 80 + 200 + 0.2
    root = math.sqrt(b * b - 4 * k)
    np.testing.assert_allclose(
        np.sort(spec.eigenvalues.real), sorted([0.0, (-b + root) / 2, -26.5, (-b - root) / 2]),
        atol=1e-9)


def test_closed_loop_complex_pair():
    """Ih = 100: 100 s² + 81 s + 280 = 0 has a complex pair, Re = −0.405, decay 0.405."""
    spec = closed_loop_eigenvalues(_hand_model(ih=100.0), PAPER_GAINS)
    assert spec.decay_rate == pytest.approx(0.405)
    pair = spec.eigenvalues[np.abs(spec.eigenvalues.imag) > 0]
    np.testing.assert_allclose(np.abs(pair.imag), math.sqrt(4 * 100 * 280 - 81**2) / 200)


def test_closed_loop_rejects_bad_shapes():
    model = _hand_model()
    model.C = model.C[:9]
    with pytest.raises(ValueError, match='shapes'):
        closed_loop_eigenvalues(model, PAPER_GAINS)
