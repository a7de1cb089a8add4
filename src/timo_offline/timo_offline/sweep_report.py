"""The outputs of a sweep: ``results.parquet`` and ``results.csv``, ``summary.md`` and plots,
written from ``rows.jsonl`` a chunk at a time (a 10,000-run sweep never holds its rows).

Two passes over the rows file: the first finds each run's row (its last final one) and each
column's type; the second writes the rows in sweep order in chunks of :data:`CHUNK` rows with
one schema, and keeps, per run, only what the plots and the summary read (status, the main
metrics, the conditions' verdict, converged, wall time: ~60 bytes).

Plots (PNG, matplotlib's Agg backend), by the shape of the sweep:

- one grid key: lines of the main metrics against it (diverged runs marked);
- two grid keys: heatmaps of the late RMS tip deflection and of the linearised decay rate over
  the grid, and a map of the four cases "conditions (44)-(53) hold / fail" × "the loop
  converged / did not" (where the paper's sufficient conditions are conservative);
- random draws: histograms and empirical CDFs of the main metrics;
- any sweep with the stability columns: the conditions-vs-converged counts.
"""
from __future__ import annotations

import dataclasses
import heapq
import json
import math
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from timo_offline.sweep import DONE_STATUSES, ROWS_FILE, SweepResult, SweepSpec, iter_rows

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
STATUSES = ('ok', 'diverged', 'invalid', 'failed')
#: Rows a chunk of the tables holds.
CHUNK = 2048


# --- pass 1: which row of each run, which type of each column --------------------------------

def _kind(value: Any) -> str:
    if value is None:
        return 'none'
    if isinstance(value, bool):
        return 'bool'
    if isinstance(value, int):
        return 'int'
    if isinstance(value, float):
        return 'float'
    if isinstance(value, str):
        return 'str'
    return 'other'


@dataclasses.dataclass
class RowIndex:
    """Where each run's row is in ``rows.jsonl`` and the columns' kinds (first-seen order)."""

    where: dict[str, tuple[int, int, bool]]
    kinds: dict[str, set[str]]

    @classmethod
    def scan(cls, out: Path) -> RowIndex:
        where: dict[str, tuple[int, int, bool]] = {}
        kinds: dict[str, set[str]] = {}
        for offset, length, row in iter_rows(out):
            final = row.get('status') in DONE_STATUSES
            previous = where.get(row['run_id'])
            if previous is None or final or not previous[2]:
                where[row['run_id']] = (offset, length, final)
            for name, value in row.items():
                kinds.setdefault(name, set()).add(_kind(value))
        return cls(where, kinds)


def _arrow_type(kinds: set[str]):
    import pyarrow as pa
    present = kinds - {'none'}
    if not present:
        return pa.null()
    if present == {'bool'}:
        return pa.bool_()
    if present == {'int'}:
        return pa.int64()
    if present <= {'int', 'float'}:
        return pa.float64()
    if present == {'str'}:
        return pa.string()
    return pa.string()          # mixed or lists: JSON text


def _column(values: list[Any], kind):
    import pyarrow as pa
    if kind == pa.float64():
        values = [None if v is None else float(v) for v in values]
    elif kind == pa.string():
        values = [None if v is None else (v if isinstance(v, str) else json.dumps(v))
                  for v in values]
    return pa.array(values, type=kind)


# --- pass 2: tables in sweep order, and what the plots read ----------------------------------

@dataclasses.dataclass
class SweepColumns:
    """Per run present, in sweep order: what the plots and the summary read."""

    index: np.ndarray
    status: np.ndarray
    metrics: dict[str, np.ndarray]
    holds: np.ndarray                   # 1 hold, 0 fail, -1 no stability columns
    converged: np.ndarray
    wall: np.ndarray
    best: list[dict[str, Any]]
    worst: list[dict[str, Any]]
    bad: list[dict[str, Any]]
    bad_count: int

    def __len__(self) -> int:
        return int(self.index.size)


