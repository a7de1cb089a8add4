"""The paper's sufficient conditions (44)-(53), the bounds of (54)-(60), and the linearised
closed loop. Expected numbers are worked out by hand from the printed formulas."""
import dataclasses
import json
import math
import types

import numpy as np
import pytest

from timo_controller_node.core.gains import PAPER_GAINS, ControllerGains
from timo_controller_node.core.laws import ControllerState
from timo_controller_node.core.stability import (
    PAPER_PLANT,
    PlantConstants,
    check_conditions,
    closed_loop_eigenvalues,
    conforming_gains,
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
