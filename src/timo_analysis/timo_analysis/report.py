"""The paper's figures 2-12 and a metrics table, from bags or in-process runs.

:func:`metrics_from_arrays` takes the arrays of a run, either
``timo_analysis.analysis.load_bag(path).arrays()`` or ``closed_loop.run_scenario(...)``, and
returns the same numbers for the same scenario (times are compared as integer nanoseconds, so
the 1-ulp difference between ``k Tc`` and ``stamp / 1e9`` never moves a sample across a window
edge).  :func:`write_report` writes the figures and ``metrics.md`` / ``metrics.json``.

Metric definitions (also in :data:`METRIC_DOCS` and at the top of ``metrics.md``):

* **Windows.**  ``whole`` = every sample of the run.  ``late`` = [10 s, t_end] when the run
  lasts at least 19 s (the paper's 19 s run: [10, 19] s, after the transient), otherwise the
  second half [t0 + (t_end − t0)/2, t_end].
* **Tip deflection** |ω(l, t)| from the boundary measurement (every control period): maximum
  and RMS over both windows; the profile maximum max_z |ω(z, t)| over the late window from the
  recorded profiles.
* **Settling time of e** = θ − θd: the first sample time after which |e| stays within the band
  for the rest of the run; bands 2 % of |e(0)| (``settling_time_2pct``) and 0.01 rad
  (``settling_time_0p01rad``).  ``null`` when the last sample is outside the band.  e comes from
  the controller (``controller_state``); an open-loop run has none, and e = θ − θd is used when
  θd is given (``theta_desired``).
* **Commands** u, γ1, γ2: peak |·| over the whole run and RMS over the late window and the whole
  run.  u and γ2 jump at the travelling fronts of the paper's initial shape (SPEC.md): their
  peaks depend on the grid; compare them through the RMS values.  Absent commands (an open-loop
  bag without a command topic) count as zero.
* **Energy** E and V_e on the samples where both a bag and an in-process run have them (the
  profile instants): initial, final, RMS of V_e over the late window.
* **Estimates** K̂, M̂, EÎ, Ĵ, Îh at the last sample (closed loop only).
* **Realism** (``timo_sim_node.core.realism``): the inputs the actuators applied (peak, late
  RMS; the commanded ones without actuator limits), the number of events.  θ, ω(l), φ(l) are
  always the exact values (``boundary_state_true`` with a sensor model), e is the controller's.

Runs are labelled open / closed loop from their commands, or with the caller's labels (any
number of runs side by side, in the given order); every time plot marks the runs' events (a
dotted line and what changed).

Samples that are not finite (a missing message in a bag) are left out of every statistic.
A bag whose input is incomplete (:meth:`timo_analysis.analysis.Run.input_check`) is reported
all the same, with ``input_complete`` false, the count in ``input_missing_samples``, and its
warnings in ``metrics.md``, ``metrics.json`` (``input``) and on stderr (``timo report``).
"""
from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_analysis import window_stats

#: Runs at least this long use the paper's late window [10 s, t_end].
PAPER_DURATION_NS = 19_000_000_000
PAPER_LATE_START_NS = 10_000_000_000
#: The paper's θd (rad), used for an open-loop run's e when nothing better is known.
PAPER_THETA_DESIRED = math.pi / 3