class _Collector:
    """Keeps a run's plotted values, the best and worst finished runs (heaps) and the first
    runs that did not finish."""

    def __init__(self) -> None:
        import array
        self.index = array.array('q')
        self.status = array.array('b')
        self.metrics = {name: array.array('d') for name, _, _ in MAIN_METRICS}
        self.holds = array.array('b')
        self.converged = array.array('b')
        self.wall = array.array('d')
        self.best: list[tuple[float, int, dict]] = []       # max-heap of the 5 smallest
        self.worst: list[tuple[float, int, dict]] = []      # min-heap of the 3 largest
        self.bad: list[dict[str, Any]] = []
        self.bad_count = 0

    def add(self, row: dict[str, Any]) -> None:
        status = row.get('status')
        self.index.append(int(row['index']))
        self.status.append(STATUSES.index(status) if status in STATUSES else 3)
        for name, values in self.metrics.items():
            value = row.get(name)
            values.append(math.nan if value is None else float(value))
        hold = row.get('conditions_all_hold')
        self.holds.append(-1 if hold is None else int(bool(hold)))
        self.converged.append(int(bool(row.get('converged'))))
        wall = row.get('wall_time_s')
        self.wall.append(math.nan if wall is None else float(wall))
        tip = row.get('tip_deflection_rms_late')
        if status == 'ok' and tip is not None:
            entry = (float(tip), int(row['index']), row)
            if len(self.best) < 5:
                heapq.heappush(self.best, (-entry[0], -entry[1], row))
            elif entry[0] < -self.best[0][0]:
                heapq.heapreplace(self.best, (-entry[0], -entry[1], row))
            if len(self.worst) < 3:
                heapq.heappush(self.worst, entry)
            elif entry[0] > self.worst[0][0]:
                heapq.heapreplace(self.worst, entry)
        elif status != 'ok':
            self.bad_count += 1
            if len(self.bad) < 20:
                self.bad.append({k: row.get(k) for k in ('index', 'run_id', 'status',
                                                          'reason')})

    def columns(self) -> SweepColumns:
        best = [row for _, _, row in sorted(self.best, key=lambda e: (-e[0], -e[1]))]
        worst = [row for _, _, row in sorted(self.worst)]
        worst = [row for row in worst if row['index'] not in {r['index'] for r in best}]
        return SweepColumns(
            index=np.asarray(self.index, dtype=np.int64),
            status=np.array([STATUSES[s] for s in self.status], dtype=object),
            metrics={k: np.asarray(v, dtype=np.float64) for k, v in self.metrics.items()},
            holds=np.asarray(self.holds, dtype=np.int8),
            converged=np.asarray(self.converged, dtype=bool),
            wall=np.asarray(self.wall, dtype=np.float64), best=best, worst=worst,
            bad=self.bad, bad_count=self.bad_count)


def write_tables(result: SweepResult, out: Path) -> tuple[tuple[Path, Path] | None,
                                                          SweepColumns]:
    """``results.parquet`` and ``results.csv`` of the sweep's rows in sweep order (a resumed
    row takes this sweep's index), written a chunk at a time; and the plotted columns."""
    import pyarrow as pa
    import pyarrow.csv as pacsv
    import pyarrow.parquet as pq

    index = RowIndex.scan(result.out)
    names = list(index.kinds)
    types = {name: _arrow_type(index.kinds[name]) for name in names}
    schema = pa.schema([(name, types[name]) for name in names])
    csv_schema = pa.schema([(name, pa.string() if types[name] == pa.null() else types[name])
                            for name in names])
    collector = _Collector()
    parquet_path, csv_path = out / 'results.parquet', out / 'results.csv'
    parquet = csv = None
    chunk: list[dict[str, Any]] = []

    def flush() -> None:
        nonlocal parquet, csv
        if not chunk:
            return
        table = pa.table({name: _column([row.get(name) for row in chunk], types[name])
                          for name in names}, schema=schema)
        if parquet is None:
            parquet = pq.ParquetWriter(parquet_path, schema)
            csv = pacsv.CSVWriter(csv_path, csv_schema)
        parquet.write_table(table)
        csv.write_table(table.cast(csv_schema))
        chunk.clear()

    try:
        with open(result.out / ROWS_FILE, 'rb') as handle:
            for sweep_index, run_id in enumerate(result.run_ids):
                place = index.where.get(run_id)
                if place is None:
                    continue
                handle.seek(place[0])
                row = {**json.loads(handle.read(place[1])), 'index': sweep_index}
                collector.add(row)
                chunk.append(row)
                if len(chunk) >= CHUNK:
                    flush()
        flush()
    except FileNotFoundError:
        pass
    finally:
        if parquet is not None:
            parquet.close()
            csv.close()
    return ((parquet_path, csv_path) if parquet is not None else None), collector.columns()


