"""The compiled statistics behind timo_analysis.report.metrics_from_arrays (window_stats).

Oracle: a straightforward numpy reference written here (np.isfinite, a copy of the finite
samples, np.max / np.mean per statistic: the definitions of report.py's module doc).  Maxima,
counts, first / last samples and settling indices must be equal; sums of squares and RMS values
agree to 1e-12 relative: the kernel adds x² in four sequential chains, numpy pairwise, so they
differ by rounding only (bound ~n/4 ε ≈ 1e-12 for n = 38,001, typically ~1e-15).
"""
from __future__ import annotations

import math
import os
import sys

import numpy as np
import pytest

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from timo_analysis import window_stats  # noqa: E402
from timo_analysis.report import METRIC_DOCS, metrics_from_arrays  # noqa: E402

RTOL = 1e-12
PAPER_SAMPLES = 38_001


def _finite(x):
    x = np.asarray(x, dtype=np.float64).ravel()
    return x[np.isfinite(x)]


def _ref_max_abs(x):
    x = _finite(x)
    return float(np.max(np.abs(x))) if x.size else None


def _ref_rms(x):
    x = _finite(x)
    return float(np.sqrt(np.mean(x * x))) if x.size else None


def _ref_last(x):
    x = _finite(x)
    return float(x[-1]) if x.size else None


def _ref_settling(t_ns, e, band):
    finite = np.isfinite(e)
    t_ns, e = t_ns[finite], e[finite]
    if e.size == 0:
        return None
    outside = np.nonzero(np.abs(e) > band)[0]
    if outside.size == 0:
        return float(t_ns[0] / 1e9)
    last = int(outside[-1])
    return None if last + 1 >= e.size else float(t_ns[last + 1] / 1e9)


def reference_metrics(a, theta_desired=None):
    """The metrics of METRIC_DOCS the straightforward way (boolean masks, copies)."""
    t_ns = np.rint(np.asarray(a['t']) * 1e9).astype(np.int64)
    t0, end = int(t_ns[0]), int(t_ns[-1])
    start = t0 + 10**10 if end - t0 >= 19 * 10**9 else t0 + (end - t0) // 2
    late = t_ns >= start
    m = {name: None for name in METRIC_DOCS}
    commands = [np.asarray(a[k]) for k in ('u', 'gamma1', 'gamma2') if k in a]
    m['open_loop'] = bool(np.all(np.concatenate([_finite(c) for c in commands]) == 0.0)
                          if commands else True)
    m['duration'] = (end - t0) / 1e9
    m['samples'] = t_ns.size
    m['late_window_start'] = start / 1e9
    w = np.asarray(a['w_tip'])
    m['tip_deflection_max_abs'] = _ref_max_abs(w)
    m['tip_deflection_rms'] = _ref_rms(w)
    m['tip_deflection_max_abs_late'] = _ref_max_abs(w[late])
    m['tip_deflection_rms_late'] = _ref_rms(w[late])
    m['tip_rotation_rms_late'] = _ref_rms(np.asarray(a['phi_tip'])[late])
    tp = np.rint(np.asarray(a['t_profile']) * 1e9).astype(np.int64)
    m['deflection_profile_max_abs_late'] = _ref_max_abs(np.asarray(a['w_profile'])[tp >= start])
    m['theta_final'] = _ref_last(a['theta'])
    e = np.asarray(a['e'])
    if np.isfinite(e).any():
        m['e_source'] = 'controller_state'
    else:
        e = np.asarray(a['theta']) - theta_desired
        m['e_source'] = 'theta - theta_desired'
    if np.isfinite(e).any():
        e0 = _finite(e)[0]
        m['e_initial_abs'] = abs(float(e0))
        m['e_final_abs'] = abs(float(_finite(e)[-1]))
        m['e_rms_late'] = _ref_rms(e[late])
        band = 0.02 * abs(float(e0))
        m['settling_band_2pct'] = band
        m['settling_time_2pct'] = _ref_settling(t_ns, e, band) if band > 0 else None
        m['settling_time_0p01rad'] = _ref_settling(t_ns, e, 0.01)
    for name in ('u', 'gamma1', 'gamma2'):
        x = np.asarray(a[name])
        applied = np.asarray(a[f'{name}_applied'])
        m[f'{name}_peak_abs'] = _ref_max_abs(x)
        m[f'{name}_rms'] = _ref_rms(x)
        m[f'{name}_rms_late'] = _ref_rms(x[late])
        m[f'{name}_applied_peak_abs'] = _ref_max_abs(applied)
        m[f'{name}_applied_rms_late'] = _ref_rms(applied[late])
    m['events'] = np.asarray(a['event_t']).size
    rows = np.isin(t_ns, tp)
    te, energy, beam = t_ns[rows], np.asarray(a['energy'])[rows], np.asarray(
        a['beam_energy'])[rows]
    m['energy_initial'] = float(energy[0])
    m['energy_final'] = float(energy[-1])
    m['beam_energy_rms_late'] = _ref_rms(beam[te >= start])
    if not m['open_loop']:
        for name in ('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat'):
            m[f'{name}_final'] = _ref_last(a[name])
    return m


