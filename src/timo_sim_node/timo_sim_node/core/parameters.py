"""Plant parameters of the Timoshenko manipulator (SPEC.md, plant table; paper section 4).

Every physical constant of eqs. (2)-(7), the grid and the time step live in one validated,
frozen dataclass.  The defaults are the paper's scenario.  Validation errors name the parameter,
the value given and the allowed range, so that a node or a command line can report them as is.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, fields, replace
from typing import Any


@dataclass(frozen=True)
class PlantParameters:
    """Physical and numerical parameters of the plant.

    :param mass_per_length: ρ, mass per unit length of the link, kg/m (> 0).
    :param tip_mass: M, mass of the tip payload, kg (>= 0).
    :param length: l, length of the link, m (> 0).
    :param bending_stiffness: EI, N m² (> 0).
    :param rotary_inertia: Iρ, distributed rotary inertia of the link, kg m (> 0).
    :param tip_inertia: J, rotary inertia of the payload, kg m² (>= 0).
    :param hub_inertia: Ih, inertia of the hub, kg m² (> 0).
    :param shear_stiffness: K = kGA, N (> 0).
    :param segments: N, number of finite-difference segments (>= 2; 21 nodes for N = 20).
    :param time_step: Δt of the leapfrog scheme, s (0 < Δt < stability bound, see
        :func:`timo_sim_node.core.discretisation.stable_time_step`).
    :param hub_clamped: hold θ fixed (θ̇ = 0) instead of integrating eq. (7); used to verify the
        clamped-free beam against its exact frequencies.
    """

    mass_per_length: float = 0.1
    tip_mass: float = 2.0
    length: float = 1.0
    bending_stiffness: float = 10.0
    rotary_inertia: float = 1.0
    tip_inertia: float = 0.1
    hub_inertia: float = 1.0
    shear_stiffness: float = 2.0
    segments: int = 20
    time_step: float = 0.5e-3
    hub_clamped: bool = False

    def __post_init__(self) -> None:
        positive = ('mass_per_length', 'length', 'bending_stiffness', 'rotary_inertia',
                    'hub_inertia', 'shear_stiffness', 'time_step')
        non_negative = ('tip_mass', 'tip_inertia')
        for name in positive + non_negative:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f'{name} = {value!r} is not a number: must be a finite float')
            if not math.isfinite(value):
                raise ValueError(f'{name} = {value!r} is out of range: must be finite')
            if name in positive and not value > 0.0:
                raise ValueError(f'{name} = {value!r} is out of range: must be > 0')
            if name in non_negative and not value >= 0.0:
                raise ValueError(f'{name} = {value!r} is out of range: must be >= 0')
        if isinstance(self.segments, bool) or not isinstance(self.segments, int):
            raise ValueError(f'segments = {self.segments!r} is not an integer: must be >= 2')
        if self.segments < 2:
            raise ValueError(f'segments = {self.segments!r} is out of range: must be >= 2')
        # Deferred import: the stability bound needs the discretisation, which needs us.
        from timo_sim_node.core.discretisation import stable_time_step
        bound = stable_time_step(self)
        if not self.time_step < bound:
            raise ValueError(
                f'time_step = {self.time_step!r} s is out of range: must be in (0, {bound:.6g}) s,'
                f' the leapfrog stability bound 2/ω_max of this grid (ω_max = '
                f'{2.0 / bound:.6g} rad/s)')

    @property
    def segment_length(self) -> float:
        """dz = l / N, m."""
        return self.length / self.segments

    def replace(self, **changes: Any) -> PlantParameters:
        """A validated copy with ``changes`` applied (unknown names raise ``TypeError``)."""
        return replace(self, **changes)

    @classmethod
    def field_names(cls) -> tuple[str, ...]:
        return tuple(f.name for f in fields(cls))
