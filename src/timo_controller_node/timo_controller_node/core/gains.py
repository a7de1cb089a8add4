"""Design parameters of the boundary robust adaptive controller (paper eqs. 11-27).

Everything the controller is allowed to know lives in :class:`ControllerGains`: its feedback
gains, its adaptation gains, the desired hub angle, the initial estimates, the control period
and one geometric constant, the link length ``l`` (see the class docstring). It never holds a
plant parameter that the controller estimates (K, M, EI, J, Ih) nor a disturbance.

Defaults are the paper's scenario as fixed by SPEC.md: k1 = 50, k2 = 80, k3 = 200, k4 = k5 = 1,
Γ1 = Γ2 = I₂, χ1 = χ2 = χ3 = ι1 = ι2 = ι3 = 0.01, θd = π/3 rad, every estimate zero, Tc = 0.5 ms.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from typing import Any

#: Gains that the paper requires to be strictly positive, with the equation that introduces them.
_POSITIVE_FIELDS: tuple[tuple[str, str], ...] = (
    ('k1', 'eq. 11'), ('k2', 'eq. 12'), ('k3', 'eq. 12'), ('k4', 'eq. 12'), ('k5', 'eq. 13'),
    ('chi1', 'eq. 22'), ('chi2', 'eq. 24'), ('chi3', 'eq. 23'),
    ('iota1', 'eq. 25'), ('iota2', 'eq. 26'), ('iota3', 'eq. 27'),
    ('control_period', 'sampled control'), ('link_length', 'eq. 8'),
)
#: Values that only have to be finite.
_FINITE_FIELDS: tuple[str, ...] = (
    'theta_desired', 'k_hat0', 'm_hat0', 'ei_hat0', 'j_hat0', 'ih_hat0',
    'd1_hat0', 'd2_hat0', 'd3_hat0',
)


def _out_of_range(name: str, value: Any, allowed: str) -> ValueError:
    return ValueError(f'{name} = {value!r} is out of range: {allowed}')


def _diagonal_gain(name: str, value: Any) -> tuple[float, float]:
    """Normalise an adaptation gain Γ to the tuple of its two diagonal entries.

    Accepts the two diagonal entries ``(g1, g2)`` or a full 2x2 matrix (nested sequence or
    array). The paper (text after eq. 27) requires Γ diagonal and positive definite; for a
    diagonal matrix that is both entries > 0 and finite.
    """
    try:
        rows = [list(r) for r in value] if _is_matrix(value) else None
    except TypeError as exc:
        raise _out_of_range(name, value, 'must be 2 diagonal entries or a 2x2 matrix') from exc
    if rows is not None:
        if len(rows) != 2 or any(len(r) != 2 for r in rows):
            raise _out_of_range(name, value, 'must be 2 diagonal entries or a 2x2 matrix')
        if float(rows[0][1]) != 0.0 or float(rows[1][0]) != 0.0:
            raise _out_of_range(
                name, value, 'must be diagonal positive definite (paper, after eq. 27)')
        diag = (float(rows[0][0]), float(rows[1][1]))
    else:
        try:
            diag = tuple(float(v) for v in value)
        except TypeError as exc:
            raise _out_of_range(
                name, value, 'must be 2 diagonal entries or a 2x2 matrix') from exc
        if len(diag) != 2:
            raise _out_of_range(name, value, 'must be 2 diagonal entries or a 2x2 matrix')
    if not all(math.isfinite(g) for g in diag):
        raise _out_of_range(name, value, 'must be finite')
    if not all(g > 0.0 for g in diag):
        raise _out_of_range(
            name, value, 'must be positive definite: diagonal entries > 0 (paper, after eq. 27)')
    return diag  # type: ignore[return-value]


def _is_matrix(value: Any) -> bool:
    if isinstance(value, (str, bytes)):
        raise TypeError
    items = list(value)
    return len(items) > 0 and all(isinstance(v, Sequence) or hasattr(v, '__len__')
                                  for v in items)


@dataclasses.dataclass(frozen=True)
class ControllerGains:
    """Gains, adaptation constants and initial estimates of the controller (eqs. 11-27).

    Symbols and units (the paper's names in brackets):

    :param k1: feedback gain on ζ1 in u [k1], eq. 11, N s/m. Must be > 0.
    :param k2: feedback gain on ζ3 in γ1 [k2], eq. 12, N m s/rad. Must be > 0.
    :param k3: feedback gain on e in γ1 [k3], eq. 12, N m/rad. Must be > 0.
    :param k4: feedback gain on θ̇ in γ1 [k4], eq. 12, N m s/rad. Must be > 0.
    :param k5: feedback gain on ζ2 in γ2 [k5], eq. 13, N m s/rad. Must be > 0.
    :param adaptation_gain1: Γ1 of eq. 22 (acts on P̂1 = [K̂, M̂]), as its two diagonal entries
        or a diagonal 2x2 matrix; stored as the tuple of the diagonal. Positive definite.
    :param adaptation_gain2: Γ2 of eq. 24 (acts on P̂2 = [EÎ, Ĵ]), same form as Γ1.
    :param chi1: leakage χ1 of eq. 22, > 0.
    :param chi2: leakage χ2 of eq. 24, > 0.
    :param chi3: leakage χ3 of eq. 23, > 0.
    :param iota1: observer leakage ι1 of eq. 25, > 0.
    :param iota2: observer leakage ι2 of eq. 26, > 0.
    :param iota3: observer leakage ι3 of eq. 27, > 0.
    :param theta_desired: desired hub angle θd of eq. 14, rad. Finite.
    :param k_hat0: initial K̂ (shear stiffness estimate), N.
    :param m_hat0: initial M̂ (tip mass estimate), kg.
    :param ei_hat0: initial EÎ (bending stiffness estimate), N m².
    :param j_hat0: initial Ĵ (tip inertia estimate), kg m².
    :param ih_hat0: initial Îh (hub inertia estimate), kg m².
    :param d1_hat0: initial D̂1 (bound on |d1|), N.
    :param d2_hat0: initial D̂2 (bound on |d2|), N m.
    :param d3_hat0: initial D̂3 (bound on |d3|), N m.
    :param control_period: control period Tc, s; the adaptive laws are integrated over it by
        forward Euler (see :func:`timo_controller_node.core.laws.update`). > 0.
    :param link_length: link length l, m, used in ẏ(l) = ω̇(l) + l θ̇ inside ζ1 (eq. 8). The
        controller treats l as a known geometric constant of the arm, like the sensor
        placement; it is *not* one of the estimated parameters (K, M, EI, J, Ih). > 0.
    :param project_inertia_estimates: if true, clamp M̂ and Ĵ at >= 0 after each Euler step
        (SPEC.md: an optional projection, not in the paper; off by default).

    Validation happens in ``__post_init__``; a bad value raises :class:`ValueError` naming the
    parameter, its value and the allowed range. ``dataclasses.replace(gains, theta_desired=x)``
    (or :meth:`with_theta_desired`) builds a changed copy and validates it again.
    """

    k1: float = 50.0
    k2: float = 80.0
    k3: float = 200.0
    k4: float = 1.0
    k5: float = 1.0
    adaptation_gain1: tuple[float, float] = (1.0, 1.0)
    adaptation_gain2: tuple[float, float] = (1.0, 1.0)
    chi1: float = 0.01
    chi2: float = 0.01
    chi3: float = 0.01
    iota1: float = 0.01
    iota2: float = 0.01
    iota3: float = 0.01
    theta_desired: float = math.pi / 3.0
    k_hat0: float = 0.0
    m_hat0: float = 0.0
    ei_hat0: float = 0.0
    j_hat0: float = 0.0
    ih_hat0: float = 0.0
    d1_hat0: float = 0.0
    d2_hat0: float = 0.0
    d3_hat0: float = 0.0
    control_period: float = 0.5e-3
    link_length: float = 1.0
    project_inertia_estimates: bool = False

    def __post_init__(self) -> None:
        for name, where in _POSITIVE_FIELDS:
            value = self._as_float(name)
            if not math.isfinite(value):
                raise _out_of_range(name, getattr(self, name), f'must be finite and > 0 ({where})')
            if not value > 0.0:
                raise _out_of_range(name, getattr(self, name), f'must be > 0 ({where})')
        for name in _FINITE_FIELDS:
            value = self._as_float(name)
            if not math.isfinite(value):
                raise _out_of_range(name, getattr(self, name), 'must be finite')
        for name in ('adaptation_gain1', 'adaptation_gain2'):
            object.__setattr__(self, name, _diagonal_gain(name, getattr(self, name)))
        if not isinstance(self.project_inertia_estimates, bool):
            raise _out_of_range('project_inertia_estimates', self.project_inertia_estimates,
                                'must be a bool')

    def _as_float(self, name: str) -> float:
        raw = getattr(self, name)
        if isinstance(raw, bool):
            raise _out_of_range(name, raw, 'must be a real number, not a bool')
        try:
            value = float(raw)
        except (TypeError, ValueError) as exc:
            raise _out_of_range(name, raw, 'must be a real number') from exc
        # Store plain floats: the update reads them 38000 times per scenario, and numpy
        # scalars make that arithmetic several times slower.
        object.__setattr__(self, name, value)
        return value

    def with_theta_desired(self, theta_desired: float) -> ControllerGains:
        """Return a validated copy with a new desired hub angle θd (eq. 14), rad."""
        return dataclasses.replace(self, theta_desired=theta_desired)

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python mapping of every field (tuples become lists), e.g. for JSON."""
        out = dataclasses.asdict(self)
        out['adaptation_gain1'] = list(self.adaptation_gain1)
        out['adaptation_gain2'] = list(self.adaptation_gain2)
        return out


#: Controller-node settings that are not gains (the scenario loader accepts them in the
#: controller section; the one-process loop ignores them).
NODE_ONLY_KEYS = ('start_subscribers', 'start_listeners', 'open_loop', 'cpu_affinity')

#: The paper's scenario (SPEC.md table): the default-constructed gains.
PAPER_GAINS = ControllerGains()