#: Every metric: (unit, description).  Order = row order of metrics.md.
METRIC_DOCS: dict[str, tuple[str, str]] = {
    'open_loop': ('', 'u = γ1 = γ2 = 0 (no or all-zero commands)'),
    'duration': ('s', 't_end − t0'),
    'samples': ('', 'control instants'),
    'input_complete': ('', 'the input holds every sample its stamps span, and neither the '
                       'recorder nor timo bag repair counted a loss (bags only)'),
    'input_missing_samples': ('', 'samples missing over all topics (stamp gaps, the '
                              "recorder's counts, what repair dropped; bags only)"),
    'late_window_start': ('s', 'start of the late window (10 s for a ≥ 19 s run, else the '
                          'second half)'),
    'tip_deflection_max_abs': ('m', 'max |ω(l)|, whole run'),
    'tip_deflection_rms': ('m', 'RMS ω(l), whole run'),
    'tip_deflection_max_abs_late': ('m', 'max |ω(l)|, late window'),
    'tip_deflection_rms_late': ('m', 'RMS ω(l), late window'),
    'deflection_profile_max_abs_late': ('m', 'max over z of |ω(z,t)|, late window (profiles)'),
    'tip_rotation_rms_late': ('rad', 'RMS φ(l), late window'),
    'theta_final': ('rad', 'θ at the last sample'),
    'e_source': ('', 'controller_state, theta - theta_desired, or none'),
    'e_initial_abs': ('rad', '|e(0)|'),
    'e_final_abs': ('rad', '|e| at the last sample'),
    'e_rms_late': ('rad', 'RMS e, late window'),
    'settling_band_2pct': ('rad', '2 % of |e(0)|'),
    'settling_time_2pct': ('s', 'first time after which |e| ≤ 2 % |e(0)| for good'),
    'settling_time_0p01rad': ('s', 'first time after which |e| ≤ 0.01 rad for good'),
    'u_peak_abs': ('N', 'max |u|, whole run (grid-dependent, see SPEC.md)'),
    'u_rms': ('N', 'RMS u, whole run'),
    'u_rms_late': ('N', 'RMS u, late window'),
    'gamma1_peak_abs': ('N m', 'max |γ1|, whole run'),
    'gamma1_rms': ('N m', 'RMS γ1, whole run'),
    'gamma1_rms_late': ('N m', 'RMS γ1, late window'),
    'gamma2_peak_abs': ('N m', 'max |γ2|, whole run (grid-dependent, see SPEC.md)'),
    'gamma2_rms': ('N m', 'RMS γ2, whole run'),
    'gamma2_rms_late': ('N m', 'RMS γ2, late window'),
    'u_applied_peak_abs': ('N', 'max |u applied by the actuator|, whole run (= u without '
                           'actuator limits)'),
    'u_applied_rms_late': ('N', 'RMS applied u, late window'),
    'gamma1_applied_peak_abs': ('N m', 'max |applied γ1|, whole run'),
    'gamma1_applied_rms_late': ('N m', 'RMS applied γ1, late window'),
    'gamma2_applied_peak_abs': ('N m', 'max |applied γ2|, whole run'),
    'gamma2_applied_rms_late': ('N m', 'RMS applied γ2, late window'),
    'events': ('', 'events that changed the plant during the run'),
    'energy_initial': ('J', 'E at the first energy sample'),
    'energy_final': ('J', 'E at the last energy sample'),
    'beam_energy_rms_late': ('J', 'RMS V_e, late window (energy samples)'),
    'K_hat_final': ('N', 'K̂ at the last sample'),
    'M_hat_final': ('kg', 'M̂ at the last sample'),
    'EI_hat_final': ('N m²', 'EÎ at the last sample'),
    'J_hat_final': ('kg m²', 'Ĵ at the last sample'),
    'Ih_hat_final': ('kg m²', 'Îh at the last sample'),
}


def _ns(t: NDArray) -> NDArray[np.int64]:
    return np.rint(np.asarray(t, dtype=np.float64) * 1e9).astype(np.int64)


def _times_ns(t: NDArray) -> tuple[NDArray[np.int64], bool]:
    """Times (s) as integer nanoseconds, and whether they strictly increase."""
    t_ns = _ns(t)
    return t_ns, bool(t_ns.ndim == 1 and np.all(t_ns[1:] > t_ns[:-1]))


def late_window_start_ns(t_ns: NDArray[np.int64]) -> int:
    """Start (ns) of the late window of a run sampled at ``t_ns`` (see the module doc)."""
    t0, end = int(t_ns[0]), int(t_ns[-1])
    if end - t0 >= PAPER_DURATION_NS:
        return t0 + PAPER_LATE_START_NS
    return t0 + (end - t0) // 2


class _Signal:
    """One signal's statistics over the whole run and its late window, finite samples only
    (:func:`timo_analysis.window_stats.summary`: one compiled pass, no copies)."""

    __slots__ = ('max_abs', 'rms', 'max_abs_late', 'rms_late', 'first', 'last')

    def __init__(self, x: NDArray, late: slice | NDArray[np.bool_] | None = None) -> None:
        x = window_stats.as_samples(x)
        if isinstance(late, slice):
            s = window_stats.summary(x, late.start)
        elif late is None:
            s = window_stats.summary(x, x.size)
        else:
            # a late window that is not a tail (times not increasing): its samples apart
            s = window_stats.summary(x, x.size)
            tail = window_stats.summary(np.ascontiguousarray(x[late]), 0)
            s = s[:3] + tail[:3] + s[6:]
        count, count_late = s[window_stats.COUNT], s[window_stats.COUNT_LATE]
        self.max_abs = float(s[window_stats.MAX_ABS]) if count else None
        self.rms = float(math.sqrt(s[window_stats.SUM_SQ] / count)) if count else None
        self.max_abs_late = float(s[window_stats.MAX_ABS_LATE]) if count_late else None
        self.rms_late = (float(math.sqrt(s[window_stats.SUM_SQ_LATE] / count_late))
                         if count_late else None)
        self.first = float(s[window_stats.FIRST]) if count else None
        self.last = float(s[window_stats.LAST]) if count else None