# --- plots -----------------------------------------------------------------------------------

def _pyplot():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    return plt


def _label(value: Any) -> str:
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        return f'{value:g}'
    return json.dumps(value) if not isinstance(value, str) else value


def _cases(columns: SweepColumns) -> np.ndarray:
    """Index into :data:`CASES` per run (-1: no stability columns)."""
    codes = np.full(len(columns), -1, dtype=np.int64)
    for code, (hold, converged) in enumerate(CASES):
        match = (columns.holds == (1 if hold == 'hold' else 0)) & (columns.converged
                                                                   == converged)
        codes[match] = code
    return codes


def plot_lines(spec: SweepSpec, columns: SweepColumns, out: Path) -> list[Path]:
    """Lines of the main metrics against the one grid key."""
    plt = _pyplot()
    key, values = spec.grid[0]
    values = list(values)
    numeric = all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values)
    position = columns.index // spec.samples
    # non-numeric values (initial_shape, a list of gains) are categories at 0, 1, 2, ...
    x = (np.array([float(values[i]) for i in position]) if numeric
         else position.astype(float))
    metrics = [m for m in MAIN_METRICS if np.isfinite(columns.metrics[m[0]]).any()]
    fig, axes = plt.subplots(len(metrics), 1, figsize=(6.4, 2.2 * len(metrics) + 0.6),
                             sharex=True, squeeze=False)
    diverged = columns.status != 'ok'
    for ax, (name, label, log) in zip(axes[:, 0], metrics, strict=True):
        y = columns.metrics[name]
        ax.plot(x, y, 'o-', color='#1f77b4')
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


