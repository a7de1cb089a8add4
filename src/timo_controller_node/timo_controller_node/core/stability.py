"""Stability checks: the paper's sufficient conditions (44)-(53) and a linearised closed loop.

:func:`check_conditions` evaluates the conditions of Lemma 5 and Lemma 4 for given plant
constants and gains, searching the free constants β, μ, δ1..δ5 of the proof; where all hold it
reports λ3, λ2, λ = λ3/λ2 and c of (54), the ultimate bound c/λ on V (eq. 56) and the implied
ultimate bounds on |ω|, |φ|, |e| (eqs. 58-60).

Notes on the printed paper (implemented *as printed* unless said otherwise):

- (53) prints σ8 = βK/2 − β|1−μ|/δ4 − K/δ1; the term it collects in (42) is
  βK|1−μ|/δ4 ∫(φ−ω')², so dimensionally σ8 should read βK/2 − βK|1−μ|/δ4 − K/δ1. The printed
  form is the default; ``sigma8_variant='consistent'`` uses the form with K.
- (52) prints the last term of σ7 as μβEIδ5; the matching term of (42) is μβEI l δ5. The
  difference vanishes for l = 1 m (the paper's scenario); implemented as printed.
- λ3 (text after (54)) lists χ1, χ2 for the rates of ½P̃ᵀΓ⁻¹P̃; that holds for Γ = I. For a
  general diagonal Γ the rate is χ·min(diag Γ); we use that, which equals the printed value at
  the paper's Γ = I. ι1..ι3 are printed t1..t3 / l1..l3 by the paper's typesetting.
- (58)-(60) print V(0)[e^{−λt} + c/λ]; from (56) the bound is V(0)e^{−λt} + c/λ. We report the
  t → ∞ limit, where only c/λ remains, with the coefficients of (58)-(60) as printed.
- (34): the |V_g| bound is implemented with β1 exactly as printed.

What the conditions ask at the paper's plant (see :func:`conforming_gains` for the algebra):
k5 > 5 (the paper's k5 = 1 fails (44)) and, through (45), (53), (51)-(52) and λ1 > 0 together,
k3 > about 243 N m/rad whatever β, μ, δ are (the paper's k3 = 200 fails as well). The resulting
rate λ is of the order 1e-3 1/s and the ultimate bounds of (58)-(60) are far larger than the
beam: the conditions certify boundedness, not a useful size of the residual set.

Margins: each condition is a signed sum of terms, ``value = Σ terms``; it holds iff value > 0.
Because the terms have different units, the search compares *relative* margins
``value / Σ|terms|`` in [−1, 1] (1: no negative term; 0: balanced; −1: no positive term).

:func:`closed_loop_eigenvalues` goes beyond the paper: it freezes the estimates, linearises
(11)-(13) at the set point and returns the spectrum of A + B F C for a given linear plant model.
"""
from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable, Mapping
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .gains import PAPER_GAINS, ControllerGains
from .laws import ControllerState, feedback_matrix, initial_state

_PLANT_FIELDS: tuple[str, ...] = (
    'mass_per_length', 'tip_mass', 'length', 'bending_stiffness', 'rotary_inertia',
    'tip_inertia', 'hub_inertia', 'shear_stiffness',
)
#: Names of the free constants of the proof, in the order of the search vector.
FREE_CONSTANTS: tuple[str, ...] = (
    'beta', 'mu', 'delta1', 'delta2', 'delta3', 'delta4', 'delta5')


