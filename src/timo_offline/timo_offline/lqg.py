"""The ``lqg`` baseline controller plug-in: LQR on the twin's finite-difference model with a
steady-state Kalman observer (no ROS import).

It lives here, not in :mod:`timo_controller_node.core.baselines` beside the other baselines,
because it builds its model from the plant's discretisation (:mod:`timo_sim_node.core`), and
the controller package never imports the plant (it has no route to the true parameters; a
test checks the imports).  Its model is the *nominal* plant of its own parameters (default the
paper's values), never the running plant's: the plug-in protocol gives it only the
measurement.  The ``timo.controllers`` entry point ``lqg`` names :class:`LQG`.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence
from functools import lru_cache

import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_controller_node.core.baselines import (
    Spec,
    _param,
    _theta_desired,
    resolve_parameters,
)
from timo_msgs_py.layout import HUB_ANGLE, MEASUREMENT_SIZE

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
    # One BLAS thread, whoever asks: OpenBLAS's blocked LAPACK routines sum in another order
    # with two threads (H and F moved by up to 7.5e-7 here), and the twin's processes run
    # with one (timo_msgs_py.runtime.single_threaded_blas), so a design made with two in
    # timo sim or a sweep was another controller than the node's.  SciPy's own OpenBLAS
    # must be loaded first: the limit reaches only the libraries loaded when it is set.
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api='blas'):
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


