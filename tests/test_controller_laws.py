"""Controller core (paper eqs. 8-27): laws by hand, signs, forward Euler, validation, purity.

Every expected number below is worked out by hand from the paper's equations in the test
itself; the code under test is never used to produce an expected value.
"""
import dataclasses
import math
import timeit

import numpy as np
import pytest

from timo_controller_node.core.gains import PAPER_GAINS, ControllerGains
from timo_controller_node.core.laws import (
    ControllerState,
    feedback_matrix,
    initial_state,
    update,
    update_reference,
)
from timo_msgs_py import layout

# Small gains with distinct values, so a swapped gain shows up in the result.
GAINS = ControllerGains(
    k1=2.0, k2=3.0, k3=5.0, k4=7.0, k5=11.0,
    adaptation_gain1=(2.0, 0.5), adaptation_gain2=(4.0, 0.25),
    chi1=0.1, chi2=0.2, chi3=0.3, iota1=0.5, iota2=0.25, iota3=0.125,
    theta_desired=1.0, link_length=2.0)
STATE = ControllerState(k_hat=1.0, m_hat=2.0, ei_hat=3.0, j_hat=0.5, ih_hat=4.0,
                        d1_hat=0.2, d2_hat=0.4, d3_hat=0.6)
SAMPLE = {
    'hub_angle': 1.5, 'hub_angle_rate': 0.25,
    'tip_deflection': 0.1, 'tip_deflection_rate': 0.5,
    'tip_slope': 0.2, 'tip_slope_rate': -0.4,
    'tip_rotation': 0.3, 'tip_rotation_rate': 0.1,
    'tip_rotation_slope': -0.6, 'tip_rotation_slope_rate': 0.8,
}


def measurement(**changes: float) -> np.ndarray:
    """The sample as a vector in layout.MEASUREMENT_FIELDS order (order never repeated here)."""
    values = {**SAMPLE, **changes}
    return np.array([values[name] for name in layout.MEASUREMENT_FIELDS], dtype=np.float64)


# By hand, for GAINS, STATE and SAMPLE:
#   e  = 1.5 - 1.0 = 0.5                           (14)
#   ẏ(l) = 0.5 + 2.0 * 0.25 = 1.0
#   ζ1 = 1.0 + 0.2 - 0.3 = 0.9                      (8)
#   ζ2 = -0.6 + 0.1 = -0.5                          (9)
#   ζ3 = 0.25 + 0.5 = 0.75                          (10)
#   Φ1 = [0.3 - 0.2, -0.4 - 0.1] = [0.1, -0.5]      (15)
#   Φ2 = [0.6, 0.8]                                 (16)
E, ZETA1, ZETA2, ZETA3 = 0.5, 0.9, -0.5, 0.75
#   u  = -(0.1*1 - 0.5*2) - 2*0.9 - 0.2 tanh 0.9 = 0.9 - 1.8 - 0.2 tanh 0.9
U = -0.9 - 0.2 * math.tanh(0.9)
#   γ1 = -3*0.75 - 4*0.25 - 5*0.5 - 7*0.25 - 0.6 tanh 0.75 = -7.5 - 0.6 tanh 0.75
GAMMA1 = -7.5 - 0.6 * math.tanh(0.75)
#   γ2 = -(0.6*3 + 0.8*0.5) - 11*(-0.5) - 0.4 tanh(-0.5) = 3.3 + 0.4 tanh 0.5
GAMMA2 = 3.3 + 0.4 * math.tanh(0.5)
RATES = ControllerState(
    k_hat=2.0 * (0.1 * 0.9 - 0.1 * 1.0),              # -0.02    (22)
    m_hat=0.5 * (-0.5 * 0.9 - 0.1 * 2.0),             # -0.325
    ei_hat=4.0 * (0.6 * -0.5 - 0.2 * 3.0),            # -3.6     (24)
    j_hat=0.25 * (0.8 * -0.5 - 0.2 * 0.5),            # -0.125
    ih_hat=0.25 * 0.75 - 0.3 * 4.0,                   # -1.0125  (23)
    d1_hat=-0.5 * 0.2 + 0.9 * math.tanh(0.9),         # (25)
    d2_hat=-0.25 * 0.4 + 0.5 * math.tanh(0.5),        # (26)
    d3_hat=-0.125 * 0.6 + 0.75 * math.tanh(0.75),     # (27)
)


def test_hand_values_of_the_rates_are_what_the_comments_say():
    """Guard on the arithmetic above: the rates written as products equal the decimals."""
    assert RATES.k_hat == pytest.approx(-0.02)
    assert RATES.m_hat == pytest.approx(-0.325)
    assert RATES.ei_hat == pytest.approx(-3.6)
    assert RATES.j_hat == pytest.approx(-0.125)
    assert RATES.ih_hat == pytest.approx(-1.0125)


