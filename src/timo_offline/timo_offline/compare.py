"""Controllers side by side on the same runs (``timo compare``; no ROS import).

**One scenario** (:func:`compare_scenario`): the scenario (default the paper's) is run once per
controller, and only the controller changes: the plant, its initial state, the disturbance,
the sensor noise and its seed, the actuator model and the events are the scenario's, so every
controller meets the same arm and the same draws.  A controller with a compiled form runs in
the compiled batch loop (:func:`timo_offline.batch_loop.run_compiled`), one without in the
Python loop (:func:`timo_offline.closed_loop.run_scenario`); both give the record of
``ARRAY_DOCS``.  The scenario's θd (``timo_controller.theta_desired``, a gain of the paper's
controller) is given to a plug-in that declares ``desired_angle`` and was not given one, so a
changed θd is every controller's target.

The metrics are :func:`timo_analysis.report.metrics_from_arrays`'s (e = θ − θd from the
plant's θ for every controller, so a plug-in's own e does not enter), written to
``comparison.json``::

    {"controllers": {name: {metric: value, ..., "status": ..., "reason": ...}},
     "scenario": <the base scenario, params-file layout>, "versions": {...}}

and ``comparison.md``, a table of :data:`TABLE_METRICS` (rows) by controller (columns) with
the best value of each row in bold (all of them: lower is better; a run that diverged or
failed has no value and is never the best).  Overlay figures: tip deflection, hub angle error,
the three inputs, energy (the style of ``timo report``).  Status: ``ok``, ``diverged`` (the
loop's divergence check, the rows up to it are plotted) or ``failed`` (the plug-in raised,
returned the wrong shape or a command that is not finite: the rows before it are plotted).

**A sweep** (:func:`compare_sweep`): the same sweep file is run once per controller through
the sweep engine (:func:`timo_offline.sweep.run_sweep`) on one Dask cluster: the base gets
``timo_controller.controller=<name>``, and the points (grid and seeded draws) do not depend on
the base, so every controller runs the same draws.  Each controller's rows, tables and plots
are the sweep engine's, in ``DIR/<slug>/``; the comparison gives per controller the success
rate (rows ``ok`` and converged, over all rows), percentiles of :data:`TABLE_METRICS` over the
``ok`` rows, the worst case (a diverged or failed row first, else the largest
:data:`ROBUSTNESS_METRIC`) and a robustness figure per swept key (that metric against the key,
a colour per controller, diverged runs marked at the top).  The paper's stability conditions
(44)-(53) are checked for the paper's controller only (they are about its gains).
"""
from __future__ import annotations

import dataclasses
import json
import math
import re
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_offline.scenario import Scenario

#: The rows of ``comparison.md`` (every metric is in ``comparison.json``); lower is better.
TABLE_METRICS: tuple[str, ...] = (
    'tip_deflection_rms_late', 'tip_deflection_max_abs_late', 'deflection_profile_max_abs_late',
    'tip_rotation_rms_late', 'e_final_abs', 'e_rms_late', 'settling_time_0p01rad',
    'u_rms_late', 'gamma1_rms_late', 'gamma2_rms_late', 'u_peak_abs', 'gamma1_peak_abs',
    'gamma2_peak_abs', 'energy_final', 'beam_energy_rms_late',
)
#: The metric of the robustness figures and of a sweep's worst case.
ROBUSTNESS_METRIC = 'tip_deflection_rms_late'
PERCENTILES = (5, 50, 95)
#: The plug-in parameter that receives the scenario's θd (the baselines' name for it).
DESIRED_ANGLE = 'desired_angle'


class CompareError(ValueError):
    """A comparison that cannot be made (one line naming the argument and what is allowed)."""


def parse_controllers(text: str) -> tuple[str, ...]:
    """The controller specs of ``--controllers a,b,c`` (at least one, each once)."""
    names = tuple(part.strip() for part in str(text).split(','))
    if not names or any(not n for n in names):
        raise CompareError(f'--controllers {text!r}: must be specs separated by commas, e.g. '
                           'paper,pd_boundary,lqg (none empty)')
    repeated = sorted({n for n in names if names.count(n) > 1})
    if repeated:
        raise CompareError(f'--controllers {text!r}: {repeated} named more than once')
    return names


def slug(name: str) -> str:
    """A file-name form of a controller spec (``my_pkg.mod:Cls`` -> ``my_pkg.mod_Cls``)."""
    return re.sub(r'[^A-Za-z0-9_.-]+', '_', name).strip('_') or 'controller'