def plot_heatmaps(spec: SweepSpec, columns: SweepColumns, out: Path) -> list[Path]:
    """Heatmaps over the two grid keys (first key on the y axis, second on x)."""
    plt = _pyplot()
    from matplotlib.colors import ListedColormap, LogNorm
    (ky, vy), (kx, vx) = spec.grid[0], spec.grid[1]
    iy, ix = np.unravel_index(columns.index, (len(vy), len(vx)))
    status = np.full((len(vy), len(vx)), None, dtype=object)
    status[iy, ix] = columns.status
    holds = np.full((len(vy), len(vx)), -1, dtype=np.int8)
    holds[iy, ix] = columns.holds
    paths = []
    for name, label, log in (MAIN_METRICS[0], MAIN_METRICS[4]):
        values = columns.metrics[name]
        if not np.isfinite(values).any():
            continue
        data = np.full((len(vy), len(vx)), np.nan)
        data[iy, ix] = np.where(columns.status == 'ok', values, np.nan)
        fig, ax = plt.subplots(figsize=(1.1 * len(vx) + 2.6, 0.8 * len(vy) + 1.6))
        positive = data[np.isfinite(data) & (data > 0)]
        norm = LogNorm(positive.min(), positive.max()) if log and positive.size and \
            positive.min() < positive.max() else None
        image = ax.imshow(data, origin='lower', cmap='viridis', norm=norm, aspect='auto')
        fig.colorbar(image, ax=ax, label=label)
        for y in range(len(vy)):
            for x in range(len(vx)):
                state = status[y, x]
                if state is None:
                    text = ''                       # not run (an interrupted sweep)
                elif state == 'ok':
                    text = f'{data[y, x]:.2g}'
                else:
                    text = state
                if holds[y, x] == 1:
                    text += '\n(44)-(53) hold'
                ax.text(x, y, text, ha='center', va='center', fontsize=7,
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
    cases = _cases(columns)
    if (cases >= 0).any():
        codes = np.full((len(vy), len(vx)), np.nan)
        codes[iy, ix] = np.where(cases >= 0, cases, np.nan)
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


def plot_distributions(spec: SweepSpec, columns: SweepColumns, out: Path) -> list[Path]:
    """Histograms (left) and empirical CDFs (right) of the main metrics over finished runs."""
    finished = columns.status == 'ok'
    metrics = [m for m in MAIN_METRICS if np.isfinite(columns.metrics[m[0]][finished]).any()]
    if not metrics:
        return []
    plt = _pyplot()
    fig, axes = plt.subplots(len(metrics), 2, figsize=(8.4, 2.1 * len(metrics) + 0.6),
                             squeeze=False)
    for (name, label, log), (hist, ecdf) in zip(metrics, axes, strict=True):
        y = columns.metrics[name][finished]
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
    diverged = int(np.sum(columns.status == 'diverged'))
    fig.suptitle(f'{Path(spec.source).name}: {int(finished.sum())} finished runs, {diverged} '
                 'diverged (not in the plots)', fontsize=10)
    fig.tight_layout()
    path = out / 'distributions.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def plot_case_counts(columns: SweepColumns, out: Path) -> list[Path]:
    """Bar chart of the four conditions-vs-converged cases."""
    cases = _cases(columns)
    counts = [int(np.sum(cases == code)) for code in range(len(CASES))]
    if not sum(counts):
        return []
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6.4, 2.8))
    ax.barh([CASE_LABELS[c] for c in CASES], counts, color=[CASE_COLOURS[c] for c in CASES])
    ax.invert_yaxis()
    ax.set_xlabel('runs')
    ax.set_title('stability conditions (44)-(53) vs the loop converging', fontsize=9)
    fig.tight_layout()
    path = out / 'conditions_vs_converged_counts.png'
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return [path]


def make_plots(spec: SweepSpec, columns: SweepColumns, out: Path) -> list[Path]:
    """The plots that fit the sweep's shape (see the module docstring)."""
    paths: list[Path] = []
    plots = [lambda: plot_case_counts(columns, out)]
    if spec.kind == 'grid1':
        plots.insert(0, lambda: plot_lines(spec, columns, out))
    elif spec.kind == 'grid2':
        plots.insert(0, lambda: plot_heatmaps(spec, columns, out))
    if spec.random:
        plots.insert(-1, lambda: plot_distributions(spec, columns, out))
    for plot in plots:
        try:
            paths += plot()
        except Exception as error:  # noqa: BLE001 - a plot that cannot be drawn is skipped
            print(f'timo sweep: a plot was skipped: {type(error).__name__}: {error}',
                  file=sys.stderr)
    return paths


# --- summary ---------------------------------------------------------------------------------

def _fmt(value: Any) -> str:
    if value is None:
        return '—'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, float):
        return f'{value:.4g}' if math.isfinite(value) else str(value)
    return str(value)


