"""The outputs of a sweep: ``results.parquet`` and ``results.csv``, ``summary.md`` and plots.

Plots (PNG, matplotlib's Agg backend), by the shape of the sweep:

- one grid key: lines of the main metrics against it (diverged runs marked);
- two grid keys: heatmaps of the late RMS tip deflection and of the linearised decay rate over
  the grid, and a map of the four cases "conditions (44)-(53) hold / fail" × "the loop
  converged / did not" (where the paper's sufficient conditions are conservative);
- random draws: histograms and empirical CDFs of the main metrics;
- any sweep with the stability columns: the conditions-vs-converged counts.
"""
from __future__ import annotations

import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from timo_offline.sweep import SweepResult, SweepSpec

#: Metrics plotted and summarised (name, label, log scale).
MAIN_METRICS: tuple[tuple[str, str, bool], ...] = (
    ('tip_deflection_rms_late', 'late RMS tip deflection ω(l) (m)', True),
    ('e_final_abs', 'final |e| = |θ − θd| (rad)', True),
    ('u_rms', 'RMS tip force u (N)', True),
    ('gamma1_rms', 'RMS hub torque γ1 (N m)', True),
    ('linearised_decay_rate', 'linearised decay rate (1/s)', False),
)
CASES = (('hold', True), ('fail', True), ('hold', False), ('fail', False))
CASE_LABELS = {
    ('hold', True): 'conditions hold, converged',
    ('fail', True): 'conditions fail, converged (theory conservative)',
    ('hold', False): 'conditions hold, not converged',
    ('fail', False): 'conditions fail, not converged',
}
CASE_COLOURS = {('hold', True): '#1b9e77', ('fail', True): '#7570b3',
                ('hold', False): '#d95f02', ('fail', False): '#e7298a'}


def _column_type(values: list[Any]):
    import pyarrow as pa
    present = [v for v in values if v is not None]
    if not present:
        return pa.null(), values
    if all(isinstance(v, bool) for v in present):
        return pa.bool_(), values
    if all(isinstance(v, int) and not isinstance(v, bool) for v in present):
        return pa.int64(), values
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in present):
        return pa.float64(), [None if v is None else float(v) for v in values]
    if all(isinstance(v, str) for v in present):
        return pa.string(), values
    return pa.string(), [None if v is None else json.dumps(v) for v in values]


def rows_table(rows: Sequence[dict[str, Any]]):
    """The rows as a pyarrow Table: columns in first-seen order, one type per column (bool,
    int64, float64, string; a value of mixed or list type as JSON text)."""
    import pyarrow as pa
    names: list[str] = []
    for row in rows:
        names.extend(k for k in row if k not in names)
    arrays = {}
    for name in names:
        kind, values = _column_type([row.get(name) for row in rows])
        arrays[name] = pa.array(values, type=kind)
    return pa.table(arrays)


def write_tables(rows: Sequence[dict[str, Any]], out: Path) -> tuple[Path, Path]:
    """``results.parquet`` and ``results.csv`` of ``rows`` in ``out``."""
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq
    table = rows_table(rows)
    parquet = out / 'results.parquet'
    csv = out / 'results.csv'
    pq.write_table(table, parquet)
    # CSV cannot hold a null-typed column: write those as empty text
    import pyarrow as pa
    casted = pa.table({name: (col.cast(pa.string()) if col.type == pa.null() else col)
                       for name, col in zip(table.column_names, table.columns, strict=True)})
    pacsv.write_csv(casted, csv)
    return parquet, csv


def _case(row: dict[str, Any]) -> tuple[str, bool] | None:
    hold = row.get('conditions_all_hold')
    if hold is None:
        return None
    return ('hold' if hold else 'fail', bool(row.get('converged')))


def _floats(rows: Sequence[dict[str, Any]], name: str) -> np.ndarray:
    return np.array([np.nan if row.get(name) is None else float(row[name]) for row in rows])