def scenario_for(base: Scenario, spec: str) -> Scenario:
    """``base`` with its controller replaced by ``spec`` (validated: a spec that does not
    load raises ``PluginError``, exit 2).  The base's plug-in parameters go with it only when
    it names the same controller; θd goes to a plug-in's ``desired_angle`` (module doc)."""
    from timo_controller_node import plugins

    given = dict(base.controller_parameters) if spec == base.controller else {}
    cls = plugins.load_controller(spec)
    if not issubclass(cls, plugins.PaperController):
        specs = plugins.parameter_specs(cls, spec)
        angle = specs.get(DESIRED_ANGLE)
        if angle is not None and DESIRED_ANGLE not in given and (
                base.gains.theta_desired != angle.default):
            given[DESIRED_ANGLE] = base.gains.theta_desired
    return dataclasses.replace(base, controller=spec,
                               controller_parameters=tuple(sorted(given.items())))


@dataclasses.dataclass
class ControllerRun:
    """One controller's run of a comparison: its record (rows up to a divergence or a
    fault), status, reason, metrics and the loop it ran in."""

    name: str
    scenario: Scenario
    status: str
    reason: str
    record: dict[str, NDArray] | None
    metrics: dict[str, Any]
    loop: str
    seconds: float


def run_controller(scenario: Scenario, name: str | None = None) -> ControllerRun:
    """Run ``scenario`` with its controller (compiled loop when it has a compiled form, else
    the Python loop); never raises for what the run does (divergence, a plug-in's fault)."""
    from timo_analysis.report import METRIC_DOCS, metrics_from_arrays
    from timo_controller_node.plugins import ControllerFault
    from timo_offline.batch_loop import controller_form, run_compiled
    from timo_offline.closed_loop import ControllerFailed, Diverged, run_scenario

    name = name or scenario.controller
    start = time.perf_counter()
    loop = 'compiled' if controller_form(scenario) is not None else 'python'
    status, reason, record = 'ok', '', None
    try:
        record = run_compiled(scenario) if loop == 'compiled' else run_scenario(scenario)
    except Diverged as diverged:
        status, reason, record = 'diverged', diverged.reason, diverged.record
    except ControllerFailed as failed:
        status, reason, record = 'failed', str(failed), failed.record
    except ControllerFault as fault:
        status, reason = 'failed', str(fault)
    seconds = time.perf_counter() - start
    metrics: dict[str, Any] = {key: None for key in METRIC_DOCS}
    if status == 'ok':
        metrics = metrics_from_arrays(record, theta_desired=scenario.gains.theta_desired)
    return ControllerRun(name, scenario, status, reason, record, metrics, loop, seconds)


def versions() -> dict[str, Any]:
    """What produced a comparison: Python, the numerical libraries, our packages, the git
    commit of the checkout the packages are in (when there is one)."""
    import importlib.metadata
    import platform
    import subprocess

    out: dict[str, Any] = {'python': platform.python_version()}
    for name in ('numpy', 'numba', 'scipy', 'dask', 'distributed', 'timo_offline',
                 'timo_controller_node', 'timo_sim_node', 'timo_analysis'):
        try:
            out[name] = importlib.metadata.version(name)
        except importlib.metadata.PackageNotFoundError:
            out[name] = None
    try:
        out['git_commit'] = subprocess.run(
            ['git', 'rev-parse', 'HEAD'], cwd=Path(__file__).resolve().parent,
            capture_output=True, text=True, timeout=10, check=True).stdout.strip() or None
    except (OSError, subprocess.SubprocessError):
        out['git_commit'] = None
    return out


def _controller_versions(names: Sequence[str]) -> dict[str, str]:
    from timo_controller_node import plugins

    out = {}
    for name in names:
        cls = plugins.load_controller(name)
        out[name] = f'{cls.__module__}:{cls.__qualname__}'
    return out


def _json_value(value: Any) -> Any:
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return _json_value(value.item())
    return value


def best_of_row(values: Sequence[Any]) -> set[int]:
    """Indices of the smallest finite numeric values of a row (ties: all of them)."""
    numbers = [(i, float(v)) for i, v in enumerate(values)
               if isinstance(v, (int, float)) and not isinstance(v, bool)
               and math.isfinite(float(v))]
    if not numbers:
        return set()
    low = min(v for _, v in numbers)
    return {i for i, v in numbers if v == low}


