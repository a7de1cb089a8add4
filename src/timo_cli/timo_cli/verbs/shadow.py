"""``timo shadow``: the shadow twin offline on a recorded run (timo_analysis.shadow)."""
from __future__ import annotations

import argparse


def add_shadow_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'shadow', help="run the shadow twin over a recorded arm and flag where it departs",
        description='Run the shadow twin (a plant in mode: shadow, offline and faster than '
        'real time) over a bag of an arm: the model of --calibration (the output '
        'directory of timo calibrate) or of --scenario '
        'follows the recorded boundary_state and applied inputs (applied_command, else '
        'command), corrected by a steady-state Kalman filter, and a CUSUM on each '
        "channel's normalised innovation flags where the arm leaves the model's band "
        '(timo_sim_node.core.shadow). Writes DIR/shadow.json (first_alarm_t, alarms, '
        'residual_rms, ...) and DIR/residuals.png (residuals and CUSUMs). Exit status 0 '
        'whether or not it alarmed (read shadow.json); --fail-on-alarm makes an alarm exit 3, '
        'for CI.')
    parser.add_argument('bag', metavar='BAG', help='a bag directory or .mcap file of the arm')
    parser.add_argument('--scenario', metavar='FILE',
                        help='the model: a scenario / params file (default: the paper '
                        "scenario); its plant section's shadow_* keys tune the filter and "
                        'the test')
    parser.add_argument('--out', metavar='DIR', help='output directory (default: BAG/shadow)')
    parser.add_argument('--calibration', metavar='DIR|FILE',
                        help='the output directory of timo calibrate: its calibrated.yaml is '
                        "the model and its calibration.json's noise_sigma each channel's "
                        'noise (then no --scenario); or a calibration.json alone, for the '
                        "noise of the --scenario model (default: the scenario's "
                        'shadow_calibration, else its noise_<q> keys); a calibration marked '
                        '"fit": "misfit" is refused (exit 2) unless --accept-misfit')
    parser.add_argument('--accept-misfit', action='store_true',
                        help='use a calibration marked "fit": "misfit" by timo calibrate all '
                        'the same (its model did not explain the data: expect alarms that are '
                        "the model's own)")
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override one scenario value, e.g. '
                        'timo_plant.shadow_warn_threshold=80.0 (repeatable)')
    parser.add_argument('--namespace', default=None, metavar='NS',
                        help="read only this arm's topics (e.g. /arm)")
    parser.add_argument('--no-plots', action='store_true', help='write shadow.json only')
    parser.add_argument('--fail-on-alarm', action='store_true',
                        help='exit with status 3 when the shadow alarmed')
    parser.set_defaults(func=_run)


#: Exit status of --fail-on-alarm when the shadow alarmed.
ALARM_EXIT_CODE = 3


def _run(args: argparse.Namespace) -> int:
    import sys
    from pathlib import Path

    from timo_cli.cli import UsageError
    if args.out is not None and Path(args.out).exists() and not Path(args.out).is_dir():
        raise UsageError(f'--out {args.out}: exists and is not a directory')
    if args.namespace is not None:
        from timo_cli.arguments import checked_namespace
        checked_namespace(args.namespace, '--namespace')
    from timo_analysis.shadow import shadow_bag

    report = shadow_bag(args.bag, scenario=args.scenario, out=args.out,
                        calibration=args.calibration, overrides=args.overrides,
                        namespace=args.namespace, plots=not args.no_plots,
                        accept_misfit=args.accept_misfit)
    s = report.summary
    for note in s['notes']:
        print(f'timo shadow: note: {note}', file=sys.stderr)
    first = s['first_alarm_t']
    rms = s['residual_rms']
    worst = max(rms, key=lambda n: (rms[n] or 0.0) / s['innovation_std'][n])
    print(f'timo shadow: {s["rows_run"]} of {s["rows"]} rows run ({s["input_source"]}, '
          f'{s["input_hold"].replace("_", " ")} hold) in '
          f'{report.seconds_read + report.seconds_run:.2f} s ({report.rows_per_s:.0f} rows/s, '
          f'{report.rows_per_s * report.run.model.run.control_period:.1f}x real time)')
    if not s['rows_tested']:
        print(f'no row tested: the run is shorter than shadow_settle_time = '
              f'{s["cusum"]["settle_time"]:g} s after its start')
    elif first is None:
        print('no alarm: every residual stayed in its band (largest RMS / band √S: '
              f'{worst}, {rms[worst] / s["innovation_std"][worst]:.2f})')
    else:
        alarm = s['alarms'][0]
        print(f'first alarm at t = {first:.4f} s: {alarm["channel"]} {alarm["level"]} '
              f'({len(s["alarms"])} alarms)')
    print(f'wrote {", ".join(p.name for p in report.files)} to {report.out}')
    return ALARM_EXIT_CODE if (args.fail_on_alarm and first is not None) else 0
