"""``timo report``: the paper's figures 2-12 and a metrics table from twin bags, side by side."""
from __future__ import annotations

import argparse
import sys


def add_report_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'report', help="write the paper's figures 2-12 and metrics from one or more bags",
        description='Read one or more twin bags (rosbag2 MCAP directories or .mcap files; a '
        '`timo sim` .npz works too), tell open loop from closed loop by their commands (no '
        'or all-zero commands = open loop) or label them with --label, and write PNG figures '
        '(paper figs. 2-12, energy, tip deflection; applied inputs and measured vs exact '
        'values of runs with actuator or sensor models; events marked) plus metrics.md and '
        'metrics.json with one column per run. Metric definitions: '
        'timo_analysis.report (late window = [10 s, t_end] for runs of 19 s or more, else the '
        'second half; settling bands 2 %% of |e(0)| and 0.01 rad).')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='bags or .npz runs (e.g. the paper run and a saturated run)')
    parser.add_argument('--label', dest='labels', action='append', default=None,
                        metavar='TEXT', help='label of the next run, in the order of the '
                        'bags (repeat once per bag; default: open / closed loop)')
    parser.add_argument('--out', metavar='DIR',
                        help='output directory (default: <first bag>/report)')
    parser.add_argument('--theta-desired', type=float, default=None, metavar='RAD',
                        help='θd for the open-loop e and the θ(t) reference (default: from '
                        'the closed-loop run, else π/3)')
    parser.add_argument('--namespace', default=None, metavar='NS',
                        help="read only this twin's topics (e.g. /arm2)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from pathlib import Path

    from timo_cli.cli import UsageError
    if args.labels is not None and len(args.labels) != len(args.bags):
        raise UsageError(f'{len(args.labels)} --label for {len(args.bags)} bags: give one per '
                         'bag')
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise UsageError(f'--out {args.out}: exists and is not a directory')
    if args.namespace is not None:
        from timo_cli.arguments import checked_namespace
        checked_namespace(args.namespace, '--namespace')
    from timo_analysis.report import write_report

    # a bag that fails its checks, or is no twin run, ends here with one line
    # (timo_recorder.bag_reader.BagError, exit status 1)
    report = write_report(args.bags, out=args.out, theta_desired=args.theta_desired,
                          namespace=args.namespace, labels=args.labels)
    for run in report.runs:
        for warning in (run.input.warnings if run.input is not None else ()):
            print(f'timo report: WARNING: {run.label} ({run.source}) is incomplete: {warning}',
                  file=sys.stderr)
    for run in report.runs:
        m = run.metrics
        settle = m['settling_time_2pct']
        print(f'{run.label}: RMS ω(l) late {_number(m["tip_deflection_rms_late"])} m, '
              f'final |e| {_number(m["e_final_abs"])} rad, settling (2 %) '
              f'{"-" if settle is None else f"{settle:.3f} s"}')
    print(f'wrote {len(report.figures)} figures, {report.metrics_md.name} and '
          f'{report.metrics_json.name} to {report.out}')
    return 0


def _number(value: float | None) -> str:
    return 'nan' if value is None else f'{value:.3e}'