def _format(value: Any) -> str:
    if value is None:
        return '—'
    if isinstance(value, bool):
        return 'yes' if value else 'no'
    if isinstance(value, float):
        return f'{value:.4g}'
    return str(value)


def _table(names: Sequence[str], rows: Sequence[tuple[str, str, Sequence[Any]]]) -> list[str]:
    """Markdown table: a metric per row (label, unit, values), the best in bold."""
    lines = ['| metric | unit | ' + ' | '.join(f'`{n}`' for n in names) + ' |',
             '| --- | --- | ' + ' | '.join('---:' for _ in names) + ' |']
    for label, unit, values in rows:
        best = best_of_row(values)
        cells = [f'**{_format(v)}**' if i in best else _format(v)
                 for i, v in enumerate(values)]
        lines.append(f'| {label} | {unit} | ' + ' | '.join(cells) + ' |')
    return lines


def comparison_markdown(document: Mapping[str, Any], figures: Sequence[Path] = ()) -> str:
    """``comparison.md`` of a one-scenario comparison (:func:`compare_scenario`)."""
    from timo_analysis.report import METRIC_DOCS

    controllers = document['controllers']
    names = list(controllers)
    lines = ['# Controller comparison', '',
             f'Scenario: {document["scenario_source"]} ({document["scenario_changes"]}); '
             'every controller on the same plant, initial state, disturbance and noise seed. '
             'Bold: the best (lowest) value of each row. Metric definitions: '
             '`timo_analysis.report` (late window: [10 s, t_end] for a run of 19 s or more).',
             '']
    rows = [('status', '', [controllers[n]['status'] for n in names]),
            ('loop', '', [controllers[n]['loop'] for n in names])]
    lines += _table(names, rows)[:2] + [
        f'| {label} | | ' + ' | '.join(_format(v) for v in values) + ' |'
        for label, _, values in rows]
    lines += [f'| {name} | {METRIC_DOCS[name][0]} | ' + ' | '.join(
        f'**{_format(v)}**' if i in best_of_row(values) else _format(v)
        for i, v in enumerate(values)) + ' |'
        for name in TABLE_METRICS
        for values in [[controllers[n].get(name) for n in names]]]
    lines.append('')
    problems = [(n, c) for n, c in controllers.items() if c['status'] != 'ok']
    if problems:
        lines += ['## Runs that did not finish', '']
        lines += [f'- `{n}`: **{c["status"]}**: {c["reason"]}' for n, c in problems]
        lines.append('')
    if figures:
        lines += ['## Figures', '']
        lines += [f'![{p.stem}]({p.name})' for p in figures]
        lines.append('')
    return '\n'.join(lines)


def overlay_figures(runs: Sequence[ControllerRun], out: Path, theta_desired: float
                    ) -> list[Path]:
    """Tip deflection, hub angle error e = θ − θd, the three inputs, energy: one line per
    controller (the rows each run has), in ``timo report``'s style."""
    from timo_analysis import report

    drawn = [r for r in runs if r.record is not None and len(r.record['t'])]
    if not drawn:
        return []

    def label(r: ControllerRun) -> str:
        return r.name if r.status == 'ok' else f'{r.name} ({r.status})'

    events = report.event_marks([report.ReportRun(label(r), r.record, False) for r in drawn])
    written = [
        report._lines(out / 'tip_deflection.png', 'Tip deflection ω(l, t)', 'ω(l) (m)',
                      [(r.record['t'], r.record['w_tip'], label(r)) for r in drawn],
                      events=events),
        report._lines(out / 'hub_angle_error.png', 'Hub angle error e = θ − θd',
                      'e (rad)', [(r.record['t'], r.record['theta'] - theta_desired, label(r))
                                  for r in drawn], (0.0, 'e = 0'), events=events),
    ]
    plt = report._pyplot()
    fig, axes = plt.subplots(3, 1, figsize=(8, 7.5), sharex=True)
    for ax, (key, unit) in zip(axes, (('u', 'u (N)'), ('gamma1', 'γ1 (N m)'),
                                      ('gamma2', 'γ2 (N m)')), strict=True):
        for index, r in enumerate(drawn):
            ax.plot(r.record['t'], r.record[key], color=f'C{index % 10}', linewidth=0.8,
                    label=label(r))
        ax.set_ylabel(unit)
    written.append(report._save_stacked(plt, fig, axes, 'Inputs u, γ1, γ2 (commanded)',
                                        events, out / 'inputs.png'))
    series = [(r.record['t'], np.asarray(r.record['energy']), label(r)) for r in drawn]
    positive = all(np.all(y[np.isfinite(y)] > 0) for _, y, _ in series)
    written.append(report._lines(out / 'energy.png', 'Energy E(t) (SPEC.md)', 'E (J)', series,
                                 logy=positive, events=events))
    return written


