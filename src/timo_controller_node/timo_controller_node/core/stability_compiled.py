"""The search of the free constants β, μ, δ1..δ5 of Lemma 5 compiled with numba: the algorithm
of :func:`.stability.search_free_constants` (``backend='python'``, the reference), run in one
compiled call per phase instead of ~10,000 Python evaluations of the conditions (44)-(53).

Same algorithm, same numbers where the problem fixes them:

- the same seeded log-uniform samples (numpy's generator, drawn once per seed and cached), the
  same 8 best starts, the same polish of each (SLSQP on the epigraph form with SciPy's forward
  differences, :mod:`.slsqp_compiled`), the same pattern searches with the same random
  directions (numpy's generators, cached), the same phase 2 (maximise λ·λ1 keeping half of the
  phase-1 margin);
- the conditions are the expressions of :func:`.stability._condition_table` in the same
  operation order.

Not the same bits: ``exp`` is the C library's (numpy's array ``exp`` is SIMD code that differs
in the last bit for ~5 % of arguments) and SLSQP's linear algebra is written out instead of
calling OpenBLAS.  That does not matter for the verdicts the problem determines, and it could
not be avoided for the ones it does not: the search is chaotic in the last bit (a one-ulp
change of one ``exp``, or a second BLAS thread, moves the point it ends at), and where the
conditions cannot all hold, the verdict of a condition the maximin leaves slack depends on that
point.  Measured with the reference on 120 random plant/gain sets: numpy's ``exp`` replaced by
``math.exp`` changed the per-condition verdicts of 7 sets, two OpenBLAS threads instead of one
those of 11; ``all_hold`` and the worst margin (to 1e-11) never changed.  Nearly all the flips
were σ5 (50) or k4 − βρlδ2 (45): δ2 enters those two conditions only, so once the others bind,
nothing moves δ2 from where the search's start put it.  Here, when the conditions cannot all
hold (no phase 2), δ2 is set to √(2 k4/(β ρ)), where the two margins are equal: the δ2 that
maximises the smaller of the two, which leaves every other condition as it was.  So a verdict
of (45) or (50) says whether it can hold at the search's β, not where a random start left δ2.
"""
from __future__ import annotations

import math
import threading
from typing import Any

import numpy as np
from numba import njit
from numpy.typing import NDArray

from . import slsqp_compiled as sq

N_FREE = 7
#: Indices of the conditions (in the order of ``stability._condition_table``) that depend on
#: the free constants; the two (44) conditions come first and do not.
DEPENDENT = tuple(range(2, 13))
N_CONDITIONS = 13
_EPS_STEP = float(np.sqrt(np.finfo(np.float64).eps))   # SciPy's default finite-difference step
_MAX_ITERATIONS = 10_000                                # the reference's guard of the searches
_BUFFER = sq.buffer_size(N_FREE + 1, 11)                # SLSQP's work for x, t and 11 margins

# the constant vector the compiled functions read (plant, gains, bounds)
(_RHO, _L, _EI, _IRHO, _K, _L2, _K1, _K2, _K3, _K4, _K5, _DEN, _LAM3_FIXED, _VARIANT, _LO,
 _HI) = range(16)


def constants(p: Any, gains: Any, sigma8_variant: str) -> NDArray[np.float64]:
    """The float64 vector of plant, gain and bound constants the compiled code reads, each
    computed as the reference computes it (``l**2``, ``min(...)`` in Python)."""
    k, ei = p.shear_stiffness, p.bending_stiffness
    fixed = (  # the λ3 terms of (54) that do not depend on the free constants, as in _lambda3
        (2 * gains.k1 - k) / p.tip_mass, (2 * gains.k5 - ei) / p.tip_inertia,
        2 * gains.k2 / p.hub_inertia, gains.chi1 * min(gains.adaptation_gain1),
        gains.chi2 * min(gains.adaptation_gain2), gains.chi3, gains.iota1, gains.iota2,
        gains.iota3)
    return np.array([
        p.mass_per_length, p.length, ei, p.rotary_inertia, k, p.length**2, gains.k1, gains.k2,
        gains.k3, gains.k4, gains.k5,
        min(p.mass_per_length, p.rotary_inertia, ei, k), float(np.min(fixed)),
        0.0 if sigma8_variant == 'printed' else 1.0, math.log(1e-6), math.log(1e6)])