def _tail_or_mask(mask: NDArray[np.bool_]) -> slice | NDArray[np.bool_]:
    """``mask`` as the slice it selects when it is one tail of the samples (a late window of
    increasing times; an empty window is the empty tail): a view instead of a copy; else the
    mask."""
    if mask.size == 0 or not mask[-1]:
        return slice(mask.size, None) if not mask.any() else mask
    first = int(np.argmax(mask))
    if mask[first:].all():
        return slice(first, None)
    return mask


def _max_abs(x: NDArray) -> float | None:
    """max |x| over the finite samples; None when there is none."""
    return _Signal(x).max_abs


def _rms(x: NDArray) -> float | None:
    """RMS of the finite samples; None when there is none."""
    return _Signal(x).rms


def _last_finite(x: NDArray) -> float | None:
    last = float(window_stats.last_finite(window_stats.as_samples(x)))
    return last if math.isfinite(last) else None


def settling_time(t_ns: NDArray[np.int64], e: NDArray, band: float) -> float | None:
    """First sample time (s) after which |e| ≤ band for the rest of the run (non-finite
    samples are skipped); None if the last finite sample is outside the band."""
    return settling_times(t_ns, e, band, band)[0]


def settling_times(t_ns: NDArray[np.int64], e: NDArray, band_a: float, band_b: float
                   ) -> tuple[float | None, float | None]:
    """:func:`settling_time` for two bands in one scan."""
    indices = window_stats.settling_indices(window_stats.as_samples(e), float(band_a),
                                            float(band_b))
    return tuple(None if i < 0 else float(t_ns[i] / 1e9) for i in indices)


def is_open_loop(arrays: Mapping[str, NDArray]) -> bool:
    """True when the run has no commands or only exactly-zero commands."""
    return all(_Signal(arrays[k]).max_abs in (None, 0.0)
               for k in ('u', 'gamma1', 'gamma2') if k in arrays)


def _energy_samples(arrays: Mapping[str, NDArray],
                    times: tuple[NDArray[np.int64], bool] | None = None
                    ) -> tuple[NDArray, NDArray, NDArray] | None:
    """(t_ns, E, V_e) on the energy instants a bag and an in-process run share (``times``:
    :func:`_times_ns` of the control instants, when the caller has them)."""
    if 'energy' not in arrays:
        return None
    energy = np.asarray(arrays['energy'])
    beam = (np.asarray(arrays['beam_energy']) if 'beam_energy' in arrays
            else np.full(energy.shape, np.nan))
    if 't_energy' in arrays:
        return _ns(arrays['t_energy']), energy, beam
    t_ns, increasing = times if times is not None else _times_ns(arrays['t'])
    if 't_profile' in arrays:
        profile = _ns(arrays['t_profile'])
        if (t_ns.size > 1 and increasing
                and bool(np.all(profile[1:] >= profile[:-1]))):
            # increasing times: the rows of the profile instants by bisection (np.isin sorts)
            at = np.searchsorted(t_ns, profile)
            at = at[at < t_ns.size]
            rows = at[t_ns[at] == profile[:at.size]]
            if rows.size > 1 and not bool(np.all(rows[1:] > rows[:-1])):
                rows = np.unique(rows)     # a repeated profile instant: its row once
        else:
            rows = np.isin(t_ns, profile)
        return t_ns[rows], energy[rows], beam[rows]
    return t_ns, energy, beam


