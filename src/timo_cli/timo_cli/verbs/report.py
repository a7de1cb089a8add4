"""``timo report``: the paper's figures 2-12 and a metrics table from one or two twin bags."""
from __future__ import annotations

import argparse
import sys


def add_report_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'report', help="write the paper's figures 2-12 and metrics from one or two bags",
        description='Read one or two twin bags (rosbag2 MCAP directories or .mcap files; a '
        '`timo sim` .npz works too), tell open loop from closed loop by their commands (no '
        'or all-zero commands = open loop), and write PNG figures (paper figs. 2-12, energy, '
        'tip deflection) plus metrics.md and metrics.json. Metric definitions: '
        'timo_analysis.report (late window = [10 s, t_end] for runs of 19 s or more, else the '
        'second half; settling bands 2 %% of |e(0)| and 0.01 rad).')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='one or two bags (e.g. an open-loop and a closed-loop run)')
    parser.add_argument('--out', metavar='DIR',
                        help='output directory (default: <first bag>/report)')
    parser.add_argument('--theta-desired', type=float, default=None, metavar='RAD',
                        help='θd for the open-loop e and the θ(t) reference (default: from '
                        'the closed-loop run, else π/3)')
    parser.add_argument('--namespace', default=None, metavar='NS',
                        help="read only this twin's topics (e.g. /arm2)")
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if len(args.bags) > 2:
        print('timo report: give one or two bags', file=sys.stderr)
        return 2
    from timo_analysis.report import write_report

    try:
        report = write_report(args.bags, out=args.out, theta_desired=args.theta_desired,
                              namespace=args.namespace)
    except (OSError, ValueError, KeyError) as error:
        print(f'timo report: {error}', file=sys.stderr)
        return 1
    for run in report.runs:
        m = run.metrics
        settle = m['settling_time_2pct']
        print(f'{run.label}: RMS ω(l) late {m["tip_deflection_rms_late"]:.3e} m, '
              f'final |e| {m["e_final_abs"] if m["e_final_abs"] is not None else float("nan"):.3e}'
              f' rad, settling (2 %) {"-" if settle is None else f"{settle:.3f} s"}')
    print(f'wrote {len(report.figures)} figures, {report.metrics_md.name} and '
          f'{report.metrics_json.name} to {report.out}')
    return 0
