"""Sweeps and Monte Carlo runs of scenarios (``timo sweep``), on Dask or in one process.

A sweep file (YAML) names a base scenario and what varies::

    base:
      scenario: paper               # a scenario file (relative to the sweep file) or 'paper'
      set: [timo_plant.duration=19.0]   # --set-style overrides of the base
    grid:                           # Cartesian product, the last key varying fastest
      timo_controller.k3: [100.0, 200.0, 400.0]
      timo_controller.k5: [1.0, 5.0, 10.0]
    random:                         # independent draws per key, in file order
      timo_plant.tip_mass: {relative: 0.5}          # base value × (1 + U(−0.5, 0.5)): ±50 %
      timo_plant.hub_inertia: {uniform: [0.5, 1.5]} # U(low, high)
      timo_plant.shear_stiffness: {normal: [2.0, 0.2]}  # N(mean, std)
    samples: 200                    # draws (with a grid: the same draws at every grid point)
    seed: 1                         # numpy default_rng seed of the draws
    open_loop: false
    stability: true                 # conditions (44)-(53) and the linearised decay rate per run
    converged: {e_final_abs: 0.01, tip_deflection_rms_late: 0.01}   # what "converged" means

Keys are ``timo_plant.<name>`` or ``timo_controller.<name>``: any scenario key (plant
parameters, run settings such as ``disturbance_scale``, gains, initial estimates).

Each run is one row: its index, run id (a hash of its full scenario and the loop kind, so the
same run has the same id in any sweep), the swept values, ``status`` (``ok``, ``diverged``,
``invalid`` for a scenario that fails validation, ``failed`` for any other error) and
``reason``, the metrics of :func:`timo_analysis.report.metrics_from_arrays`, ``converged``, the
verdict of each stability condition and the linearised decay rate (:mod:`.stability`), and
its wall time.  Rows stream into ``rows.jsonl`` in the output folder as batches finish; a sweep
started again with the same folder skips the rows already there (``failed`` ones are retried),
so a stopped sweep resumes.  :mod:`.sweep_report` writes the tables, ``summary.md`` and plots.

Execution: batches of runs are Dask tasks (:func:`run_batch`); by default on a
``LocalCluster`` with one single-threaded worker process per core of this machine, or on any
Dask cluster by its scheduler address.  Every worker loads the compiled loop once
(:func:`warm_worker`) before the first batch.
"""
from __future__ import annotations

import copy
import dataclasses
import hashlib
import itertools
import json
import math
import os
import socket
import sys
import time
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from timo_offline.scenario import (
    CONTROLLER_SECTION,
    PAPER_SCENARIO,
    PLANT_SECTION,
    REALISM_KEYS,
    Scenario,
    parse_override,
    scenario_from_dict,
    set_value,
)

SWEEP_KEYS = ('base', 'grid', 'random', 'samples', 'seed', 'open_loop', 'stability',
              'converged', 'batch_size')
DRAW_KINDS = ('uniform', 'normal', 'relative')
#: Default thresholds of "the loop converged": a finished run whose final |e| and late RMS
#: tip deflection are at most these (rad, m).  The paper's run: 3.1e-4 rad and 8.9e-4 m; its
#: open loop: 0.37 m.
CONVERGED_DEFAULTS = {'e_final_abs': 0.01, 'tip_deflection_rms_late': 0.01}
ROWS_FILE = 'rows.jsonl'
#: Statuses that are final: a resumed sweep does not run them again.
DONE_STATUSES = ('ok', 'diverged', 'invalid')


class SweepError(ValueError):
    """A sweep file that cannot be run (the message names the key and what is allowed)."""