def metrics_from_arrays(arrays: Mapping[str, NDArray],
                        theta_desired: float | None = None,
                        input_check: Any = None) -> dict[str, Any]:
    """The metrics of :data:`METRIC_DOCS` for one run (bag arrays or in-process arrays).

    Each signal's statistics come from one compiled pass over it (``window_stats``).

    :param arrays: ``load_bag(path).arrays()`` or ``closed_loop.run_scenario(...)``.
    :param theta_desired: θd (rad) for e = θ − θd when the run has no controller e (open
        loop); None leaves the e metrics of such a run undefined.
    :param input_check: the bag's :class:`timo_analysis.analysis.InputCheck`, for the
        ``input_*`` metrics (None: not a bag, they stay None).
    :return: metric name → float, int, bool, str or None (JSON-ready).
    """
    t_ns, increasing = times = _times_ns(arrays['t'])
    late_start_ns = late_window_start_ns(t_ns)
    if increasing:
        late = slice(int(np.searchsorted(t_ns, late_start_ns)), None)
    else:
        late = _tail_or_mask(t_ns >= late_start_ns)
    m: dict[str, Any] = {name: None for name in METRIC_DOCS}
    m['duration'] = float((t_ns[-1] - t_ns[0]) / 1e9)
    m['samples'] = int(t_ns.size)
    m['late_window_start'] = float(late_start_ns / 1e9)
    if input_check is not None:
        m['input_complete'] = input_check.complete
        m['input_missing_samples'] = input_check.missing_total

    w = _Signal(arrays['w_tip'], late)
    m['tip_deflection_max_abs'] = w.max_abs
    m['tip_deflection_rms'] = w.rms
    m['tip_deflection_max_abs_late'] = w.max_abs_late
    m['tip_deflection_rms_late'] = w.rms_late
    if 'phi_tip' in arrays:
        m['tip_rotation_rms_late'] = _Signal(arrays['phi_tip'], late).rms_late
    if 'w_profile' in arrays and 't_profile' in arrays:
        rows = _tail_or_mask(_ns(arrays['t_profile']) >= late_start_ns)
        m['deflection_profile_max_abs_late'] = _max_abs(np.asarray(arrays['w_profile'])[rows])
    theta = np.asarray(arrays['theta'])
    m['theta_final'] = _last_finite(theta)

    e = np.asarray(arrays['e']) if 'e' in arrays else None
    e_signal = _Signal(e, late) if e is not None else None
    if e_signal is not None and e_signal.first is not None:
        m['e_source'] = 'controller_state'
    elif theta_desired is not None:
        e = theta - theta_desired
        e_signal = _Signal(e, late)
        m['e_source'] = 'theta - theta_desired'
    else:
        e = None
        m['e_source'] = 'none'
    if e is not None and e_signal.first is not None:
        m['e_initial_abs'] = abs(e_signal.first)
        m['e_final_abs'] = abs(e_signal.last)
        m['e_rms_late'] = e_signal.rms_late
        band = 0.02 * abs(e_signal.first)
        m['settling_band_2pct'] = band
        settle_2pct, settle_0p01 = settling_times(t_ns, e, band, 0.01)
        m['settling_time_2pct'] = settle_2pct if band > 0 else None
        m['settling_time_0p01rad'] = settle_0p01

    signals = []
    for name in ('u', 'gamma1', 'gamma2'):
        # an absent command counts as zero (an open-loop bag without a command topic)
        x = _Signal(arrays[name] if name in arrays else np.zeros(t_ns.size), late)
        applied = (_Signal(arrays[f'{name}_applied'], late) if f'{name}_applied' in arrays
                   else x)
        signals.append(x)
        m[f'{name}_peak_abs'] = x.max_abs
        m[f'{name}_rms'] = x.rms
        m[f'{name}_rms_late'] = x.rms_late
        m[f'{name}_applied_peak_abs'] = applied.max_abs
        m[f'{name}_applied_rms_late'] = applied.rms_late
    # is_open_loop from the statistics at hand: every finite command sample is zero
    open_loop = all(x.max_abs in (None, 0.0) for x in signals)
    m['open_loop'] = open_loop
    m['events'] = int(np.asarray(arrays.get('event_t', ())).size)

    energy = _energy_samples(arrays, times)
    if energy is not None and energy[0].size:
        te, total, beam = energy
        m['energy_initial'] = float(total[0])
        m['energy_final'] = float(total[-1])
        m['beam_energy_rms_late'] = _rms(beam[_tail_or_mask(te >= late_start_ns)])
    if not open_loop:
        for name in ('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat'):
            if name in arrays:
                m[f'{name}_final'] = _last_finite(arrays[name])
    return m


# --- runs and roles ------------------------------------------------------------------------

@dataclass
class ReportRun:
    """One run of a report: its label, arrays, role and source."""

    label: str
    arrays: Mapping[str, NDArray]
    open_loop: bool
    source: str = ''
    metrics: dict[str, Any] = field(default_factory=dict)
    index: int = 0
    input: Any = None               # analysis.InputCheck of a bag (None: arrays, .npz)

    @property
    def slug(self) -> str:
        return re.sub(r'[^A-Za-z0-9]+', '_', self.label).strip('_').lower()


