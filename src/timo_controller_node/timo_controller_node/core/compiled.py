"""Compiled port of the sampled control and adaptive laws, eqs. (8)-(27) (numba, cached).

:func:`update_into` is :func:`timo_controller_node.core.laws.update` transcribed line for line
for numba, so that a compiled loop (``timo_offline.batch_loop``) can call the controller
without returning to Python every period.  Every expression keeps the operation order of
``laws.update`` (Python evaluates ``a * b * c`` as ``(a * b) * c`` and so does this code;
numba does not contract ``a * b + c`` into a fused multiply-add without ``fastmath``), and
``math.tanh`` is the C library's ``tanh`` in both, so the two give the same bits.  The tests
compare them with ``np.array_equal``; ``laws.update`` stays the reference.

Arrays instead of objects: the gains are the float64 vector of :func:`gains_vector` (order
:data:`GAIN_VECTOR_FIELDS`), the estimates the float64 vector of ``ControllerState`` field order
(K̂, M̂, EÎ, Ĵ, Îh, D̂1, D̂2, D̂3), the measurement and command vectors the
``timo_msgs_py.layout`` orders.  The layout indices are read as compile-time constants: numba's
cache does not see a change of another module's globals, so changing the layout needs
``NUMBA_CACHE_DIR`` cleared (it has not changed since the contract was fixed).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_msgs_py.layout import (
    HUB_ANGLE,
    HUB_ANGLE_RATE,
    HUB_TORQUE,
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

#: Order of the gain vector read by :func:`update_into` (``project_inertia_estimates`` as 1.0/0.0).
GAIN_VECTOR_FIELDS: tuple[str, ...] = (
    'theta_desired', 'link_length', 'k1', 'k2', 'k3', 'k4', 'k5',
    'gamma1_k', 'gamma1_m', 'gamma2_ei', 'gamma2_j', 'chi1', 'chi2', 'chi3',
    'iota1', 'iota2', 'iota3', 'project_inertia_estimates',
)
GAIN_VECTOR_SIZE = len(GAIN_VECTOR_FIELDS)
STATE_SIZE = 8
DIAGNOSTICS_SIZE = 4


def gains_vector(gains: ControllerGains) -> NDArray[np.float64]:
    """The gains in :data:`GAIN_VECTOR_FIELDS` order (Γ1, Γ2 as their diagonals)."""
    g = gains
    return np.array([
        g.theta_desired, g.link_length, g.k1, g.k2, g.k3, g.k4, g.k5,
        g.adaptation_gain1[0], g.adaptation_gain1[1],
        g.adaptation_gain2[0], g.adaptation_gain2[1], g.chi1, g.chi2, g.chi3,
        g.iota1, g.iota2, g.iota3, 1.0 if g.project_inertia_estimates else 0.0,
    ], dtype=np.float64)


@njit(cache=True)
def update_into(state: NDArray[np.float64], m: NDArray[np.float64], g: NDArray[np.float64],
                period: float, command: NDArray[np.float64],
                diagnostics: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """One controller sample, in place: eqs. (8)-(16) into ``command``, then one forward-Euler
    step of (22)-(27) on ``state``.

    :param state: (8,) estimates before the sample (used in the command); overwritten with the
        estimates after it (M̂, Ĵ clamped at >= 0 when the projection flag of ``g`` is set).
    :param m: (10,) boundary measurement in ``MEASUREMENT_FIELDS`` order, SI units.
    :param g: (18,) gains of :func:`gains_vector`.
    :param period: Tc, s, the Euler step of the adaptive laws.
    :param command: (3,) output u (N), γ1 (N m), γ2 (N m) in ``COMMAND_FIELDS`` order.
    :param diagnostics: (4,) output e (rad), ζ1, ζ2, ζ3.
    """
    theta_rate = m[HUB_ANGLE_RATE]
    slope = m[TIP_SLOPE]
    rotation = m[TIP_ROTATION]
    rotation_rate = m[TIP_ROTATION_RATE]
    k_hat = state[0]
    m_hat = state[1]
    ei_hat = state[2]
    j_hat = state[3]
    ih_hat = state[4]
    d1_hat = state[5]
    d2_hat = state[6]
    d3_hat = state[7]
    theta_desired = g[0]
    link_length = g[1]
    k1 = g[2]
    k2 = g[3]
    k3 = g[4]
    k4 = g[5]
    k5 = g[6]

    e = m[HUB_ANGLE] - theta_desired                                          # (14)
    zeta1 = m[TIP_DEFLECTION_RATE] + link_length * theta_rate + slope - rotation  # (8)
    zeta2 = m[TIP_ROTATION_SLOPE] + rotation_rate                             # (9)
    zeta3 = theta_rate + e                                                    # (10)
    phi1_a = rotation - slope                                                 # (15)
    phi1_b = m[TIP_SLOPE_RATE] - rotation_rate
    phi2_a = -m[TIP_ROTATION_SLOPE]                                           # (16)
    phi2_b = m[TIP_ROTATION_SLOPE_RATE]
    tanh1 = math.tanh(zeta1)
    tanh2 = math.tanh(zeta2)
    tanh3 = math.tanh(zeta3)

    u = -(phi1_a * k_hat + phi1_b * m_hat) - k1 * zeta1 - tanh1 * d1_hat     # (11)
    gamma1 = (-k2 * zeta3 - ih_hat * theta_rate - k3 * e - k4 * theta_rate
              - tanh3 * d3_hat)                                               # (12)
    gamma2 = -(phi2_a * ei_hat + phi2_b * j_hat) - k5 * zeta2 - tanh2 * d2_hat  # (13)

    g11 = g[7]
    g12 = g[8]
    g21 = g[9]
    g22 = g[10]
    chi1 = g[11]
    chi2 = g[12]
    k_hat_n = k_hat + period * g11 * (phi1_a * zeta1 - chi1 * k_hat)          # (22)
    m_hat_n = m_hat + period * g12 * (phi1_b * zeta1 - chi1 * m_hat)
    ei_hat_n = ei_hat + period * g21 * (phi2_a * zeta2 - chi2 * ei_hat)       # (24)
    j_hat_n = j_hat + period * g22 * (phi2_b * zeta2 - chi2 * j_hat)
    ih_hat_n = ih_hat + period * (theta_rate * zeta3 - g[13] * ih_hat)        # (23)
    d1_hat_n = d1_hat + period * (zeta1 * tanh1 - g[14] * d1_hat)             # (25)
    d2_hat_n = d2_hat + period * (zeta2 * tanh2 - g[15] * d2_hat)             # (26)
    d3_hat_n = d3_hat + period * (zeta3 * tanh3 - g[16] * d3_hat)             # (27)
    if g[17] != 0.0:
        # Not in the paper (SPEC.md): a negative M̂ or Ĵ acts as negative tip inertia.
        if m_hat_n < 0.0:
            m_hat_n = 0.0
        if j_hat_n < 0.0:
            j_hat_n = 0.0

    command[TIP_FORCE] = u
    command[HUB_TORQUE] = gamma1
    command[TIP_TORQUE] = gamma2
    state[0] = k_hat_n
    state[1] = m_hat_n
    state[2] = ei_hat_n
    state[3] = j_hat_n
    state[4] = ih_hat_n
    state[5] = d1_hat_n
    state[6] = d2_hat_n
    state[7] = d3_hat_n
    diagnostics[0] = e
    diagnostics[1] = zeta1
    diagnostics[2] = zeta2
    diagnostics[3] = zeta3


#: Size of the state vector of :func:`paper_step`: the estimates used in the last command
#: (8), e and ζ1-3 of that sample (4), the estimates for the next sample (8).
PAPER_STEP_STATE_SIZE = 2 * STATE_SIZE + DIAGNOSTICS_SIZE
_NEXT = STATE_SIZE + DIAGNOSTICS_SIZE


def paper_initial_vector(gains: ControllerGains) -> NDArray[np.float64]:
    """x(0) of :func:`paper_step`: the initial estimates, e and ζ NaN (no sample yet)."""
    x = np.full(PAPER_STEP_STATE_SIZE, np.nan)
    estimates = np.array([gains.k_hat0, gains.m_hat0, gains.ei_hat0, gains.j_hat0,
                          gains.ih_hat0, gains.d1_hat0, gains.d2_hat0, gains.d3_hat0])
    x[:STATE_SIZE] = estimates
    x[_NEXT:] = estimates
    return x


def paper_parameter_vector(gains: ControllerGains) -> NDArray[np.float64]:
    """p of :func:`paper_step`: :func:`gains_vector` then Tc (19 entries)."""
    return np.append(gains_vector(gains), gains.control_period)


@njit(cache=True)
def paper_step(t: float, y: NDArray[np.float64], x: NDArray[np.float64],
               p: NDArray[np.float64], u: NDArray[np.float64]) -> None:  # pragma: no cover
    """The plug-in form of :func:`update_into` (``timo_controller_node.plugins`` protocol).

    ``x`` (20,): x[0:8] the estimates used in this command (copied from x[12:20], the held
    ones), x[8:12] e, ζ1-3 of this sample, x[12:20] the estimates after its Euler step; ``p``
    (19,): the gains vector then Tc.  The arithmetic is :func:`update_into`'s, so the bits are.
    """
    for i in range(STATE_SIZE):
        x[i] = x[_NEXT + i]
    update_into(x[_NEXT:], y, p[:GAIN_VECTOR_SIZE], p[GAIN_VECTOR_SIZE], u,
                x[STATE_SIZE:_NEXT])
