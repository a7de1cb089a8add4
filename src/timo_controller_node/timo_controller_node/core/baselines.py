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
- ``lqg``: LQR on the finite-difference model's one-period map with a steady-state Kalman
  observer from the ten boundary measurements (Cannon & Schmitz 1984); it knows the nominal
  plant, and is the one baseline that reads the plant model (``timo_sim_node.core``, imported
  when a design is made).

How the gains were chosen, and the late tip RMS and |e(19)| they give on the paper's
scenario, are in each class's docstring: pd_boundary and lqg damp the link and hold the hub;
pd holds the hub and leaves the link ringing (it reaches the link only through the hub);
zero is the reference.  None of these laws saturates its output; the paper's u_m = 20 N,
γ1m = γ2m = 1 N m are not applied (SPEC.md), as for the paper's controller.
"""
from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from functools import lru_cache
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_msgs_py.layout import (
    HUB_ANGLE,
    HUB_ANGLE_RATE,
    MEASUREMENT_SIZE,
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


# --- lqg: LQR + steady-state Kalman observer on the FD model ---------------------------------

#: The nominal plant the LQG is designed on (names and defaults of ``PlantParameters``).
_PLANT_KEYS = ('mass_per_length', 'tip_mass', 'length', 'bending_stiffness', 'rotary_inertia',
               'tip_inertia', 'hub_inertia', 'shear_stiffness', 'segments', 'time_step')
#: The design's largest grid: the Riccati equations are dense, O((4N+2)³), and the step
#: costs O((4N+2)²) a period (``shadow.MAX_SHADOW_SEGMENTS``).
MAX_LQG_SEGMENTS = 80


@njit(cache=True)
def lqg_step(t: float, y: NDArray, x: NDArray, p: NDArray, u: NDArray
             ) -> None:  # pragma: no cover - compiled
    """One period of the LQG, p = (θd, n, Hᵀ (n × (3+n)), Fᵀ (10 × (3+n))), x = x̂_{k|k−1}.

    [c_k; x̂_{k+1|k}] = H x̂_{k|k−1} + F ỹ_k, ỹ = y − θd on θ (see :class:`LQG`); each row a
    sequential sum over x̂ then over ỹ, as :meth:`LQG.step` does.
    """
    n = x.shape[0]
    rows = n + 3
    theta_desired = p[0]
    h = 2
    f = 2 + n * rows
    new = np.empty(n)
    for i in range(rows):
        s = 0.0
        for j in range(n):
            s += p[h + j * rows + i] * x[j]
        for m in range(MEASUREMENT_SIZE):
            ym = y[m] - theta_desired if m == HUB_ANGLE else y[m]
            s += p[f + m * rows + i] * ym
        if i < 3:
            u[i] = s
        else:
            new[i - 3] = s
    for j in range(n):
        x[j] = new[j]


def _lqg_key(params: Mapping[str, float], period: float) -> tuple:
    values = resolve_parameters(LQG.parameters, params)
    return tuple(values[name] for name in LQG.parameters) + (float(period),)


class LQGDesign:
    """The LQG's matrices for one parameter set and period (:func:`lqg_design`).

    :ivar feedback: K (3, n), c = −K x̂_{k|k}.
    :ivar gain: L (n, 10), x̂_{k|k} = x̂_{k|k−1} + L (ỹ_k − C x̂_{k|k−1}).
    :ivar transition, inputs, observation: A (n, n), B (n, 3), C (10, n) of the model.
    :ivar h, f: H (3+n, n), F (3+n, 10) of the step (:class:`LQG`), in the step's state
        order :attr:`order` (x_step[i] = x_model[order[i]]: ω_N, φ_N, θ − θd first).
    :ivar regulator_radius, observer_radius: spectral radii of A − B K and (I − L C) A.
    """

    def __init__(self, key: tuple) -> None:
        from scipy.linalg import solve_discrete_are

        from timo_sim_node.core import shadow
        from timo_sim_node.core.discretisation import lumped_masses, stiffness_and_mass
        from timo_sim_node.core.parameters import PlantParameters
        from timo_sim_node.core.realism import SensorModel
        from timo_sim_node.core.run import RunSettings

        values = dict(zip(LQG.parameters, key[:-1], strict=True))
        period = key[-1]
        segments = values['segments']
        if segments != round(segments) or not 2 <= segments <= MAX_LQG_SEGMENTS:
            raise ValueError(f'segments = {segments!r} is out of range for the LQG: must be '
                             f'an integer from 2 to {MAX_LQG_SEGMENTS}')
        plant = PlantParameters(**{name: (int(round(values[name])) if name == 'segments'
                                          else values[name]) for name in _PLANT_KEYS})
        run = RunSettings(time_step=plant.time_step, control_period=float(period),
                          duration=0.0)
        # The shadow twin's linearisation (the kernel's one-period map applied to unit
        # vectors) and its steady-state Kalman gain, with the observer's noise levels.
        settings = shadow.ShadowSettings(
            tip_force_noise=values['observer_force_noise'],
            hub_torque_noise=values['observer_hub_noise'],
            tip_torque_noise=values['observer_force_noise'],
            distributed_force_noise=values['observer_distributed_noise'],
            distributed_moment_noise=values['observer_distributed_noise'],
            settle_time=0.0)
        model = shadow.build_model(plant, run, SensorModel(), settings,
                                   noise_sigma=np.full(MEASUREMENT_SIZE,
                                                       values['observer_sensor_noise']))
        a, b, c, gain = model.transition, model.boundary_inputs, model.observation, model.gain
        n = a.shape[0]
        nn = plant.segments
        # LQR weight: twice the link's energy E (potential in ω, φ; kinetic in ẏ, φ̇, θ̇)
        # plus q_e e² and q_w ω(l)², per second of run; input weight r per second.
        stiffness, _ = stiffness_and_mass(plant.replace(hub_clamped=True))
        m, j = lumped_masses(plant)
        q = np.zeros((n, n))
        q[:2 * nn, :2 * nn] = stiffness
        q[2 * nn:3 * nn, 2 * nn:3 * nn] = np.diag(m[1:])
        q[3 * nn:4 * nn, 3 * nn:4 * nn] = np.diag(j[1:])
        q[4 * nn, 4 * nn] += values['weight_angle']
        q[4 * nn + 1, 4 * nn + 1] += plant.hub_inertia
        q[nn - 1, nn - 1] += values['weight_tip']
        r = np.eye(3) * values['input_weight']
        try:
            p = solve_discrete_are(a, b, q * period, r * period)
        except (np.linalg.LinAlgError, ValueError) as error:
            raise ValueError(f'the LQR Riccati equation has no stabilising solution ({error}):'
                             ' change weight_angle, weight_tip or input_weight') from None
        p = 0.5 * (p + p.T)
        k = np.linalg.solve(r * period + b.T @ p @ b, b.T @ p @ a)
        closed = a - b @ k
        self.regulator_radius = float(np.max(np.abs(np.linalg.eigvals(closed))))
        self.observer_radius = model.error_radius
        if not (self.regulator_radius < 1.0 and self.observer_radius < 1.0
                and np.all(np.isfinite(k))):
            raise ValueError(f'the LQG design is not stable (regulator radius '
                             f'{self.regulator_radius!r}, observer {self.observer_radius!r}): '
                             'change its weights or noise levels')
        self.feedback, self.gain = k, gain
        self.transition, self.inputs, self.observation = a, b, c
        self.theta_desired = values['desired_angle']
        # x̂ = (I − L C) x̂p + L ỹ;  c = −K x̂;  x̂p' = (A − B K) x̂
        correct = np.eye(n) - gain @ c
        out = np.vstack([-k, closed])
        # the step's state order: ω_N, φ_N, θ − θd first (state_names), then the model's
        order = [nn - 1, 2 * nn - 1, 4 * nn]
        order += [i for i in range(n) if i not in order]
        rows = [0, 1, 2] + [3 + i for i in order]
        self.order = np.array(order)
        self.h = np.ascontiguousarray((out @ correct)[rows][:, order])
        self.f = np.ascontiguousarray((out @ gain)[rows])
        self.h_columns = np.ascontiguousarray(self.h.T)     # row j: column j of H
        self.f_columns = np.ascontiguousarray(self.f.T)
        self.state_size = n
        self.vector = np.concatenate([[self.theta_desired, float(n)], self.h_columns.ravel(),
                                      self.f_columns.ravel()])


@lru_cache(maxsize=8)
def _design(key: tuple) -> LQGDesign:
    return LQGDesign(key)


def lqg_design(params: Mapping[str, float] | None, period: float) -> LQGDesign:
    """The LQG's matrices for ``params`` (over the defaults) and Tc = ``period``; the last
    few designs are kept (a design solves two Riccati equations, ~1 s at N = 20)."""
    return _design(_lqg_key(params or {}, period))


class _LQGCompiled:
    step = lqg_step
    state_names = ('predicted_tip_deflection', 'predicted_tip_rotation',
                   'predicted_angle_error')

    @staticmethod
    def state_size(params: Mapping[str, float]) -> int:
        segments = resolve_parameters(LQG.parameters, params)['segments']
        return 4 * int(round(segments)) + 2

    @staticmethod
    def initial_state(params: Mapping[str, float], period: float) -> NDArray[np.float64]:
        return np.zeros(lqg_design(params, period).state_size)

    @staticmethod
    def parameter_vector(params: Mapping[str, float], period: float) -> NDArray[np.float64]:
        return lqg_design(params, period).vector.copy()


class LQG:
    """LQR on the finite-difference model with a steady-state Kalman observer (LQG).

    Cannon & Schmitz (Int. J. Robotics Research 1984) control a flexible link by LQR on a
    truncated model, the approach of every modal or FD controller since; here the model is
    the twin's own FD discretisation (N segments, eqs. 2-7) over one control period, taken
    from the shadow twin's linearisation (:func:`timo_sim_node.core.shadow.build_model`: the
    plant kernel applied to unit vectors, exact because the model is linear), state
    x = (ω_1..N, φ_1..N, ẏ_1..N, φ̇_1..N, θ − θd, θ̇) (θ enters the dynamics only through θ̇,
    so the shift by θd leaves A unchanged).  It **knows the nominal plant** (the plant
    parameters below, default the paper's), which the paper's adaptive law does not; a sweep
    that changes the plant and not these keys tests its robustness to a wrong model.

    Per period, with ỹ_k the measurement with θ − θd in place of θ:

        x̂_{k|k} = x̂_{k|k−1} + L (ỹ_k − C x̂_{k|k−1})      (the shadow's Kalman gain L)
        c_k = −K x̂_{k|k}                                   (LQR, c = (u, γ1, γ2))
        x̂_{k+1|k} = (A − B K) x̂_{k|k}                      (disturbances not modelled)

    computed as one product [c_k; x̂_{k+1|k}] = H x̂_{k|k−1} + F ỹ_k.  x̂_{0|−1} = 0 (the link at
    rest at θd): the first measurements correct it.  ``state()`` (and the compiled form's
    ``state_names``): the prediction x̂_{k+1|k} of ω(l), φ(l) and e for the next sample.

    Weights (how they were chosen): the LQR cost per second is 2E (twice the energy of
    SPEC.md, so every mode is weighted by its energy) + q_e e² + q_w ω(l)² + r |c|²; the
    Kalman filter takes the disturbances as white boundary loads of σ ≈ their size in the
    paper's scenario (0.5 N, 1 N m) and a small distributed load, with a small sensor σ (the
    twin's sensor is exact by default).  q_e = q_w = q, r from a grid q ∈ {1e2, 1e3, 1e4},
    r ∈ {1e-3, 1e-2, 1e-1} on the paper's scenario, judged by the late tip RMS with the peak
    |u| near the paper's u_m = 20 N: q = 1e3, r = 1e-3 (q = 1e4 gives 9.0e-5 m with peak
    |u| 24.8 N, |γ1| 5.7 N m; r = 1e-1 gives 3.7e-3 m with 4.3 N).  Paper's scenario, 19 s:
    late tip RMS 3.354e-4 m, |e(19)| 7.195e-4 rad, peaks |u| 22.5 N, |γ1| 3.4 N m,
    |γ2| 11.9 N m (at the start, while the observer learns the initial shape).  The design
    (two Riccati equations on 4N + 2 = 82 states) takes ~1 s and is cached per parameters.
    Knowing the plant is also its weakness: over the ±50 % plant draws of
    ``plant_pm50.sweep.yaml`` with the model left nominal, 62 of 200 runs diverged (the
    paper's adaptive law and pd_boundary: none; bench/controllers.py).
    """

    parameters: Spec = {
        'desired_angle': _theta_desired(),
        'weight_angle': _param(1e3, 0.0, 1e12, '1/(s rad²)', 'q_e, LQR weight on e²'),
        'weight_tip': _param(1e3, 0.0, 1e12, '1/(s m²)', 'q_w, LQR weight on ω(l)²'),
        'input_weight': _param(1e-3, 1e-12, 1e12, '1/(s N²)', 'r, LQR weight on |c|²'),
        'observer_force_noise': _param(0.5, 1e-9, 1e6, 'N', 'Kalman: σ of unknown tip '
                                       'force and tip torque (N m) per period'),
        'observer_hub_noise': _param(1.0, 1e-9, 1e6, 'N m', 'Kalman: σ of unknown hub '
                                     'torque per period'),
        'observer_distributed_noise': _param(0.05, 0.0, 1e6, 'N/m', 'Kalman: σ of unknown '
                                             'distributed loads'),
        'observer_sensor_noise': _param(1e-4, 1e-12, 1e6, '(channel unit)', 'Kalman: σ of '
                                        'each measured channel'),
        'mass_per_length': _param(0.1, 1e-9, 1e9, 'kg/m', 'nominal ρ'),
        'tip_mass': _param(2.0, 0.0, 1e9, 'kg', 'nominal M'),
        'length': _param(1.0, 1e-6, 1e6, 'm', 'nominal l'),
        'bending_stiffness': _param(10.0, 1e-9, 1e12, 'N m²', 'nominal EI'),
        'rotary_inertia': _param(1.0, 1e-9, 1e9, 'kg m', 'nominal Iρ'),
        'tip_inertia': _param(0.1, 0.0, 1e9, 'kg m²', 'nominal J'),
        'hub_inertia': _param(1.0, 1e-9, 1e9, 'kg m²', 'nominal Ih'),
        'shear_stiffness': _param(2.0, 1e-9, 1e12, 'N', 'nominal K'),
        'segments': _param(20.0, 2.0, MAX_LQG_SEGMENTS, '', 'N of the model (an integer)'),
        'time_step': _param(5e-4, 1e-9, 1.0, 's', "Δt of the model's kernel (Tc/Δt steps a "
                            'period)'),
    }
    compiled = _LQGCompiled

    def __init__(self, params: Mapping[str, float] | None = None, period: float = 5e-4
                 ) -> None:
        self.design = lqg_design(params, period)
        self.period = float(period)
        self.theta_desired = self.design.theta_desired
        self.reset()

    def reset(self) -> None:
        self.estimate = np.zeros(self.design.state_size)

    def state(self) -> dict[str, float]:
        x = self.estimate
        return {name: float(x[i]) for i, name in enumerate(_LQGCompiled.state_names)}

    def step(self, t: float, measurement: Sequence[float]) -> tuple[float, float, float]:
        # H x̂p + F ỹ summed column after column: the compiled step's order, row by row
        d = self.design
        x = self.estimate
        acc = np.zeros(d.state_size + 3)
        for j in range(d.state_size):
            acc += d.h_columns[j] * x[j]
        y = np.asarray(measurement, dtype=np.float64)
        for m in range(MEASUREMENT_SIZE):
            ym = y[m] - self.theta_desired if m == HUB_ANGLE else y[m]
            acc += d.f_columns[m] * ym
        self.estimate = acc[3:]
        return float(acc[0]), float(acc[1]), float(acc[2])


#: The built-in baselines by their short names (the entry points of ``timo.controllers``).
BASELINES: dict[str, type] = {'zero': Zero, 'pd': HubPD, 'pd_boundary': PDBoundary,
                              'lqg': LQG}