def label_runs(arrays_list: Sequence[Mapping[str, NDArray]],
               names: Sequence[str] | None = None,
               labels: Sequence[str] | None = None) -> list[ReportRun]:
    """Label runs 'open loop' / 'closed loop' from their commands (:func:`is_open_loop`).

    Two runs detected as the same kind keep that kind and get their source name added to the
    label ('closed loop (bag_b)'), so nothing is mislabelled.  With ``labels`` (one per run,
    distinct) the runs keep those labels and their order.
    """
    names = list(names) if names is not None else [f'run {i + 1}' for i in
                                                    range(len(arrays_list))]
    roles = [is_open_loop(a) for a in arrays_list]
    if labels is not None:
        labels = [str(label) for label in labels]
        if len(labels) != len(arrays_list):
            raise ValueError(f'{len(labels)} labels for {len(arrays_list)} runs: give one label '
                             'per run')
        if len(set(labels)) != len(labels) or not all(label.strip() for label in labels):
            raise ValueError(f'labels {labels} must be distinct and not empty')
        return [ReportRun(label=label, arrays=arrays, open_loop=role, source=name, index=i)
                for i, (arrays, role, name, label) in enumerate(
                    zip(arrays_list, roles, names, labels, strict=True))]
    runs = []
    for index, (arrays, role, name) in enumerate(zip(arrays_list, roles, names, strict=True)):
        label = 'open loop' if role else 'closed loop'
        if roles.count(role) > 1:
            label = f'{label} ({name})'
            if [n for n, r in zip(names, roles, strict=True) if r == role].count(name) > 1:
                label = f'{label} #{index + 1}'
        runs.append(ReportRun(label=label, arrays=arrays, open_loop=role, source=name,
                              index=index))
    runs.sort(key=lambda r: not r.open_loop)       # open loop first, like the paper
    return runs


def infer_theta_desired(runs: Sequence[ReportRun]) -> float | None:
    """θd from a closed-loop run (median of θ − e), else None."""
    for run in runs:
        a = run.arrays
        if 'e' in a and np.isfinite(a['e']).any():
            d = np.asarray(a['theta']) - np.asarray(a['e'])
            return float(np.median(d[np.isfinite(d)]))
    return None


# --- figures -------------------------------------------------------------------------------

