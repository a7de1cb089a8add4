"""The plant: state, stepping, boundary measurements and energy of eqs. (2)-(7).

:class:`Plant` owns the state arrays and calls either the compiled kernel or the numpy
reference.  It is the single object that knows the true parameters and the disturbances; the
ROS plant node and the in-process closed loop both drive it through :meth:`Plant.advance` and
read it through :meth:`Plant.measurement`, so that they produce the same bits.
"""
from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_sim_node.core import kernel, reference
from timo_sim_node.core.discretisation import lumped_masses, nodes
from timo_sim_node.core.disturbances import Disturbance, resolve
from timo_sim_node.core.parameters import PlantParameters

_ZERO_COMMAND = np.zeros(3)


@dataclass(frozen=True)
class InitialState:
    """Initial deflection ω(z,0), rotation φ(z,0) (arrays on the N+1 nodes, entry 0 must be 0),
    their rates, and the hub angle and rate."""

    deflection: NDArray[np.float64]
    rotation: NDArray[np.float64]
    deflection_rate: NDArray[np.float64]
    rotation_rate: NDArray[np.float64]
    hub_angle: float
    hub_angle_rate: float = 0.0


def paper_initial_state(p: PlantParameters, hub_angle: float = math.pi / 3 + 0.1
                        ) -> InitialState:
    """SPEC.md's initial state: ω = φ = z/(2l), ω̇ = φ̇ = 0, θ = π/3 + 0.1, θ̇ = 0."""
    z = nodes(p)
    shape = z / (2.0 * p.length)
    return InitialState(shape.copy(), shape.copy(), np.zeros_like(z), np.zeros_like(z),
                        hub_angle, 0.0)


def rest_state(p: PlantParameters, hub_angle: float = 0.0) -> InitialState:
    """Undeformed link at rest."""
    zero = np.zeros(p.segments + 1)
    return InitialState(zero, zero.copy(), zero.copy(), zero.copy(), hub_angle, 0.0)


class EnergyParts(NamedTuple):
    """Parts of the energy E of SPEC.md (J); ``beam`` is V_e of eq. (29)."""

    beam_kinetic: float      # ½ρ∫ẏ²
    beam_rotary: float       # ½Iρ∫φ̇²
    bending: float           # ½EI∫φ'²
    shear: float             # ½K∫(φ − ω')²
    tip_kinetic: float       # ½M ẏ(l)²
    tip_rotary: float        # ½J φ̇(l)²
    hub_kinetic: float       # ½Ih θ̇²

    @property
    def total(self) -> float:
        return float(sum(self))

    @property
    def beam(self) -> float:
        return self.beam_kinetic + self.beam_rotary + self.bending + self.shear


