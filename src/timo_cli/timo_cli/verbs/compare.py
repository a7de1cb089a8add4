"""``timo compare``: controllers side by side on the same scenario, or over the same sweep."""
from __future__ import annotations

import argparse
import signal
import sys


def add_compare_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'compare', help='run several controllers on the same scenario or sweep and compare',
        description='Run each controller of --controllers on the same plant, disturbance, '
        'noise seed and events (only the controller changes), and write comparison.json, '
        'comparison.md (a metrics table, the best of each row in bold) and overlay figures '
        '(tip deflection, hub angle error, inputs, energy) to --out. With --sweep, the same '
        "sweep file (its grid and seeded draws) runs for every controller through timo "
        "sweep's engine on one Dask cluster; the comparison gives each controller's success "
        'rate, percentiles, worst case and a robustness figure per swept key, and each '
        "controller's rows and tables are in --out/<controller>/. Exit 0 when every run "
        'finished (a diverged run is a result: it is named on stderr), 1 when a run failed '
        '(a plug-in raised or gave a bad command), 2 for bad input.')
    parser.add_argument('--controllers', required=True, metavar='A,B,...',
                        help='controller specs separated by commas: short names (paper, zero, '
                        'pd, pd_boundary, lqg, or any of the timo.controllers entry points), '
                        'package.module:Class or path/to/file.py:Class')
    parser.add_argument('--scenario', metavar='FILE',
                        help='scenario YAML (params-file layout); default: the paper scenario')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override one value of the scenario (or of the sweep base; '
                        'repeatable)')
    parser.add_argument('--sweep', metavar='SPEC.yaml',
                        help='a sweep file (timo sweep): run it for every controller')
    parser.add_argument('--out', metavar='DIR', required=True, help='output folder')
    parser.add_argument('--scheduler', metavar='tcp://HOST:8786',
                        help='with --sweep: a running Dask scheduler (default: a LocalCluster)')
    parser.add_argument('--workers', type=int, metavar='N',
                        help='with --sweep: LocalCluster worker processes (default: one per '
                        'core)')
    parser.add_argument('--serial', action='store_true',
                        help='with --sweep: run in this process without Dask')
    parser.add_argument('--yes', action='store_true',
                        help='with --sweep: run a comparison estimated at more than a day')
    parser.add_argument('--no-plots', action='store_true', help='tables only')
    parser.add_argument('--quiet', action='store_true', help='no progress lines')
    parser.set_defaults(func=_run)


def _stop(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from timo_controller_node.plugins import PluginError
    from timo_offline.compare import CompareError, parse_controllers

    try:
        controllers = parse_controllers(args.controllers)
    except CompareError as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return 2
    if args.workers is not None and args.workers < 1:
        print(f'timo compare: --workers = {args.workers} is out of range: must be >= 1',
              file=sys.stderr)
        return 2
    if args.sweep is None and (args.scheduler or args.workers or args.serial or args.yes):
        print('timo compare: --scheduler, --workers, --serial and --yes go with --sweep',
              file=sys.stderr)
        return 2
    if args.sweep is not None and args.scenario is not None:
        print('timo compare: --scenario and --sweep: the sweep file names its base scenario '
              '(base.scenario); use --set for changes to it', file=sys.stderr)
        return 2
    if args.serial and (args.scheduler or args.workers):
        print('timo compare: --serial runs in this process: it takes no --scheduler or '
              '--workers', file=sys.stderr)
        return 2
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        print(f'timo compare: --out {out} exists and is not a folder', file=sys.stderr)
        return 2
    try:
        if args.sweep is not None:
            return _sweep(args, controllers, out)
        return _scenario(args, controllers, out)
    except PluginError as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return error.exit_code


def _scenario(args: argparse.Namespace, controllers: tuple[str, ...], out) -> int:
    from timo_offline.compare import compare_scenario
    from timo_offline.scenario import load_scenario

    try:
        base = load_scenario(args.scenario, tuple(args.overrides))
    except (OSError, ValueError, TypeError) as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return 2

    def progress(run) -> None:
        if not args.quiet:
            m = run.metrics
            what = (f'tip RMS late {m["tip_deflection_rms_late"]:.3e} m, |e| final '
                    f'{m["e_final_abs"]:.3e} rad' if run.status == 'ok' else run.reason)
            print(f'timo compare: {run.name}: {run.status} ({run.loop} loop, '
                  f'{run.seconds:.1f} s): {what}', file=sys.stderr)

    document = compare_scenario(base, controllers, out, source=args.scenario or
                                'the paper scenario', plots=not args.no_plots,
                                progress=progress)
    statuses = {name: c['status'] for name, c in document['controllers'].items()}
    print(f'timo compare: {len(controllers)} controllers in {out} (comparison.md, '
          'comparison.json)')
    return _verdict(document['controllers'], statuses)


def _verdict(controllers: dict, statuses: dict[str, str]) -> int:
    diverged = [n for n, s in statuses.items() if s == 'diverged']
    failed = [n for n, s in statuses.items() if s == 'failed']
    for name in diverged:
        print(f'timo compare: {name} diverged: {controllers[name]["reason"]}', file=sys.stderr)
    for name in failed:
        print(f'timo compare: {name} FAILED: {controllers[name]["reason"]}', file=sys.stderr)
    return 1 if failed else 0


def _sweep(args: argparse.Namespace, controllers: tuple[str, ...], out) -> int:
    from timo_offline.compare import CompareError, compare_sweep
    from timo_offline.sweep import SweepError, load_sweep

    try:
        spec = load_sweep(args.sweep, tuple(args.overrides))
    except SweepError as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return 2
    signal.signal(signal.SIGTERM, _stop)
    try:
        document = compare_sweep(spec, controllers, out, scheduler=args.scheduler,
                                 workers=args.workers, serial=args.serial, quiet=args.quiet,
                                 yes=args.yes, plots=not args.no_plots)
    except (SweepError, CompareError) as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f'timo compare: stopped; the rows done are in {out}/<controller>/rows.jsonl '
              '(run the same command again to resume)', file=sys.stderr)
        return 130
    except OSError as error:
        print(f'timo compare: {error}', file=sys.stderr)
        return 2
    summary = document['controllers']
    runs = document['sweep']['runs_per_controller']
    print(f'timo compare: {len(controllers)} controllers × {runs} runs in {out} (' + ', '.join(
              f'{n}: success {_rate(c["success_rate"])}, {c["diverged"]} diverged, '
              f'{c["failed"]} failed' for n, c in summary.items()) + ')')
    failed = [n for n, c in summary.items() if c['failed']]
    for name in failed:
        print(f'timo compare: {name}: {summary[name]["failed"]} runs FAILED (their reasons: '
              f'{out}/{summary[name]["folder"]}/rows.jsonl)', file=sys.stderr)
    return 1 if failed else 0


def _rate(value) -> str:
    return '—' if value is None else f'{100 * value:.0f} %'