@dataclass(frozen=True)
class Draw:
    """One random key: ``kind`` of :data:`DRAW_KINDS` and its two numbers (``relative``: the
    fraction x of ±x and the base value)."""

    kind: str
    first: float
    second: float

    def sample(self, rng: np.random.Generator, size: int) -> list[float]:
        if self.kind == 'uniform':
            values = rng.uniform(self.first, self.second, size)
        elif self.kind == 'normal':
            values = rng.normal(self.first, self.second, size)
        else:
            values = self.second * (1.0 + rng.uniform(-self.first, self.first, size))
        return [float(v) for v in values]


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file (see the module docstring)."""

    source: str
    base_document: dict[str, Any]
    grid: tuple[tuple[str, tuple[Any, ...]], ...] = ()
    random: tuple[tuple[str, Draw], ...] = ()
    samples: int = 1
    seed: int = 0
    open_loop: bool = False
    stability: bool = True
    converged: tuple[tuple[str, float], ...] = tuple(CONVERGED_DEFAULTS.items())
    batch_size: int | None = None

    @property
    def keys(self) -> tuple[str, ...]:
        """The swept keys: grid keys, then random keys."""
        return tuple(k for k, _ in self.grid) + tuple(k for k, _ in self.random)

    @property
    def kind(self) -> str:
        """``'grid1'``, ``'grid2'``, ``'gridN'``, ``'random'``, ``'grid+random'``, ``'single'``."""
        if self.grid and self.random:
            return 'grid+random'
        if self.grid:
            return f'grid{len(self.grid)}' if len(self.grid) <= 2 else 'gridN'
        return 'random' if self.random else 'single'


@dataclass(frozen=True)
class Point:
    """One run of a sweep: its position, its swept values and its validated scenario (None
    with ``error`` set when the values do not make a valid scenario)."""

    index: int
    params: dict[str, Any]
    scenario: Scenario | None
    run_id: str
    error: str = ''


def _key(text: Any, where: str) -> tuple[str, str]:
    if not isinstance(text, str):
        raise SweepError(f'{where}: key {text!r} must be a string SECTION.NAME')
    section, dot, name = text.partition('.')
    if not dot or section not in (PLANT_SECTION, CONTROLLER_SECTION) or not name:
        raise SweepError(f'{where}: key {text!r} must look like {PLANT_SECTION}.<name> or '
                         f'{CONTROLLER_SECTION}.<name>')
    return section, name


def _base_value(document: dict[str, Any], key: str) -> Any:
    section, name = _key(key, 'random')
    scenario = scenario_from_dict(copy.deepcopy(document))
    if section == PLANT_SECTION and name in REALISM_KEYS:   # a scenario lists only those on
        return scenario.realism.values()[name]
    values = scenario.to_yaml_dict()
    for section_key, body in values.items():
        if section_key.endswith(section):
            return body['ros__parameters'].get(name)
    return None


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SweepError(f'{where} = {value!r} is out of range: must be a finite number')
    return float(value)


def _draw(key: str, spec: Any, document: dict[str, Any]) -> Draw:
    where = f'random.{key}'
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DRAW_KINDS:
        raise SweepError(f'{where} = {spec!r} must be one of {{uniform: [low, high]}}, '
                         '{normal: [mean, std]}, {relative: x} (±x as a fraction, e.g. 0.5)')
    kind, args = next(iter(spec.items()))
    if kind == 'relative':
        if isinstance(args, str) and args.strip().endswith('%'):
            args = float(args.strip()[:-1]) / 100.0
        fraction = _number(args, f'{where}.relative')
        if not 0.0 < fraction < 1.0:
            raise SweepError(f'{where}.relative = {args!r} is out of range: must be in (0, 1) '
                             '(a fraction: 0.5 is ±50 %)')
        base = _base_value(document, key)
        if isinstance(base, bool) or not isinstance(base, float):
            raise SweepError(f'{where}: a relative draw needs a float base value, '
                             f'{key} is {base!r}')
        if base == 0.0:
            raise SweepError(f'{where}: a relative draw of a zero base value is always 0; '
                             'use uniform or normal')
        return Draw('relative', fraction, base)
    if not isinstance(args, (list, tuple)) or len(args) != 2:
        raise SweepError(f'{where}.{kind} = {args!r} must be two numbers')
    first, second = (_number(a, f'{where}.{kind}') for a in args)
    if kind == 'uniform' and not first < second:
        raise SweepError(f'{where}.uniform = {args!r} is out of range: needs low < high')
    if kind == 'normal' and not second > 0.0:
        raise SweepError(f'{where}.normal = {args!r} is out of range: needs std > 0')
    return Draw(kind, first, second)


def base_document(scenario: str | Path | None, overrides: Sequence[str], relative_to: Path
                  ) -> dict[str, Any]:
    """The base scenario file's document with ``section.name=value`` overrides applied."""
    if scenario in (None, 'paper'):
        path = PAPER_SCENARIO
    else:
        path = Path(scenario)
        if not path.is_absolute():
            path = relative_to / path
    try:
        document = yaml.safe_load(path.read_text()) or {}
    except OSError as error:
        raise SweepError(f'base.scenario: cannot read {path}: {error.strerror}') from None
    if not isinstance(document, dict):
        raise SweepError(f'base.scenario: {path} must be a mapping of node sections')
    for text in overrides:
        section, name, value = parse_override(text)
        set_value(document, section, name, value)
    scenario_from_dict(copy.deepcopy(document), str(path))    # the base itself must be valid
    return document