def summary_markdown(spec: SweepSpec, result: SweepResult, columns: SweepColumns,
                     figures: Sequence[Path]) -> str:
    """``summary.md``: what was swept, how the runs ended, the conditions-vs-converged table,
    the best and worst runs, where a run's time went, the figures."""
    statuses = {s: int(np.sum(columns.status == s)) for s in STATUSES}
    lines = [f'# Sweep `{Path(spec.source).name}`', '',
             f'{len(columns)} of {spec.runs} runs ({spec.kind}); ' + ', '.join(
                 f'{n} {s}' for s, n in statuses.items()) + '.',
             f'This invocation ran {result.ran} and skipped {result.skipped} already done, in '
             f'{result.seconds:.1f} s on {result.where} ({result.workers} worker(s), '
             f'{result.batches} batches)' + (', **interrupted**' if result.interrupted else '')
             + '.', '', '## What varies', '']
    for key, values in spec.grid:
        lines.append(f'- grid `{key}`: {", ".join(_fmt(v) for v in values)}')
    for key, draw in spec.random:
        lines.append(f'- random `{key}`: {draw.describe()}')
    if spec.random:
        lines.append(f'- {spec.samples} samples, seed {spec.seed}')
    converged = ', '.join(f'`{k}` ≤ {v:g}' for k, v in spec.converged)
    lines += ['', f'"Converged": the run finished and {converged}.', '']
    cases = _cases(columns)
    if (cases >= 0).any():
        lines += ['## Stability conditions (44)-(53) against the loop', '',
                  '| | converged | not converged |', '| --- | --- | --- |']
        for hold in ('hold', 'fail'):
            lines.append(f'| conditions {hold} | '
                         f'{int(np.sum(cases == CASES.index((hold, True))))} | '
                         f'{int(np.sum(cases == CASES.index((hold, False))))} |')
        lines += ['', 'The conditions are sufficient, not necessary: "fail, converged" is where '
                  "the paper's theory is conservative.", '']
    keys = list(spec.keys)
    shown = columns.best + columns.worst
    if shown:
        head = ['index', *keys, 'tip_deflection_rms_late', 'e_final_abs', 'u_rms',
                'converged', 'conditions_all_hold', 'linearised_decay_rate']
        lines += ['## Best and worst finished runs (late RMS tip deflection)', '',
                  '| ' + ' | '.join(head) + ' |', '|' + ' --- |' * len(head)]
        for row in shown:
            lines.append('| ' + ' | '.join(_fmt(row.get(h)) for h in head) + ' |')
        lines.append('')
    if columns.bad:
        lines += ['## Runs that did not finish', '']
        for row in columns.bad:
            lines.append(f'- {row["index"]} (`{row["run_id"]}`): {row["status"]}: '
                         f'{row["reason"]}')
        if columns.bad_count > len(columns.bad):
            lines.append(f'- … and {columns.bad_count - len(columns.bad)} more (see '
                         'results.csv)')
        lines.append('')
    if np.isfinite(columns.wall).any():
        lines += [f'Wall time per run (compiled loop + metrics + stability): median '
                  f'{np.nanmedian(columns.wall):.3f} s, max {np.nanmax(columns.wall):.3f} s '
                  '(columns simulation_s, metrics_s, stability_s).', '']
    if figures:
        lines += ['## Figures', ''] + [f'![]({p.name})' for p in figures] + ['']
    lines += ['## Files', '', '- `results.parquet`, `results.csv`: one row per run (columns: '
              'index, run_id, the swept keys, status, reason, diverged, diverged_at, converged, '
              'the metrics of timo_analysis.report.METRIC_DOCS, holds_<eq>_<condition>, '
              'conditions_all_hold, conditions_decay_rate, linearised_decay_rate, '
              'linearised_stable, simulation_s, metrics_s, stability_s, wall_time_s, worker)',
              '- `rows.jsonl`: the rows as they finished (what a resumed sweep reads)', '']
    return '\n'.join(lines)


def write_outputs(spec: SweepSpec, result: SweepResult, out: Path, plots: bool = True
                  ) -> dict[str, Any]:
    """Tables, plots and summary of a sweep's rows in ``out``; return what was written."""
    out.mkdir(parents=True, exist_ok=True)
    tables, columns = write_tables(result, out)
    written: dict[str, Any] = {}
    if tables is not None:
        written['parquet'], written['csv'] = tables
    figures = make_plots(spec, columns, out) if plots and len(columns) else []
    written['figures'] = figures
    written['columns'] = columns
    summary = out / 'summary.md'
    summary.write_text(summary_markdown(spec, result, columns, figures))
    written['summary'] = summary
    return written
