"""Compiled statistics of a run's sampled signals for :mod:`timo_analysis.report`.

One pass over a signal x[0..n) gives what the metrics need of it over the whole run and over
its late window x[start..n) (the window is a tail of the samples: times increase), leaving out
the samples that are not finite (a missing message in a bag):

* max |x| and Σ x² with the count of finite samples, for each window (RMS = sqrt(Σ x² / count));
* the first and the last finite sample.

A sweep computes ~30 metrics per run from the compiled loop's arrays (38,001 samples for the
paper's 19 s run); the numpy form (``np.isfinite`` and a copy of the finite samples per
statistic) made metrics_from_arrays ~2.3 ms a run, this ~0.5 ms (~20 µs a signal).

Σ x² is summed in four interleaved partial sums, in a fixed order (never BLAS, never threads,
no fast-math reassociation): the same input gives the same bits on every machine and in every
Dask worker.  It differs from numpy's pairwise sum only by rounding, a relative ~1e-15 at the
paper's size (the bound for four sequential sums of non-negative terms is ~n/4 ε).
"""
from __future__ import annotations

import math

import numpy as np
from numba import njit
from numpy.typing import NDArray

#: Fields of :func:`summary`'s tuple.
MAX_ABS, SUM_SQ, COUNT, MAX_ABS_LATE, SUM_SQ_LATE, COUNT_LATE, FIRST, LAST = range(8)


@njit(cache=True, inline='always')
def _block_all_finite(x, lo, hi):  # pragma: no cover - compiled
    """(max |x|, Σ x²) over x[lo:hi] as if every sample were finite.  Σ x² is finite only
    when they all are: a NaN or ±inf makes it NaN or inf for good (the terms are ≥ 0)."""
    s0 = s1 = s2 = s3 = 0.0
    m0 = m1 = m2 = m3 = 0.0
    i = lo
    # four independent chains (the adds of one do not wait for another's); each is summed in
    # sample order, never reassociated, so the bits do not depend on the compiler's choices
    while i + 4 <= hi:
        a, b, c, d = x[i], x[i + 1], x[i + 2], x[i + 3]
        s0 += a * a
        s1 += b * b
        s2 += c * c
        s3 += d * d
        m0 = max(m0, abs(a))
        m1 = max(m1, abs(b))
        m2 = max(m2, abs(c))
        m3 = max(m3, abs(d))
        i += 4
    while i < hi:
        a = x[i]
        s0 += a * a
        m0 = max(m0, abs(a))
        i += 1
    return max(max(m0, m1), max(m2, m3)), (s0 + s1) + (s2 + s3)


@njit(cache=True, inline='always')
def _block_finite_only(x, lo, hi):  # pragma: no cover - compiled
    """(max |x|, Σ x², count) over the finite samples of x[lo:hi], in the chains and order of
    :func:`_block_all_finite` (a left-out sample adds nothing to its chain)."""
    s0 = s1 = s2 = s3 = 0.0
    m0 = m1 = m2 = m3 = 0.0
    count = 0
    i = lo
    while i + 4 <= hi:
        a, b, c, d = x[i], x[i + 1], x[i + 2], x[i + 3]
        if math.isfinite(a):
            s0 += a * a
            m0 = max(m0, abs(a))
            count += 1
        if math.isfinite(b):
            s1 += b * b
            m1 = max(m1, abs(b))
            count += 1
        if math.isfinite(c):
            s2 += c * c
            m2 = max(m2, abs(c))
            count += 1
        if math.isfinite(d):
            s3 += d * d
            m3 = max(m3, abs(d))
            count += 1
        i += 4
    while i < hi:
        a = x[i]
        if math.isfinite(a):
            s0 += a * a
            m0 = max(m0, abs(a))
            count += 1
        i += 1
    return max(max(m0, m1), max(m2, m3)), (s0 + s1) + (s2 + s3), count


@njit(cache=True, inline='always')
def _block(x, lo, hi):  # pragma: no cover - compiled
    """(max |x|, Σ x², finite count) over x[lo:hi], non-finite samples left out: the plain
    loop (most signals are finite throughout), the checking one only when it must."""
    m, s = _block_all_finite(x, lo, hi)
    if math.isfinite(s):
        return m, s, hi - lo
    return _block_finite_only(x, lo, hi)


@njit(cache=True)
def summary(x, start):  # pragma: no cover - compiled
    """Statistics of the finite samples of ``x`` (1-D float64) whole and over ``x[start:]``.

    :param start: first sample of the late window, 0 to ``x.size`` (``x.size``: empty).
    :return: (max |x|, Σ x², count, max |x| late, Σ x² late, count late, first finite, last
        finite); a max is 0 and first/last are NaN where the count is 0.
    """
    n = x.shape[0]
    start = min(max(start, 0), n)
    m_early, s_early, c_early = _block(x, 0, start)
    m_late, s_late, c_late = _block(x, start, n)
    first = last = np.nan
    for i in range(n):
        if math.isfinite(x[i]):
            first = x[i]
            break
    for i in range(n - 1, -1, -1):
        if math.isfinite(x[i]):
            last = x[i]
            break
    return (max(m_early, m_late), s_early + s_late, c_early + c_late,
            m_late, s_late, c_late, first, last)


@njit(cache=True)
def last_finite(x):  # pragma: no cover - compiled
    """The last finite sample of ``x`` (1-D float64); NaN when there is none."""
    for i in range(x.shape[0] - 1, -1, -1):
        if math.isfinite(x[i]):
            return x[i]
    return np.nan


@njit(cache=True, inline='always')
def _last_outside(e, band, start):  # pragma: no cover - compiled
    """The last i ≤ ``start`` with e[i] finite and |e[i]| > band; -1 if none.  (A NaN is never
    > band; an inf is, and is left out.)"""
    for i in range(start, -1, -1):
        value = abs(e[i])
        if value > band and value != np.inf:
            return i
    return -1


@njit(cache=True, inline='always')
def _next_finite(e, i):  # pragma: no cover - compiled
    """The first j > i with e[j] finite; -1 if none."""
    for j in range(i + 1, e.shape[0]):
        if math.isfinite(e[j]):
            return j
    return -1


@njit(cache=True)
def settling_indices(e, band_a, band_b):  # pragma: no cover - compiled
    """For each band, the index of the first finite sample of ``e`` after which every finite
    sample has |e| ≤ band; -1 when the last finite sample is outside the band or none is
    finite.  Scans from the end to the last sample outside the narrower band, then on to the
    last outside the wider one (it cannot come later)."""
    narrow, wide = (band_a, band_b) if band_a <= band_b else (band_b, band_a)
    last_narrow = _last_outside(e, narrow, e.shape[0] - 1)
    last_wide = _last_outside(e, wide, last_narrow) if last_narrow >= 0 else -1
    index_narrow, index_wide = _next_finite(e, last_narrow), _next_finite(e, last_wide)
    if band_a <= band_b:
        return index_narrow, index_wide
    return index_wide, index_narrow


def as_samples(x: NDArray) -> NDArray[np.float64]:
    """``x`` as a 1-D float64 array: a view when it already is one (or a contiguous array)."""
    x = np.asarray(x, dtype=np.float64)
    return x if x.ndim == 1 else x.reshape(-1)


def warm_up() -> None:
    """Load (or compile) the kernels now, for the contiguous arrays of the compiled loop (a
    sweep worker's first run then times its metrics, not their loading)."""
    x = np.zeros(5)
    summary(x, 2)
    last_finite(x)
    settling_indices(x, 0.1, 0.2)