def load_sweep(path: str | Path, extra_overrides: Sequence[str] = ()) -> SweepSpec:
    """Read and validate a sweep file; ``extra_overrides`` (``--set``) apply to the base.

    :raises SweepError: naming the key at fault and what is allowed (also for a ValueError of
        the scenario loader, whose message names the parameter).
    """
    path = Path(path)
    try:
        raw = yaml.safe_load(path.read_text())
    except OSError as error:
        raise SweepError(f'{path}: {error.strerror}') from None
    except yaml.YAMLError as error:
        raise SweepError(f'{path}: not YAML: {error}'.splitlines()[0]) from None
    try:
        return _parse_sweep(raw, str(path), path.parent, extra_overrides)
    except SweepError as error:
        raise SweepError(f'{path}: {error}') from None
    except (ValueError, TypeError) as error:
        raise SweepError(f'{path}: {error}') from None


def _parse_sweep(raw: Any, source: str, folder: Path, extra_overrides: Sequence[str]
                 ) -> SweepSpec:
    if not isinstance(raw, dict):
        raise SweepError('a sweep file must be a mapping with keys ' + ', '.join(SWEEP_KEYS))
    unknown = sorted(set(raw) - set(SWEEP_KEYS))
    if unknown:
        raise SweepError(f'unknown keys {unknown}: allowed are {list(SWEEP_KEYS)}')
    base = raw.get('base') or {}
    if not isinstance(base, dict) or set(base) - {'scenario', 'set'}:
        raise SweepError(f'base = {base!r} must be a mapping with scenario and/or set')
    overrides = base.get('set') or []
    if isinstance(overrides, str) or not all(isinstance(o, str) for o in overrides):
        raise SweepError(f'base.set = {overrides!r} must be a list of SECTION.NAME=VALUE')
    document = base_document(base.get('scenario'), [*overrides, *extra_overrides], folder)

    grid_raw = raw.get('grid') or {}
    if not isinstance(grid_raw, dict):
        raise SweepError(f'grid = {grid_raw!r} must map keys to lists of values')
    grid = []
    for key, values in grid_raw.items():
        _key(key, 'grid')
        if not isinstance(values, list) or not values:
            raise SweepError(f'grid.{key} = {values!r} must be a non-empty list of values')
        grid.append((key, tuple(values)))
    random_raw = raw.get('random') or {}
    if not isinstance(random_raw, dict):
        raise SweepError(f'random = {random_raw!r} must map keys to draws')
    random = []
    for key, draw in random_raw.items():
        _key(key, 'random')
        random.append((key, _draw(key, draw, document)))
    both = {k for k, _ in grid} & {k for k, _ in random}
    if both:
        raise SweepError(f'keys {sorted(both)} are both in grid and random')
    samples = raw.get('samples', 1 if not random else None)
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 1:
        raise SweepError(f'samples = {samples!r} is out of range: must be an integer >= 1'
                         + (' (random draws need it)' if random else ''))
    if samples > 1 and not random:
        raise SweepError(f'samples = {samples} needs random draws (without them every '
                         'sample would be the same run)')
    seed = raw.get('seed', 0)
    if isinstance(seed, bool) or not isinstance(seed, int) or seed < 0:
        raise SweepError(f'seed = {seed!r} is out of range: must be an integer >= 0')
    flags = {}
    for name, default in (('open_loop', False), ('stability', True)):
        flags[name] = raw.get(name, default)
        if not isinstance(flags[name], bool):
            raise SweepError(f'{name} = {flags[name]!r} must be true or false')
    converged = dict(CONVERGED_DEFAULTS)
    given = raw.get('converged') or {}
    if not isinstance(given, dict) or set(given) - set(CONVERGED_DEFAULTS):
        raise SweepError(f'converged = {given!r} may only set {list(CONVERGED_DEFAULTS)}')
    for name, value in given.items():
        converged[name] = _number(value, f'converged.{name}')
        if converged[name] <= 0:
            raise SweepError(f'converged.{name} = {value!r} is out of range: must be > 0')
    batch_size = raw.get('batch_size')
    if batch_size is not None and (isinstance(batch_size, bool) or not isinstance(
            batch_size, int) or batch_size < 1):
        raise SweepError(f'batch_size = {batch_size!r} is out of range: must be an integer >= 1')
    return SweepSpec(source=source, base_document=document, grid=tuple(grid),
                     random=tuple(random), samples=samples, seed=seed,
                     open_loop=flags['open_loop'], stability=flags['stability'],
                     converged=tuple(converged.items()), batch_size=batch_size)