class Plant:
    """Finite-difference Timoshenko manipulator (see :mod:`.discretisation`, :mod:`.kernel`).

    :param params: validated :class:`PlantParameters`.
    :param initial: initial state; default :func:`paper_initial_state`.
    :param disturbance: ``'paper'`` (eqs. 61-62), ``'zero'`` or a callable of time.
    :param backend: ``'numba'`` (compiled kernel) or ``'numpy'`` (reference).
    """

    def __init__(self, params: PlantParameters, initial: InitialState | None = None,
                 disturbance: str | Disturbance = 'paper', backend: str = 'numba') -> None:
        if backend not in ('numba', 'numpy'):
            raise ValueError(f"backend = {backend!r} is not known: must be 'numba' or 'numpy'")
        self.params = params
        self.disturbance = resolve(disturbance)
        self._advance = kernel.advance if backend == 'numba' else reference.advance
        n = params.segments
        self.z = nodes(params)
        m, j = lumped_masses(params)
        self._inv_m = 1.0 / m
        self._inv_j = 1.0 / j
        self._inv_hub = 1.0 / params.hub_inertia
        self._dz = params.segment_length
        self._acc = np.zeros((2, n + 1))
        self.w = np.zeros(n + 1)
        self.phi = np.zeros(n + 1)
        self.v = np.zeros(n + 1)
        self.phid = np.zeros(n + 1)
        self.hub = np.zeros(2)
        self._steps: dict[int, NDArray] = {}
        self.step_index = 0
        self.last_disturbance = np.zeros(3)
        self.reset(initial if initial is not None else paper_initial_state(params))

    def reset(self, initial: InitialState) -> None:
        """Set the state to ``initial`` and the clock to t = 0."""
        n = self.params.segments
        for name in ('deflection', 'rotation', 'deflection_rate', 'rotation_rate'):
            value = np.asarray(getattr(initial, name), dtype=np.float64)
            if value.shape != (n + 1,) or not np.all(np.isfinite(value)):
                raise ValueError(f'initial {name} must be {n + 1} finite values on the nodes')
            if value[0] != 0.0:
                raise ValueError(f'initial {name} must be 0 at the clamp z = 0 (eq. 4)')
        if not (math.isfinite(initial.hub_angle) and math.isfinite(initial.hub_angle_rate)):
            raise ValueError('initial hub angle and rate must be finite')
        hub_rate = 0.0 if self.params.hub_clamped else float(initial.hub_angle_rate)
        self.w[:] = initial.deflection
        self.phi[:] = initial.rotation
        self.v[:] = np.asarray(initial.deflection_rate) + self.z * hub_rate
        self.phid[:] = initial.rotation_rate
        self.hub[:] = (float(initial.hub_angle), hub_rate)
        self.step_index = 0
        self.last_disturbance = self.disturbance(np.zeros(1))[0]

    @property
    def time(self) -> float:
        """Simulation time t = k Δt, s (an integer step count, so it never drifts)."""
        return self.step_index * self.params.time_step

    def advance(self, n_steps: int, command: NDArray[np.float64] | tuple[float, float, float]
                ) -> None:
        """Integrate ``n_steps`` steps with ``command`` = (u, γ1, γ2) held (zero-order hold).

        The disturbance is sampled at t_k, ..., t_{k+n}; the last sample is kept in
        :attr:`last_disturbance` (the value acting at the new time).
        """
        if n_steps < 1:
            raise ValueError(f'n_steps = {n_steps} is out of range: must be >= 1')
        command = np.asarray(command, dtype=np.float64)
        if command.shape != (3,) or not (math.isfinite(command[0]) and math.isfinite(command[1])
                                         and math.isfinite(command[2])):
            raise ValueError(f'command = {command!r} must be three finite numbers (u, γ1, γ2)')
        dt = self.params.time_step
        steps = self._steps.get(n_steps)
        if steps is None:                      # 0..n, made once per period length
            steps = self._steps[n_steps] = np.arange(n_steps + 1)
        times = (self.step_index + steps) * dt
        dist = np.ascontiguousarray(self.disturbance(times), dtype=np.float64)
        self._kernel(self.w, self.phi, self.v, self.phid, self.hub, command, dist, self._acc)
        self.step_index += n_steps
        self.last_disturbance = dist[-1].copy()

    def advance_inputs(self, n_steps: int, inputs: Sequence[Sequence[float]]) -> None:
        """Integrate ``n_steps`` steps with inputs that vary within the call (an actuator lag).

        :param inputs: n_steps + 1 rows (u, γ1, γ2) applied at t_k, ..., t_{k+n}, sampled at
            the step ends as the disturbance is; each step's two half kicks use the inputs at
            its two ends (with constant rows this is :meth:`advance`, up to the sign of zero).
        """
        if n_steps < 1:
            raise ValueError(f'n_steps = {n_steps} is out of range: must be >= 1')
        if len(inputs) != n_steps + 1:
            raise ValueError(f'inputs must be {n_steps + 1} rows (u, γ1, γ2), got {len(inputs)}')
        dt = self.params.time_step
        steps = self._steps.get(n_steps)
        if steps is None:
            steps = self._steps[n_steps] = np.arange(n_steps + 1)
        times = (self.step_index + steps) * dt
        dist = np.ascontiguousarray(self.disturbance(times), dtype=np.float64)
        # The kernel adds the held command to each disturbance sample: a zero command and the
        # inputs folded into the samples (d1 + u, d2 + γ2, d3 + γ1) give it varying inputs.
        # Plain floats: a few values a period, where numpy's per-call cost would dominate.
        isfinite = math.isfinite
        rows = []
        for (d1, d2, d3), (u, g1, g2) in zip(dist.tolist(), inputs, strict=True):
            if not (isfinite(u) and isfinite(g1) and isfinite(g2)):
                raise ValueError(f'inputs = {(u, g1, g2)!r} must be three finite numbers '
                                 '(u, γ1, γ2)')
            rows.append((d1 + u, d2 + g2, d3 + g1))
        self._kernel(self.w, self.phi, self.v, self.phid, self.hub, _ZERO_COMMAND,
                     np.array(rows), self._acc)
        self.step_index += n_steps
        self.last_disturbance = dist[-1].copy()

    def set_parameters(self, params: PlantParameters) -> None:
        """Change the physical parameters now, at fixed state (positions and velocities): an
        event such as a payload picked up (a jump ΔM of the tip mass changes E by
        ½ ΔM ẏ(l)²).  The grid, the step and the clamp must stay as they are."""
        for name in ('segments', 'length', 'time_step', 'hub_clamped'):
            if getattr(params, name) != getattr(self.params, name):
                raise ValueError(f'{name} cannot change during a run ('
                                 f'{getattr(self.params, name)!r} -> {getattr(params, name)!r})')
        m, j = lumped_masses(params)
        self.params = params
        self._inv_m = 1.0 / m
        self._inv_j = 1.0 / j
        self._inv_hub = 1.0 / params.hub_inertia

    def set_disturbance(self, disturbance: str | Disturbance) -> None:
        """Change the disturbance from now on; :attr:`last_disturbance` becomes its value at
        the current time (the steps from now sample the new one)."""
        self.disturbance = resolve(disturbance)
        self.last_disturbance = np.ascontiguousarray(self.disturbance(
            np.array([self.step_index * self.params.time_step])), dtype=np.float64)[0].copy()

    def _kernel(self, w, phi, v, phid, hub, command, dist, acc) -> None:
        """The backend's ``advance`` on these state arrays, with this plant's constants."""
        p = self.params
        self._advance(w, phi, v, phid, hub, self.z, self._inv_m, self._inv_j, self._inv_hub,
                      self._dz, p.bending_stiffness, p.shear_stiffness, p.hub_clamped,
                      p.time_step, command, dist, acc)

    def warm_up(self) -> None:
        """Load (or compile) the kernel now, on copies of the state: the state is unchanged.

        numba loads a cached kernel at its first call (about 0.2-0.5 s, more when it has to
        compile); a node calls this before its run starts so that the first control period
        does not pay for it.
        """
        self._kernel(self.w.copy(), self.phi.copy(), self.v.copy(), self.phid.copy(),
                     self.hub.copy(), np.zeros(3), np.zeros((2, 3)), self._acc.copy())

    def measurement(self) -> NDArray[np.float64]:
        """Boundary measurement in ``layout.MEASUREMENT_FIELDS`` order.

        ω'(l), φ'(l) and their rates use the one-sided second-order stencil
        (3 f_N − 4 f_{N−1} + f_{N−2}) / (2 dz); ω̇_i = v_i − z_i θ̇.
        """
        w, phi, v, phid = self.w, self.phi, self.v, self.phid
        theta, theta_rate = float(self.hub[0]), float(self.hub[1])
        z = self.z
        two_dz = 2.0 * self._dz
        wd_n = v[-1] - z[-1] * theta_rate
        wd_n1 = v[-2] - z[-2] * theta_rate
        wd_n2 = v[-3] - z[-3] * theta_rate
        out = np.empty(layout.MEASUREMENT_SIZE)
        out[layout.HUB_ANGLE] = theta
        out[layout.HUB_ANGLE_RATE] = theta_rate
        out[layout.TIP_DEFLECTION] = w[-1]
        out[layout.TIP_DEFLECTION_RATE] = wd_n
        out[layout.TIP_SLOPE] = (3.0 * w[-1] - 4.0 * w[-2] + w[-3]) / two_dz
        out[layout.TIP_SLOPE_RATE] = (3.0 * wd_n - 4.0 * wd_n1 + wd_n2) / two_dz
        out[layout.TIP_ROTATION] = phi[-1]
        out[layout.TIP_ROTATION_RATE] = phid[-1]
        out[layout.TIP_ROTATION_SLOPE] = (3.0 * phi[-1] - 4.0 * phi[-2] + phi[-3]) / two_dz
        out[layout.TIP_ROTATION_SLOPE_RATE] = (3.0 * phid[-1] - 4.0 * phid[-2]
                                               + phid[-3]) / two_dz
        return out

    def deflection_rate(self) -> NDArray[np.float64]:
        """ω̇(z_i) = ẏ_i − z_i θ̇ on the nodes, m/s."""
        return self.v - self.z * self.hub[1]

    def profiles(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        """(z, ω(z), φ(z)) on the nodes (copies)."""
        return self.z.copy(), self.w.copy(), self.phi.copy()

    def energy(self) -> EnergyParts:
        """Discrete energy E with its parts (SPEC.md; the discrete form is in .discretisation)."""
        p = self.params
        dz = self._dz
        gamma = np.diff(self.w) / dz - 0.5 * (self.phi[:-1] + self.phi[1:])
        kappa = np.diff(self.phi) / dz
        beam_m = np.full(self.z.size, p.mass_per_length * dz)
        beam_m[0] = beam_m[-1] = 0.5 * p.mass_per_length * dz
        beam_j = beam_m * (p.rotary_inertia / p.mass_per_length)
        return EnergyParts(
            beam_kinetic=0.5 * float(np.dot(beam_m, self.v ** 2)),
            beam_rotary=0.5 * float(np.dot(beam_j, self.phid ** 2)),
            bending=0.5 * p.bending_stiffness * dz * float(np.dot(kappa, kappa)),
            shear=0.5 * p.shear_stiffness * dz * float(np.dot(gamma, gamma)),
            tip_kinetic=0.5 * p.tip_mass * float(self.v[-1]) ** 2,
            tip_rotary=0.5 * p.tip_inertia * float(self.phid[-1]) ** 2,
            hub_kinetic=0.5 * p.hub_inertia * float(self.hub[1]) ** 2,
        )

    def modified_energy(self, command: NDArray[np.float64] | None = None) -> float:
        """Ẽ = E − Δt²/8 Σ f_k²/m_k, the quadratic invariant of velocity Verlet without input.

        For a linear system leapfrog conserves Ẽ exactly; a test oracle for the kernel.
        ``command`` (u, γ1, γ2) is included in the forces f when given (with no disturbance).
        """
        c = np.zeros(3) if command is None else np.asarray(command, dtype=np.float64)
        p = self.params
        ay, aphi, ath = reference.accelerations(
            self.w, self.phi, self._dz, p.bending_stiffness, p.shear_stiffness, self._inv_m,
            self._inv_j, self._inv_hub, p.hub_clamped, c[0], c[2], c[1])
        m = 1.0 / self._inv_m
        j = 1.0 / self._inv_j
        quad = float(np.sum(m[1:] * ay[1:] ** 2) + np.sum(j[1:] * aphi[1:] ** 2))
        if not p.hub_clamped:
            quad += p.hub_inertia * ath ** 2
        return self.energy().total - p.time_step ** 2 / 8.0 * quad
