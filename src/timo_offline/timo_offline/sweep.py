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
      timo_plant.shear_stiffness: {normal: [2.0, 0.2]}  # N(mean, std), mean ± 6 std in range
      timo_plant.tip_inertia: {normal: [0.1, 0.05, 0.01, 0.3]}  # N(0.1, 0.05²) cut to [0.01, 0.3]
    samples: 200                    # draws (with a grid: the same draws at every grid point)
    seed: 1                         # numpy default_rng seed of the draws
    open_loop: false
    stability: true                 # conditions (44)-(53) and the linearised decay rate per run
    converged: {e_final_abs: 0.01, tip_deflection_rms_late: 0.01}   # what "converged" means
    max_runs: 100000                # optional: the number of runs this file may ask for

Keys are ``timo_plant.<name>`` or ``timo_controller.<name>``: any parameter a scenario holds
(``timo_offline.scenario.varied_keys``: plant parameters, run settings such as
``disturbance_scale``, realism options, gains, initial estimates).  The values are typed as a
params file types them (``1e3`` is a double, ``3`` an integer, ``'3.0'`` a string).

The controller (:mod:`timo_controller_node.plugins`) is the key ``timo_controller.controller``:
fixed in ``base.set`` (``[timo_controller.controller=pd]``) or on the grid, a list of specs
(``[paper, lqg, my_pkg.mod:Mine, path/to/mine.py:Mine]``; each must load, once).  A plug-in's
parameter (``timo_controller.kp``) is a key, on the grid or drawn, when every controller of
the sweep declares it; its values are checked with each of them (the narrowest bounds).  A
point of a controller without a compiled form runs through the Python loop
(``closed_loop.run_scenario``, ~40x slower; the row's ``loop`` is ``python``, else
``compiled``); the paper's stability conditions are computed for the paper's points only.

**Checked before anything runs** (:func:`load_sweep`, with the scenario loader's rules and
declarations, :mod:`timo_offline.scenario`): every key names a parameter a scenario holds ("did
you mean" for a typo; a node setting such as ``busy_wait`` is refused: it would repeat one run;
so is a plug-in parameter that a controller of the sweep does not declare); every grid value,
set alone on the base, is a valid scenario; every random draw's support lies in its parameter's
range and its ends and middle are valid scenarios. A normal draw has unbounded support:
``{normal: [mean, std]}`` is taken when mean ± 6 std lies inside the range (a draw outside,
probability 2e-9, is an ``invalid`` row naming the value), else refused with a pointer to the
truncated form ``{normal: [mean, std, low, high]}``, whose support is exactly [low, high]. What
only a run can tell (a combination of values that makes no valid plant, a run that diverges) is
a row. A sweep whose runs would take more than a day is refused before it starts, with its size
and an estimate of its time; ``--yes`` or a ``max_runs`` key at least its size lets it run.

