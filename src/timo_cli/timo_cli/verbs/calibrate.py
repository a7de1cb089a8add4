"""``timo calibrate``: fit the plant to recorded runs of an arm (open-loop replay, least squares,
confidence intervals) and write calibrated.yaml, calibration.json and report.md.

Which twin of a bag: the one of ``--namespace``, else the bag's only namespace (said in a
``BAG:`` line and in calibration.json's inputs); a bag with two or more and no
``--namespace`` is refused (status 2).

Exit status: 0 done; 1 a bag that cannot be read; 2 a wrong command line, scenario or bag
(one line); **3 a misfit** (:data:`timo_offline.calibration.MISFIT_EXIT_CODE`): some channel's
residual RMS is above 3 × its noise level estimated from the data alone, so the model does not
explain the data: one ``MISFIT <channel>`` line each, the outputs are written and marked
``"fit": "misfit"``, no parameter is "well"; ``--accept-misfit`` exits 0 with the same lines;
130 Ctrl-C (the outputs appear all at once at the end, so an interrupted calibration leaves
the folder as it was).
"""
from __future__ import annotations

import argparse
import sys


def add_calibrate_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'calibrate', help='fit the plant parameters to recorded runs of an arm (bags)',
        description='Replay the inputs recorded in each BAG (applied_command when there, else '
        'command) open loop through the compiled plant of the scenario, and fit the chosen '
        'keys by bounded nonlinear least squares (SciPy least_squares) to its boundary_state, '
        'each channel weighted by its noise (estimated from the data). Continuation over the '
        "run's length from the scenario's values (the first 0.25 s from several starts, then "
        'doubling windows). Writes DIR/calibrated.yaml (a --params-file for timo twin, timo sim '
        'and the nodes), DIR/calibration.json (estimates, 95 %% intervals from σ²(JᵀJ)⁻¹, '
        'well/weak, RMSE, noise σ per channel, natural frequencies) and DIR/report.md with '
        'plots, all at once (renamed into place at the end: Ctrl-C leaves DIR as it was). '
        'Method: timo_offline.calibration.',
        epilog='exit status: 0 done; 1 a bag that cannot be read; 2 a wrong option, scenario '
        'or bag; 3 a misfit: a channel\'s residual RMS above 3 × its noise level estimated from '
        'the data alone (the model does not explain it: one MISFIT line per channel, '
        'calibration.json "fit": "misfit", no parameter "well"; --accept-misfit: 0); 130 '
        'interrupted.')
    parser.add_argument('bags', nargs='+', metavar='BAG',
                        help='recorded runs of the arm (rosbag2 MCAP directories or .mcap '
                        'files), fitted jointly; each starts at t = 0 from the scenario\'s '
                        'initial state')
    parser.add_argument('--out', metavar='DIR', required=True, help='output folder')
    parser.add_argument('--params', metavar='KEY,KEY...', default=None,
                        help='keys to fit (default: the seven physical parameters '
                        'mass_per_length,tip_mass,bending_stiffness,rotary_inertia,'
                        'tip_inertia,hub_inertia,shear_stiffness); also disturbance_scale, '
                        'bias_<channel> (e.g. bias_hub_angle) and sensor_delay')
    parser.add_argument('--scenario', metavar='FILE',
                        help="the prior: start values, grid, step, control period, initial "
                        "state and disturbance shape (default: the paper's scenario)")
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override a value of the scenario (repeatable)')
    parser.add_argument('--holdout', metavar='BAG',
                        help='a run that is not fitted: RMSE per channel before and after')
    parser.add_argument('--namespace', default=None, metavar='NS',
                        help="read only this twin's topics (e.g. /arm2; default: the bag's "
                        'only namespace; a bag with two or more needs it)')
    parser.add_argument('--accept-misfit', action='store_true',
                        help='exit 0 on a misfit (the MISFIT lines are printed and '
                        'calibration.json is marked "fit": "misfit" all the same)')
    parser.add_argument('--overwrite', action='store_true',
                        help='replace the outputs of an earlier calibration in DIR')
    parser.add_argument('--no-plots', action='store_true', help='tables only, no PNG')
    parser.add_argument('--quiet', action='store_true', help='no progress lines')
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    import time
    from pathlib import Path

    from timo_cli.cli import UsageError

    began = time.perf_counter()
    out = Path(args.out)
    if out.exists() and not out.is_dir():
        raise UsageError(f'--out {args.out}: exists and is not a directory')
    if (out / 'calibration.json').exists() and not args.overwrite:
        raise UsageError(f'--out {args.out}: holds an earlier calibration (calibration.json): '
                         'name a new folder or give --overwrite')
    if args.namespace is not None:
        from timo_cli.arguments import checked_namespace
        args.namespace = checked_namespace(args.namespace, '--namespace')
    from timo_msgs_py import topics
    from timo_offline.calibration import (
        MISFIT_EXIT_CODE,
        calibrate,
        load_recording,
        parse_keys,
        qualified,
    )
    from timo_offline.calibration_report import misfit_lines, write_outputs
    from timo_offline.namespaces import chosen_namespace
    from timo_offline.scenario import load_scenario

    keys = parse_keys(args.params)
    # a scenario mistake: timo_offline.params.ScenarioError, one line, status 2
    scenario = load_scenario(args.scenario, tuple(args.overrides))

    def say(text: str) -> None:
        if not args.quiet:
            print(f'timo calibrate: {text}', file=sys.stderr, flush=True)

    namespaces: dict[str, tuple[str, str]] = {}
    twin_topics = (topics.BOUNDARY_STATE, topics.COMMAND, topics.APPLIED_COMMAND)

    def read(bag: str, what: str = ''):
        started = time.perf_counter()
        # a bag with two twins and no --namespace, or without the one asked for: status 2
        namespace, why = chosen_namespace(bag, args.namespace, twin_topics)
        if args.namespace is None and namespace != '/':
            # said even with --quiet: a twin in a namespace nobody named
            print(f'timo calibrate: {bag}: the twin in {namespace} ({why})', file=sys.stderr,
                  flush=True)
        elif args.namespace is None:
            say(f'{bag}: the twin in {namespace} ({why})')
        # a damaged or foreign bag: BagError (status 1); an unusable one: CalibrationError (2)
        recording = load_recording(bag, scenario, namespace)
        namespaces[recording.source] = (namespace, why)
        say(f'read {bag}{what}: {recording.rows} rows of {recording.input_topic} and '
            f'boundary_state ({time.perf_counter() - started:.1f} s)')
        for note in getattr(recording, 'notes', ()):
            say(f'note: {bag}: {note}')
        return recording

    recordings = [read(bag) for bag in args.bags]
    holdout = None if args.holdout is None else read(args.holdout, ' (holdout)')
    say(f'fitting {", ".join(keys)}')
    result = calibrate(recordings, scenario, keys, holdout=holdout, progress=say)
    written = write_outputs(result, out, plots=not args.no_plots, progress=say,
                            namespaces=namespaces)
    for key, p in result.parameters.items():
        print(f'{qualified(key)} = {p.estimate:.7g} (prior {p.prior:.6g}, 95 % '
              f'[{p.ci95[0]:.6g}, {p.ci95[1]:.6g}], {p.constrained})')
    if result.holdout_rmse is not None:
        ratio = result.holdout_rmse['after'] / result.noise_sigma
        print(f'holdout RMSE / noise σ per channel: {min(ratio):.3g} to {max(ratio):.3g} '
              f'(prior: {min(result.holdout_rmse["before"] / result.noise_sigma):.3g} to '
              f'{max(result.holdout_rmse["before"] / result.noise_sigma):.3g})')
    print(f'wrote {", ".join(p.name for p in written.values() if p.suffix != ".png")} and '
          f'{sum(p.suffix == ".png" for p in written.values())} figures to {out} '
          f'({time.perf_counter() - began:.1f} s)')
    if result.fit != 'misfit':
        return 0
    # never silent, even with --quiet: one line per channel the model does not explain
    for line in misfit_lines(result):
        print(f'timo calibrate: {line}', file=sys.stderr)
    if args.accept_misfit:
        print(f'timo calibrate: misfit accepted (--accept-misfit): {out}/calibration.json is '
              'marked "fit": "misfit"', file=sys.stderr)
        return 0
    print(f'timo calibrate: exit status {MISFIT_EXIT_CODE}: {out}/calibration.json is marked '
          '"fit": "misfit" and no parameter is "well"; timo shadow refuses it; '
          '--accept-misfit exits 0', file=sys.stderr)
    return MISFIT_EXIT_CODE