def _assert_metrics_match(got, expected):
    assert got.keys() == expected.keys()
    for name, value in expected.items():
        if isinstance(value, float) and got[name] is not None and not isinstance(got[name], str):
            assert got[name] == pytest.approx(value, rel=RTOL, abs=0.0), name
        else:
            assert got[name] == value, (name, got[name], value)


def _sprinkle(rng, x, fraction):
    x = np.array(x, dtype=np.float64)
    bad = rng.random(x.shape) < fraction
    x[bad] = rng.choice([np.nan, np.inf, -np.inf], size=int(bad.sum()))
    return x


@pytest.mark.parametrize('n', [0, 1, 3, 4, 5, 17, 1000, PAPER_SAMPLES])
@pytest.mark.parametrize('fraction', [0.0, 0.01, 0.5, 1.0])
def test_summary_equals_numpy(n, fraction):
    """max |x|, RMS, count, first and last finite, whole and late, against numpy; start at
    0, inside and at n (an empty late window)."""
    rng = np.random.default_rng(n * 7 + int(fraction * 100))
    x = _sprinkle(rng, rng.normal(scale=3.0, size=n) * 10.0 ** rng.integers(-6, 6, n), fraction)
    for start in sorted({0, n // 3, max(n - 1, 0), n}):
        s = window_stats.summary(x, start)
        for (m, sq, c), part in (((s[0], s[1], s[2]), x), ((s[3], s[4], s[5]), x[start:])):
            finite = _finite(part)
            assert c == finite.size
            if c:
                assert m == _ref_max_abs(part)
                assert math.sqrt(sq / c) == pytest.approx(_ref_rms(part), rel=RTOL)
        finite = _finite(x)
        if finite.size:
            assert (s[6], s[7]) == (finite[0], finite[-1])
        else:
            assert math.isnan(s[6]) and math.isnan(s[7])


def test_summary_is_deterministic_and_layout_independent():
    """The same samples give the same bits twice and through a strided view (a bag's
    column) as through a contiguous copy."""
    rng = np.random.default_rng(3)
    table = _sprinkle(rng, rng.normal(size=(PAPER_SAMPLES, 3)), 0.001)
    column = table[:, 1]
    assert not column.flags.c_contiguous
    a = window_stats.summary(column, 20_000)
    assert a == window_stats.summary(column, 20_000)
    assert a == window_stats.summary(np.ascontiguousarray(column), 20_000)


def test_settling_indices_equal_numpy():
    """Both bands of one scan against the mask-and-nonzero reference, NaN and inf skipped,
    either band order, a signal that never settles and one with no finite sample."""
    rng = np.random.default_rng(5)
    t_ns = np.arange(2000, dtype=np.int64) * 500_000
    decay = np.exp(-np.arange(2000) / 300.0) * np.cos(np.arange(2000) / 7.0)
    cases = [decay, _sprinkle(rng, decay, 0.05), _sprinkle(rng, decay, 1.0),
             np.ones(2000), _sprinkle(rng, np.ones(2000), 0.3), np.zeros(0)]
    for e in cases:
        times = t_ns[:e.size]
        for a, b in ((0.02, 0.01), (0.01, 0.02), (0.5, 0.5), (2.0, 1e-9)):
            ia, ib = window_stats.settling_indices(e, a, b)
            got = [None if i < 0 else float(times[i] / 1e9) for i in (ia, ib)]
            assert got == [_ref_settling(times, e, a), _ref_settling(times, e, b)]


@pytest.fixture(scope='module')
def paper_runs():
    from timo_offline.batch_loop import run_compiled
    from timo_offline.scenario import load_scenario

    scenario = load_scenario()
    return (scenario.gains.theta_desired, run_compiled(scenario, views=True),
            run_compiled(scenario, open_loop=True, views=True))


def test_metrics_of_the_paper_run_equal_the_numpy_reference(paper_runs):
    theta_desired, closed, opened = paper_runs
    assert np.asarray(closed['t']).size == PAPER_SAMPLES
    for run in (closed, opened):
        _assert_metrics_match(metrics_from_arrays(run, theta_desired),
                              reference_metrics(run, theta_desired))


def test_metrics_skip_non_finite_samples_as_the_reference(paper_runs):
    """NaN and inf sprinkled into every signal (a bag with missing messages), then a run
    whose e and commands have no finite sample at all."""
    theta_desired, closed, _ = paper_runs
    rng = np.random.default_rng(11)
    keys = ('theta', 'w_tip', 'phi_tip', 'e', 'u', 'gamma1', 'gamma2', 'u_applied',
            'gamma1_applied', 'gamma2_applied', 'beam_energy', 'K_hat', 'M_hat', 'EI_hat',
            'J_hat', 'Ih_hat', 'w_profile')
    gappy = dict(closed)
    gappy.update({k: _sprinkle(rng, closed[k], 0.02) for k in keys})
    _assert_metrics_match(metrics_from_arrays(gappy, theta_desired),
                          reference_metrics(gappy, theta_desired))
    empty = dict(gappy)
    empty.update({k: np.full(PAPER_SAMPLES, np.nan) for k in
                  ('e', 'u', 'gamma1', 'gamma2', 'u_applied', 'gamma1_applied',
                   'gamma2_applied')})
    got = metrics_from_arrays(empty, theta_desired)
    _assert_metrics_match(got, reference_metrics(empty, theta_desired))
    assert got['e_source'] == 'theta - theta_desired' and got['u_rms'] is None