def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _surface(path: Path, title: str, arrays: Mapping[str, NDArray], key: str,
             zlabel: str) -> Path:
    plt = _pyplot()
    t = np.asarray(arrays['t_profile'])
    z = np.asarray(arrays['z'])
    values = np.asarray(arrays[key])
    stride = max(1, t.size // 250)
    T, Z = np.meshgrid(t[::stride], z, indexing='ij')
    fig = plt.figure(figsize=(8, 6))
    ax = fig.add_subplot(projection='3d')
    ax.plot_surface(T, Z, values[::stride], cmap='viridis', linewidth=0, antialiased=True,
                    rcount=T.shape[0], ccount=T.shape[1])
    ax.set_xlabel('t (s)')
    ax.set_ylabel('z (m)')
    ax.set_zlabel(zlabel)
    ax.set_title(title)
    ax.view_init(elev=25, azim=-125)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def event_marks(runs: Sequence[ReportRun]) -> list[tuple[float, str]]:
    """(t, what changed) of every event of the runs (``event_t``, ``event_values``), once
    per distinct pair, in time order."""
    marks = []
    for run in runs:
        a = run.arrays
        times = np.asarray(a.get('event_t', ()), dtype=np.float64)
        if times.size == 0:
            continue
        names = [str(n) for n in np.asarray(a['event_parameters'])]
        after, before = np.asarray(a['event_values']), np.asarray(a['event_values_before'])
        for t, new, old in zip(times, after, before, strict=True):
            changes = [f'{n} {o:g}→{v:g}' for n, v, o in zip(names, new, old, strict=True)
                       if v != o]
            marks.append((float(t), ', '.join(changes) or 'event'))
    return sorted(set(marks))


def _mark_events(ax, events: Sequence[tuple[float, str]]) -> None:
    from matplotlib.transforms import blended_transform_factory
    where = blended_transform_factory(ax.transData, ax.transAxes)
    for t, text in events:
        ax.axvline(t, color='0.35', linestyle=':', linewidth=1.0)
        ax.text(t, 0.98, f' {text}', transform=where, rotation=90, va='top', ha='right',
                fontsize=7, color='0.25',
                bbox={'facecolor': 'white', 'alpha': 0.75, 'edgecolor': 'none', 'pad': 1.0})


def _lines(path: Path, title: str, ylabel: str,
           series: Sequence[tuple[NDArray, NDArray, str]],
           reference: tuple[float, str] | None = None, logy: bool = False,
           events: Sequence[tuple[float, str]] = ()) -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(8, 4.5))
    for t, y, label in series:
        ax.plot(t, y, linewidth=0.9, label=label)
    if reference is not None:
        ax.axhline(reference[0], color='k', linestyle='--', linewidth=0.8, label=reference[1])
    if logy:
        ax.set_yscale('log')
    _mark_events(ax, events)
    ax.set_xlabel('t (s)')
    ax.set_ylabel(ylabel)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    if len(series) > 1 or reference is not None:
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def make_figures(runs: Sequence[ReportRun], out: Path,
                 theta_desired: float | None = None) -> list[Path]:
    """Write the paper's figures 2-12 (those the runs have data for), the energy and the
    tip deflection into ``out``, with the applied inputs (``applied_inputs.png``) and the
    measured against the exact boundary values (``measured_vs_true.png``) of runs that have
    actuator or sensor models; the runs' events are marked on every time plot.  Returns the
    paths."""
    out.mkdir(parents=True, exist_ok=True)
    written: list[Path] = []
    events = event_marks(runs)
    for kind in (True, False):
        same = [r for r in runs if r.open_loop == kind]
        for run in same:
            a = run.arrays
            suffix = f'_{run.slug}' if len(same) > 1 else ''
            numbers = (2, 3) if kind else (4, 5)
            role = 'open_loop' if kind else 'closed_loop'
            what = 'without control' if kind else 'with proposed control'
            if 'w_profile' in a and 'z' in a:
                written.append(_surface(
                    out / f'fig{numbers[0]:02d}_{role}_deflection{suffix}.png',
                    f'Fig. {numbers[0]}: deflection ω(z,t) {what}' + (
                        f' [{run.label}]' if suffix else ''), a, 'w_profile', 'ω (m)'))
            if 'phi_profile' in a and 'z' in a:
                written.append(_surface(
                    out / f'fig{numbers[1]:02d}_{role}_rotation{suffix}.png',
                    f'Fig. {numbers[1]}: rotation φ(z,t) {what}' + (
                        f' [{run.label}]' if suffix else ''), a, 'phi_profile', 'φ (rad)'))
    reference = None if theta_desired is None else (theta_desired, 'θd')
    written.append(_lines(out / 'fig06_hub_angle.png', 'Fig. 6: angular position θ(t)',
                          'θ (rad)', [(r.arrays['t'], r.arrays['theta'], r.label)
                                      for r in runs], reference, events=events))
    closed = [r for r in runs if not r.open_loop]
    signals = [
        (7, 'u', 'Fig. 7: control input force u(t)', 'u (N)'),
        (8, 'gamma1', 'Fig. 8: control input torque γ1(t)', 'γ1 (N m)'),
        (9, 'gamma2', 'Fig. 9: control input torque γ2(t)', 'γ2 (N m)'),
        (10, 'EI_hat', 'Fig. 10: estimate of EI', 'EÎ (N m²)'),
        (11, 'J_hat', 'Fig. 11: estimate of J', 'Ĵ (kg m²)'),
    ]
    for number, key, title, ylabel in signals:
        series = [(r.arrays['t'], r.arrays[key], r.label) for r in closed if key in r.arrays]
        # the input the actuators applied, where it differs from the command
        series += [(r.arrays['t'], r.arrays[f'{key}_applied'], f'{r.label}, applied')
                   for r in closed if _applied_differs(r.arrays, key)]
        if series:
            written.append(_lines(out / f'fig{number:02d}_{key}.png', title, ylabel, series,
                                  events=events))
    series = []
    for r in closed:
        for key, name in (('K_hat', 'K̂ (N)'), ('M_hat', 'M̂ (kg)'), ('Ih_hat', 'Îh (kg m²)')):
            if key in r.arrays:
                label = name if len(closed) == 1 else f'{name}, {r.label}'
                series.append((r.arrays['t'], r.arrays[key], label))
    if series:
        written.append(_lines(out / 'fig12_K_M_Ih_hat.png', 'Fig. 12: estimates of K, M and Ih',
                              'estimate (N, kg, kg m²)', series, events=events))
    series = []
    for r in runs:
        a = r.arrays
        if 'energy' in a:
            t = a.get('t_energy', a['t'])
            series.append((t, np.asarray(a['energy']), f'E, {r.label}'))
            if 'beam_energy' in a:
                series.append((t, np.asarray(a['beam_energy']), f'V_e, {r.label}'))
    if series:
        positive = all(np.all(np.asarray(y)[np.isfinite(y)] > 0) for _, y, _ in series)
        written.append(_lines(out / 'energy.png', 'Energy E(t) and beam energy V_e(t) (eq. 29)',
                              'energy (J)', series, logy=positive, events=events))
    written.append(_lines(out / 'tip_deflection.png', 'Tip deflection ω(l, t)', 'ω(l) (m)',
                          [(r.arrays['t'], r.arrays['w_tip'], r.label) for r in runs],
                          events=events))
    actuated = [r for r in closed if any(_applied_differs(r.arrays, k)
                                         for k in ('u', 'gamma1', 'gamma2'))]
    if actuated:
        written.append(_inputs(out / 'applied_inputs.png', closed, events))
    sensed = [r for r in runs if 'measurement_true' in r.arrays and not np.array_equal(
        r.arrays['measurement'], r.arrays['measurement_true'], equal_nan=True)]
    if sensed:
        written.append(_measured(out / 'measured_vs_true.png', sensed, events))
    return written