@dataclasses.dataclass(frozen=True)
class PlantConstants:
    """True plant parameters, as plain floats (field names as in the plant's PlantParameters).

    :param mass_per_length: ρ, kg/m.
    :param tip_mass: M, kg.
    :param length: l, m.
    :param bending_stiffness: EI, N m².
    :param rotary_inertia: Iρ, kg m.
    :param tip_inertia: J, kg m².
    :param hub_inertia: Ih, kg m².
    :param shear_stiffness: K = kGA, N.
    """

    mass_per_length: float = 0.1
    tip_mass: float = 2.0
    length: float = 1.0
    bending_stiffness: float = 10.0
    rotary_inertia: float = 1.0
    tip_inertia: float = 0.1
    hub_inertia: float = 1.0
    shear_stiffness: float = 2.0

    def __post_init__(self) -> None:
        for name in _PLANT_FIELDS:
            value = float(getattr(self, name))
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f'{name} = {value!r} is out of range: must be finite and > 0')
            object.__setattr__(self, name, value)

    @classmethod
    def from_any(cls, plant: Any) -> PlantConstants:
        """Build from a PlantConstants, a mapping, or any object with the eight attributes."""
        if isinstance(plant, cls):
            return plant
        if isinstance(plant, Mapping):
            return cls(**{name: plant[name] for name in _PLANT_FIELDS})
        return cls(**{name: getattr(plant, name) for name in _PLANT_FIELDS})


#: The paper's plant (section 4; SPEC.md table).
PAPER_PLANT = PlantConstants()
#: The paper's disturbance bounds: |d1|, |d2| <= (1 + 1)/4 = 0.5, |d3| <= 1 (eqs. 61-62).
PAPER_DISTURBANCE_BOUNDS: tuple[float, float, float] = (0.5, 0.5, 1.0)


@dataclasses.dataclass(frozen=True)
class ConditionResult:
    """One sufficient condition evaluated at the chosen free constants.

    :ivar name: short name (``'sigma7'``, ``'k5 - EI/2'``, ...).
    :ivar equation: the paper's equation number, e.g. ``'(44)'``.
    :ivar expression: the condition as printed (``... > 0``).
    :ivar value: the left-hand side, in the condition's units; holds iff > 0.
    :ivar relative_margin: value / Σ|terms|, in [−1, 1].
    :ivar holds: value > 0.
    :ivar depends_on_free_constants: false for conditions fixed by plant and gains alone.
    """

    name: str
    equation: str
    expression: str
    value: float
    relative_margin: float
    holds: bool
    depends_on_free_constants: bool