# --- the conditions ---------------------------------------------------------------------------

@njit(cache=True, inline='always')
def _margin2(t0, t1):  # pragma: no cover - compiled
    return (0.0 + t0) + t1, (0.0 + abs(t0)) + abs(t1)


@njit(cache=True, inline='always')
def _margin3(t0, t1, t2):  # pragma: no cover - compiled
    return ((0.0 + t0) + t1) + t2, ((0.0 + abs(t0)) + abs(t1)) + abs(t2)


@njit(cache=True, inline='always')
def _beta1(pc, beta, mu):  # pragma: no cover - compiled
    """β1 of eq. (34) (stability.beta1_of)."""
    rho, l_, irho = pc[_RHO], pc[_L], pc[_IRHO]
    a = 2 * rho * l_
    b = (l_ + mu) * irho
    top = a if a >= b else b
    c = irho * l_ + (mu * irho + 14 * rho * l_) * pc[_L2]
    top = top if top >= c else c
    return 2 * beta * top / pc[_DEN]


@njit(cache=True)
def conditions_into(v, pc, values, rel):  # pragma: no cover - compiled
    """The 13 conditions at free constants ``v`` = (β, μ, δ1..δ5) (not logs): their values
    (> 0: holds) and relative margins value / Σ|terms|, in the table's order."""
    beta, mu, d1, d2, d3, d4, d5 = v[0], v[1], v[2], v[3], v[4], v[5], v[6]
    rho, l_, ei, irho, k, l2 = pc[_RHO], pc[_L], pc[_EI], pc[_IRHO], pc[_K], pc[_L2]
    one_mu = abs(1 - mu)
    values[0], s = _margin2(pc[_K1], -k / 2)
    rel[0] = values[0] / s
    values[1], s = _margin2(pc[_K5], -ei / 2)
    rel[1] = values[1] / s
    values[2], s = _margin2(pc[_K4], -beta * rho * l_ * d2)
    rel[2] = values[2] / s
    values[3], s = _margin2(pc[_K3], -k * d1)
    rel[3] = values[3] / s
    values[4], s = _margin2(k / 2, -beta * rho * l_ / 2)
    rel[4] = values[4] / s
    values[5], s = _margin3(k / 2, -beta * k * l_ / d3, -beta * k * l_ / 2)
    rel[5] = values[5] / s
    values[6], s = _margin2(ei / 2, -beta * irho * l_ / 2)
    rel[6] = values[6] / s
    values[7], s = _margin3(ei / 2, -beta * ei * l_ / 2, -mu * beta * ei / d5)
    rel[7] = values[7] / s
    values[8], s = _margin2(beta * rho / 2, -beta * rho * l_ / d2)
    rel[8] = values[8] / s
    values[9], s = _margin2(beta * irho / 2, -mu * beta * irho)
    rel[9] = values[9] / s
    t0 = beta * ei / 2
    t1 = -beta * k * l2 * d3
    t2 = -beta * k * one_mu * l2 * d4
    t3 = mu * beta * ei
    t4 = -mu * beta * ei * d5
    values[10] = ((((0.0 + t0) + t1) + t2) + t3) + t4
    rel[10] = values[10] / (((((0.0 + abs(t0)) + abs(t1)) + abs(t2)) + abs(t3)) + abs(t4))
    if pc[_VARIANT] == 0.0:
        values[11], s = _margin3(beta * k / 2, -beta * one_mu / d4, -k / d1)
    else:
        values[11], s = _margin3(beta * k / 2, -beta * k * one_mu / d4, -k / d1)
    rel[11] = values[11] / s
    values[12], s = _margin2(1.0, -_beta1(pc, beta, mu))
    rel[12] = values[12] / s


@njit(cache=True, inline='always')
def _worst(rel):  # pragma: no cover - compiled
    """min of the dependent conditions' relative margins (NaN if any is NaN, as np.min)."""
    out = rel[2]
    for i in range(3, N_CONDITIONS):
        r = rel[i]
        if r != r or out != out:
            return math.nan
        if r < out:
            out = r
    return out


@njit(cache=True)
def _exp_into(x, v):  # pragma: no cover - compiled
    for i in range(N_FREE):
        v[i] = math.exp(x[i])


@njit(cache=True)
def _worst_at(x, pc, v, values, rel):  # pragma: no cover - compiled
    _exp_into(x, v)
    conditions_into(v, pc, values, rel)
    return _worst(rel)


