"""Baseline controllers for the Timoshenko manipulator, as controller plug-ins (no ROS import).

Each class is a plug-in of :mod:`timo_controller_node.plugins` (issue 25): a ``parameters``
spec (name -> default, bounds, unit, description), ``__init__(params, period)``,
``step(t, measurement) -> (u, γ1, γ2)`` with the measurement in
``timo_msgs_py.layout.MEASUREMENT_FIELDS`` order and the command in ``COMMAND_FIELDS`` order
(u tip force, γ1 hub torque, γ2 tip torque: eqs. 5-7), ``reset()``, ``state()``, and a
``compiled`` form for the batch loop: a numba ``step(t, y, x, p, u)`` (y (10,), x the state,
updated in place, p the parameter vector, u (3,) written) with ``state_size``,
``initial_state``, ``parameter_vector`` and ``state_names``.  The Python ``step`` and the
compiled ``step`` do the same floating-point operations in the same order, so they give the
same bits (tested over whole runs with ``np.array_equal``).

- ``zero``: the open loop, u = γ1 = γ2 = 0 (the paper's figs. 2-3);
- ``pd``: hub PD on e = θ − θd, γ1 = −kp e − kd θ̇, u = γ2 = 0;
- ``pd_boundary``: hub PD plus tip boundary damping (Morgül 1991), u = −c1 ẏ(l),
  γ2 = −c2 φ̇(l);
- ``lqg`` (:mod:`timo_offline.lqg`, not here: it builds its model from the plant's
  discretisation, and the controller package never imports the plant): LQR on the
  finite-difference model's one-period map with a steady-state Kalman observer from the ten
  boundary measurements (Cannon & Schmitz 1984); it knows the nominal plant.

How the gains were chosen, and the late tip RMS and |e(19)| they give on the paper's
scenario, are in each class's docstring: pd_boundary and lqg damp the link and hold the hub;
pd holds the hub and leaves the link ringing (it reaches the link only through the hub);
zero is the reference.  None of these laws saturates its output; the paper's u_m = 20 N,
γ1m = γ2m = 1 N m are not applied (SPEC.md), as for the paper's controller.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_msgs_py.layout import (
    HUB_ANGLE,
    HUB_ANGLE_RATE,
    TIP_DEFLECTION_RATE,
    TIP_ROTATION_RATE,
)

THETA_DESIRED = math.pi / 3
Spec = dict[str, dict[str, Any]]


def _param(default: float, low: float, high: float, unit: str, description: str
           ) -> dict[str, Any]:
    return {'default': float(default), 'low': float(low), 'high': float(high), 'unit': unit,
            'description': description}


def resolve_parameters(spec: Spec, params: Mapping[str, float] | None) -> dict[str, float]:
    """``params`` over the spec's defaults, checked: every value a finite float within its
    bounds; ValueError naming the parameter and its range (or the unknown name)."""
    values = {name: entry['default'] for name, entry in spec.items()}
    for name, value in (params or {}).items():
        if name not in spec:
            raise ValueError(f'{name} is not a parameter of this controller: must be one of '
                             f'{sorted(spec)}')
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                value):
            raise ValueError(f'{name} = {value!r} is not a finite number')
        low, high = spec[name]['low'], spec[name]['high']
        if not low <= value <= high:
            raise ValueError(f'{name} = {value!r} is out of range: must be in [{low:g}, '
                             f'{high:g}] {spec[name]["unit"]}'.rstrip())
        values[name] = float(value)
    return values


def _theta_desired() -> dict[str, Any]:
    # Not named theta_desired: the controller node and the scenario files route that name to
    # the paper's gains (timo compare gives the scenario's θd to every desired_angle).
    return _param(THETA_DESIRED, -100.0, 100.0, 'rad', 'θd, the desired hub angle')


# --- zero: the open loop --------------------------------------------------------------------

@njit(cache=True)
def zero_step(t: float, y: NDArray, x: NDArray, p: NDArray, u: NDArray
              ) -> None:  # pragma: no cover - compiled
    """u = γ1 = γ2 = 0."""
    u[0] = 0.0
    u[1] = 0.0
    u[2] = 0.0


class _ZeroCompiled:
    step = zero_step
    state_names: tuple[str, ...] = ()

    @staticmethod
    def state_size(params: Mapping[str, float]) -> int:
        return 0

    @staticmethod
    def initial_state(params: Mapping[str, float], period: float) -> NDArray[np.float64]:
        return np.zeros(0)

    @staticmethod
    def parameter_vector(params: Mapping[str, float], period: float) -> NDArray[np.float64]:
        return np.zeros(1)                # m >= 1 (the plug-in protocol); not read


class Zero:
    """The open loop, u = γ1 = γ2 = 0: the paper's figs. 2-3 (SPEC.md, "open-loop run").

    Not a controller one would use: the link is undamped and the hub is free (eq. 7 has no
    restoring term), so under the paper's disturbances θ drifts and the beam keeps ringing.
    It is the reference every other row of a comparison is read against.
    """

    parameters: Spec = {}
    compiled = _ZeroCompiled

    def __init__(self, params: Mapping[str, float] | None = None, period: float = 5e-4
                 ) -> None:
        resolve_parameters(self.parameters, params)
        self.period = float(period)

    def reset(self) -> None:
        pass

    def state(self) -> dict[str, float]:
        return {}

    def step(self, t: float, measurement: Sequence[float]) -> tuple[float, float, float]:
        return 0.0, 0.0, 0.0


# --- pd: hub PD ----------------------------------------------------------------------------

@njit(cache=True)
def hub_pd_step(t: float, y: NDArray, x: NDArray, p: NDArray, u: NDArray
                ) -> None:  # pragma: no cover - compiled
    """γ1 = −kp (θ − θd) − kd θ̇; p = (θd, kp, kd)."""
    e = y[HUB_ANGLE] - p[0]
    u[0] = 0.0
    u[1] = -p[1] * e - p[2] * y[HUB_ANGLE_RATE]
    u[2] = 0.0


def _vector_of(names: Sequence[str]):
    def parameter_vector(params: Mapping[str, float], period: float) -> NDArray[np.float64]:
        return np.array([float(params[name]) for name in names], dtype=np.float64)
    return staticmethod(parameter_vector)


class _HubPDCompiled(_ZeroCompiled):
    step = hub_pd_step
    parameter_vector = _vector_of(('desired_angle', 'kp', 'kd'))


class HubPD:
    """Hub PD on e = θ − θd (eq. 14): γ1 = −kp e − kd θ̇, u = γ2 = 0.

    The rigid-hub law every flexible-link study starts from; Luo & Guo (IEEE TAC 1997) add
    root-strain feedback to it and prove exponential stability for an Euler-Bernoulli arm.
    With V = E + ½ kp e² (E the energy of SPEC.md) the closed loop has
    dV/dt = −kd θ̇² + θ̇ d3 + ẏ(l) d1 + φ̇(l) d2: the hub is damped, the link only through its
    coupling to the hub (eq. 7), which is weak here (K = 2 N): the paper's initial shape
    rings for a long time, and so does the forced response to d1, d2.

    Gains: kp = 280 N m/rad, kd = 81 N m s/rad are the paper's hub loop (12) without its
    adaptive and observer terms, γ1 = −(k2 + k3) e − (k2 + k4) θ̇ with k2 = 80, k3 = 200,
    k4 = 1; a grid (kp, kd) ∈ {(50, 20), (100, 40), (200, 81), (400, 160), (280, 40),
    (280, 160)} on the paper's scenario moves the late tip RMS only within 0.37-0.41 m (the
    open loop's is 0.37 m): the hub PD cannot damp the link, so the hub loop is kept as the
    paper's.  Paper's scenario, 19 s: late tip RMS 0.406 m, |e(19)| 7.70e-4 rad; the energy
    stays near E(0) (the disturbances' work against no tip damping).  On the linear FD model
    some flexible modes keep |λ| = 1 to round-off: their hub torque K dz Σγ vanishes.
    """

    parameters: Spec = {
        'desired_angle': _theta_desired(),
        'kp': _param(280.0, 0.0, 1e6, 'N m/rad', 'hub angle gain'),
        'kd': _param(81.0, 0.0, 1e6, 'N m s/rad', 'hub rate gain'),
    }
    compiled = _HubPDCompiled

    def __init__(self, params: Mapping[str, float] | None = None, period: float = 5e-4
                 ) -> None:
        v = resolve_parameters(self.parameters, params)
        self.theta_desired, self.kp, self.kd = v['desired_angle'], v['kp'], v['kd']
        self.period = float(period)

    def reset(self) -> None:
        pass

    def state(self) -> dict[str, float]:
        return {}

    def step(self, t: float, measurement: Sequence[float]) -> tuple[float, float, float]:
        e = float(measurement[HUB_ANGLE]) - self.theta_desired
        return 0.0, -self.kp * e - self.kd * float(measurement[HUB_ANGLE_RATE]), 0.0


# --- pd_boundary: hub PD + tip boundary damping ----------------------------------------------

@njit(cache=True)
def pd_boundary_step(t: float, y: NDArray, x: NDArray, p: NDArray, u: NDArray
                     ) -> None:  # pragma: no cover - compiled
    """u = −c1 (ω̇(l) + l θ̇), γ1 = −kp e − kd θ̇, γ2 = −c2 φ̇(l); p = (θd, kp, kd, c1, c2, l)."""
    rate = y[HUB_ANGLE_RATE]
    e = y[HUB_ANGLE] - p[0]
    u[0] = -p[3] * (y[TIP_DEFLECTION_RATE] + p[5] * rate)
    u[1] = -p[1] * e - p[2] * rate
    u[2] = -p[4] * y[TIP_ROTATION_RATE]


class _PDBoundaryCompiled(_ZeroCompiled):
    step = pd_boundary_step
    parameter_vector = _vector_of(('desired_angle', 'kp', 'kd', 'c1', 'c2', 'length'))


class PDBoundary:
    """Hub PD plus tip boundary damping: γ1 = −kp e − kd θ̇, u = −c1 ẏ(l), γ2 = −c2 φ̇(l).

    Morgül (Int. J. Control 1991) stabilises a Timoshenko beam on a rigid hub with the tip
    boundary feedback F = −k1 w_t(l), M = −k2 φ_t(l); Luo & Guo (IEEE TAC 1997) the same kind
    of dissipative boundary feedback for an Euler-Bernoulli arm.  Here ẏ(l) = ω̇(l) + l θ̇ is
    the tip's absolute velocity, the output collocated with u in the energy balance of
    SPEC.md: with V = E + ½ kp e²,

        dV/dt = −c1 ẏ(l)² − c2 φ̇(l)² − kd θ̇² + ẏ(l) d1 + φ̇(l) d2 + θ̇ d3,

    so the law is passive (dissipative) for every kp, kd, c1, c2 ≥ 0, and monotone: no
    feedback of a slope or a strain, which is where non-monotone boundary feedback can
    destabilise a Timoshenko model (Marchand & McDevitt 2013).  (The issue writes ω̇(l);
    ω̇(l) = ẏ(l) − l θ̇ differs only while the hub moves, and keeps V decreasing only for
    c1 l² < 4 kd.)

    Gains: the hub loop is :class:`HubPD`'s (the paper's (12) without its adaptive terms).
    c1, c2 from a grid c1 ∈ {1, 1.5, 2, 2.5, 3, 4, 5, 10, 20, 50, 100} N s/m,
    c2 ∈ {0.03, 0.1, 0.3, 1, 3, 10} N m s/rad on the paper's scenario, judged by the late tip
    RMS: c1 = 3, c2 = 1 (1.38e-3 m; c1 = 2-5 within 2.5x of it, c1 = 10 gives 4.8e-2 and
    c1 = 100 4.6e-1: a large c1 pins the tip and reflects the waves instead of absorbing
    them; c2 matters little).  Paper's scenario, 19 s: late tip RMS 1.384e-3 m, |e(19)|
    3.179e-4 rad, peaks |u| 0.89 N, |γ1| 28 N m, |γ2| 1.18 N m.  About 1.7 % of E(0) stays
    in the FD grid's high modes (~170-180 rad/s), which the tip hardly moves: on the linear
    model they decay by 1 − 1.6e-10 a period, the known loss of uniform damping of
    finite-difference wave models (Zuazua, SIAM Review 2005), not a defect of the law.
    """

    parameters: Spec = {
        'desired_angle': _theta_desired(),
        'kp': _param(280.0, 0.0, 1e6, 'N m/rad', 'hub angle gain'),
        'kd': _param(81.0, 0.0, 1e6, 'N m s/rad', 'hub rate gain'),
        'c1': _param(3.0, 0.0, 1e6, 'N s/m', 'tip damping: u = -c1 ẏ(l)'),
        'c2': _param(1.0, 0.0, 1e6, 'N m s/rad', 'tip rotation damping: γ2 = -c2 φ̇(l)'),
        'length': _param(1.0, 1e-6, 1e6, 'm', 'l, in ẏ(l) = ω̇(l) + l θ̇'),
    }
    compiled = _PDBoundaryCompiled

    def __init__(self, params: Mapping[str, float] | None = None, period: float = 5e-4
                 ) -> None:
        v = resolve_parameters(self.parameters, params)
        self.theta_desired, self.kp, self.kd = v['desired_angle'], v['kp'], v['kd']
        self.c1, self.c2, self.length = v['c1'], v['c2'], v['length']
        self.period = float(period)

    def reset(self) -> None:
        pass

    def state(self) -> dict[str, float]:
        return {}

    def step(self, t: float, measurement: Sequence[float]) -> tuple[float, float, float]:
        rate = float(measurement[HUB_ANGLE_RATE])
        e = float(measurement[HUB_ANGLE]) - self.theta_desired
        u = -self.c1 * (float(measurement[TIP_DEFLECTION_RATE]) + self.length * rate)
        return u, -self.kp * e - self.kd * rate, -self.c2 * float(measurement[TIP_ROTATION_RATE])


#: The built-in baselines by their short names (the entry points of ``timo.controllers``).
#: (``lqg`` is :class:`timo_offline.lqg.LQG`: it reads the plant's model, which this package
#: never imports.)
BASELINES: dict[str, type] = {'zero': Zero, 'pd': HubPD, 'pd_boundary': PDBoundary}