def compare_scenario(base: Scenario, controllers: Sequence[str], out: str | Path,
                     source: str = 'the paper scenario', plots: bool = True,
                     progress=None) -> dict[str, Any]:
    """Run ``base`` once per controller and write ``comparison.json``, ``comparison.md`` and
    the overlay figures into ``out`` (module docstring).  Returns the JSON document.

    :param progress: called as ``progress(run)`` after each controller's run.
    :raises PluginError: a spec does not load (before anything runs).
    """
    from timo_offline.closed_loop import scenario_changes

    out = Path(out)
    scenarios = {name: scenario_for(base, name) for name in controllers}   # all load first
    runs = []
    for name, scenario in scenarios.items():
        run = run_controller(scenario, name)
        runs.append(run)
        if progress is not None:
            progress(run)
    document: dict[str, Any] = {
        'controllers': {r.name: {**{k: _json_value(v) for k, v in r.metrics.items()},
                                 'status': r.status, 'reason': r.reason, 'loop': r.loop,
                                 'run_s': r.seconds,
                                 'controller_parameters': dict(r.scenario.controller_parameters)}
                        for r in runs},
        'scenario': base.to_yaml_dict(),
        'scenario_source': source,
        'scenario_changes': scenario_changes(dataclasses.replace(
            base, controller='paper', controller_parameters=())),
        'versions': {**versions(), 'controllers': _controller_versions(controllers)},
    }
    out.mkdir(parents=True, exist_ok=True)
    figures = overlay_figures(runs, out, base.gains.theta_desired) if plots else []
    (out / 'comparison.json').write_text(json.dumps(document, indent=1, allow_nan=False) + '\n')
    (out / 'comparison.md').write_text(comparison_markdown(document, figures))
    document['_runs'] = runs
    return document


# --- sweeps ---------------------------------------------------------------------------------

def controller_sweep(spec, name: str):
    """The sweep ``spec`` with its base's controller replaced by ``name`` (the same points and
    draws; the paper's stability conditions only for the paper's controller)."""
    from timo_controller_node import plugins

    base = scenario_for(spec.base, name)
    document = base.to_yaml_dict()
    paper = issubclass(plugins.load_controller(name), plugins.PaperController)
    return dataclasses.replace(spec, base_document=document, base=base,
                               stability=spec.stability and paper)


def sweep_summary(rows: Sequence[Mapping[str, Any]], keys: Sequence[str]) -> dict[str, Any]:
    """Success rate, counts, percentiles of :data:`TABLE_METRICS` over the ``ok`` rows and
    the worst case of one controller's sweep rows."""
    total = len(rows)
    counts = {s: sum(1 for r in rows if r.get('status') == s)
              for s in ('ok', 'diverged', 'invalid', 'failed')}
    converged = sum(1 for r in rows if r.get('status') == 'ok' and r.get('converged'))
    out: dict[str, Any] = {'runs': total, **counts, 'converged': converged,
                           'success_rate': converged / total if total else None}
    ok = [r for r in rows if r.get('status') == 'ok']
    for metric in TABLE_METRICS:
        values = np.array([r[metric] for r in ok if isinstance(r.get(metric), (int, float))
                           and r.get(metric) is not None], dtype=float)
        values = values[np.isfinite(values)]
        for q in PERCENTILES:
            out[f'{metric}_p{q}'] = float(np.percentile(values, q)) if values.size else None
        out[f'{metric}_max'] = float(values.max()) if values.size else None
    bad = [r for r in rows if r.get('status') in ('diverged', 'failed')]
    if bad:
        worst = bad[0]
    else:
        scored = [r for r in ok if isinstance(r.get(ROBUSTNESS_METRIC), (int, float))]
        worst = max(scored, key=lambda r: r[ROBUSTNESS_METRIC]) if scored else None
    out['worst'] = None if worst is None else {
        'index': worst.get('index'), 'status': worst.get('status'),
        'reason': worst.get('reason'), ROBUSTNESS_METRIC: worst.get(ROBUSTNESS_METRIC),
        'e_final_abs': worst.get('e_final_abs'),
        **{k: worst.get(k) for k in keys}}
    return out