def _applied_differs(arrays: Mapping[str, NDArray], key: str) -> bool:
    """The run has the applied ``key`` and it is not the commanded one."""
    applied = arrays.get(f'{key}_applied')
    return applied is not None and key in arrays and not np.array_equal(
        np.asarray(applied), np.asarray(arrays[key]), equal_nan=True)


def _inputs(path: Path, runs: Sequence[ReportRun], events: Sequence[tuple[float, str]]
            ) -> Path:
    """u, γ1, γ2 applied at the plant (solid) and commanded (thin, where they differ)."""
    plt = _pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ax, (key, name) in zip(axes, (('u', 'u (N)'), ('gamma1', 'γ1 (N m)'),
                                      ('gamma2', 'γ2 (N m)')), strict=True):
        for index, r in enumerate(runs):
            a = r.arrays
            color = f'C{index % 10}'
            applied = a.get(f'{key}_applied', a.get(key))
            if applied is None:
                continue
            ax.plot(a['t'], applied, color=color, linewidth=1.0, label=f'{r.label}, applied')
            if _applied_differs(a, key):
                ax.plot(a['t'], a[key], color=color, linewidth=0.5, alpha=0.45,
                        label=f'{r.label}, commanded')
        ax.set_ylabel(name)
    return _save_stacked(plt, fig, axes, 'Inputs at the plant: applied (actuator limits, lag) '
                         'and commanded', events, path)


def _save_stacked(plt, fig, axes, title: str, events: Sequence[tuple[float, str]],
                  path: Path) -> Path:
    """Grid and event marks on each of ``axes`` (stacked over t), title and legend on the top
    one; the figure saved to ``path`` and closed."""
    for ax in axes:
        ax.grid(True, alpha=0.3)
        _mark_events(ax, events)
    axes[0].set_title(title)
    axes[0].legend(fontsize=7, loc='upper right')
    axes[-1].set_xlabel('t (s)')
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _measured(path: Path, runs: Sequence[ReportRun], events: Sequence[tuple[float, str]]
              ) -> Path:
    """θ and ω(l) as the controller was given them (sensor model) and exact."""
    from timo_msgs_py import layout
    plt = _pyplot()
    fig, axes = plt.subplots(2, 1, figsize=(8, 6), sharex=True)
    for ax, (column, name) in zip(axes, ((layout.HUB_ANGLE, 'θ (rad)'),
                                         (layout.TIP_DEFLECTION, 'ω(l) (m)')), strict=True):
        for index, r in enumerate(runs):
            a = r.arrays
            color = f'C{index % 10}'
            ax.plot(a['t'], np.asarray(a['measurement'])[:, column], color=color,
                    linewidth=0.5, alpha=0.5, label=f'{r.label}, measured')
            ax.plot(a['t'], np.asarray(a['measurement_true'])[:, column], color=color,
                    linewidth=1.0, label=f'{r.label}, exact')
        ax.set_ylabel(name)
    return _save_stacked(plt, fig, axes, 'Boundary measurement: given to the controller and '
                         'exact', events, path)


# --- tables --------------------------------------------------------------------------------

def _format(value: Any) -> str:
    if value is None:
        return '—'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return f'{value:.4g}'
    return str(value)


