"""``timo sweep``: a grid and/or Monte Carlo sweep of scenarios on Dask, with tables and plots."""
from __future__ import annotations

import argparse
import signal
import sys


def add_sweep_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'sweep', help='run a grid or Monte Carlo sweep of scenarios (compiled loop, Dask)',
        description='Check a sweep file (base scenario + grid and/or random draws; format: '
        'timo_offline.sweep) with the scenario rules, then run every point through the '
        'compiled loop, on a Dask LocalCluster of one worker process per core or on the '
        'cluster at --scheduler, streaming rows to --out/rows.jsonl, and write '
        'results.parquet, results.csv, summary.md and plots to --out. Rows already in '
        '--out/rows.jsonl are skipped, so a stopped sweep resumes; a diverged or failed run '
        'is a row with its reason. A sweep estimated at more than a day is refused unless '
        '--yes (or a max_runs key in the file).')
    parser.add_argument('spec', metavar='SPEC.yaml', help='the sweep file')
    parser.add_argument('--out', metavar='DIR', required=True, help='output folder')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override one value of the base scenario (repeatable)')
    parser.add_argument('--scheduler', metavar='tcp://HOST:8786',
                        help='address of a running Dask scheduler (default: start a '
                        'LocalCluster on this machine)')
    parser.add_argument('--workers', type=int, metavar='N',
                        help='LocalCluster worker processes (default: one per core)')
    parser.add_argument('--serial', action='store_true',
                        help='run in this process without Dask (a baseline; the same rows)')
    parser.add_argument('--batch-size', type=int, metavar='N',
                        help='runs per Dask task (default: about 1 s of work, at least four '
                        'tasks per worker)')
    parser.add_argument('--yes', action='store_true',
                        help='run a sweep estimated at more than a day of work')
    parser.add_argument('--no-plots', action='store_true', help='tables and summary only')
    parser.add_argument('--quiet', action='store_true', help='no progress bar')
    parser.set_defaults(func=_run)


def _stop(signum: int, frame: object) -> None:
    raise KeyboardInterrupt


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from timo_offline.sweep import SweepError, load_sweep, run_sweep
    from timo_offline.sweep_report import write_outputs

    for name in ('workers', 'batch_size'):
        value = getattr(args, name)
        if value is not None and value < 1:
            print(f'timo sweep: --{name.replace("_", "-")} = {value} is out of range: must be '
                  '>= 1', file=sys.stderr)
            return 2
    if args.serial and (args.scheduler or args.workers):
        print('timo sweep: --serial runs in this process: it takes no --scheduler or '
              '--workers', file=sys.stderr)
        return 2
    try:
        spec = load_sweep(args.spec, tuple(args.overrides))
    except SweepError as error:
        print(f'timo sweep: {error}', file=sys.stderr)
        return 2
    out = Path(args.out)
    # SIGTERM (a batch system's stop, kill) stops like Ctrl-C: rows done stay, workers end.
    signal.signal(signal.SIGTERM, _stop)
    try:
        result = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers,
                           serial=args.serial, batch_size=args.batch_size, quiet=args.quiet,
                           yes=args.yes)
    except SweepError as error:
        print(f'timo sweep: {error}', file=sys.stderr)
        return 2
    except KeyboardInterrupt:       # a second Ctrl-C while the sweep wound down
        print(f'timo sweep: stopped; the rows done are in {out}/rows.jsonl (run the same '
              'command again to resume)', file=sys.stderr)
        return 130
    except OSError as error:
        # e.g. a scheduler address nobody listens on
        print(f'timo sweep: Dask scheduler {args.scheduler}: {error}'
              if args.scheduler else f'timo sweep: {error}', file=sys.stderr)
        return 2
    try:
        written = write_outputs(spec, result, out, plots=not args.no_plots)
    except KeyboardInterrupt:
        print(f'timo sweep: stopped while writing the tables; the rows are in {out}/rows.jsonl '
              '(run the same command again to resume and write them)', file=sys.stderr)
        return 130
    columns = written['columns']
    counts = {s: int((columns.status == s).sum())
              for s in ('ok', 'diverged', 'invalid', 'failed')}
    what = 'runs done so far' if result.interrupted else 'runs'
    print(f'timo sweep: {len(columns)} {what} in {out} '
          f'({", ".join(f"{n} {s}" for s, n in counts.items())}; ran {result.ran}, skipped '
          f'{result.skipped}, {result.seconds:.1f} s on {result.where}); summary '
          f'{written["summary"]}')
    if result.interrupted:
        print('timo sweep: stopped; run the same command again to resume', file=sys.stderr)
        return 130
    return 0