def robustness_figures(results: Mapping[str, Sequence[Mapping[str, Any]]],
                       keys: Sequence[str], out: Path) -> list[Path]:
    """Per swept key: :data:`ROBUSTNESS_METRIC` against the key, a colour per controller; a
    diverged or failed run as an ``x`` at the top of the axes."""
    from timo_analysis.report import METRIC_DOCS, _pyplot

    plt = _pyplot()
    written = []
    for key in keys:
        fig, ax = plt.subplots(figsize=(8, 4.5))
        numeric = True
        for index, (name, rows) in enumerate(results.items()):
            color = f'C{index % 10}'
            xs = [r.get(key) for r in rows]
            if not all(isinstance(x, (int, float)) and not isinstance(x, bool) for x in xs):
                numeric = False
                break
            ok = [(r[key], r[ROBUSTNESS_METRIC]) for r in rows if r.get('status') == 'ok'
                  and isinstance(r.get(ROBUSTNESS_METRIC), (int, float))]
            if ok:
                x, y = np.array(ok, dtype=float).T
                order = np.argsort(x, kind='stable')
                ax.plot(x[order], y[order], 'o', color=color, markersize=3.5, alpha=0.8,
                        label=name)
            bad = [r[key] for r in rows if r.get('status') in ('diverged', 'failed')]
            if bad:
                ax.plot(bad, [1.0] * len(bad), 'x', color=color, markersize=7,
                        transform=ax.get_xaxis_transform(), clip_on=False,
                        label=f'{name}: diverged/failed')
        if not numeric:
            plt.close(fig)
            continue
        if ax.get_lines() and all(np.all(line.get_ydata() > 0) for line in ax.get_lines()
                                  if line.get_marker() == 'o'):
            ax.set_yscale('log')
        ax.set_xlabel(key)
        ax.set_ylabel(f'{ROBUSTNESS_METRIC} ({METRIC_DOCS[ROBUSTNESS_METRIC][0]})')
        ax.set_title(f'Robustness: {ROBUSTNESS_METRIC} against {key}')
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f'robustness_{slug(key)}.png'
        fig.savefig(path, dpi=110)
        plt.close(fig)
        written.append(path)
    return written


def sweep_markdown(document: Mapping[str, Any], figures: Sequence[Path] = ()) -> str:
    """``comparison.md`` of a sweep comparison."""
    from timo_analysis.report import METRIC_DOCS

    controllers = document['controllers']
    names = list(controllers)
    sweep = document['sweep']
    lines = ['# Controller comparison over a sweep', '',
             f'Sweep: {sweep["source"]}: {sweep["runs_per_controller"]} runs per controller '
             f'({sweep["kind"]}, seed {sweep["seed"]}; keys: '
             f'{", ".join(sweep["keys"]) or "none"}), the same points for every controller. '
             'Success: status ok and converged ('
             + ', '.join(f'{k} ≤ {v:g}' for k, v in sweep['converged'].items())
             + '). Percentiles over the ok runs; bold: the best of each row. Each '
             "controller's rows, tables and plots: its folder.", '']
    rows: list[tuple[str, str, list[Any]]] = [
        (label, '', [controllers[n][key] for n in names])
        for label, key in (('runs', 'runs'), ('ok', 'ok'), ('diverged', 'diverged'),
                           ('failed', 'failed'), ('invalid', 'invalid'))]
    rows.insert(0, ('success rate', '', [controllers[n]['success_rate'] for n in names]))
    head = _table(names, [])
    lines += head
    # success rate: higher is better
    values = rows[0][2]
    best = {i for i, v in enumerate(values) if v is not None and v == max(
        (x for x in values if x is not None), default=None)}
    lines.append('| success rate | | ' + ' | '.join(
        f'**{_format(v)}**' if i in best else _format(v) for i, v in enumerate(values)) + ' |')
    lines += [f'| {label} | | ' + ' | '.join(_format(v) for v in vals) + ' |'
              for label, _, vals in rows[1:]]
    for metric in TABLE_METRICS:
        for suffix in [f'p{q}' for q in PERCENTILES] + ['max']:
            vals = [controllers[n].get(f'{metric}_{suffix}') for n in names]
            best = best_of_row(vals)
            lines.append(f'| {metric} {suffix} | {METRIC_DOCS[metric][0]} | ' + ' | '.join(
                f'**{_format(v)}**' if i in best else _format(v)
                for i, v in enumerate(vals)) + ' |')
    lines += ['', '## Worst case per controller', '']
    for name in names:
        worst = controllers[name]['worst']
        if worst is None:
            lines.append(f'- `{name}`: no run')
            continue
        values = ', '.join(f'{k} = {_format(worst.get(k))}' for k in sweep['keys'])
        what = (f'**{worst["status"]}**: {worst["reason"]}' if worst['status'] != 'ok' else
                f'{ROBUSTNESS_METRIC} = {_format(worst[ROBUSTNESS_METRIC])}, '
                f'e_final_abs = {_format(worst["e_final_abs"])}')
        lines.append(f'- `{name}`: run {worst["index"]} ({values or "the base"}): {what}; '
                     f'its folder: `{controllers[name]["folder"]}`')
    lines.append('')
    if figures:
        lines += ['## Robustness', '']
        lines += [f'![{p.stem}]({p.name})' for p in figures]
        lines.append('')
    return '\n'.join(lines)