def metrics_markdown(runs: Sequence[ReportRun], figures: Sequence[Path] = ()) -> str:
    """``metrics.md``: the definitions, then one column per run."""
    lines = ['# Timoshenko twin: run metrics', '',
             'Windows: *whole* = every control instant; *late* = [10 s, t_end] for a run of '
             'at least 19 s (the paper\'s [10, 19] s), otherwise the second half of the run. '
             'Settling time of e = θ − θd: first time after which |e| stays within the band '
             '(2 % of |e(0)|, or 0.01 rad) until the end; — when it never settles. u and γ2 '
             'jump at the travelling fronts of the initial shape, so their peaks depend on the '
             'grid: compare their RMS values. Energy metrics use the profile instants.', '']
    header = '| metric | unit | ' + ' | '.join(r.label for r in runs) + ' |'
    lines += [header, '|' + ' --- |' * (2 + len(runs))]
    for name, (unit, _) in METRIC_DOCS.items():
        lines.append(f'| `{name}` | {unit} | '
                     + ' | '.join(_format(r.metrics.get(name)) for r in runs) + ' |')
    lines += ['', '## Definitions', '']
    lines += [f'- `{name}` ({unit or "-"}): {doc}' for name, (unit, doc) in METRIC_DOCS.items()]
    lines += ['', '## Sources', '']
    lines += [f'- {r.label}: `{r.source}`' for r in runs]
    incomplete = [r for r in runs if r.input is not None and not r.input.complete]
    if incomplete:
        lines += ['', '## Incomplete input', '',
                  'These runs miss samples; their metrics use what is there.', '']
        lines += [f'- **{r.label}**: {warning}' for r in incomplete
                  for warning in r.input.warnings]
    if figures:
        lines += ['', '## Figures', '']
        lines += [f'- [{p.name}]({p.name})' for p in figures]
    return '\n'.join(lines) + '\n'


@dataclass
class Report:
    """What :func:`write_report` wrote."""

    out: Path
    runs: list[ReportRun]
    figures: list[Path]
    metrics_md: Path
    metrics_json: Path
    theta_desired: float | None


def write_report(sources: Sequence[str | Path | Mapping[str, NDArray]],
                 out: str | Path | None = None, names: Sequence[str] | None = None,
                 theta_desired: float | None = None, namespace: str | None = None,
                 labels: Sequence[str] | None = None) -> Report:
    """Write the figures and the metrics of one or more runs into ``out``, side by side.

    :param sources: bag directories, ``.mcap`` files, ``timo sim`` ``.npz`` files or arrays.
    :param out: output directory; default ``<first bag>/report`` (a directory bag) or
        ``<file stem>_report`` next to a file.
    :param names: source names for labels (default: the paths' names).
    :param theta_desired: θd for the open-loop e and the θ(t) reference; default: inferred
        from a closed-loop run (θ − e), else the paper's π/3.
    :param labels: one label per source for the plots and tables (default: open / closed
        loop from the commands, with the source's name where two are of one kind).
    """
    from timo_analysis.analysis import load_bag, load_npz

    arrays_list, source_names, checks = [], [], []
    for i, source in enumerate(sources):
        if isinstance(source, Mapping):
            arrays_list.append(source)
            source_names.append(f'run {i + 1}')
            checks.append(None)
        elif Path(source).suffix == '.npz':
            arrays_list.append(load_npz(source))
            source_names.append(str(source))
            checks.append(None)
        else:
            run = load_bag(source, namespace=namespace)
            arrays_list.append(run.arrays())
            source_names.append(str(source))
            checks.append(run.input_check())
    if names is None:
        names = [Path(n).name if not n.startswith('run ') else n for n in source_names]
    if out is None:
        first = sources[0]
        if isinstance(first, Mapping):
            raise ValueError('write_report: out is required when the first source is arrays')
        first = Path(first)
        out = first / 'report' if first.is_dir() else first.with_name(f'{first.stem}_report')
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    runs = label_runs(arrays_list, names, labels)
    for run in runs:
        run.source = source_names[run.index]
        run.input = checks[run.index]
    if theta_desired is None:
        theta_desired = infer_theta_desired(runs)
        if theta_desired is None:
            theta_desired = PAPER_THETA_DESIRED
    for run in runs:
        run.metrics = metrics_from_arrays(run.arrays, theta_desired, run.input)
    figures = make_figures(runs, out, theta_desired)
    md = out / 'metrics.md'
    md.write_text(metrics_markdown(runs, figures))
    document = {
        'theta_desired': theta_desired,
        'windows': {'whole': 'every control instant',
                    'late': '[10 s, t_end] for runs of at least 19 s, else the second half'},
        'settling_bands': {'settling_time_2pct': '2 % of |e(0)|',
                           'settling_time_0p01rad': '0.01 rad'},
        'definitions': {k: {'unit': u, 'description': d} for k, (u, d) in METRIC_DOCS.items()},
        'runs': {r.label: r.metrics for r in runs},
        'input': {r.label: r.input.to_dict() for r in runs if r.input is not None},
        'sources': {r.label: r.source for r in runs},
        'figures': [p.name for p in figures],
    }
    js = out / 'metrics.json'
    js.write_text(json.dumps(document, indent=2, allow_nan=False) + '\n')
    return Report(out=out, runs=runs, figures=figures, metrics_md=md, metrics_json=js,
                  theta_desired=theta_desired)