def run_id(scenario: Scenario, open_loop: bool) -> str:
    """A run's id: the first 16 hex digits of the SHA-256 of its full scenario (every key, as
    the params-file document) and the loop kind."""
    text = json.dumps({'scenario': scenario.to_yaml_dict(), 'open_loop': open_loop},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def points(spec: SweepSpec) -> list[Point]:
    """Every run of the sweep, in order: grid points (last key fastest) × draws."""
    rng = np.random.default_rng(spec.seed)
    draws = [(key, draw.sample(rng, spec.samples)) for key, draw in spec.random]
    grid_keys = [k for k, _ in spec.grid]
    out = []
    combos = itertools.product(*(values for _, values in spec.grid))
    index = 0
    for combo in combos:
        for sample in range(spec.samples):
            params = dict(zip(grid_keys, combo, strict=True))
            params.update({key: values[sample] for key, values in draws})
            out.append(make_point(spec, index, params))
            index += 1
    return out


def make_point(spec: SweepSpec, index: int, params: dict[str, Any]) -> Point:
    """The point with these swept values; an invalid scenario gives ``error`` and an id from
    the values themselves."""
    document = copy.deepcopy(spec.base_document)
    for key, value in params.items():
        section, name = _key(key, 'grid')
        set_value(document, section, name, value)
    try:
        scenario = scenario_from_dict(document, 'sweep point')
    except (ValueError, TypeError) as error:
        text = json.dumps({'invalid': params, 'base': spec.base_document}, sort_keys=True,
                          default=str)
        return Point(index, params, None, hashlib.sha256(text.encode()).hexdigest()[:16],
                     f'invalid scenario: {str(error).removeprefix("sweep point: ")}')
    return Point(index, params, scenario, run_id(scenario, spec.open_loop))


# --- one run, one batch (what a worker executes) -----------------------------------------

_STABILITY_CACHE: dict[tuple[Any, Any], dict[str, Any]] = {}
_WARM = {'done': False}


def warm_worker() -> float:
    """Load the compiled loop in this process once; return the seconds it took (0 after)."""
    if _WARM['done']:
        return 0.0
    from timo_offline.batch_loop import warm_up
    seconds = warm_up()
    _WARM['done'] = True
    return seconds


def condition_column(name: str, equation: str) -> str:
    """Column name of a stability condition's verdict, e.g. ``holds_44_k5_EI_2``."""
    text = ''.join(ch if ch.isalnum() else '_' for ch in f'{equation} {name}')
    return 'holds_' + '_'.join(part for part in text.split('_') if part)


def stability_columns(scenario: Scenario) -> dict[str, Any]:
    """The verdict of each condition (44)-(53) and λ1 > 0, whether all hold, the theorem's
    rate λ (None unless all hold) and the linearised decay rate, as ``timo stability``
    computes them, with one BLAS thread (cached per plant and gains in this process)."""
    key = (scenario.plant, scenario.gains)
    if key not in _STABILITY_CACHE:
        from threadpoolctl import threadpool_limits

        from timo_offline.stability import stability_report

        # The search of the free constants β, μ, δ (check_conditions) ends elsewhere with
        # another BLAS thread count, which flips the verdicts of conditions it leaves slack;
        # Dask workers have one thread, so every row is computed with one.
        with threadpool_limits(limits=1, user_api='blas'):
            report = stability_report(scenario)
        columns: dict[str, Any] = {
            condition_column(c['name'], c['equation']): bool(c['holds'])
            for c in report['conditions']}
        columns['conditions_all_hold'] = bool(report['all_hold'])
        columns['conditions_decay_rate'] = report['decay_rate']
        columns['conditions_worst_relative_margin'] = report['worst_relative_margin']
        decay = float(report['linearised_closed_loop']['decay_rate'])
        columns['linearised_decay_rate'] = decay
        columns['linearised_stable'] = bool(decay > 0)
        _STABILITY_CACHE[key] = columns
    return dict(_STABILITY_CACHE[key])


def run_point(point: Point, open_loop: bool, stability: bool,
              converged: tuple[tuple[str, float], ...]) -> dict[str, Any]:
    """One row: the run through the compiled loop, its metrics, verdicts and wall time.
    Never raises: every error becomes the row's ``status`` and ``reason``."""
    from timo_analysis.report import METRIC_DOCS, metrics_from_arrays
    from timo_offline.batch_loop import run_compiled
    from timo_offline.closed_loop import Diverged

    start = time.perf_counter()
    row: dict[str, Any] = {'index': point.index, 'run_id': point.run_id, **point.params,
                           'status': 'ok', 'reason': '', 'diverged': False,
                           'diverged_at': None, 'converged': False}
    metrics: dict[str, Any] = {name: None for name in METRIC_DOCS}
    if point.scenario is None:
        row.update(status='invalid', reason=point.error)
    else:
        scenario = point.scenario
        try:
            record = run_compiled(scenario, open_loop=open_loop)
            metrics = metrics_from_arrays(record, theta_desired=scenario.gains.theta_desired)
            limits = dict(converged)
            row['converged'] = all(
                metrics[name] is not None and metrics[name] <= limit
                for name, limit in limits.items())
        except Diverged as diverged:
            row.update(status='diverged', reason=diverged.reason, diverged=True,
                       diverged_at=diverged.time)
        except Exception as error:  # noqa: BLE001 - a failed run is a row, never a crash
            row.update(status='failed', reason=f'{type(error).__name__}: {error}')
    row.update(metrics)
    if stability and point.scenario is not None:
        try:
            row.update(stability_columns(point.scenario))
        except Exception as error:  # noqa: BLE001
            row['stability_error'] = f'{type(error).__name__}: {error}'
    row['wall_time_s'] = time.perf_counter() - start
    row['worker'] = f'{socket.gethostname()}:{os.getpid()}'
    return row


def run_batch(batch: Sequence[Point], open_loop: bool, stability: bool,
              converged: tuple[tuple[str, float], ...]) -> list[dict[str, Any]]:
    """Run a batch of points (one Dask task); the worker warms the compiled loop first."""
    warm_worker()
    return [run_point(p, open_loop, stability, converged) for p in batch]


def failed_rows(batch: Sequence[Point], reason: str) -> list[dict[str, Any]]:
    """Rows of a batch whose task itself failed (a worker died, the cluster went away)."""
    return [{'index': p.index, 'run_id': p.run_id, **p.params, 'status': 'failed',
             'reason': reason, 'diverged': False, 'diverged_at': None, 'converged': False}
            for p in batch]


# --- rows on disk (stream, resume) ----------------------------------------------------------

def read_rows(out: Path) -> list[dict[str, Any]]:
    """Rows already in ``out/rows.jsonl`` (a line cut short by a kill is ignored)."""
    path = out / ROWS_FILE
    rows = []
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                rows.append(json.loads(line))
            except json.JSONDecodeError:
                continue
    return rows


class RowWriter:
    """Appends rows to ``out/rows.jsonl``, one JSON object a line, flushed per batch."""

    def __init__(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        path = out / ROWS_FILE
        # a kill in the middle of a line leaves it unterminated: start on a fresh line
        if path.exists() and path.stat().st_size and not path.read_bytes().endswith(b'\n'):
            with open(path, 'a') as handle:
                handle.write('\n')
        self.handle = open(path, 'a')  # noqa: SIM115 - closed by close()

    def write(self, rows: Iterable[dict[str, Any]]) -> None:
        for row in rows:
            self.handle.write(json.dumps(row, default=_json_default) + '\n')
        self.handle.flush()

    def close(self) -> None:
        self.handle.close()


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, tuple):
        return list(value)
    raise TypeError(f'{value!r} is not JSON serialisable')


# --- progress -------------------------------------------------------------------------------

class Progress:
    """``timo sweep: 37/200 runs (3 diverged, 0 failed), 12.3 s, ~40 s left`` on stderr."""

    def __init__(self, total: int, skipped: int, stream=sys.stderr, quiet: bool = False) -> None:
        self.total = total
        self.done = skipped
        self.skipped = skipped
        self.counts = {'diverged': 0, 'failed': 0, 'invalid': 0}
        self.stream = stream
        self.quiet = quiet
        self.tty = hasattr(stream, 'isatty') and stream.isatty()
        self.start = time.perf_counter()
        self.last_print = -math.inf
        self.shown_complete = False

    def update(self, rows: Sequence[dict[str, Any]]) -> None:
        self.done += len(rows)
        for row in rows:
            if row['status'] in self.counts:
                self.counts[row['status']] += 1
        self.show()

    def show(self, final: bool = False) -> None:
        if self.quiet or (final and self.shown_complete):
            return
        self.shown_complete = self.done == self.total
        now = time.perf_counter()
        if not (final or self.tty or now - self.last_print >= 5.0 or self.done == self.total):
            return
        self.last_print = now
        elapsed = now - self.start
        new = self.done - self.skipped
        left = (self.total - self.done) * elapsed / new if new else math.nan
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        bar = '#' * filled + '-' * (width - filled)
        extra = ', '.join(f'{n} {k}' for k, n in self.counts.items() if n) or 'none diverged'
        eta = f', ~{left:.0f} s left' if math.isfinite(left) and self.done < self.total else ''
        text = (f'timo sweep [{bar}] {self.done}/{self.total} runs ({extra}), '
                f'{elapsed:.1f} s{eta}')
        if self.tty:
            self.stream.write('\r' + text + ('\n' if final else ''))
        else:
            self.stream.write(text + '\n')
        self.stream.flush()


# --- executing a sweep ----------------------------------------------------------------------

def estimated_run_seconds(spec: SweepSpec) -> float:
    """A rough cost of one run, to size the batches: ~0.03 s per 38000 periods of N = 20 in
    the compiled loop, plus ~0.3 s for the stability conditions' search."""
    scenario = scenario_from_dict(copy.deepcopy(spec.base_document))
    loop = 0.03 * scenario.periods * scenario.steps_per_period / 38000 * (
        scenario.plant.segments / 20)
    return loop + (0.3 if spec.stability else 0.0) + 0.005


def make_batches(todo: Sequence[Point], workers: int, spec: SweepSpec,
                 batch_size: int | None = None) -> list[list[Point]]:
    """Batches of about 1 s of work (the per-task cost of Dask is 5-20 ms), but at least four
    per worker so that the workers stay busy until the end."""
    if not todo:
        return []
    size = batch_size or spec.batch_size
    if size is None:
        by_time = math.ceil(1.0 / estimated_run_seconds(spec))
        by_balance = math.ceil(len(todo) / (4 * max(workers, 1)))
        size = max(1, min(by_time, by_balance))
    return [list(todo[i:i + size]) for i in range(0, len(todo), size)]


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


@dataclass
class SweepResult:
    """What :func:`run_sweep` did: every row in sweep order, what ran and how long."""

    rows: list[dict[str, Any]]
    ran: int
    skipped: int
    seconds: float
    workers: int
    where: str
    interrupted: bool = False
    batches: int = 0
    warm_seconds: dict[str, float] = dataclasses.field(default_factory=dict)


def run_sweep(spec: SweepSpec, out: str | Path, *, scheduler: str | None = None,
              workers: int | None = None, serial: bool = False,
              batch_size: int | None = None, quiet: bool = False,
              on_rows: Callable[[list[dict[str, Any]]], None] | None = None) -> SweepResult:
    """Run every point of ``spec`` not yet in ``out/rows.jsonl``; return all rows in order.

    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``); None starts a
        ``LocalCluster`` of ``workers`` processes (default: one per core), one thread each.
    :param serial: run in this process without Dask (same rows; used as the bench's baseline).
    :param on_rows: called with each finished batch's rows (after they are on disk).
    """
    out = Path(out)
    all_points = points(spec)
    done = {row['run_id']: row for row in read_rows(out) if row.get('status') in DONE_STATUSES}
    todo = [p for p in all_points if p.run_id not in done]
    skipped = len(all_points) - len(todo)
    workers = workers or default_workers()
    progress = Progress(len(all_points), skipped, quiet=quiet)
    progress.show()
    writer = RowWriter(out)
    fresh: dict[str, dict[str, Any]] = {}
    args = (spec.open_loop, spec.stability, spec.converged)
    start = time.perf_counter()
    result = SweepResult([], 0, skipped, 0.0, 1 if serial else workers,
                         'serial' if serial else (scheduler or f'LocalCluster({workers})'))

    def take(rows: list[dict[str, Any]]) -> None:
        writer.write(rows)
        for row in rows:
            fresh[row['run_id']] = row
        progress.update(rows)
        if on_rows is not None:
            on_rows(rows)

    try:
        if serial:
            batches = make_batches(todo, 1, spec, batch_size)
            result.batches = len(batches)
            for batch in batches:
                take(run_batch(batch, *args))
        elif todo:
            _run_on_dask(todo, spec, args, scheduler, workers, batch_size, take, result)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        writer.close()
        progress.show(final=True)
    result.seconds = time.perf_counter() - start
    result.ran = len(fresh)
    by_id = {**done, **fresh}
    result.rows = []
    for p in all_points:
        row = by_id.get(p.run_id)
        if row is not None:
            # a resumed row keeps its values; its index is the one of this sweep
            result.rows.append({**row, 'index': p.index})
    return result


def _run_on_dask(todo: list[Point], spec: SweepSpec, args: tuple, scheduler: str | None,
                 workers: int, batch_size: int | None,
                 take: Callable[[list[dict[str, Any]]], None], result: SweepResult) -> None:
    """Submit the batches to a Dask cluster and hand their rows to ``take`` as they finish."""
    import logging

    from distributed import Client, LocalCluster, as_completed

    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True,
                               dashboard_address=None, silence_logs=logging.ERROR)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=30)
        client.wait_for_workers(1, timeout=120)
    futures: dict[Any, list[Point]] = {}
    try:
        n_workers = len(client.scheduler_info(n_workers=-1)['workers']) or workers
        result.workers = n_workers
        try:
            result.warm_seconds = {str(k): float(v)
                                   for k, v in client.run(warm_worker).items()}
        except Exception as error:  # noqa: BLE001 - each batch warms again and reports
            print(f'timo sweep: warming the workers failed ({type(error).__name__}: {error}); '
                  'their batches will say why', file=sys.stderr)
        batches = make_batches(todo, n_workers, spec, batch_size)
        result.batches = len(batches)
        for batch in batches:
            futures[client.submit(run_batch, batch, *args, pure=False)] = batch
        for future in as_completed(list(futures)):
            try:
                rows = future.result()
            except Exception as error:  # noqa: BLE001 - the batch's rows say what happened
                rows = failed_rows(futures[future], f'{type(error).__name__}: {error}')
            take(rows)
    finally:
        for future in futures:
            future.cancel()
        client.close()
        if cluster is not None:
            cluster.close()