def compare_sweep(spec, controllers: Sequence[str], out: str | Path, *,
                  scheduler: str | None = None, workers: int | None = None,
                  serial: bool = False, quiet: bool = False, yes: bool = False,
                  plots: bool = True) -> dict[str, Any]:
    """Run the sweep ``spec`` (:func:`timo_offline.sweep.load_sweep`) once per controller on
    one Dask cluster (a LocalCluster started here unless ``scheduler``; ``serial``: in this
    process) and write the comparison into ``out`` (module docstring).  Returns the JSON
    document (and the sweep results under ``_results``).

    :raises PluginError: a spec does not load (before anything runs).
    :raises SweepError: a sweep too large (before anything runs).
    """
    import contextlib
    import logging

    from timo_offline import sweep as engine
    from timo_offline.sweep_report import write_outputs

    out = Path(out)
    specs = {name: controller_sweep(spec, name) for name in controllers}    # all load first
    engine.check_size(dataclasses.replace(spec, samples=spec.samples * len(controllers)),
                      1 if serial else (workers or engine.default_workers()), yes)
    results = {}
    started = time.perf_counter()
    with contextlib.ExitStack() as stack:
        address = scheduler
        if not serial and scheduler is None:
            import dask
            from distributed import LocalCluster

            stack.enter_context(dask.config.set(engine.QUIET_DASK))
            cluster = stack.enter_context(LocalCluster(
                n_workers=workers or engine.default_workers(), threads_per_worker=1,
                processes=True, dashboard_address=None,
                scheduler_kwargs={'dashboard_address': '127.0.0.1:0'},
                silence_logs=logging.CRITICAL))
            address = cluster.scheduler_address
        for name, controller_spec in specs.items():
            if not quiet:
                print(f'timo compare: sweep of {name} ({controller_spec.runs} runs)',
                      file=sys.stderr)
            folder = out / slug(name)
            results[name] = engine.run_sweep(controller_spec, folder, scheduler=address,
                                             serial=serial, quiet=quiet, yes=True)
            if results[name].interrupted:
                raise KeyboardInterrupt
    seconds = time.perf_counter() - started
    where = 'serial' if serial else (
        scheduler or f'LocalCluster({workers or engine.default_workers()})')
    rows = {name: result.rows for name, result in results.items()}
    keys = list(spec.keys)
    document: dict[str, Any] = {
        'controllers': {name: {**sweep_summary(rows[name], keys), 'folder': slug(name),
                               'seconds': results[name].seconds}
                        for name in controllers},
        'sweep': {'source': spec.source, 'kind': spec.kind, 'keys': keys, 'seed': spec.seed,
                  'samples': spec.samples, 'runs_per_controller': spec.runs,
                  'converged': dict(spec.converged), 'seconds': seconds,
                  'where': where,
                  'runs_per_s': sum(len(r) for r in rows.values()) / seconds if seconds else None},
        'scenario': spec.base.to_yaml_dict(),
        'versions': {**versions(), 'controllers': _controller_versions(controllers)},
    }
    out.mkdir(parents=True, exist_ok=True)
    for name in controllers:
        write_outputs(specs[name], results[name], out / slug(name), plots=plots)
    figures = robustness_figures(rows, keys, out) if plots else []
    (out / 'comparison.json').write_text(json.dumps(document, indent=1, allow_nan=False,
                                                    default=_json_value) + '\n')
    (out / 'comparison.md').write_text(sweep_markdown(document, figures))
    document['_results'] = results
    return document