@dataclasses.dataclass(frozen=True)
class StabilityReport:
    """Result of :func:`check_conditions`; ``to_dict()`` is JSON-serialisable.

    Rate and bound fields are None unless every condition holds.
    """

    conditions: tuple[ConditionResult, ...]
    all_hold: bool
    free_constants: dict[str, float]
    worst_relative_margin: float
    sigma8_variant: str
    beta1: float
    lambda1: float
    lambda2: float
    lambda3: float | None
    lambda3_limiting_term: str | None
    decay_rate: float | None
    c: float | None
    disturbance_bounds: tuple[float, float, float]
    ultimate_bound_v: float | None
    ultimate_bound_deflection: float | None
    ultimate_bound_rotation: float | None
    ultimate_bound_angle_error: float | None

    def failing(self) -> tuple[ConditionResult, ...]:
        """The conditions that do not hold."""
        return tuple(c for c in self.conditions if not c.holds)

    def condition(self, name: str) -> ConditionResult:
        """The condition called ``name``."""
        for cond in self.conditions:
            if cond.name == name:
                return cond
        raise KeyError(name)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of floats, strings, bools, lists and None (``json.dumps`` accepts it)."""
        out = dataclasses.asdict(self)
        out['conditions'] = [dataclasses.asdict(c) for c in self.conditions]
        out['disturbance_bounds'] = list(self.disturbance_bounds)
        return out


# A condition: (name, equation, expression, uses free constants, terms(v) -> list of arrays).
_Terms = Callable[[dict[str, Any]], list[Any]]


def _check_variant(sigma8_variant: str) -> None:
    if sigma8_variant not in ('printed', 'consistent'):
        raise ValueError(f"sigma8_variant = {sigma8_variant!r} is out of range: must be "
                         "'printed' or 'consistent'")


def _condition_table(p: PlantConstants, g: ControllerGains, sigma8_variant: str
                     ) -> list[tuple[str, str, str, bool, _Terms]]:
    rho, l_, ei, irho, k = (p.mass_per_length, p.length, p.bending_stiffness,
                            p.rotary_inertia, p.shear_stiffness)
    if sigma8_variant == 'printed':
        s8_expr = 'beta*K/2 - beta*|1-mu|/delta4 - K/delta1 > 0'

        def s8(v: dict[str, Any]) -> list[Any]:
            return [v['beta'] * k / 2, -v['beta'] * abs(1 - v['mu']) / v['delta4'],
                    -k / v['delta1']]
    elif sigma8_variant == 'consistent':
        s8_expr = 'beta*K/2 - beta*K*|1-mu|/delta4 - K/delta1 > 0'

        def s8(v: dict[str, Any]) -> list[Any]:
            return [v['beta'] * k / 2, -v['beta'] * k * abs(1 - v['mu']) / v['delta4'],
                    -k / v['delta1']]
    else:
        _check_variant(sigma8_variant)

    def beta1_terms(v: dict[str, Any]) -> list[Any]:
        return [1.0, -beta1_of(p, v['beta'], v['mu'])]

    return [
        ('k1 - K/2', '(44)', 'k1 - K/2 > 0', False, lambda v: [g.k1, -k / 2]),
        ('k5 - EI/2', '(44)', 'k5 - EI/2 > 0', False, lambda v: [g.k5, -ei / 2]),
        ('k4 - beta*rho*l*delta2', '(45)', 'k4 - beta*rho*l*delta2 > 0', True,
         lambda v: [g.k4, -v['beta'] * rho * l_ * v['delta2']]),
        ('k3 - K*delta1', '(45)', 'k3 - K*delta1 > 0', True,
         lambda v: [g.k3, -k * v['delta1']]),
        ('sigma1', '(46)', 'K/2 - beta*rho*l/2 > 0', True,
         lambda v: [k / 2, -v['beta'] * rho * l_ / 2]),
        ('sigma2', '(47)', 'K/2 - beta*K*l/delta3 - beta*K*l/2 > 0', True,
         lambda v: [k / 2, -v['beta'] * k * l_ / v['delta3'], -v['beta'] * k * l_ / 2]),
        ('sigma3', '(48)', 'EI/2 - beta*I_rho*l/2 > 0', True,
         lambda v: [ei / 2, -v['beta'] * irho * l_ / 2]),
        ('sigma4', '(49)', 'EI/2 - beta*EI*l/2 - mu*beta*EI/delta5 > 0', True,
         lambda v: [ei / 2, -v['beta'] * ei * l_ / 2, -v['mu'] * v['beta'] * ei / v['delta5']]),
        ('sigma5', '(50)', 'beta*rho/2 - beta*rho*l/delta2 > 0', True,
         lambda v: [v['beta'] * rho / 2, -v['beta'] * rho * l_ / v['delta2']]),
        ('sigma6', '(50)', 'beta*I_rho/2 - mu*beta*I_rho > 0', True,
         lambda v: [v['beta'] * irho / 2, -v['mu'] * v['beta'] * irho]),
        ('sigma7', '(51)-(52)',
         'beta*EI/2 - beta*K*l^2*delta3 - beta*K*|1-mu|*l^2*delta4 + mu*beta*EI'
         ' - mu*beta*EI*delta5 > 0', True,
         lambda v: [v['beta'] * ei / 2, -v['beta'] * k * l_**2 * v['delta3'],
                    -v['beta'] * k * abs(1 - v['mu']) * l_**2 * v['delta4'],
                    v['mu'] * v['beta'] * ei, -v['mu'] * v['beta'] * ei * v['delta5']]),
        ('sigma8', '(53)', s8_expr, True, s8),
        ('lambda1', '(36) with beta1 of (34)', '1 - beta1 > 0', True, beta1_terms),
    ]


def beta1_of(p: PlantConstants, beta: Any, mu: Any) -> Any:
    """β1 of eq. (34), as printed:
    2β·max(2ρl, (l+μ)Iρ, Iρl + (μIρ + 14ρl)l²) / min(ρ, Iρ, EI, K). Broadcasts over arrays."""
    rho, l_, irho = p.mass_per_length, p.length, p.rotary_inertia
    top = np.maximum(np.maximum(2 * rho * l_, (l_ + mu) * irho),
                     irho * l_ + (mu * irho + 14 * rho * l_) * l_**2)
    return 2 * beta * top / min(rho, irho, p.bending_stiffness, p.shear_stiffness)


def _margins(table: list[tuple[str, str, str, bool, _Terms]], v: dict[str, Any]
             ) -> tuple[list[Any], list[Any]]:
    values, rel = [], []
    for _, _, _, _, terms in table:
        t = terms(v)
        value = sum(t)
        scale = sum(np.abs(x) for x in t)
        values.append(value)
        rel.append(value / scale)
    return values, rel


def _lambda3_terms(p: PlantConstants, g: ControllerGains, v: dict[str, Any],
                   values: dict[str, Any]) -> dict[str, Any]:
    """The terms of λ3 in (54), by name (broadcasts over arrays of free constants)."""
    k, ei = p.shear_stiffness, p.bending_stiffness
    return {
        '2*sigma5/rho': 2 * values['sigma5'] / p.mass_per_length,
        '2*sigma6/I_rho': 2 * values['sigma6'] / p.rotary_inertia,
        '2*sigma7/EI': 2 * values['sigma7'] / ei,
        '2*sigma8/K': 2 * values['sigma8'] / k,
        '(2*k1 - K)/M': (2 * g.k1 - k) / p.tip_mass,
        '(2*k5 - EI)/J': (2 * g.k5 - ei) / p.tip_inertia,
        '2*k2/I_h': 2 * g.k2 / p.hub_inertia,
        '(2*k3 - 2*K*delta1)/(k3 + k4)': (2 * g.k3 - 2 * k * v['delta1']) / (g.k3 + g.k4),
        'chi1*min(Gamma1)': g.chi1 * min(g.adaptation_gain1),
        'chi2*min(Gamma2)': g.chi2 * min(g.adaptation_gain2),
        'chi3': g.chi3,
        'iota1': g.iota1, 'iota2': g.iota2, 'iota3': g.iota3,
    }


def _lambda3(p: PlantConstants, g: ControllerGains, v: dict[str, Any],
             values: dict[str, Any]) -> Any:
    """λ3 of (54): the minimum of :func:`_lambda3_terms` (broadcasts)."""
    terms = _lambda3_terms(p, g, v, values)
    stacked = np.broadcast_arrays(*[np.asarray(x, dtype=np.float64) for x in terms.values()])
    return np.min(np.stack(stacked), axis=0)


def _objective(table: list[tuple[str, str, str, bool, _Terms]], p: PlantConstants,
               g: ControllerGains, x: NDArray[np.float64], bound_phase: bool,
               keep_margin: float = 1e-6) -> NDArray[np.float64]:
    """Search objective for log-constants ``x`` of shape (n, 7).

    Phase 1: the worst relative margin of the conditions that depend on the free constants.
    Phase 2 (``bound_phase``): λ·λ1 where all of those hold with relative margin >
    ``keep_margin``, else −inf. The ultimate bounds (58)-(60) all scale as sqrt(c / (λ λ1))
    and c does not depend on the free constants, so maximising λ·λ1 minimises all of them.
    """
    v = dict(zip(FREE_CONSTANTS, np.exp(x.T), strict=True))
    values, rel = _margins(table, v)
    dep = [i for i, row in enumerate(table) if row[3]]
    worst = np.min(np.stack([np.broadcast_to(rel[i], x.shape[:1]) for i in dep]), axis=0)
    if not bound_phase:
        return worst
    named = {row[0]: values[i] for i, row in enumerate(table)}
    beta1 = beta1_of(p, v['beta'], v['mu'])
    product = _lambda3(p, g, v, named) / (1 + beta1) * (1 - beta1)
    return np.where(worst > keep_margin, product, -np.inf)


def _pattern_search(fun: Callable[[NDArray[np.float64]], NDArray[np.float64]],
                    x0: NDArray[np.float64], rng: np.random.Generator, lo: float, hi: float,
                    step: float = 1.0, min_step: float = 1e-4, n_random: int = 16
                    ) -> tuple[NDArray[np.float64], float]:
    """Maximise ``fun`` by compass steps along the axes plus random directions (log space)."""
    n = x0.size
    x, fx = x0.copy(), float(fun(x0[None, :])[0])
    for _ in range(10_000):  # a guard; the step rule ends the loop long before
        if step <= min_step:
            break
        dirs = np.vstack([np.eye(n), -np.eye(n), rng.normal(size=(n_random, n))])
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        trial = np.clip(x + step * dirs, lo, hi)
        ft = fun(trial)
        best = int(np.argmax(ft))
        if ft[best] > fx:
            x, fx = trial[best], float(ft[best])
            step *= 1.5
        else:
            step *= 0.5
    return x, fx


def _max_min_polish(table: list[tuple[str, str, str, bool, _Terms]], x0: NDArray[np.float64],
                    lo: float, hi: float) -> tuple[NDArray[np.float64], float]:
    """Maximise the worst relative margin from ``x0`` (log constants) in epigraph form,
    max t s.t. margin_i(x) >= t, with SLSQP; the max-min itself is not smooth, the epigraph
    problem is. A pattern search finishes the job (and replaces SLSQP if SciPy is missing)."""
    dep = [i for i, row in enumerate(table) if row[3]]

    def margins(x: NDArray[np.float64]) -> NDArray[np.float64]:
        _, rel = _margins(table, dict(zip(FREE_CONSTANTS, np.exp(x), strict=True)))
        return np.array([float(rel[i]) for i in dep])

    def worst(xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return np.array([float(np.min(margins(x))) for x in np.atleast_2d(xs)])

    f0 = float(worst(x0)[0])
    try:
        from scipy.optimize import minimize
    except ImportError:  # pragma: no cover - scipy is in the venv
        return _pattern_search(worst, x0, np.random.default_rng(0), lo, hi)
    n = x0.size
    res = minimize(lambda z: -z[n], np.append(x0, f0), method='SLSQP',
                   jac=lambda z: np.append(np.zeros(n), -1.0),
                   constraints=[{'type': 'ineq', 'fun': lambda z: margins(z[:n]) - z[n]}],
                   bounds=[(lo, hi)] * n + [(-1.0, 1.0)],
                   options={'maxiter': 200, 'ftol': 1e-12})
    x1 = np.clip(res.x[:n], lo, hi)
    f1 = float(worst(x1)[0])
    x1, f1 = (x1, f1) if f1 > f0 else (x0.copy(), f0)
    # From an infeasible start SLSQP can stall; a short derivative-free pass picks up the rest.
    return _pattern_search(worst, x1, np.random.default_rng(0), lo, hi, step=0.25)


def search_free_constants(plant: Any, gains: ControllerGains, *, sigma8_variant: str = 'printed',
                          seed: int = 0, n_samples: int = 4000,
                          minimise_ultimate_bound: bool = True, backend: str = 'compiled'
                          ) -> tuple[dict[str, float], float]:
    """Choose β, μ, δ1..δ5 > 0 for the proof of Lemma 5.

    Phase 1 maximises the worst relative margin of the conditions that depend on them
    (log-uniform seeded random sampling over [1e-6, 1e6], then SLSQP on the epigraph form
    from the 8 best samples, in log space). If that leaves every such condition holding and
    ``minimise_ultimate_bound``, phase 2 maximises λ·λ1 (λ = λ3/λ2, λ1 = 1 − β1), i.e. it
    minimises the ultimate bounds (58)-(60), among choices that keep at least half of the
    phase-1 worst relative margin (the optimum of λ·λ1 alone sits on the boundary of the
    feasible set, where a condition holds by a hair). Deterministic for a given ``seed``.

    ``backend='compiled'`` (the default) runs the same algorithm compiled
    (:mod:`.stability_compiled`: milliseconds instead of ~0.4 s) and, where the conditions
    cannot all hold, chooses δ2 (which enters only (45) and (50)) where those two margins are
    equal; ``'python'`` is this reference, whose verdicts of those two conditions then depend
    on the last bit of its arithmetic (see :mod:`.stability_compiled`).

    :return: (free constants by name, worst relative margin at them).
    """
    p = PlantConstants.from_any(plant)
    if backend == 'compiled':
        _check_variant(sigma8_variant)
        from .stability_compiled import search_free_constants as compiled_search

        return compiled_search(p, gains, sigma8_variant=sigma8_variant, seed=seed,
                               n_samples=n_samples,
                               minimise_ultimate_bound=minimise_ultimate_bound)
    if backend != 'python':
        raise ValueError(f"backend = {backend!r} is out of range: must be 'compiled' or "
                         "'python'")
    table = _condition_table(p, gains, sigma8_variant)
    rng = np.random.default_rng(seed)
    lo, hi = math.log(1e-6), math.log(1e6)
    x = rng.uniform(lo, hi, size=(n_samples, len(FREE_CONSTANTS)))

    def worst(xs: NDArray[np.float64]) -> NDArray[np.float64]:
        return _objective(table, p, gains, xs, False)

    starts = x[np.argsort(worst(x))[-8:]]
    results = [_max_min_polish(table, s, lo, hi) for s in starts]
    x_best, f_best = max(results, key=lambda r: r[1])
    if f_best > 1e-6 and minimise_ultimate_bound:
        def bound(xs: NDArray[np.float64]) -> NDArray[np.float64]:
            return _objective(table, p, gains, xs, True, keep_margin=0.5 * f_best)
        x_bound, _ = _pattern_search(bound, x_best, rng, lo, hi, n_random=32)
        x_best, f_best = x_bound, float(worst(x_bound[None, :])[0])
    free = dict(zip(FREE_CONSTANTS, (float(math.exp(t)) for t in x_best), strict=True))
    return free, float(f_best)


def check_conditions(plant: Any, gains: ControllerGains, *,
                     disturbance_bounds: tuple[float, float, float] = PAPER_DISTURBANCE_BOUNDS,
                     free_constants: Mapping[str, float] | None = None,
                     sigma8_variant: str = 'printed', seed: int = 0,
                     minimise_ultimate_bound: bool = True,
                     backend: str = 'compiled') -> StabilityReport:
    """Evaluate the sufficient conditions (44)-(53) and λ1 > 0 (Lemma 4).

    :param plant: true plant constants: a :class:`PlantConstants`, a mapping, or any object
        with the attributes ``mass_per_length, tip_mass, length, bending_stiffness,
        rotary_inertia, tip_inertia, hub_inertia, shear_stiffness`` (the plant's naming).
    :param gains: the controller gains.
    :param disturbance_bounds: D1, D2, D3 with |di| <= Di (Assumption 1), for c of (54).
    :param free_constants: β, μ, δ1..δ5 to use; if None they are searched for
        (:func:`search_free_constants`).
    :param sigma8_variant: ``'printed'`` (default, eq. 53 as printed) or ``'consistent'``.
    :param seed: seed of the search.
    :param minimise_ultimate_bound: run phase 2 of the search (see
        :func:`search_free_constants`).
    :param backend: ``'compiled'`` or ``'python'`` (the reference search).
    :return: a :class:`StabilityReport`, condition by condition; λ3, λ2, λ, c, c/λ and the
        ultimate bounds of (58)-(60) are filled in only if every condition holds.
    """
    p = PlantConstants.from_any(plant)
    d_bounds = tuple(float(d) for d in disturbance_bounds)
    if len(d_bounds) != 3 or not all(math.isfinite(d) and d >= 0 for d in d_bounds):
        raise ValueError(f'disturbance_bounds = {disturbance_bounds!r} is out of range: '
                         'must be 3 finite values >= 0')
    table = _condition_table(p, gains, sigma8_variant)
    if free_constants is None:
        free, _ = search_free_constants(p, gains, sigma8_variant=sigma8_variant, seed=seed,
                                        minimise_ultimate_bound=minimise_ultimate_bound,
                                        backend=backend)
    else:
        free = {name: float(free_constants[name]) for name in FREE_CONSTANTS}
        for name, value in free.items():
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name} = {value!r} is out of range: must be finite and > 0')
    values, rel = _margins(table, free)
    conditions = tuple(
        ConditionResult(name=row[0], equation=row[1], expression=row[2], value=float(val),
                        relative_margin=float(r), holds=bool(val > 0),
                        depends_on_free_constants=row[3])
        for row, val, r in zip(table, values, rel, strict=True))
    all_hold = all(c.holds for c in conditions)
    beta1 = float(beta1_of(p, free['beta'], free['mu']))
    lambda1, lambda2 = 1.0 - beta1, 1.0 + beta1
    lam3 = lam3_name = lam = c = v_inf = w_inf = phi_inf = e_inf = None
    if all_hold:
        named = {cond.name: cond.value for cond in conditions}
        lam3_terms = {name: float(t)
                      for name, t in _lambda3_terms(p, gains, free, named).items()}
        lam3_name = min(lam3_terms, key=lam3_terms.__getitem__)
        lam3 = lam3_terms[lam3_name]
        k, ei, l_ = p.shear_stiffness, p.bending_stiffness, p.length
        lam = lam3 / lambda2
        d1, d2, d3 = d_bounds
        c = (gains.iota1 * d1**2 + gains.iota2 * d2**2 + gains.iota3 * d3**2
             + gains.chi1 * (k**2 + p.tip_mass**2) + gains.chi2 * (ei**2 + p.tip_inertia**2)
             + gains.chi3 * p.hub_inertia**2) / 2
        v_inf = c / lam
        w_inf = math.sqrt(28 * l_**3 / (ei * lambda1) * v_inf)                   # (58)
        phi_inf = math.sqrt(2 * l_ / (ei * lambda1) * v_inf)                     # (59)
        e_inf = math.sqrt(2 / ((gains.k3 + gains.k4) * lambda1) * v_inf)         # (60)
    return StabilityReport(
        conditions=conditions, all_hold=all_hold, free_constants=free,
        worst_relative_margin=float(min(c_.relative_margin for c_ in conditions)),
        sigma8_variant=sigma8_variant, beta1=beta1, lambda1=lambda1, lambda2=lambda2,
        lambda3=lam3, lambda3_limiting_term=lam3_name, decay_rate=lam, c=c,
        disturbance_bounds=d_bounds, ultimate_bound_v=v_inf, ultimate_bound_deflection=w_inf,
        ultimate_bound_rotation=phi_inf, ultimate_bound_angle_error=e_inf)



def conforming_gains(plant: Any = PAPER_PLANT, base: ControllerGains | None = None, *,
                     min_relative_margin: float = 0.1, sigma8_variant: str = 'printed',
                     seed: int = 0) -> ControllerGains:
    """A gain set, close to ``base`` (default: the paper's), for which (44)-(53) all hold.

    Algebra at the paper's plant (ρ = 0.1, l = 1, EI = 10, Iρ = 1, K = 2), as printed:
    (44) needs k1 > K/2 = 1 and k5 > EI/2 = 5; we take k1 = max(k1, K), k5 = max(k5, EI)
    (relative margin 1/3). λ1 > 0 needs β1 = 20β(2.4 + μ) < 1, so β < 0.021; σ6 needs
    μ < 1/2; σ7 needs (δ3, δ5 → 0) δ4 < (5 + 10μ)/(2(1 − μ)); σ8 as printed needs
    δ1 > 2/(β(1 − (1 − μ)/δ4)), whose infimum over the rest is about 2/0.0165 ≈ 121, and (45)
    needs k3 > K δ1, so k3 must exceed about 242 N m/rad: the paper's k3 = 200 cannot satisfy
    (45) and (53) together. k4 > βρlδ2 with δ2 > 2l (σ5) is met by k4 = 1. So k3 (and k4, if
    (45) asks) is doubled from ``base`` until every condition holds with worst relative
    margin >= ``min_relative_margin`` (phase-1 search). At the paper's plant this gives
    k3 = 800, k5 = 10, the rest as in the paper (k3 = 400 already gives 0.08).

    :raises ValueError: if doubling k3, k4 twenty times does not help (a condition that
        depends only on the plant and the free constants cannot be met).
    """
    p = PlantConstants.from_any(plant)
    g = PAPER_GAINS if base is None else base
    g = dataclasses.replace(g, k1=max(g.k1, p.shear_stiffness), k5=max(g.k5, p.bending_stiffness))
    for _ in range(20):
        report = check_conditions(p, g, sigma8_variant=sigma8_variant, seed=seed,
                                  minimise_ultimate_bound=False)
        if report.all_hold and report.worst_relative_margin >= min_relative_margin:
            return g
        k4_short = report.condition('k4 - beta*rho*l*delta2').relative_margin < min_relative_margin
        g = dataclasses.replace(g, k3=2 * g.k3, k4=2 * g.k4 if k4_short else g.k4)
    failing = ', '.join(f'{c.name} {c.equation}' for c in report.failing()) or 'none'
    raise ValueError(f'no conforming gains found near the given ones (failing: {failing}; '
                     f'worst relative margin {report.worst_relative_margin:.3g})')


@dataclasses.dataclass(frozen=True)
class ClosedLoopSpectrum:
    """Spectrum of the linearised closed loop A + B F C.

    :ivar eigenvalues: complex, shape (n,), sorted by real part, largest first.
    :ivar decay_rate: −max Re λ over the non-trivial eigenvalues (> 0: locally stable), 1/s.
    :ivar n_trivial: number of eigenvalues with |λ| <= zero_tol·max(1, max|λ|), left out of
        the decay rate (structural zeros, e.g. a mode that neither B nor C sees).
    :ivar feedback: F, shape (3, 10).
    :ivar a_closed: A + B F C, shape (n, n).
    """

    eigenvalues: NDArray[np.complex128]
    decay_rate: float
    n_trivial: int
    feedback: NDArray[np.float64]
    a_closed: NDArray[np.float64]

    def to_dict(self) -> dict[str, Any]:
        """JSON-friendly summary (eigenvalues as [re, im] pairs; matrices left out)."""
        return {'eigenvalues': [[float(z.real), float(z.imag)] for z in self.eigenvalues],
                'decay_rate': self.decay_rate, 'n_trivial': self.n_trivial}


def closed_loop_eigenvalues(linear_model: Any, gains: ControllerGains,
                            frozen_estimates: ControllerState | None = None, *,
                            zero_tol: float = 1e-9) -> ClosedLoopSpectrum:
    """Eigenvalues of the plant linearised about θ = θd, closed by (11)-(13) with frozen estimates.

    ``A_cl = A + B F C`` with F from :func:`timo_controller_node.core.laws.feedback_matrix`
    (tanh(ζ)D̂ → D̂ζ). The linear model's state must be measured from the set point, i.e. its
    θ is θ − θd, so that C x gives the measurement with e in place of θ. The plant is not
    imported: any object with the attributes below will do (the plant core provides one).

    :param linear_model: object with ``A`` (n, n), ``B`` (n, 3) in ``COMMAND_FIELDS`` order
        and ``C`` (10, n) in ``MEASUREMENT_FIELDS`` order (continuous time, SI units).
    :param gains: controller gains.
    :param frozen_estimates: estimates to freeze; default ``initial_state(gains)``.
    :param zero_tol: relative tolerance below which an eigenvalue counts as trivial (zero).
    :return: a :class:`ClosedLoopSpectrum`.
    """
    a = np.asarray(linear_model.A, dtype=np.float64)
    b = np.asarray(linear_model.B, dtype=np.float64)
    c = np.asarray(linear_model.C, dtype=np.float64)
    n = a.shape[0]
    if a.shape != (n, n) or b.shape != (n, 3) or c.shape != (10, n):
        raise ValueError(f'linear model shapes A {a.shape}, B {b.shape}, C {c.shape}: '
                         f'must be (n, n), (n, 3), (10, n)')
    est = initial_state(gains) if frozen_estimates is None else frozen_estimates
    f = feedback_matrix(gains, est)
    a_cl = a + b @ f @ c
    eig = np.linalg.eigvals(a_cl)
    eig = eig[np.lexsort((-eig.imag, -eig.real))]
    scale = max(1.0, float(np.max(np.abs(eig)))) if eig.size else 1.0
    trivial = np.abs(eig) <= zero_tol * scale
    rest = eig[~trivial]
    decay = float(-np.max(rest.real)) if rest.size else math.inf
    return ClosedLoopSpectrum(eigenvalues=eig, decay_rate=decay, n_trivial=int(trivial.sum()),
                              feedback=f, a_closed=a_cl)