@njit(cache=True)
def _bound_objective(x, pc, keep, v, values, rel):  # pragma: no cover - compiled
    """Phase 2: λ·λ1 = λ3 (1 − β1)/(1 + β1) where every dependent margin exceeds ``keep``,
    else −inf (stability._objective with bound_phase)."""
    _exp_into(x, v)
    conditions_into(v, pc, values, rel)
    worst = _worst(rel)
    k3, k4, k = pc[_K3], pc[_K4], pc[_K]
    terms = (2 * values[8] / pc[_RHO], 2 * values[9] / pc[_IRHO], 2 * values[10] / pc[_EI],
             2 * values[11] / k, (2 * k3 - 2 * k * v[2]) / (k3 + k4), pc[_LAM3_FIXED])
    lam3 = terms[0]
    for t in terms[1:]:
        if t != t or lam3 != lam3:
            lam3 = math.nan
        elif t < lam3:
            lam3 = t
    beta1 = _beta1(pc, v[0], v[1])
    product = lam3 / (1 + beta1) * (1 - beta1)
    return product if worst > keep else -math.inf


@njit(cache=True)
def sample_worst(samples_exp, pc):  # pragma: no cover - compiled
    """The worst dependent margin at each sample; ``samples_exp`` (7, n) the samples' exp."""
    n = samples_exp.shape[1]
    out = np.empty(n)
    v = np.empty(N_FREE)
    values = np.empty(N_CONDITIONS)
    rel = np.empty(N_CONDITIONS)
    for j in range(n):
        for i in range(N_FREE):
            v[i] = samples_exp[i, j]
        conditions_into(v, pc, values, rel)
        out[j] = _worst(rel)
    return out


# --- pattern search and the SLSQP polish -------------------------------------------------------

@njit(cache=True)
def _argmax(values, count):  # pragma: no cover - compiled
    """np.argmax: the first maximum, or the first NaN."""
    best = 0
    if values[0] != values[0]:
        return 0
    for i in range(1, count):
        if values[i] != values[i]:
            return i
        if values[i] > values[best]:
            best = i
    return best


@njit(cache=True)
def _pattern_search(x0, pc, directions, step, kind, keep):  # pragma: no cover - compiled
    """stability._pattern_search on the worst margin (kind 0) or the phase-2 objective (kind 1)
    with the directions the reference's generator draws (``directions[i]``: the normalised
    directions of iteration i).  Returns (x, f, iterations); iterations == len(directions)
    means the table ran out before the step rule ended the search."""
    lo, hi = pc[_LO], pc[_HI]
    v = np.empty(N_FREE)
    values = np.empty(N_CONDITIONS)
    rel = np.empty(N_CONDITIONS)
    rows = directions.shape[1]
    trial = np.empty((rows, N_FREE))
    ft = np.empty(rows)
    x = x0.copy()
    fx = (_worst_at(x, pc, v, values, rel) if kind == 0
          else _bound_objective(x, pc, keep, v, values, rel))
    for it in range(directions.shape[0]):
        if step <= 1e-4:
            return x, fx, True
        for r in range(rows):
            for i in range(N_FREE):
                value = x[i] + step * directions[it, r, i]
                trial[r, i] = lo if value < lo else (hi if value > hi else value)
            ft[r] = (_worst_at(trial[r], pc, v, values, rel) if kind == 0
                     else _bound_objective(trial[r], pc, keep, v, values, rel))
        best = _argmax(ft, rows)
        if ft[best] > fx:
            x = trial[best].copy()
            fx = ft[best]
            step *= 1.5
        else:
            step *= 0.5
    return x, fx, step <= 1e-4 or directions.shape[0] >= _MAX_ITERATIONS


@njit(cache=True)
def _constraints(z, pc, v, values, rel, out):  # pragma: no cover - compiled
    """The epigraph constraints margin_i(x) − t >= 0, z = (x, t)."""
    _exp_into(z, v)
    conditions_into(v, pc, values, rel)
    for i in range(11):
        out[i] = rel[2 + i] - z[N_FREE]