def test_intermediate_signals_by_hand():
    """e, ζ1, ζ2, ζ3 of eqs. (14), (8)-(10)."""
    _, _, diag = update(STATE, measurement(), GAINS, 0.01)
    assert diag.e == pytest.approx(E, rel=1e-14)
    assert diag.zeta1 == pytest.approx(ZETA1, rel=1e-14)
    assert diag.zeta2 == pytest.approx(ZETA2, rel=1e-14)
    assert diag.zeta3 == pytest.approx(ZETA3, rel=1e-14)


def test_commands_by_hand_in_layout_order():
    """u, γ1, γ2 of eqs. (11)-(13), with the estimates from *before* the update."""
    command, _, _ = update(STATE, measurement(), GAINS, 0.01)
    assert len(command) == layout.COMMAND_SIZE
    assert command[layout.TIP_FORCE] == pytest.approx(U, rel=1e-14)
    assert command[layout.HUB_TORQUE] == pytest.approx(GAMMA1, rel=1e-14)
    assert command[layout.TIP_TORQUE] == pytest.approx(GAMMA2, rel=1e-14)


def test_forward_euler_step_by_hand():
    """new estimate = estimate + period · rhs(estimate, sample), eqs. (22)-(27)."""
    period = 0.01
    _, new, _ = update(STATE, measurement(), GAINS, period)
    for name in ControllerState._fields:
        expected = getattr(STATE, name) + period * getattr(RATES, name)
        assert getattr(new, name) == pytest.approx(expected, rel=1e-14, abs=1e-16), name


def test_the_command_does_not_depend_on_the_period():
    """Zero-order hold rule: the command answers the sample with the old estimates."""
    c1, _, _ = update(STATE, measurement(), GAINS, 1e-3)
    c2, _, _ = update(STATE, measurement(), GAINS, 0.5)
    assert c1 == c2


@pytest.mark.parametrize('period', [0.0, -1e-3, math.nan, math.inf])
def test_bad_period_is_rejected(period):
    with pytest.raises(ValueError, match='period'):
        update(STATE, measurement(), GAINS, period)


def test_wrong_measurement_length_is_rejected():
    with pytest.raises(ValueError, match='measurement'):
        update(STATE, np.zeros(9), GAINS, 1e-3)


def test_accepts_list_and_tuple_measurements():
    m = measurement()
    ref = update(STATE, m, GAINS, 1e-3)
    assert update(STATE, m.tolist(), GAINS, 1e-3) == ref
    assert update(STATE, tuple(m.tolist()), GAINS, 1e-3) == ref


def _command(m: np.ndarray, state: ControllerState = STATE) -> np.ndarray:
    return np.array(update(state, m, GAINS, 1e-3)[0])


def _derivative(field: str, out: int, h: float = 1e-6) -> float:
    base = SAMPLE[field]
    up = _command(measurement(**{field: base + h}))[out]
    down = _command(measurement(**{field: base - h}))[out]
    return (up - down) / (2 * h)


def test_u_opposes_zeta1():
    """ω̇(l) enters only ζ1: ∂u/∂ω̇(l) = −(k1 + D̂1 sech² ζ1) < 0 (eq. 11)."""
    d = _derivative('tip_deflection_rate', layout.TIP_FORCE)
    assert d == pytest.approx(-(2.0 + 0.2 * (1 - math.tanh(0.9) ** 2)), rel=1e-8)
    assert d < 0


def test_gamma2_opposes_zeta2():
    """φ̇(l) enters γ2 only through ζ2: ∂γ2/∂φ̇(l) = −(k5 + D̂2 sech² ζ2) < 0 (eq. 13)."""
    d = _derivative('tip_rotation_rate', layout.TIP_TORQUE)
    assert d == pytest.approx(-(11.0 + 0.4 * (1 - math.tanh(0.5) ** 2)), rel=1e-8)
    assert d < 0


def test_gamma1_opposes_zeta3_and_e():
    """θ enters γ1 through e and ζ3: ∂γ1/∂θ = −(k2 + k3 + D̂3 sech² ζ3) < 0 (eq. 12);
    θ̇ through ζ3, Îh θ̇ and k4 θ̇: ∂γ1/∂θ̇ = −(k2 + Îh + k4 + D̂3 sech² ζ3) < 0."""
    sech2 = 1 - math.tanh(0.75) ** 2
    assert _derivative('hub_angle', layout.HUB_TORQUE) == pytest.approx(
        -(3.0 + 5.0 + 0.6 * sech2), rel=1e-8)
    assert _derivative('hub_angle_rate', layout.HUB_TORQUE) == pytest.approx(
        -(3.0 + 4.0 + 7.0 + 0.6 * sech2), rel=1e-8)