Each run is one row: its index, run id (a hash of its full scenario and the loop kind, so the
same run has the same id in any sweep), the swept values, ``status`` (``ok``, ``diverged``,
``invalid`` for a point that makes no valid scenario, ``failed`` for any other error, a
plug-in's fault included: it raised, returned the wrong shape or a command that is not finite)
and ``reason`` (for a fault: the controller, the stamp and what it did), ``loop``, the metrics
of :func:`timo_analysis.report.metrics_from_arrays`, ``converged``, the verdict of each
stability condition and the linearised decay rate (:mod:`.stability`), and where its wall time
went (``simulation_s``, ``stability_s``, ``metrics_s``, ``wall_time_s``).

Scale: points are made one by one as batches are needed (draws in chunks from the generator
states of :class:`_DrawStreams`), at most a few batches are in flight, and rows go to
``rows.jsonl`` in the output folder as batches finish; the process keeps ~16 bytes a run.  A
sweep started again with the same folder skips the rows already there (``failed`` ones are
retried), so a sweep stopped by Ctrl-C resumes; a killed worker's batch is run again by Dask
(and its rows written once).  :mod:`.sweep_report` writes the tables, ``summary.md`` and plots
from ``rows.jsonl``, a chunk at a time.

Execution: batches of runs are Dask tasks (:func:`run_batch`); by default on a
``LocalCluster`` with one single-threaded worker process per core of this machine, or on any
Dask cluster by its scheduler address.  Every worker loads the compiled loop and the compiled
stability search once (:func:`warm_worker`) before the first batch.  Batches hold ~1 s of
runs and shrink towards the end so that the workers finish together.
"""
from __future__ import annotations

import copy
import dataclasses
import difflib
import hashlib
import itertools
import json
import math
import os
import socket
import sys
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import yaml
from numpy.typing import NDArray

from timo_controller_node import plugins
from timo_offline import params
from timo_offline.scenario import (
    CONTROLLER_NAMES,
    CONTROLLER_SECTION,
    PAPER_SCENARIO,
    PLANT_SECTION,
    REALISM_KEYS,
    Scenario,
    ScenarioError,
    declaration,
    parse_override,
    plugin_declarations,
    scenario_from_dict,
    set_value,
    unknown_parameter,
    varied_keys,
    with_values,
)

SWEEP_KEYS = ('base', 'grid', 'random', 'samples', 'seed', 'open_loop', 'stability',
              'converged', 'batch_size', 'max_runs')
DRAW_KINDS = ('uniform', 'normal', 'relative')
#: An untruncated normal draw is taken when mean ± this many std lie in the range.
NORMAL_SIGMAS = 6.0
#: Default thresholds of "the loop converged": a finished run whose final |e| and late RMS
#: tip deflection are at most these (rad, m).  The paper's run: 3.1e-4 rad and 8.9e-4 m; its
#: open loop: 0.37 m.
CONVERGED_DEFAULTS = {'e_final_abs': 0.01, 'tip_deflection_rms_late': 0.01}
ROWS_FILE = 'rows.jsonl'
#: Statuses that are final: a resumed sweep does not run them again.
DONE_STATUSES = ('ok', 'diverged', 'invalid')
#: A sweep estimated to take longer than this (s) needs ``--yes`` or ``max_runs``.
REFUSE_ABOVE_S = 86400.0
#: Columns that say where and how fast a row ran, not what it computed.
RUN_ENVIRONMENT = ('simulation_s', 'stability_s', 'metrics_s', 'wall_time_s', 'worker')


class SweepError(ValueError):
    """A sweep file that cannot be run (the message names the key and what is allowed)."""


class SweepTooLarge(SweepError):
    """A sweep whose runs would take more than :data:`REFUSE_ABOVE_S` (or more runs than its
    ``max_runs``)."""


@dataclass(frozen=True)
class Draw:
    """One random key: ``kind`` of :data:`DRAW_KINDS` and its numbers (``relative``: the
    fraction x of ±x and the base value; ``normal``: mean, std and, truncated, low, high)."""

    kind: str
    first: float
    second: float
    low: float | None = None
    high: float | None = None

    def sample(self, rng: np.random.Generator, size: int) -> NDArray[np.float64]:
        """``size`` draws (a run of calls gives the values of one call of their total)."""
        if self.kind == 'uniform':
            return rng.uniform(self.first, self.second, size)
        if self.kind == 'normal' and self.low is None:
            return rng.normal(self.first, self.second, size)
        if self.kind == 'normal':
            # inverse CDF of the truncated normal: one uniform a draw, support [low, high]
            from scipy.special import ndtr, ndtri
            a = ndtr((self.low - self.first) / self.second)
            b = ndtr((self.high - self.first) / self.second)
            values = self.first + self.second * ndtri(rng.uniform(a, b, size))
            return np.clip(values, self.low, self.high)
        return self.second * (1.0 + rng.uniform(-self.first, self.first, size))

    def support(self) -> tuple[float, float]:
        """[low, high] of the values (mean ± 6 std for an untruncated normal)."""
        if self.kind == 'uniform':
            return self.first, self.second
        if self.kind == 'normal' and self.low is None:
            return (self.first - NORMAL_SIGMAS * self.second,
                    self.first + NORMAL_SIGMAS * self.second)
        if self.kind == 'normal':
            return self.low, self.high
        ends = sorted((self.second * (1.0 - self.first), self.second * (1.0 + self.first)))
        return ends[0], ends[1]

    def describe(self) -> str:
        if self.kind == 'uniform':
            return f'U({self.first:g}, {self.second:g})'
        if self.kind == 'normal' and self.low is None:
            return f'N({self.first:g}, {self.second:g}²)'
        if self.kind == 'normal':
            return f'N({self.first:g}, {self.second:g}²) cut to [{self.low:g}, {self.high:g}]'
        return f'{self.second:g} × (1 + U(−{self.first:g}, {self.first:g}))'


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
    max_runs: int | None = None
    base: Scenario | None = dataclasses.field(default=None, compare=False, repr=False)

    def __post_init__(self) -> None:
        if self.base is None:
            object.__setattr__(self, 'base', scenario_from_dict(copy.deepcopy(
                self.base_document), self.source))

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

    @property
    def runs(self) -> int:
        """The number of runs: grid points × samples."""
        return math.prod(len(values) for _, values in self.grid) * self.samples

    @property
    def grid_shape(self) -> tuple[int, ...]:
        return tuple(len(values) for _, values in self.grid)


@dataclass(frozen=True)
class Point:
    """One run of a sweep: its position, its swept values and its validated scenario (None
    with ``error`` set when the values do not make a valid scenario)."""

    index: int
    params: dict[str, Any]
    scenario: Scenario | None
    run_id: str
    error: str = ''


# --- reading and checking a sweep file ------------------------------------------------------

#: The sweep key of the controller itself (a grid of specs, or fixed in ``base.set``).
CONTROLLER_KEY = f'{CONTROLLER_SECTION}.controller'


def _key(text: Any, where: str, controllers: Sequence[str] = (plugins.PAPER,)
         ) -> tuple[str, str]:
    """(section, name) of a swept key: one a scenario holds (the loader's declarations), the
    controller itself, or a parameter every controller of the sweep (``controllers``)
    declares."""
    if not isinstance(text, str):
        raise SweepError(f'{where}: key {text!r} must be a string SECTION.NAME')
    section, dot, name = text.partition('.')
    if not dot or section not in (PLANT_SECTION, CONTROLLER_SECTION) or not name:
        raise SweepError(f'{where}: key {text!r} must look like {PLANT_SECTION}.<name> or '
                         f'{CONTROLLER_SECTION}.<name>')
    if text == CONTROLLER_KEY:
        return section, name
    if section == CONTROLLER_SECTION and name not in CONTROLLER_NAMES:
        _plugin_key(text, name, controllers, where)
        return section, name
    if name not in varied_keys(section):
        try:
            declaration(section, name)
        except ScenarioError:
            raise SweepError(f'{where}.{text}: {unknown_parameter(section, name)}') from None
        raise SweepError(
            f'{where}.{text}: {name!r} is a setting of the {section} node, not of the run: '
            'every point would be the same run (a sweep varies: '
            + ', '.join(varied_keys(section)) + ')')
    return section, name


def _declared_by(controllers: Sequence[str]) -> dict[str, tuple[str, ...]]:
    """The plug-in parameter names each controller declares (none for the paper's: its gains
    are the node's own parameters)."""
    return {spec: params.names(plugin_declarations(spec)) for spec in controllers}


def _plugin_key(text: str, name: str, controllers: Sequence[str], where: str) -> None:
    """Refuse a plug-in parameter key that some controller of the sweep does not declare (its
    node would ignore it: those rows would repeat one run), with a did-you-mean."""
    declared = _declared_by(controllers)
    missing = [spec for spec, names in declared.items() if name not in names]
    if not missing:
        return
    if not any(declared.values()):          # the paper's alone: the loader's own message
        raise SweepError(f'{where}.{text}: {unknown_parameter(CONTROLLER_SECTION, name)}')
    having = [spec for spec in declared if spec not in missing]
    if having:
        raise SweepError(
            f'{where}.{text}: {name!r} is a parameter of controller '
            f'{", ".join(map(repr, having))} but not of {", ".join(map(repr, missing))}: a '
            'swept key must be a parameter of every controller of the sweep (sweep the '
            'others in a sweep file of their own)')
    known = list(dict.fromkeys([*varied_keys(CONTROLLER_SECTION), 'controller',
                                *(n for names in declared.values() for n in names)]))
    close = difflib.get_close_matches(name, known, n=1)
    own = sorted({n for names in declared.values() for n in names})
    who = 'the controller declares' if len(declared) == 1 else 'they declare'
    hint = (f'did you mean {close[0]!r}?' if close else
            f'{who}: {", ".join(own) or "no parameters of its own"};')
    raise SweepError(
        f'{where}.{text}: unknown {CONTROLLER_SECTION} parameter {name!r} for controller '
        f'{", ".join(map(repr, declared))} ({hint} a sweep varies the paper\'s gains, '
        f'{CONTROLLER_KEY} and the parameters every controller of the sweep declares)')


def _plugin_spec(controllers: Sequence[str], name: str, key: str) -> params.Declaration:
    """The declaration (type, range) of plug-in parameter ``name``: the narrowest range of
    the controllers of the sweep."""
    lows, highs = [], []
    for spec in controllers:
        item = next(d for d in plugin_declarations(spec) if d.name == name)
        if item.floating_point_range is not None:
            low, high = sorted(item.floating_point_range[:2])
            lows.append(low)
            highs.append(high)
    if not lows:
        return params.double(name)
    return params.double(name, max(lows), min(highs))


def _base_value(spec_base: Scenario, key: str, controllers: Sequence[str] = (plugins.PAPER,)
                ) -> Any:
    section, name = _key(key, 'random', controllers)
    if section == PLANT_SECTION and name in REALISM_KEYS:   # a scenario lists only those on
        return spec_base.realism.values()[name]
    if section == CONTROLLER_SECTION and name not in CONTROLLER_NAMES:
        given = dict(spec_base.controller_parameters)
        values = {given[name] if name in given and spec == spec_base.controller else
                  plugins.parameter_specs(plugins.load_controller(spec), spec)[name].default
                  for spec in controllers}
        if len(values) > 1:
            raise SweepError(f'random.{key}: a relative draw needs one base value, the '
                             f'controllers of the sweep have {sorted(values)}: use uniform '
                             'or normal')
        return values.pop()
    for section_key, body in spec_base.to_yaml_dict().items():
        if section_key.endswith(section):
            return body['ros__parameters'].get(name)
    return None


def _number(value: Any, where: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise SweepError(f'{where} = {value!r} is out of range: must be a finite number')
    return float(value)


def _draw(key: str, spec: Any, base: Scenario, controllers: Sequence[str] = (plugins.PAPER,)
          ) -> Draw:
    where = f'random.{key}'
    if not isinstance(spec, dict) or len(spec) != 1 or next(iter(spec)) not in DRAW_KINDS:
        raise SweepError(f'{where} = {spec!r} must be one of {{uniform: [low, high]}}, '
                         '{normal: [mean, std]}, {normal: [mean, std, low, high]} (truncated), '
                         '{relative: x} (±x as a fraction, e.g. 0.5)')
    kind, args = next(iter(spec.items()))
    if kind == 'relative':
        if isinstance(args, str) and args.strip().endswith('%'):
            try:
                args = float(args.strip()[:-1]) / 100.0
            except ValueError:
                pass
        fraction = _number(args, f'{where}.relative')
        if not 0.0 < fraction < 1.0:
            raise SweepError(f'{where}.relative = {args!r} is out of range: must be in (0, 1) '
                             '(a fraction: 0.5 is ±50 %)')
        value = _base_value(base, key, controllers)
        if isinstance(value, bool) or not isinstance(value, float):
            raise SweepError(f'{where}: a relative draw needs a float base value, '
                             f'{key} is {value!r}')
        if value == 0.0:
            raise SweepError(f'{where}: a relative draw of a zero base value is always 0; '
                             'use uniform or normal')
        return Draw('relative', fraction, value)
    sizes = (2,) if kind == 'uniform' else (2, 4)
    if not isinstance(args, (list, tuple)) or len(args) not in sizes:
        what = 'two numbers [low, high]' if kind == 'uniform' else (
            'two numbers [mean, std] or four [mean, std, low, high]')
        raise SweepError(f'{where}.{kind} = {args!r} must be {what}')
    numbers = [_number(a, f'{where}.{kind}') for a in args]
    if kind == 'uniform':
        if not numbers[0] < numbers[1]:
            raise SweepError(f'{where}.uniform = {args!r} is out of range: needs low < high')
        return Draw('uniform', numbers[0], numbers[1])
    if not numbers[1] > 0.0:
        raise SweepError(f'{where}.normal = {args!r} is out of range: needs std > 0')
    if len(numbers) == 4:
        if not numbers[2] < numbers[3]:
            raise SweepError(f'{where}.normal = {args!r} is out of range: needs low < high')
        return Draw('normal', numbers[0], numbers[1], numbers[2], numbers[3])
    return Draw('normal', numbers[0], numbers[1])


def _check_value(base: Scenario, section: str, name: str, value: Any, where: str,
                 controllers: Sequence[str] = ()) -> None:
    """Refuse a value that, set alone on the base, makes no valid scenario (the loader's
    rules: the declaration's type and range, then the cores'); a plug-in parameter's value
    with each controller of the sweep (``controllers``), a controller's spec must load."""
    changes = [{(section, name): value}]
    if section == CONTROLLER_SECTION and name not in CONTROLLER_NAMES and controllers:
        changes = [{(CONTROLLER_SECTION, 'controller'): spec, (section, name): value}
                   for spec in controllers]
    for change in changes:
        try:
            with_values(base, change, where)
        except plugins.PluginError as error:
            raise SweepError(f'{where}: {error}') from None
        except ScenarioError as error:
            raise SweepError(str(error)) from None


def _check_draw(base: Scenario, key: str, draw: Draw,
                controllers: Sequence[str] = (plugins.PAPER,)) -> None:
    """Refuse a draw whose support leaves the parameter's declared range, or whose ends or
    middle make no valid scenario (rules no range states: ``> 0``, a multiple of the time
    step, ...)."""
    section, name = _key(key, 'random', controllers)
    where = f'random.{key}'
    declared = (_plugin_spec(controllers, name, key)
                if section == CONTROLLER_SECTION and name not in CONTROLLER_NAMES
                and key != CONTROLLER_KEY else declaration(section, name))
    if declared.type not in (params.DOUBLE, None):
        raise SweepError(f'{where}: a random draw gives floats, {key} is a {declared.type} '
                         'parameter (vary it on a grid)')
    low, high = draw.support()
    if declared.floating_point_range is not None:
        lowest, highest = sorted(declared.floating_point_range[:2])
        if low < lowest or high > highest:
            support = (f'mean ± {NORMAL_SIGMAS:g} std = [{low:g}, {high:g}]'
                       if draw.kind == 'normal' and draw.low is None
                       else f'[{low:g}, {high:g}]')
            hint = ('; a normal draw cut to the range is written {normal: [mean, std, low, '
                    'high]}' if draw.kind == 'normal' and draw.low is None else '')
            raise SweepError(f'{where} = {draw.describe()}: its support {support} is not in '
                             f'the range of {key}, [{lowest:g}, {highest:g}]{hint}')
    for value in (low, 0.5 * (low + high), high):
        _check_value(base, section, name, float(value),
                     f'{where} = {draw.describe()}: the value {value:g} of its support',
                     controllers)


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
    """Read and check a sweep file (see the module docstring); ``extra_overrides`` (``--set``)
    apply to the base.

    :raises SweepError: naming the key at fault and what is allowed (also for a ValueError of
        the scenario loader, whose message names the parameter).
    """
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as error:
        raise SweepError(f'{path}: {error.strerror}') from None
    try:
        raw = params.load_typed(text, str(path))
        return _parse_sweep(raw, str(path), path.parent, extra_overrides)
    except SweepError as error:
        raise SweepError(f'{path}: {error}') from None
    except (ValueError, TypeError) as error:
        message = str(error)
        raise SweepError(message if message.startswith(str(path)) else f'{path}: {message}'
                         ) from None


def _grid_controllers(grid: dict[Any, Any], base: Scenario) -> tuple[str, ...]:
    """The controllers a sweep runs: its grid over :data:`CONTROLLER_KEY` (each spec must
    load, and a spec may appear once), else the base's."""
    values = grid.get(CONTROLLER_KEY)
    if values is None:
        return (base.controller,)
    if not isinstance(values, list) or not values:
        raise SweepError(f'grid.{CONTROLLER_KEY} = {values!r} must be a non-empty list of '
                         'controller specs')
    for i, value in enumerate(values):
        where = f'grid.{CONTROLLER_KEY}[{i}]'
        if not isinstance(value, str):
            raise SweepError(f'{where} = {value!r} must be a controller spec (a short name, '
                             "'package.module:Class' or 'path/to/file.py:Class')")
        try:
            plugins.load_controller(value)
        except plugins.PluginError as error:
            raise SweepError(f'{where}: {error}') from None
    twice = sorted({v for v in values if values.count(v) > 1})
    if twice:
        raise SweepError(f'grid.{CONTROLLER_KEY}: {twice} appear more than once (every point '
                         'would be run twice)')
    return tuple(values)


def _positive_int(raw: dict[str, Any], name: str, default: Any) -> Any:
    value = raw.get(name, default)
    if value is not None and (isinstance(value, bool) or not isinstance(value, int)
                              or value < 1):
        raise SweepError(f'{name} = {value!r} is out of range: must be an integer >= 1')
    return value


def _parse_sweep(raw: Any, source: str, folder: Path, extra_overrides: Sequence[str]
                 ) -> SweepSpec:
    if not isinstance(raw, dict):
        raise SweepError('a sweep file must be a mapping with keys ' + ', '.join(SWEEP_KEYS))
    unknown = sorted(set(raw) - set(SWEEP_KEYS), key=str)
    if unknown:
        raise SweepError(f'unknown keys {unknown}: allowed are {list(SWEEP_KEYS)}')
    base = raw.get('base') or {}
    if not isinstance(base, dict) or set(base) - {'scenario', 'set'}:
        raise SweepError(f'base = {base!r} must be a mapping with scenario and/or set')
    overrides = base.get('set') or []
    if isinstance(overrides, str) or not all(isinstance(o, str) for o in overrides):
        raise SweepError(f'base.set = {overrides!r} must be a list of SECTION.NAME=VALUE')
    document = base_document(base.get('scenario'), [*overrides, *extra_overrides], folder)
    base_scenario = scenario_from_dict(copy.deepcopy(document), source)

    grid_raw = raw.get('grid') or {}
    if not isinstance(grid_raw, dict):
        raise SweepError(f'grid = {grid_raw!r} must map keys to lists of values')
    controllers = _grid_controllers(grid_raw, base_scenario)
    grid = []
    for key, values in grid_raw.items():
        section, name = _key(key, 'grid', controllers)
        if not isinstance(values, list) or not values:
            raise SweepError(f'grid.{key} = {values!r} must be a non-empty list of values')
        for i, value in enumerate(values):
            _check_value(base_scenario, section, name, value, f'grid.{key}[{i}]',
                         controllers)
        grid.append((key, tuple(values)))
    random_raw = raw.get('random') or {}
    if not isinstance(random_raw, dict):
        raise SweepError(f'random = {random_raw!r} must map keys to draws')
    random = []
    for key, spec in random_raw.items():
        _key(key, 'random', controllers)
        draw = _draw(key, spec, base_scenario, controllers)
        _check_draw(base_scenario, key, draw, controllers)
        random.append((key, draw))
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
    return SweepSpec(source=source, base_document=document, grid=tuple(grid),
                     random=tuple(random), samples=samples, seed=seed,
                     open_loop=flags['open_loop'], stability=flags['stability'],
                     converged=tuple(converged.items()),
                     batch_size=_positive_int(raw, 'batch_size', None),
                     max_runs=_positive_int(raw, 'max_runs', None), base=base_scenario)


# --- the points, one by one ------------------------------------------------------------------

def run_id(scenario: Scenario, open_loop: bool) -> str:
    """A run's id: the first 16 hex digits of the SHA-256 of its full scenario (every key, as
    the params-file document) and the loop kind."""
    text = json.dumps({'scenario': scenario.to_yaml_dict(), 'open_loop': open_loop},
                      sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


class _DrawStreams:
    """The draws of every random key for sample 0, 1, 2, ...: the values of
    ``[draw.sample(rng, samples) for key, draw in random]`` with one generator of ``seed``
    (key after key), without holding them: each key's stream starts from the generator state
    that key's block starts at, found once by drawing (and dropping) the blocks before it a
    chunk at a time, and gives its values a chunk at a time."""

    CHUNK = 8192

    def __init__(self, spec: SweepSpec) -> None:
        self.draws = [draw for _, draw in spec.random]
        rng = np.random.default_rng(spec.seed)
        self.starts = []
        for draw in self.draws:
            self.starts.append(copy.deepcopy(rng.bit_generator.state))
            left = spec.samples
            while left:
                size = min(left, self.CHUNK)
                draw.sample(rng, size)
                left -= size
        self.samples = spec.samples

    def __iter__(self) -> Iterator[tuple[float, ...]]:
        """(value of each key) for each sample, from the start."""
        rngs = []
        for state in self.starts:
            generator = np.random.Generator(np.random.PCG64())
            generator.bit_generator.state = copy.deepcopy(state)
            rngs.append(generator)
        left = self.samples
        while left:
            size = min(left, self.CHUNK)
            columns = [draw.sample(rng, size) for draw, rng in zip(self.draws, rngs,
                                                                   strict=True)]
            for values in zip(*columns, strict=True):
                yield tuple(float(v) for v in values)
            left -= size


def make_point(spec: SweepSpec, index: int, values: dict[str, Any]) -> Point:
    """The point with these swept values; an invalid scenario gives ``error`` and an id from
    the values themselves."""
    changes = {tuple(key.split('.', 1)): value for key, value in values.items()}
    try:
        scenario = with_values(spec.base, changes, 'sweep point')
    except (ValueError, TypeError) as error:
        text = json.dumps({'invalid': values, 'base': spec.base_document}, sort_keys=True,
                          default=str)
        return Point(index, values, None, hashlib.sha256(text.encode()).hexdigest()[:16],
                     f'invalid scenario: {str(error).removeprefix("sweep point: ")}')
    return Point(index, values, scenario, run_id(scenario, spec.open_loop))


def iter_points(spec: SweepSpec) -> Iterator[Point]:
    """Every run of the sweep, in order (grid points, last key fastest, × draws), made one at a
    time."""
    grid_keys = [k for k, _ in spec.grid]
    random_keys = [k for k, _ in spec.random]
    draws = _DrawStreams(spec)
    index = 0
    for combo in itertools.product(*(values for _, values in spec.grid)):
        fixed = dict(zip(grid_keys, combo, strict=True))
        for sample in (draws if random_keys else [()]):
            yield make_point(spec, index, {**fixed, **dict(zip(random_keys, sample,
                                                               strict=True))})
            index += 1


def points(spec: SweepSpec) -> list[Point]:
    """Every run of the sweep, in order (a list: for small sweeps and tests)."""
    return list(iter_points(spec))


# --- one run, one batch (what a worker executes) -----------------------------------------

#: Stability columns by :func:`timo_offline.stability.stability_key`, least recently used out.
_STABILITY_CACHE: OrderedDict[Any, dict[str, Any]] = OrderedDict()
STABILITY_CACHE_SIZE = 4096
_WARM = {'done': False, 'limited': False}


#: glibc's mallopt parameters (malloc.h).
_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory() -> bool:
    """Let glibc keep freed blocks for the next run: blocks up to 32 MiB come from the heap
    (M_MMAP_THRESHOLD) and the heap's free top goes back to the system only beyond 128 MiB
    (M_TRIM_THRESHOLD).  A 19 s run allocates ~14 MB of arrays in ~3 MB blocks plus the
    metrics' temporaries; Dask's nanny starts its workers with MALLOC_TRIM_THRESHOLD_=65536,
    which also pins the mmap threshold at 128 KiB, so each of those blocks was a fresh
    mapping: 5,200 minor page faults a run in a worker against 2,500 in a plain process, and
    ~1 with this setting (on the 2-vCPU VM: a worker's run took 78 ms of CPU against 50 ms).
    False where there is no glibc ``mallopt``."""
    import ctypes
    try:
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):     # pragma: no cover - not glibc
        return False
    return bool(mallopt(_M_MMAP_THRESHOLD, 32 << 20)) and bool(
        mallopt(_M_TRIM_THRESHOLD, 128 << 20))


def warm_worker(limit_threads: bool = True) -> float:
    """Load the compiled loop, metrics and stability search in this process once, keep
    freed memory for the next run (:func:`keep_freed_memory`) and, in a worker, limit BLAS to
    one thread for the linearised loop's eigenvalues (what Dask's nanny sets, also for a
    worker started without one: serial and distributed rows agree); return the seconds it
    took (0 after)."""
    if limit_threads and not _WARM['limited']:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1, user_api='blas')
        _WARM['limited'] = True
    if _WARM['done']:
        return 0.0
    keep_freed_memory()
    from timo_analysis import window_stats
    from timo_controller_node.core.gains import ControllerGains
    from timo_controller_node.core.stability import PAPER_PLANT, check_conditions
    from timo_offline.batch_loop import warm_up
    start = time.perf_counter()
    warm_up()
    window_stats.warm_up()
    check_conditions(PAPER_PLANT, ControllerGains())
    _WARM['done'] = True
    return time.perf_counter() - start


def condition_column(name: str, equation: str) -> str:
    """Column name of a stability condition's verdict, e.g. ``holds_44_k5_EI_2``."""
    text = ''.join(ch if ch.isalnum() else '_' for ch in f'{equation} {name}')
    return 'holds_' + '_'.join(part for part in text.split('_') if part)


def stability_columns(scenario: Scenario) -> dict[str, Any]:
    """The verdict of each condition (44)-(53) and λ1 > 0, whether all hold, the theorem's
    rate λ (None unless all hold) and the linearised decay rate, as ``timo stability``
    computes them; cached in this process by what they depend on
    (:func:`timo_offline.stability.stability_key`: plant and gains, not the initial estimates
    K̂..Îh, the disturbance or the run length)."""
    from timo_offline.stability import stability_key, stability_report

    key = stability_key(scenario)
    columns = _STABILITY_CACHE.get(key)
    if columns is None:
        report = stability_report(scenario)
        columns = {condition_column(c['name'], c['equation']): bool(c['holds'])
                   for c in report['conditions']}
        columns['conditions_all_hold'] = bool(report['all_hold'])
        columns['conditions_decay_rate'] = report['decay_rate']
        columns['conditions_worst_relative_margin'] = report['worst_relative_margin']
        decay = float(report['linearised_closed_loop']['decay_rate'])
        columns['linearised_decay_rate'] = decay
        columns['linearised_stable'] = bool(decay > 0)
        _STABILITY_CACHE[key] = columns
        if len(_STABILITY_CACHE) > STABILITY_CACHE_SIZE:
            _STABILITY_CACHE.popitem(last=False)
    else:
        _STABILITY_CACHE.move_to_end(key)
    return dict(columns)


def run_point(point: Point, open_loop: bool, stability: bool,
              converged: tuple[tuple[str, float], ...]) -> dict[str, Any]:
    """One row: the run through the compiled loop (the Python loop, ``closed_loop.
    run_scenario``, for a controller without a compiled form: column ``loop``), its metrics
    (from the loop's arrays, no copies), verdicts and where the wall time went.  The paper's
    stability conditions only for the paper's controller.  Never raises: every error becomes
    the row's ``status`` and ``reason`` (a plug-in's fault: ``failed`` with its line)."""
    from timo_analysis.report import METRIC_DOCS, metrics_from_arrays
    from timo_controller_node.plugins import ControllerFault, PluginError
    from timo_offline.batch_loop import controller_form, run_compiled
    from timo_offline.closed_loop import Diverged, run_scenario

    start = time.perf_counter()
    row: dict[str, Any] = {'index': point.index, 'run_id': point.run_id, **point.params,
                           'status': 'ok', 'reason': '', 'diverged': False,
                           'diverged_at': None, 'converged': False, 'loop': None}
    metrics: dict[str, Any] = {name: None for name in METRIC_DOCS}
    simulated = measured = start
    paper = True
    if point.scenario is None:
        row.update(status='invalid', reason=point.error)
    else:
        scenario = point.scenario
        try:
            paper = scenario.is_paper
            if paper or controller_form(scenario) is not None:
                row['loop'] = 'compiled'
                record = run_compiled(scenario, open_loop=open_loop, views=True)
            else:                       # ~40x slower a run: the row says which loop ran
                row['loop'] = 'python'
                record = run_scenario(scenario, open_loop=open_loop)
            simulated = time.perf_counter()
            metrics = metrics_from_arrays(record, theta_desired=scenario.gains.theta_desired)
            del record
            measured = time.perf_counter()
            row['converged'] = all(
                metrics[name] is not None and metrics[name] <= limit
                for name, limit in converged)
        except Diverged as diverged:
            simulated = measured = time.perf_counter()
            row.update(status='diverged', reason=diverged.reason, diverged=True,
                       diverged_at=diverged.time)
        except (ControllerFault, PluginError) as fault:   # its line names the controller
            simulated = measured = time.perf_counter()
            row.update(status='failed', reason=str(fault))
        except Exception as error:  # noqa: BLE001 - a failed run is a row, never a crash
            simulated = measured = time.perf_counter()
            row.update(status='failed', reason=f'{type(error).__name__}: {error}')
    row.update(metrics)
    checked = time.perf_counter()
    if stability and point.scenario is not None and paper:
        try:
            row.update(stability_columns(point.scenario))
        except Exception as error:  # noqa: BLE001
            row['stability_error'] = f'{type(error).__name__}: {error}'
        checked = time.perf_counter()
    row['simulation_s'] = simulated - start
    row['metrics_s'] = measured - simulated
    row['stability_s'] = checked - measured if stability and paper else 0.0
    row['wall_time_s'] = time.perf_counter() - start
    row['worker'] = f'{socket.gethostname()}:{os.getpid()}'
    return row


def run_batch(batch: Sequence[Point], open_loop: bool, stability: bool,
              converged: tuple[tuple[str, float], ...]) -> list[dict[str, Any]]:
    """Run a batch of points (one Dask task); the worker warms the compiled code first."""
    warm_worker()
    return [run_point(p, open_loop, stability, converged) for p in batch]


def _run_serial(batch: Sequence[Point], args: tuple) -> list[dict[str, Any]]:
    """A batch in this process (the caller holds the one-thread BLAS limit)."""
    warm_worker(limit_threads=False)
    return [run_point(p, *args) for p in batch]


def failed_rows(batch: Sequence[Point], reason: str) -> list[dict[str, Any]]:
    """Rows of a batch whose task itself failed (a worker died every time it ran it, the
    cluster went away)."""
    return [{'index': p.index, 'run_id': p.run_id, **p.params, 'status': 'failed',
             'reason': reason, 'diverged': False, 'diverged_at': None, 'converged': False}
            for p in batch]


# --- rows on disk (stream, resume) ----------------------------------------------------------

def iter_rows(out: Path) -> Iterator[tuple[int, int, dict[str, Any]]]:
    """(byte offset, length, row) of each row in ``out/rows.jsonl`` (a line cut short by a
    kill is skipped)."""
    path = out / ROWS_FILE
    if not path.exists():
        return
    with open(path, 'rb') as handle:
        offset = 0
        for line in handle:
            try:
                row = json.loads(line)
            except (json.JSONDecodeError, UnicodeDecodeError):
                row = None
            if isinstance(row, dict) and 'run_id' in row:
                yield offset, len(line), row
            offset += len(line)


def read_rows(out: Path) -> list[dict[str, Any]]:
    """Rows already in ``out/rows.jsonl``, in file order."""
    return [row for _, _, row in iter_rows(out)]


def done_run_ids(out: Path) -> set[str]:
    """Run ids with a final row (:data:`DONE_STATUSES`) in ``out/rows.jsonl``."""
    return {row['run_id'] for _, _, row in iter_rows(out) if row.get('status') in DONE_STATUSES}


class RowWriter:
    """Appends rows to ``out/rows.jsonl``, one JSON object a line, flushed per batch."""

    def __init__(self, out: Path) -> None:
        out.mkdir(parents=True, exist_ok=True)
        path = out / ROWS_FILE
        # a kill in the middle of a line leaves it unterminated: start on a fresh line
        if path.exists() and path.stat().st_size:
            with open(path, 'rb') as handle:
                handle.seek(-1, os.SEEK_END)
                last = handle.read(1)
            if last != b'\n':
                with open(path, 'a') as handle:
                    handle.write('\n')
        self.handle = open(path, 'a')  # noqa: SIM115 - closed by close()

    def write(self, rows: Iterable[dict[str, Any]]) -> None:
        self.handle.write(''.join(json.dumps(row, default=_json_default) + '\n'
                                  for row in rows))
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
    """``timo sweep [####----] 37/200 runs (3 diverged), 12.3 s, ~40 s left`` on stderr; the
    time left from the rate of the runs done in this invocation since the first came back
    (not counting the start of the cluster)."""

    def __init__(self, total: int, stream=None, quiet: bool = False) -> None:
        self.total = total
        self.done = 0
        self.fresh = 0
        self.counts = {'diverged': 0, 'failed': 0, 'invalid': 0}
        self.stream = sys.stderr if stream is None else stream
        self.quiet = quiet
        self.tty = hasattr(self.stream, 'isatty') and self.stream.isatty()
        self.start = time.perf_counter()
        self.first = None
        self.first_fresh = 0
        self.last_print = -math.inf
        self.shown_complete = False

    def skip(self, count: int) -> None:
        """``count`` runs already on disk."""
        self.done += count

    def update(self, rows: Sequence[dict[str, Any]]) -> None:
        now = time.perf_counter()
        if self.first is None:
            self.first = now
            self.first_fresh = len(rows)
        self.done += len(rows)
        self.fresh += len(rows)
        for row in rows:
            if row['status'] in self.counts:
                self.counts[row['status']] += 1
        self.show()

    def seconds_left(self, now: float) -> float:
        rate_runs = self.fresh - self.first_fresh
        if self.first is None or rate_runs <= 0 or now <= self.first:
            return math.nan
        return (self.total - self.done) * (now - self.first) / rate_runs

    def show(self, final: bool = False) -> None:
        if self.quiet or (final and self.shown_complete):
            return
        self.shown_complete = self.done == self.total
        now = time.perf_counter()
        if not (final or self.tty or now - self.last_print >= 5.0 or self.done == self.total):
            return
        if self.tty and not final and now - self.last_print < 0.2 and self.done < self.total:
            return
        self.last_print = now
        elapsed = now - self.start
        left = self.seconds_left(now)
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        bar = '#' * filled + '-' * (width - filled)
        extra = ', '.join(f'{n} {k}' for k, n in self.counts.items() if n) or 'none diverged'
        eta = f', ~{_duration(left)} left' if math.isfinite(left) and self.done < self.total \
            else ''
        text = (f'timo sweep [{bar}] {self.done}/{self.total} runs ({extra}), '
                f'{elapsed:.1f} s{eta}')
        if self.tty:
            self.stream.write('\r' + text + ('\n' if final else ''))
        else:
            self.stream.write(text + '\n')
        self.stream.flush()


def _duration(seconds: float) -> str:
    if seconds < 120:
        return f'{seconds:.0f} s'
    if seconds < 7200:
        return f'{seconds / 60:.0f} min'
    if seconds < 2 * 86400:
        return f'{seconds / 3600:.1f} h'
    return f'{seconds / 86400:.1f} days'


# --- the cost of a sweep ------------------------------------------------------------------

#: Seconds of the compiled loop per plant step and node (38000 steps of N = 20 in ~0.04 s on
#: the 2-vCPU machine of bench/README.md), of the stability search and of the rest of a row.
LOOP_S_PER_STEP_NODE = 0.04 / (38000 * 21)
STABILITY_S = 0.012
ROW_S = 0.004


#: The Python loop's time over the compiled loop's (1.54 s against 0.038 s, README).
PYTHON_LOOP_FACTOR = 40.0


def _python_share(spec: SweepSpec) -> float:
    """The fraction of the sweep's controllers that have no compiled form (they run through
    the Python loop)."""
    specs = dict(spec.grid).get(CONTROLLER_KEY) or (spec.base.controller,)
    slow = 0
    for name in specs:
        try:
            cls = plugins.load_controller(name)
        except plugins.PluginError:
            continue
        if not issubclass(cls, plugins.PaperController) and getattr(
                cls, 'compiled', None) is None:
            slow += 1
    return slow / len(specs)


def estimated_run_seconds(spec: SweepSpec) -> float:
    """A rough cost of one run, to size the batches and to refuse a sweep of more than a day:
    the loop by its steps and nodes (the Python loop's for a controller without a compiled
    form), the stability search, the metrics and bookkeeping."""
    scenario = spec.base
    loop = LOOP_S_PER_STEP_NODE * scenario.periods * scenario.steps_per_period * (
        scenario.plant.segments + 1)
    loop *= 1.0 + (PYTHON_LOOP_FACTOR - 1.0) * _python_share(spec)
    return loop + (STABILITY_S if spec.stability else 0.0) + ROW_S


def check_size(spec: SweepSpec, workers: int, yes: bool = False) -> float:
    """The estimated seconds of the sweep on ``workers`` workers.

    :raises SweepTooLarge: more runs than ``max_runs``, or (without ``max_runs`` or ``yes``)
        more than :data:`REFUSE_ABOVE_S` of work, naming the size and the estimate.
    """
    runs = spec.runs
    per_run = estimated_run_seconds(spec)
    seconds = runs * per_run / max(workers, 1)
    if spec.max_runs is not None and runs > spec.max_runs:
        raise SweepTooLarge(f'{spec.source}: the sweep has {runs:,} runs, more than its '
                            f'max_runs = {spec.max_runs:,}')
    if spec.max_runs is None and not yes and seconds > REFUSE_ABOVE_S:
        shape = ' × '.join(f'{len(v)} {k}' for k, v in spec.grid) or ''
        if spec.random:
            shape += (' × ' if shape else '') + f'{spec.samples:,} samples'
        raise SweepTooLarge(
            f'{spec.source}: the sweep has {runs:,} runs ({shape}), about '
            f'{_duration(seconds)} on {workers} worker(s) at ~{per_run:.2g} s a run: more '
            f'than a day. Run it with --yes, or set max_runs: {runs} in the sweep file, or '
            'make it smaller')
    return seconds


def batch_size_for(spec: SweepSpec, left: int, workers: int, batch_size: int | None) -> int:
    """Runs for the next batch: ~1 s of work (Dask costs 5-20 ms a task), and no more than
    a third of what is left per worker, so the last batches are small and the workers end
    together."""
    size = batch_size or spec.batch_size
    if size is not None:
        return size
    by_time = max(1, math.ceil(1.0 / estimated_run_seconds(spec)))
    by_balance = max(1, math.ceil(left / (3 * max(workers, 1))))
    return min(by_time, by_balance)


def default_workers() -> int:
    """One worker per core this process may run on."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # pragma: no cover - not Linux
        return os.cpu_count() or 1


# --- executing a sweep ----------------------------------------------------------------------

class RunIds:
    """The run ids of a sweep's points by index, 8 bytes each (a run id is 16 hex digits)."""

    def __init__(self) -> None:
        import array
        self.values = array.array('Q')

    def append(self, run_id: str) -> None:
        self.values.append(int(run_id, 16))

    def __len__(self) -> int:
        return len(self.values)

    def __iter__(self) -> Iterator[str]:
        return (f'{value:016x}' for value in self.values)


@dataclass
class SweepResult:
    """What :func:`run_sweep` did: what ran and how long; :attr:`rows` reads the rows back."""

    out: Path
    spec: SweepSpec
    run_ids: RunIds
    ran: int
    skipped: int
    seconds: float
    workers: int
    where: str
    interrupted: bool = False
    batches: int = 0
    warm_seconds: dict[str, float] = dataclasses.field(default_factory=dict)
    _rows: list[dict[str, Any]] | None = dataclasses.field(default=None, repr=False)

    @property
    def rows(self) -> list[dict[str, Any]]:
        """Every row of this sweep on disk, in sweep order (a resumed row keeps its values and
        takes this sweep's index).  Held in memory: for small sweeps and tests; the tables
        (:mod:`.sweep_report`) read ``rows.jsonl`` a chunk at a time."""
        if self._rows is None:
            by_id = latest_rows(self.out)
            self._rows = [{**by_id[rid][2], 'index': index}
                          for index, rid in enumerate(self.run_ids) if rid in by_id]
        return self._rows


def latest_rows(out: Path) -> dict[str, tuple[int, int, dict[str, Any]]]:
    """For each run id in ``out/rows.jsonl``: (offset, length, row) of its last final row, or
    of its last row if none is final."""
    chosen: dict[str, tuple[int, int, dict[str, Any]]] = {}
    for offset, length, row in iter_rows(out):
        previous = chosen.get(row['run_id'])
        if previous is None or row.get('status') in DONE_STATUSES or \
                previous[2].get('status') not in DONE_STATUSES:
            chosen[row['run_id']] = (offset, length, row)
    return chosen


def run_sweep(spec: SweepSpec, out: str | Path, *, scheduler: str | None = None,
              workers: int | None = None, serial: bool = False,
              batch_size: int | None = None, quiet: bool = False, yes: bool = False,
              on_rows: Callable[[list[dict[str, Any]]], None] | None = None) -> SweepResult:
    """Run every point of ``spec`` not yet in ``out/rows.jsonl``, writing rows as they finish.

    :param scheduler: address of a running Dask scheduler (``tcp://host:8786``); None starts a
        ``LocalCluster`` of ``workers`` processes (default: one per core), one thread each.
    :param serial: run in this process without Dask (same rows; the bench's baseline).
    :param yes: run a sweep estimated at more than a day (:func:`check_size`).
    :param on_rows: called with each finished batch's rows (after they are on disk).
    :raises SweepTooLarge: before anything runs.
    """
    out = Path(out)
    if serial or scheduler is None:
        check_size(spec, 1 if serial else (workers or default_workers()), yes)
    done = done_run_ids(out)
    progress = Progress(spec.runs, quiet=quiet)
    progress.show()
    writer = RowWriter(out)
    args = (spec.open_loop, spec.stability, spec.converged)
    start = time.perf_counter()
    where = 'serial' if serial else (
        scheduler or f'LocalCluster({workers or default_workers()})')
    result = SweepResult(out, spec, RunIds(), 0, 0, 0.0, 1 if serial else (workers or 0),
                         where)

    def todo() -> Iterator[Point]:
        for point in iter_points(spec):
            result.run_ids.append(point.run_id)
            if point.run_id in done:
                result.skipped += 1
                progress.skip(1)
            else:
                yield point

    pending = todo()

    def next_batch(n_workers: int) -> list[Point]:
        left = spec.runs - len(result.run_ids)
        return list(itertools.islice(pending, batch_size_for(spec, left, n_workers,
                                                             batch_size)))

    def take(rows: list[dict[str, Any]]) -> None:
        writer.write(rows)
        result.ran += len(rows)
        progress.update(rows)
        if on_rows is not None:
            on_rows(rows)

    try:
        if serial:
            from threadpoolctl import threadpool_limits
            with threadpool_limits(limits=1, user_api='blas'):
                while batch := next_batch(1):
                    result.batches += 1
                    take(_run_serial(batch, args))
        else:
            _run_on_dask(spec, args, scheduler, workers, yes, next_batch, take, result)
    except KeyboardInterrupt:
        result.interrupted = True
    finally:
        writer.close()
        progress.show(final=True)
    # the run ids of points the sweep did not reach (an interrupted sweep): for result.rows
    for point in pending:
        result.run_ids.append(point.run_id)
    result.seconds = time.perf_counter() - start
    return result


#: Dask settings of the LocalCluster ``timo sweep`` starts: its background work, idle, took
#: 9 % of a CPU in the scheduler's process and 5.5 % in each worker on the 2-vCPU VM (the
#: workers' stack sampler every 10 ms, the 20 ms event-loop tick, memory and system monitors),
#: ~20 % of a CPU the runs did not get; with these, 1.2 % and 0.5 %.  Work stealing is off: a
#: sweep keeps only a few batches in flight.  (A cluster given by ``--scheduler`` runs with
#: its own settings: the same keys as DASK_DISTRIBUTED__... environment variables.)
QUIET_DASK = {
    'distributed.worker.profile.enabled': False,
    'distributed.admin.tick.interval': '1s',
    'distributed.worker.memory.monitor-interval': '1s',
    'distributed.admin.system-monitor.interval': '2s',
    'distributed.scheduler.work-stealing': False,
}


def _run_on_dask(spec: SweepSpec, args: tuple, scheduler: str | None, workers: int | None,
                 yes: bool, next_batch: Callable[[int], list[Point]],
                 take: Callable[[list[dict[str, Any]]], None], result: SweepResult) -> None:
    """Keep a few batches in flight on a Dask cluster and hand their rows to ``take`` as they
    finish.  A worker that dies mid-batch has its batch run again elsewhere (Dask's
    ``allowed-failures``); the rows of a batch are written when it returns, so once."""
    import contextlib
    import logging

    import dask
    from distributed import Client, LocalCluster, as_completed

    cluster = None
    settings = contextlib.ExitStack()
    if scheduler is None:
        settings.enter_context(dask.config.set(QUIET_DASK))
        # no dashboard; the scheduler's HTTP routes (health, metrics) on a free port
        cluster = LocalCluster(n_workers=workers or default_workers(), threads_per_worker=1,
                               processes=True, dashboard_address=None,
                               scheduler_kwargs={'dashboard_address': '127.0.0.1:0'},
                               silence_logs=logging.CRITICAL)
        client = Client(cluster)
    else:
        client = Client(scheduler, timeout=30)
        client.wait_for_workers(1, timeout=120)
    futures: dict[Any, list[Point]] = {}
    try:
        n_workers = len(client.scheduler_info(n_workers=-1)['workers']) or workers or 1
        result.workers = n_workers
        if scheduler is not None:
            check_size(spec, n_workers, yes)
        try:
            result.warm_seconds = {str(k): float(v)
                                   for k, v in client.run(warm_worker).items()}
        except Exception as error:  # noqa: BLE001 - each batch warms again and reports
            print(f'timo sweep: warming the workers failed ({type(error).__name__}: {error}); '
                  'their batches will say why', file=sys.stderr)
        queue = as_completed()

        def submit() -> bool:
            batch = next_batch(n_workers)
            if not batch:
                return False
            future = client.submit(run_batch, batch, *args, pure=False)
            futures[future] = batch
            queue.add(future)
            result.batches += 1
            return True

        for _ in range(2 * n_workers + 1):
            if not submit():
                break
        for future in queue:
            batch = futures.pop(future)
            try:
                rows = future.result()
            except Exception as error:  # noqa: BLE001 - the batch's rows say what happened
                rows = failed_rows(batch, f'{type(error).__name__}: {error}')
            take(rows)
            submit()
    finally:
        for future in futures:
            future.cancel()
        client.close()
        if cluster is not None:
            cluster.close()
        settings.close()