@njit(cache=True)
def _jacobian(z, xl, xu, pc, v, values, rel, f0, f1, z1, base, c
              ):  # pragma: no cover - compiled
    """SciPy's approx_derivative(method='2-point', abs_step=√eps, bounds) of the constraints,
    column-major (11, 8) into ``c``.  A step of x_i changes exp(x_i) only: the others are
    reused (the same values a full evaluation computes)."""
    m = 11
    _constraints(z, pc, v, values, rel, f0)
    for r in range(m):
        base[r] = rel[2 + r]
    for i in range(N_FREE + 1):
        h = _EPS_STEP
        if (z[i] + h) - z[i] == 0.0:
            h = _EPS_STEP * (1.0 if z[i] >= 0 else -1.0) * max(1.0, abs(z[i]))
        lower = z[i] - xl[i]
        upper = xu[i] - z[i]
        fitting = abs(h) <= max(lower, upper)
        if (z[i] + h < xl[i] or z[i] + h > xu[i]) and fitting:
            h = -h
        if not fitting:
            h = upper if upper >= lower else -lower
        stepped = z[i] + h
        if i < N_FREE:
            for j in range(N_FREE):
                z1[j] = v[j]
            z1[i] = math.exp(stepped)
            conditions_into(z1, pc, values, rel)
            for r in range(m):
                f1[r] = rel[2 + r] - z[N_FREE]
        else:
            for r in range(m):
                f1[r] = base[r] - stepped
        dx = stepped - z[i]
        for r in range(m):
            c[r + i * m] = (f1[r] - f0[r]) / dx


@njit(cache=True)
def polish(x0, pc, directions):  # pragma: no cover - compiled
    """stability._max_min_polish: SLSQP on max t s.t. margin_i(x) >= t (ftol 1e-12, 200
    iterations, bounds on x and t ∈ [−1, 1]) from ``x0``, kept only if it improved the worst
    margin, then a pattern search of step 0.25.  Returns (x, worst margin, finished) as
    :func:`_pattern_search`."""
    n = N_FREE + 1
    m = 11
    lo, hi = pc[_LO], pc[_HI]
    v = np.empty(N_FREE)
    values = np.empty(N_CONDITIONS)
    rel = np.empty(N_CONDITIONS)
    f0 = _worst_at(x0, pc, v, values, rel)
    xl = np.empty(n)
    xu = np.empty(n)
    for i in range(N_FREE):
        xl[i] = lo
        xu[i] = hi
    xl[N_FREE] = -1.0
    xu[N_FREE] = 1.0
    z = np.empty(n)
    for i in range(N_FREE):
        z[i] = x0[i]
    z[N_FREE] = f0
    for i in range(n):
        z[i] = xl[i] if z[i] < xl[i] else (xu[i] if z[i] > xu[i] else z[i])
    sd = np.zeros(sq.SD_SIZE)
    sd[sq.SD_ACC] = 1e-12
    sd[sq.SD_TOL] = 1e-11
    si = np.zeros(sq.SI_SIZE, dtype=np.int64)
    si[sq.SI_ITERMAX] = 200
    si[sq.SI_M] = m
    si[sq.SI_N] = n
    mult = np.zeros(m + 2 * n + 2)
    c = np.zeros(m * n)
    d = np.zeros(m)
    gradx = np.zeros(n)
    gradx[N_FREE] = -1.0
    buffer = np.zeros(_BUFFER)
    indices = np.zeros(m + 2 * n + 2, dtype=np.int64)
    f_a = np.empty(m)
    f_b = np.empty(m)
    z1 = np.empty(n)
    base = np.empty(m)
    fx = -z[N_FREE]
    _jacobian(z, xl, xu, pc, v, values, rel, f_a, f_b, z1, base, c)
    _constraints(z, pc, v, values, rel, d)
    while True:
        sq.slsqp_step(sd, si, fx, gradx, c, d, z, mult, xl, xu, buffer, indices)
        mode = si[sq.SI_MODE]
        if mode == 1:
            fx = -z[N_FREE]
            _constraints(z, pc, v, values, rel, d)
        if mode == -1:
            _jacobian(z, xl, xu, pc, v, values, rel, f_a, f_b, z1, base, c)
        if abs(mode) != 1:
            break
    x1 = np.empty(N_FREE)
    for i in range(N_FREE):
        x1[i] = lo if z[i] < lo else (hi if z[i] > hi else z[i])
    f1 = _worst_at(x1, pc, v, values, rel)
    if not f1 > f0:
        x1 = x0.copy()
    return _pattern_search(x1, pc, directions, 0.25, 0, 0.0)