def test_parameter_terms_cancel_tip_dynamics_with_true_values():
    """With P̂1 = [K, M], −Φ1·P̂1 = −K(φ−ω') − M(ω̇'−φ̇): by hand ∂u/∂ω̇'(l) = −M̂ = −2,
    and ∂γ2/∂φ̇'(l) = −Ĵ = −0.5 (the tip-inertia terms of (11), (13))."""
    assert _derivative('tip_slope_rate', layout.TIP_FORCE) == pytest.approx(-2.0, rel=1e-8)
    assert _derivative('tip_rotation_slope_rate', layout.TIP_TORQUE) == pytest.approx(
        -0.5, rel=1e-8)
    # ω(l) is measured but enters no law.
    assert _derivative('tip_deflection', layout.TIP_FORCE) == 0.0


def test_numpy_reference_agrees():
    """The fast float kernel and the readable numpy transcription agree to round-off."""
    rng = np.random.default_rng(1)
    for projection in (False, True):
        gains = dataclasses.replace(GAINS, project_inertia_estimates=projection)
        for _ in range(200):
            state = ControllerState(*rng.normal(size=8))
            m = rng.normal(size=layout.MEASUREMENT_SIZE)
            c_fast, s_fast, d_fast = update(state, m, gains, 0.01)
            c_ref, s_ref, d_ref = update_reference(state, m, gains, 0.01)
            np.testing.assert_allclose(c_fast, c_ref, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(s_fast, s_ref, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(d_fast, d_ref, rtol=1e-12, atol=1e-12)


def test_deterministic_bits():
    """A pure function: the same inputs give bit-identical outputs, and the inputs survive."""
    m = measurement()
    before = m.tobytes()
    a = update(STATE, m, GAINS, 5e-4)
    b = update(STATE, m.copy(), GAINS, 5e-4)
    assert np.array(a[0]).tobytes() == np.array(b[0]).tobytes()
    assert np.array(a[1]).tobytes() == np.array(b[1]).tobytes()
    assert np.array(a[2]).tobytes() == np.array(b[2]).tobytes()
    assert m.tobytes() == before


def test_projection_keeps_inertia_estimates_non_negative():
    """A sample with Φ1[1]ζ1 < 0 and Φ2[1]ζ2 < 0 drives M̂ and Ĵ down (eqs. 22, 24).
    Without projection (the default) they go negative; with it they stay >= 0."""
    assert PAPER_GAINS.project_inertia_estimates is False
    m = measurement()  # Φ1[1] ζ1 = -0.45, Φ2[1] ζ2 = -0.4
    for projection, expect_negative in ((False, True), (True, False)):
        gains = dataclasses.replace(GAINS, project_inertia_estimates=projection)
        state = initial_state(gains)
        lowest_m = lowest_j = 0.0
        for _ in range(2000):
            _, state, _ = update(state, m, gains, 1e-2)
            lowest_m, lowest_j = min(lowest_m, state.m_hat), min(lowest_j, state.j_hat)
        assert (lowest_m < 0) is expect_negative
        assert (lowest_j < 0) is expect_negative
        if projection:
            assert lowest_m == 0.0 and lowest_j == 0.0


def test_initial_state_and_paper_defaults():
    """SPEC.md scenario: all estimates 0, k = (50, 80, 200, 1, 1), Γ = I, χ = ι = 0.01."""
    g = PAPER_GAINS
    assert initial_state(g) == ControllerState(0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    assert (g.k1, g.k2, g.k3, g.k4, g.k5) == (50.0, 80.0, 200.0, 1.0, 1.0)
    assert g.adaptation_gain1 == g.adaptation_gain2 == (1.0, 1.0)
    assert {g.chi1, g.chi2, g.chi3, g.iota1, g.iota2, g.iota3} == {0.01}
    assert g.theta_desired == math.pi / 3 and g.control_period == 0.5e-3
    assert g.link_length == 1.0
    s = initial_state(dataclasses.replace(g, m_hat0=2.0, d3_hat0=0.5))
    assert s.p1_hat == (0.0, 2.0) and s.d_hat == (0.0, 0.0, 0.5)


POSITIVE = ['k1', 'k2', 'k3', 'k4', 'k5', 'chi1', 'chi2', 'chi3', 'iota1', 'iota2', 'iota3',
            'control_period', 'link_length']


@pytest.mark.parametrize('name', POSITIVE)
@pytest.mark.parametrize('bad', [0.0, -1.0, math.nan, math.inf])
def test_non_positive_or_non_finite_gain_is_rejected(name, bad):
    with pytest.raises(ValueError) as info:
        ControllerGains(**{name: bad})
    msg = str(info.value)
    assert msg.startswith(f'{name} = {bad!r} is out of range: must be')
    assert '> 0' in msg


def test_message_format_example():
    with pytest.raises(ValueError, match=r'^k5 = -1\.0 is out of range: must be > 0'):
        ControllerGains(k5=-1.0)


@pytest.mark.parametrize('name', ['theta_desired', 'k_hat0', 'm_hat0', 'ei_hat0', 'j_hat0',
                                  'ih_hat0', 'd1_hat0', 'd2_hat0', 'd3_hat0'])
def test_non_finite_value_is_rejected(name):
    with pytest.raises(ValueError, match=f'^{name} = nan is out of range: must be finite'):
        ControllerGains(**{name: math.nan})


@pytest.mark.parametrize('bad', [
    (1.0, 0.0), (-1.0, 1.0), (1.0, math.nan), (1.0, 2.0, 3.0),
    [[1.0, 0.0], [0.0, -1.0]],          # diagonal, not positive definite
    [[1.0, 0.5], [0.5, 1.0]],           # positive definite but not diagonal (paper: diagonal)
    [[1.0, 2.0], [2.0, 1.0]],           # neither
    'ab', 3.0,
])
@pytest.mark.parametrize('name', ['adaptation_gain1', 'adaptation_gain2'])
def test_bad_adaptation_gain_is_rejected(name, bad):
    with pytest.raises(ValueError, match=f'^{name} = .* is out of range: must be'):
        ControllerGains(**{name: bad})


def test_adaptation_gain_accepts_diagonal_matrix():
    g = ControllerGains(adaptation_gain1=np.diag([2.0, 3.0]), adaptation_gain2=[[4.0, 0], [0, 5]])
    assert g.adaptation_gain1 == (2.0, 3.0) and g.adaptation_gain2 == (4.0, 5.0)


def test_replace_theta_desired_is_validated():
    g = PAPER_GAINS.with_theta_desired(0.25)
    assert g.theta_desired == 0.25 and dataclasses.replace(PAPER_GAINS, theta_desired=0.5)
    with pytest.raises(ValueError, match='theta_desired'):
        dataclasses.replace(PAPER_GAINS, theta_desired=math.inf)
    with pytest.raises(dataclasses.FrozenInstanceError):
        g.k1 = 3.0  # type: ignore[misc]


def test_bool_is_not_a_gain():
    with pytest.raises(ValueError, match='k1'):
        ControllerGains(k1=True)
    with pytest.raises(ValueError, match='project_inertia_estimates'):
        ControllerGains(project_inertia_estimates=1)


def test_feedback_matrix_is_the_jacobian_at_the_set_point():
    """F of the frozen-estimate linearisation equals the finite-difference Jacobian of the
    command at θ = θd, every other measurement 0 (ζ = 0, where tanh(ζ)D̂ ≈ D̂ζ)."""
    f = feedback_matrix(GAINS, STATE)
    x0 = np.zeros(layout.MEASUREMENT_SIZE)
    x0[layout.HUB_ANGLE] = GAINS.theta_desired
    h = 1e-6
    jac = np.zeros_like(f)
    for j in range(layout.MEASUREMENT_SIZE):
        dx = np.zeros(layout.MEASUREMENT_SIZE)
        dx[j] = h
        jac[:, j] = (_command(x0 + dx) - _command(x0 - dx)) / (2 * h)
    np.testing.assert_allclose(f, jac, rtol=1e-7, atol=1e-7)
    # By hand, two entries: ∂u/∂ω̇(l) = −(k1 + D̂1) = −2.2; ∂γ1/∂θ = −(k2 + k3 + D̂3) = −8.6.
    assert f[layout.TIP_FORCE, layout.TIP_DEFLECTION_RATE] == pytest.approx(-2.2)
    assert f[layout.HUB_TORQUE, layout.HUB_ANGLE] == pytest.approx(-8.6)


def test_update_is_cheap():
    """Budget: <= 15 µs per update in plain Python (38000 per scenario); checked loosely."""
    m = measurement()
    n = 5000
    per_call = min(timeit.repeat(lambda: update(STATE, m, PAPER_GAINS, 5e-4),
                                 number=n, repeat=3)) / n
    assert per_call < 30e-6, f'{per_call * 1e6:.1f} µs per update'