def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _label(value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f'{value:g}'
    return json.dumps(value) if not isinstance(value, str) else value


def _grid_axis(spec: SweepSpec, i: int) -> tuple[str, list[Any]]:
    key, values = spec.grid[i]
    return key, list(values)


def plot_lines(spec: SweepSpec, rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Lines of the main metrics against the one grid key."""
    plt = _pyplot()
    key, values = _grid_axis(spec, 0)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    # non-numeric values (initial_shape, a list of gains) are categories at 0, 1, 2, ...
    x = np.array([float(row[key]) if numeric else float(values.index(row[key]))
                  for row in rows])
    metrics = [m for m in MAIN_METRICS if any(row.get(m[0]) is not None for row in rows)]
    fig, axes = plt.subplots(len(metrics), 1, figsize=(6.4, 2.2 * len(metrics) + 0.6),
                             sharex=True, squeeze=False)
    diverged = np.array([row['status'] != 'ok' for row in rows])
    for ax, (name, label, log) in zip(axes[:, 0], metrics, strict=True):
        y = _floats(rows, name)
        ax.plot(x, y, 'o-', color='#1f77b4')
        if diverged.any():
            for xv in x[diverged]:
                ax.axvline(xv, color='#d62728', alpha=0.4)
        if log and np.nanmin(np.abs(y), initial=np.inf) > 0 and np.isfinite(y).any():
            ax.set_yscale('log')
        ax.set_ylabel(label, fontsize=8)
        ax.grid(alpha=0.3)
    axes[-1, 0].set_xlabel(key)
    if not numeric:
        axes[-1, 0].set_xticks(range(len(values)), [_label(v) for v in values])
    fig.suptitle(f'{Path(spec.source).name}: metrics against {key}'
                 + (' (red: diverged)' if diverged.any() else ''), fontsize=10)
    fig.tight_layout()
    path = out / 'lines.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def _grid_matrix(spec: SweepSpec, rows: Sequence[dict[str, Any]], value) -> np.ndarray:
    (kx, vx), (ky, vy) = _grid_axis(spec, 1), _grid_axis(spec, 0)
    matrix = np.full((len(vy), len(vx)), np.nan, dtype=object)
    for row in rows:
        iy = vy.index(row[ky])
        ix = vx.index(row[kx])
        matrix[iy, ix] = value(row)
    return matrix


def plot_heatmaps(spec: SweepSpec, rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Heatmaps over the two grid keys (first key on the y axis, second on x)."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap, LogNorm
    (kx, vx), (ky, vy) = _grid_axis(spec, 1), _grid_axis(spec, 0)
    paths = []
    for name, label, log in (MAIN_METRICS[0], MAIN_METRICS[4]):
        if not any(row.get(name) is not None for row in rows):
            continue
        data = _grid_matrix(spec, rows, lambda r, n=name: np.nan if r.get(n) is None
                            or r['status'] != 'ok' else float(r[n])).astype(float)
        fig, ax = plt.subplots(figsize=(1.1 * len(vx) + 2.6, 0.8 * len(vy) + 1.6))
        positive = data[np.isfinite(data) & (data > 0)]
        norm = LogNorm(positive.min(), positive.max()) if log and positive.size and \
            positive.min() < positive.max() else None
        image = ax.imshow(data, origin='lower', cmap='viridis', norm=norm, aspect='auto')
        fig.colorbar(image, ax=ax, label=label)
        holds = _grid_matrix(spec, rows, lambda r: r.get('conditions_all_hold'))
        status = _grid_matrix(spec, rows, lambda r: r['status'])
        for iy in range(len(vy)):
            for ix in range(len(vx)):
                state = status[iy, ix]
                if not isinstance(state, str):
                    text = ''                       # not run (an interrupted sweep)
                elif state == 'ok':
                    text = f'{data[iy, ix]:.2g}'
                else:
                    text = state
                if holds[iy, ix] is True:
                    text += '\n(44)-(53) hold'
                ax.text(ix, iy, text, ha='center', va='center', fontsize=7,
                        color='white' if state == 'ok' else 'black')
        ax.set_xticks(range(len(vx)), [_label(v) for v in vx])
        ax.set_yticks(range(len(vy)), [_label(v) for v in vy])
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        ax.set_title(f'{label}', fontsize=9)
        fig.tight_layout()
        path = out / f'heatmap_{name}.png'
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    if any(_case(row) for row in rows):
        cases = _grid_matrix(spec, rows, _case)
        codes = np.full(cases.shape, np.nan)
        for index, case in enumerate(CASES):
            for iy in range(cases.shape[0]):
                for ix in range(cases.shape[1]):
                    if cases[iy, ix] == case:
                        codes[iy, ix] = index
        fig, ax = plt.subplots(figsize=(1.1 * len(vx) + 3.6, 0.8 * len(vy) + 1.6))
        ax.imshow(codes, origin='lower', aspect='auto', vmin=-0.5, vmax=3.5,
                  cmap=ListedColormap([CASE_COLOURS[c] for c in CASES]))
        ax.set_xticks(range(len(vx)), [_label(v) for v in vx])
        ax.set_yticks(range(len(vy)), [_label(v) for v in vy])
        ax.set_xlabel(kx)
        ax.set_ylabel(ky)
        from matplotlib.patches import Patch
        ax.legend(handles=[Patch(color=CASE_COLOURS[c], label=CASE_LABELS[c]) for c in CASES],
                  fontsize=7, loc='upper left', bbox_to_anchor=(1.01, 1.0))
        ax.set_title('conditions (44)-(53) vs the loop converging', fontsize=9)
        fig.tight_layout()
        path = out / 'conditions_vs_converged.png'
        fig.savefig(path, dpi=110)
        plt.close(fig)
        paths.append(path)
    return paths


def plot_distributions(spec: SweepSpec, rows: Sequence[dict[str, Any]], out: Path
                       ) -> list[Path]:
    """Histograms (left) and empirical CDFs (right) of the main metrics over finished runs."""
    plt = _pyplot()
    finished = [row for row in rows if row['status'] == 'ok']
    metrics = [m for m in MAIN_METRICS if any(row.get(m[0]) is not None for row in finished)]
    if not metrics:
        return []
    fig, axes = plt.subplots(len(metrics), 2, figsize=(8.4, 2.1 * len(metrics) + 0.6),
                             squeeze=False)
    for (name, label, log), (hist, ecdf) in zip(metrics, axes, strict=True):
        y = _floats(finished, name)
        y = y[np.isfinite(y)]
        use_log = log and y.size and y.min() > 0
        data = np.log10(y) if use_log else y
        hist.hist(data, bins=min(30, max(5, y.size // 5)), color='#1f77b4')
        hist.set_xlabel(('log10 ' if use_log else '') + label, fontsize=8)
        hist.set_ylabel('runs', fontsize=8)
        ordered = np.sort(data)
        ecdf.step(ordered, np.arange(1, ordered.size + 1) / max(ordered.size, 1), where='post')
        ecdf.set_xlabel(('log10 ' if use_log else '') + label, fontsize=8)
        ecdf.set_ylabel('fraction of runs', fontsize=8)
        ecdf.grid(alpha=0.3)
    diverged = sum(row['status'] == 'diverged' for row in rows)
    fig.suptitle(f'{Path(spec.source).name}: {len(finished)} finished runs, {diverged} '
                 'diverged (not in the plots)', fontsize=10)
    fig.tight_layout()
    path = out / 'distributions.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def plot_case_counts(rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """Bar chart of the four conditions-vs-converged cases."""
    counts = {case: sum(_case(row) == case for row in rows) for case in CASES}
    if not sum(counts.values()):
        return []
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 2.8))
    ax.barh([CASE_LABELS[c] for c in CASES], [counts[c] for c in CASES],
            color=[CASE_COLOURS[c] for c in CASES])
    ax.invert_yaxis()
    ax.set_xlabel('runs')
    ax.set_title('stability conditions (44)-(53) vs the loop converging', fontsize=9)
    fig.tight_layout()
    path = out / 'conditions_vs_converged_counts.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def make_plots(spec: SweepSpec, rows: Sequence[dict[str, Any]], out: Path) -> list[Path]:
    """The plots that fit the sweep's shape (see the module docstring)."""
    paths: list[Path] = []
    plots = [lambda: plot_case_counts(rows, out)]
    if spec.kind == 'grid1':
        plots.insert(0, lambda: plot_lines(spec, rows, out))
    elif spec.kind == 'grid2':
        plots.insert(0, lambda: plot_heatmaps(spec, rows, out))
    if spec.random:
        plots.insert(-1, lambda: plot_distributions(spec, rows, out))
    for plot in plots:
        try:
            paths += plot()
        except Exception as error:  # noqa: BLE001 - a plot that cannot be drawn is skipped
            print(f'timo sweep: a plot was skipped: {type(error).__name__}: {error}',
                  file=sys.stderr)
    return paths


def _fmt(value: Any) -> str:
    if value is None:
        return '—'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, float):
        return f'{value:.4g}' if math.isfinite(value) else str(value)
    return str(value)


def summary_markdown(spec: SweepSpec, result: SweepResult, rows: Sequence[dict[str, Any]],
                     figures: Sequence[Path]) -> str:
    """``summary.md``: what was swept, how the runs ended, the conditions-vs-converged table,
    the best and worst runs, the figures."""
    statuses = {s: sum(row['status'] == s for row in rows)
                for s in ('ok', 'diverged', 'invalid', 'failed')}
    lines = [f'# Sweep `{Path(spec.source).name}`', '',
             f'{len(rows)} runs ({spec.kind}); ' + ', '.join(
                 f'{n} {s}' for s, n in statuses.items()) + '.',
             f'This invocation ran {result.ran} and skipped {result.skipped} already done, in '
             f'{result.seconds:.1f} s on {result.where} ({result.workers} worker(s), '
             f'{result.batches} batches)' + (', **interrupted**' if result.interrupted else '')
             + '.', '', '## What varies', '']
    for key, values in spec.grid:
        lines.append(f'- grid `{key}`: {", ".join(_fmt(v) for v in values)}')
    for key, draw in spec.random:
        what = {'uniform': f'U({draw.first:g}, {draw.second:g})',
                'normal': f'N({draw.first:g}, {draw.second:g}²)',
                'relative': f'{draw.second:g} × (1 + U(−{draw.first:g}, {draw.first:g}))'}
        lines.append(f'- random `{key}`: {what[draw.kind]}')
    if spec.random:
        lines.append(f'- {spec.samples} samples, seed {spec.seed}')
    converged = ', '.join(f'`{k}` ≤ {v:g}' for k, v in spec.converged)
    lines += ['', f'"Converged": the run finished and {converged}.', '']
    if any(_case(row) for row in rows):
        lines += ['## Stability conditions (44)-(53) against the loop', '',
                  '| | converged | not converged |', '| --- | --- | --- |']
        for hold in ('hold', 'fail'):
            lines.append(f'| conditions {hold} | '
                         f'{sum(_case(r) == (hold, True) for r in rows)} | '
                         f'{sum(_case(r) == (hold, False) for r in rows)} |')
        lines += ['', 'The conditions are sufficient, not necessary: "fail, converged" is where '
                  "the paper's theory is conservative.", '']
    finished = [row for row in rows if row['status'] == 'ok'
                and row.get('tip_deflection_rms_late') is not None]
    keys = list(spec.keys)
    if finished:
        ordered = sorted(finished, key=lambda r: r['tip_deflection_rms_late'])
        head = ['index', *keys, 'tip_deflection_rms_late', 'e_final_abs', 'u_rms',
                'converged', 'conditions_all_hold', 'linearised_decay_rate']
        lines += ['## Best and worst finished runs (late RMS tip deflection)', '',
                  '| ' + ' | '.join(head) + ' |', '|' + ' --- |' * len(head)]
        shown = ordered[:5] + (ordered[-3:] if len(ordered) > 8 else ordered[5:])
        for row in shown:
            lines.append('| ' + ' | '.join(_fmt(row.get(h)) for h in head) + ' |')
        lines.append('')
    bad = [row for row in rows if row['status'] != 'ok']
    if bad:
        lines += ['## Runs that did not finish', '']
        for row in bad[:20]:
            lines.append(f'- {row["index"]} (`{row["run_id"]}`): {row["status"]}: '
                         f'{row["reason"]}')
        if len(bad) > 20:
            lines.append(f'- … and {len(bad) - 20} more (see results.csv)')
        lines.append('')
    walls = _floats(rows, 'wall_time_s')
    if np.isfinite(walls).any():
        lines += [f'Wall time per run (compiled loop + metrics + stability): median '
                  f'{np.nanmedian(walls):.3f} s, max {np.nanmax(walls):.3f} s.', '']
    if figures:
        lines += ['## Figures', ''] + [f'![]({p.name})' for p in figures] + ['']
    lines += ['## Files', '', '- `results.parquet`, `results.csv`: one row per run (columns: '
              'index, run_id, the swept keys, status, reason, diverged, diverged_at, converged, '
              'the metrics of timo_analysis.report.METRIC_DOCS, holds_<eq>_<condition>, '
              'conditions_all_hold, conditions_decay_rate, linearised_decay_rate, '
              'linearised_stable, wall_time_s, worker)',
              '- `rows.jsonl`: the rows as they finished (what a resumed sweep reads)', '']
    return '\n'.join(lines)


def write_outputs(spec: SweepSpec, result: SweepResult, out: Path, plots: bool = True
                  ) -> dict[str, Any]:
    """Tables, plots and summary of a sweep's rows in ``out``; return what was written."""
    out.mkdir(parents=True, exist_ok=True)
    rows = result.rows
    written: dict[str, Any] = {}
    if rows:
        written['parquet'], written['csv'] = write_tables(rows, out)
    figures = make_plots(spec, rows, out) if plots and rows else []
    written['figures'] = figures
    summary = out / 'summary.md'
    summary.write_text(summary_markdown(spec, result, rows, figures))
    written['summary'] = summary
    return written