# --- the random numbers of the reference, cached ---------------------------------------------

class _Directions:
    """The normalised pattern-search directions a generator gives, iteration by iteration,
    drawn as the reference draws them and kept (the generator stays where it stopped)."""

    def __init__(self, rng: np.random.Generator, n_random: int) -> None:
        self.rng = rng
        self.n_random = n_random
        self.table = np.empty((0, 2 * N_FREE + n_random, N_FREE))

    def at_least(self, iterations: int) -> NDArray[np.float64]:
        if self.table.shape[0] < iterations:
            more = []
            for _ in range(iterations - self.table.shape[0]):
                dirs = np.vstack([np.eye(N_FREE), -np.eye(N_FREE),
                                  self.rng.normal(size=(self.n_random, N_FREE))])
                dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
                more.append(dirs)
            self.table = np.concatenate([self.table, np.stack(more)])
        return self.table


_LOCK = threading.Lock()
_POLISH_DIRECTIONS: list[_Directions] = []
_SEEDED: dict[tuple[int, int], tuple[NDArray, NDArray, _Directions]] = {}


def _seeded(seed: int, n_samples: int) -> tuple[NDArray, NDArray, _Directions]:
    """The samples of a seed (log constants), their exp (7, n), and the phase-2 directions
    (the same generator, after the samples)."""
    key = (seed, n_samples)
    if key not in _SEEDED:
        rng = np.random.default_rng(seed)
        samples = rng.uniform(math.log(1e-6), math.log(1e6), size=(n_samples, N_FREE))
        exps = np.empty((N_FREE, n_samples))
        for i in range(N_FREE):
            exps[i] = [math.exp(t) for t in samples[:, i]]
        _SEEDED[key] = (samples, exps, _Directions(rng, 32))
    return _SEEDED[key]


def _polish_directions() -> _Directions:
    if not _POLISH_DIRECTIONS:
        _POLISH_DIRECTIONS.append(_Directions(np.random.default_rng(0), 16))
    return _POLISH_DIRECTIONS[0]


def search_free_constants(p: Any, gains: Any, *, sigma8_variant: str = 'printed', seed: int = 0,
                          n_samples: int = 4000, minimise_ultimate_bound: bool = True
                          ) -> tuple[dict[str, float], float]:
    """:func:`.stability.search_free_constants` compiled (see the module docstring); ``p`` is
    a ``PlantConstants``.  Returns (free constants by name, worst relative margin)."""
    from .stability import FREE_CONSTANTS

    pc = constants(p, gains, sigma8_variant)
    with _LOCK:
        samples, exps, bound_directions = _seeded(seed, n_samples)
        polish_table = _polish_directions().at_least(512)[:512]
    worst = sample_worst(exps, pc)
    starts = samples[np.argsort(worst)[-8:]]
    x_best, f_best = None, -math.inf
    for start in starts:
        while True:
            x, f, finished = polish(np.ascontiguousarray(start), pc, polish_table)
            if finished:
                break
            with _LOCK:
                polish_table = _polish_directions().at_least(
                    min(2 * polish_table.shape[0], _MAX_ITERATIONS))
        if x_best is None or f > f_best:            # max(): the first of equal maxima
            x_best, f_best = x, f
    if f_best > 1e-6 and minimise_ultimate_bound:
        iterations = 512
        while True:
            with _LOCK:
                table = bound_directions.at_least(iterations)[:iterations]
            x, _, finished = _pattern_search(x_best, pc, table, 1.0, 1, 0.5 * f_best)
            if finished:
                break
            iterations = min(2 * iterations, _MAX_ITERATIONS)
        x_best = x
        v = np.empty(N_FREE)
        f_best = _worst_at(x_best, pc, v, np.empty(N_CONDITIONS), np.empty(N_CONDITIONS))
    free = dict(zip(FREE_CONSTANTS, (float(math.exp(t)) for t in x_best), strict=True))
    if not (f_best > 1e-6 and minimise_ultimate_bound):
        # δ2 enters only (45) k4 − βρlδ2 and σ5 (50): the δ2 that maximises the smaller of
        # the two margins makes them equal, βρlδ2/k4 = 2l/δ2 (see the module docstring)
        delta2 = math.sqrt(2 * gains.k4 / (free['beta'] * p.mass_per_length))
        free['delta2'] = min(max(delta2, 1e-6), 1e6)
    return free, float(f_best)
