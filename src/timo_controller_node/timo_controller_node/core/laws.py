"""Boundary robust adaptive control laws of the paper, eqs. (8)-(27), sampled.

The controller is a pure function :func:`update` of (estimates, measurement, gains, period):
no hidden state, no plant parameter, no disturbance. It reads the boundary measurement in
``timo_msgs_py.layout.MEASUREMENT_FIELDS`` order and writes the command in
``timo_msgs_py.layout.COMMAND_FIELDS`` order (u, γ1, γ2).

Sampling rule (SPEC.md "Sampled control"): at sample k the command uses the estimates held
*before* the update, and the adaptive laws (22)-(27) are advanced over one control period with
forward Euler on the sampled signals,

    x̂[k+1] = x̂[k] + Tc · f(x̂[k], measurement[k]),

the command being held (zero-order hold) until the next sample.

:func:`update` is written with plain floats and ``math.tanh`` because it runs 38000 times per
scenario; :func:`update_reference` is a readable numpy transcription of the same equations that
the tests compare it against.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py.layout import (
    COMMAND_SIZE,
    HUB_ANGLE,
    HUB_ANGLE_RATE,
    HUB_TORQUE,
    MEASUREMENT_SIZE,
    TIP_DEFLECTION_RATE,
    TIP_FORCE,
    TIP_ROTATION,
    TIP_ROTATION_RATE,
    TIP_ROTATION_SLOPE,
    TIP_ROTATION_SLOPE_RATE,
    TIP_SLOPE,
    TIP_SLOPE_RATE,
    TIP_TORQUE,
)

from .gains import ControllerGains

_tanh = math.tanh


class ControllerState(NamedTuple):
    """Estimates of the adaptive controller (eqs. 17-18, 22-27); immutable, 8 floats.

    :ivar k_hat: K̂, shear stiffness estimate, N (first entry of P̂1, eq. 17).
    :ivar m_hat: M̂, tip mass estimate, kg (second entry of P̂1).
    :ivar ei_hat: EÎ, bending stiffness estimate, N m² (first entry of P̂2, eq. 18).
    :ivar j_hat: Ĵ, tip inertia estimate, kg m² (second entry of P̂2).
    :ivar ih_hat: Îh, hub inertia estimate, kg m² (eq. 23).
    :ivar d1_hat: D̂1, disturbance-bound estimate for d1, N (eq. 25).
    :ivar d2_hat: D̂2, for d2, N m (eq. 26).
    :ivar d3_hat: D̂3, for d3, N m (eq. 27).
    """

    k_hat: float
    m_hat: float
    ei_hat: float
    j_hat: float
    ih_hat: float
    d1_hat: float
    d2_hat: float
    d3_hat: float

    @property
    def p1_hat(self) -> tuple[float, float]:
        """P̂1 = [K̂, M̂]ᵀ (eq. 17)."""
        return (self.k_hat, self.m_hat)

    @property
    def p2_hat(self) -> tuple[float, float]:
        """P̂2 = [EÎ, Ĵ]ᵀ (eq. 18)."""
        return (self.ei_hat, self.j_hat)

    @property
    def d_hat(self) -> tuple[float, float, float]:
        """D̂ = [D̂1, D̂2, D̂3]."""
        return (self.d1_hat, self.d2_hat, self.d3_hat)

    def as_array(self) -> NDArray[np.float64]:
        """The 8 estimates as a float64 array, in field order."""
        return np.array(self, dtype=np.float64)


class ControllerDiagnostics(NamedTuple):
    """Intermediate signals of one sample, for analysis topics.

    :ivar e: hub angle error e = θ − θd (eq. 14), rad.
    :ivar zeta1: ζ1 = ẏ(l) + ω'(l) − φ(l) (eq. 8).
    :ivar zeta2: ζ2 = φ'(l) + φ̇(l) (eq. 9).
    :ivar zeta3: ζ3 = θ̇ + e (eq. 10).
    """

    e: float
    zeta1: float
    zeta2: float
    zeta3: float


def initial_state(gains: ControllerGains) -> ControllerState:
    """Initial estimates K̂0, M̂0, EÎ0, Ĵ0, Îh0, D̂1..3(0) taken from ``gains``."""
    return ControllerState(gains.k_hat0, gains.m_hat0, gains.ei_hat0, gains.j_hat0,
                           gains.ih_hat0, gains.d1_hat0, gains.d2_hat0, gains.d3_hat0)


def _check_period(period: float) -> None:
    if not 0.0 < period < math.inf:
        raise ValueError(f'period = {period!r} is out of range: must be finite and > 0')


def _as_floats(measurement: object) -> list[float]:
    # tolist() turns a numpy vector into Python floats in one call; arithmetic on numpy
    # scalars would cost several times more in this loop.
    values = measurement.tolist() if hasattr(measurement, 'tolist') else list(measurement)
    if len(values) != MEASUREMENT_SIZE:
        raise ValueError(
            f'measurement has {len(values)} entries: must have {MEASUREMENT_SIZE} '
            '(timo_msgs_py.layout.MEASUREMENT_FIELDS)')
    return values


def update(state: ControllerState, measurement: object, gains: ControllerGains,
           period: float) -> tuple[tuple[float, float, float], ControllerState,
                                   ControllerDiagnostics]:
    """One controller sample: command from eqs. (8)-(16), then one Euler step of (22)-(27).

    :param state: estimates before this sample (used in the command).
    :param measurement: boundary measurement, length 10, in ``MEASUREMENT_FIELDS`` order:
        θ, θ̇, ω(l), ω̇(l), ω'(l), ω̇'(l), φ(l), φ̇(l), φ'(l), φ̇'(l) (SI units).
    :param gains: controller gains; ``gains.link_length`` is the l of ẏ(l) = ω̇(l) + l θ̇.
    :param period: integration step of the adaptive laws, s (> 0; normally the control period).
    :return: ``(command, new_state, diagnostics)``; ``command`` is a 3-tuple of floats in
        ``COMMAND_FIELDS`` order (u [N], γ1 [N m], γ2 [N m]); ``new_state`` =
        ``state + period · f(state, measurement)`` (forward Euler), with M̂, Ĵ clamped at >= 0
        if ``gains.project_inertia_estimates``.
    :raises ValueError: if ``period`` is not finite and > 0, or the measurement length is wrong.
    """
    _check_period(period)
    m = _as_floats(measurement)
    theta_rate = m[HUB_ANGLE_RATE]
    slope = m[TIP_SLOPE]
    rotation = m[TIP_ROTATION]
    rotation_rate = m[TIP_ROTATION_RATE]
    k_hat, m_hat, ei_hat, j_hat, ih_hat, d1_hat, d2_hat, d3_hat = state
    g = gains

    e = m[HUB_ANGLE] - g.theta_desired                                        # (14)
    zeta1 = m[TIP_DEFLECTION_RATE] + g.link_length * theta_rate + slope - rotation  # (8)
    zeta2 = m[TIP_ROTATION_SLOPE] + rotation_rate                             # (9)
    zeta3 = theta_rate + e                                                    # (10)
    phi1_a = rotation - slope                                                 # (15)
    phi1_b = m[TIP_SLOPE_RATE] - rotation_rate
    phi2_a = -m[TIP_ROTATION_SLOPE]                                           # (16)
    phi2_b = m[TIP_ROTATION_SLOPE_RATE]
    tanh1 = _tanh(zeta1)
    tanh2 = _tanh(zeta2)
    tanh3 = _tanh(zeta3)

    u = -(phi1_a * k_hat + phi1_b * m_hat) - g.k1 * zeta1 - tanh1 * d1_hat    # (11)
    gamma1 = (-g.k2 * zeta3 - ih_hat * theta_rate - g.k3 * e - g.k4 * theta_rate
              - tanh3 * d3_hat)                                               # (12)
    gamma2 = -(phi2_a * ei_hat + phi2_b * j_hat) - g.k5 * zeta2 - tanh2 * d2_hat  # (13)

    # Forward Euler on (22)-(27); Γ diagonal, so Γ(Φᵀζ − χP̂) is entry by entry.
    g11, g12 = g.adaptation_gain1
    g21, g22 = g.adaptation_gain2
    chi1 = g.chi1
    chi2 = g.chi2
    k_hat_n = k_hat + period * g11 * (phi1_a * zeta1 - chi1 * k_hat)          # (22)
    m_hat_n = m_hat + period * g12 * (phi1_b * zeta1 - chi1 * m_hat)
    ei_hat_n = ei_hat + period * g21 * (phi2_a * zeta2 - chi2 * ei_hat)       # (24)
    j_hat_n = j_hat + period * g22 * (phi2_b * zeta2 - chi2 * j_hat)
    ih_hat_n = ih_hat + period * (theta_rate * zeta3 - g.chi3 * ih_hat)       # (23)
    d1_hat_n = d1_hat + period * (zeta1 * tanh1 - g.iota1 * d1_hat)           # (25)
    d2_hat_n = d2_hat + period * (zeta2 * tanh2 - g.iota2 * d2_hat)           # (26)
    d3_hat_n = d3_hat + period * (zeta3 * tanh3 - g.iota3 * d3_hat)           # (27)
    if g.project_inertia_estimates:
        # Not in the paper (SPEC.md): a negative M̂ or Ĵ acts as negative tip inertia.
        if m_hat_n < 0.0:
            m_hat_n = 0.0
        if j_hat_n < 0.0:
            j_hat_n = 0.0

    command = [0.0] * COMMAND_SIZE
    command[TIP_FORCE] = u
    command[HUB_TORQUE] = gamma1
    command[TIP_TORQUE] = gamma2
    return (tuple(command),  # type: ignore[return-value]
            ControllerState(k_hat_n, m_hat_n, ei_hat_n, j_hat_n, ih_hat_n,
                            d1_hat_n, d2_hat_n, d3_hat_n),
            ControllerDiagnostics(e, zeta1, zeta2, zeta3))


def update_reference(state: ControllerState, measurement: NDArray[np.float64],
                     gains: ControllerGains, period: float
                     ) -> tuple[NDArray[np.float64], ControllerState, ControllerDiagnostics]:
    """Readable numpy transcription of :func:`update` (same equations, vectors and matrices).

    Used as a test oracle; returns the command as a float64 array of shape (3,).
    """
    _check_period(period)
    x = np.asarray(measurement, dtype=np.float64).reshape(MEASUREMENT_SIZE)
    s = np.asarray(state, dtype=np.float64)
    p1_hat, p2_hat, ih_hat, d_hat = s[0:2], s[2:4], s[4], s[5:8]
    gamma_1 = np.diag(gains.adaptation_gain1)
    gamma_2 = np.diag(gains.adaptation_gain2)
    theta, theta_rate = x[HUB_ANGLE], x[HUB_ANGLE_RATE]
    y_rate_tip = x[TIP_DEFLECTION_RATE] + gains.link_length * theta_rate
    e = theta - gains.theta_desired
    zeta = np.array([y_rate_tip + x[TIP_SLOPE] - x[TIP_ROTATION],
                     x[TIP_ROTATION_SLOPE] + x[TIP_ROTATION_RATE],
                     theta_rate + e])
    phi_1 = np.array([x[TIP_ROTATION] - x[TIP_SLOPE], x[TIP_SLOPE_RATE] - x[TIP_ROTATION_RATE]])
    phi_2 = np.array([-x[TIP_ROTATION_SLOPE], x[TIP_ROTATION_SLOPE_RATE]])
    command = np.zeros(COMMAND_SIZE)
    command[TIP_FORCE] = -phi_1 @ p1_hat - gains.k1 * zeta[0] - np.tanh(zeta[0]) * d_hat[0]
    command[HUB_TORQUE] = (-gains.k2 * zeta[2] - ih_hat * theta_rate - gains.k3 * e
                           - gains.k4 * theta_rate - np.tanh(zeta[2]) * d_hat[2])
    command[TIP_TORQUE] = -phi_2 @ p2_hat - gains.k5 * zeta[1] - np.tanh(zeta[1]) * d_hat[1]
    iota = np.array([gains.iota1, gains.iota2, gains.iota3])
    rate = np.concatenate([
        gamma_1 @ phi_1 * zeta[0] - gains.chi1 * gamma_1 @ p1_hat,
        gamma_2 @ phi_2 * zeta[1] - gains.chi2 * gamma_2 @ p2_hat,
        [theta_rate * zeta[2] - gains.chi3 * ih_hat],
        -iota * d_hat + zeta * np.tanh(zeta),
    ])
    new = s + period * rate
    if gains.project_inertia_estimates:
        new[1] = max(new[1], 0.0)
        new[3] = max(new[3], 0.0)
    return (command, ControllerState(*(float(v) for v in new)),
            ControllerDiagnostics(float(e), *(float(z) for z in zeta)))


def feedback_matrix(gains: ControllerGains, estimates: ControllerState) -> NDArray[np.float64]:
    """Linearisation F of the command (11)-(13) at zero state with frozen estimates.

    With the estimates frozen the laws are linear in the measurement except for
    ``tanh(ζi) D̂i``, whose linearisation at ζi = 0 is ``D̂i ζi``. The hub angle enters as the
    error e = θ − θd, so F acts on the measurement *relative to the set point*: entry
    ``HUB_ANGLE`` of the measurement is taken to be e (the linear state's θ is measured from θd)
    and every other entry is the measured value itself. Then ``command ≈ F @ x_rel``.

    :return: F, shape (3, 10), rows in ``COMMAND_FIELDS`` order, columns in
        ``MEASUREMENT_FIELDS`` order.
    """
    g = gains
    l_ = g.link_length
    f = np.zeros((COMMAND_SIZE, MEASUREMENT_SIZE))
    # ζ1 = ω̇(l) + l θ̇ + ω'(l) − φ(l); ζ2 = φ'(l) + φ̇(l); ζ3 = θ̇ + e.
    zeta1 = np.zeros(MEASUREMENT_SIZE)
    zeta1[[TIP_DEFLECTION_RATE, HUB_ANGLE_RATE, TIP_SLOPE, TIP_ROTATION]] = [1.0, l_, 1.0, -1.0]
    zeta2 = np.zeros(MEASUREMENT_SIZE)
    zeta2[[TIP_ROTATION_SLOPE, TIP_ROTATION_RATE]] = [1.0, 1.0]
    zeta3 = np.zeros(MEASUREMENT_SIZE)
    zeta3[[HUB_ANGLE_RATE, HUB_ANGLE]] = [1.0, 1.0]
    # Φ1 P̂1 = K̂ (φ(l) − ω'(l)) + M̂ (ω̇'(l) − φ̇(l)); Φ2 P̂2 = −EÎ φ'(l) + Ĵ φ̇'(l).
    phi1_p1 = np.zeros(MEASUREMENT_SIZE)
    phi1_p1[[TIP_ROTATION, TIP_SLOPE]] = [estimates.k_hat, -estimates.k_hat]
    phi1_p1[[TIP_SLOPE_RATE, TIP_ROTATION_RATE]] = [estimates.m_hat, -estimates.m_hat]
    phi2_p2 = np.zeros(MEASUREMENT_SIZE)
    phi2_p2[[TIP_ROTATION_SLOPE, TIP_ROTATION_SLOPE_RATE]] = [-estimates.ei_hat, estimates.j_hat]
    e_row = np.zeros(MEASUREMENT_SIZE)
    e_row[HUB_ANGLE] = 1.0
    rate_row = np.zeros(MEASUREMENT_SIZE)
    rate_row[HUB_ANGLE_RATE] = 1.0
    f[TIP_FORCE] = -phi1_p1 - (g.k1 + estimates.d1_hat) * zeta1
    f[HUB_TORQUE] = (-(g.k2 + estimates.d3_hat) * zeta3 - (estimates.ih_hat + g.k4) * rate_row
                     - g.k3 * e_row)
    f[TIP_TORQUE] = -phi2_p2 - (g.k5 + estimates.d2_hat) * zeta2
    return f
