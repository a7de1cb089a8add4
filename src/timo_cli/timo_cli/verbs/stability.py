"""``timo stability``: the paper's sufficient conditions and the linearised closed loop."""
from __future__ import annotations

import argparse
import json
import sys
from typing import Any

from timo_offline.stability import stability_report  # noqa: F401 (the verb's own API)


def add_stability_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'stability', help="check the paper's stability conditions (44)-(53) for a scenario",
        description="Evaluate the sufficient conditions (44)-(53) and λ1 > 0 of Lemma 4 for "
        "the scenario's plant and gains, searching β, μ, δ1-δ5 > 0; report λ, c and the "
        'ultimate bounds where all hold, and the eigenvalues of the linearised FD closed loop '
        '(estimates frozen at the scenario\'s initial values, or --estimates).')
    parser.add_argument('--scenario', metavar='FILE', help='scenario YAML (default: paper)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE', help='override one scenario value')
    parser.add_argument('--estimates', metavar='K,M,EI,J,Ih', default=None,
                        help='frozen estimates for the linearised loop (default: the true '
                        'plant values, i.e. perfect adaptation)')
    parser.add_argument('--json', action='store_true', help='print the report as JSON')
    parser.set_defaults(func=_run)


def _format(report: dict[str, Any]) -> str:
    lines = ['condition                 eq.     margin        relative  holds']
    for c in report['conditions']:
        lines.append(f"{c['name']:24s}  {c['equation']:6s}  {c['value']:+.4e}  "
                     f"{c['relative_margin']:+.3f}    {'yes' if c['holds'] else 'FAILS'}")
    free = ', '.join(f'{k} = {v:.4g}' for k, v in report['free_constants'].items())
    lines.append(f'free constants: {free}')
    lines.append(f"λ1 = 1 − β1 = {report['lambda1']:.4g}")
    if report['all_hold']:
        lines.append(f"all conditions hold: λ3 = {report['lambda3']:.4g} "
                     f"(limited by {report['lambda3_limiting_term']}), λ = λ3/λ2 = "
                     f"{report['decay_rate']:.4g} 1/s, c = {report['c']:.4g}")
        lines.append(f"ultimate bounds: V → {report['ultimate_bound_v']:.4g}, |ω| ≤ "
                     f"{report['ultimate_bound_deflection']:.4g} m, |φ| ≤ "
                     f"{report['ultimate_bound_rotation']:.4g} rad, |e| ≤ "
                     f"{report['ultimate_bound_angle_error']:.4g} rad")
    else:
        failing = ', '.join(f"{c['name']} {c['equation']}" for c in report['conditions']
                            if not c['holds'])
        lines.append(f'NOT all conditions hold (failing: {failing}): the paper\'s theorem '
                     'gives no guarantee for these gains')
    loop = report['linearised_closed_loop']
    eig = loop['eigenvalues']
    slowest = max(eig, key=lambda z: z[0]) if eig else [float('nan'), 0.0]
    verdict = 'stable' if loop['decay_rate'] > 0 else 'NOT stable'
    lines.append(f"linearised closed loop (N = {loop['segments']}, estimates frozen): decay "
                 f"rate {loop['decay_rate']:.4g} 1/s ({verdict}), "
                 f"slowest eigenvalue {slowest[0]:+.4g} {slowest[1]:+.4g}i, "
                 f"{loop['n_trivial']} trivial")
    return '\n'.join(lines)


def _run(args: argparse.Namespace) -> int:
    from timo_offline.scenario import load_scenario

    try:
        scenario = load_scenario(args.scenario, tuple(args.overrides))
        estimates = None
        if args.estimates is not None:
            try:
                estimates = tuple(float(x) for x in args.estimates.split(','))
            except ValueError:
                raise ValueError(f'--estimates = {args.estimates!r} must be 5 numbers '
                                 'K,M,EI,J,Ih') from None
            if len(estimates) != 5:
                raise ValueError(f'--estimates = {args.estimates!r} must be 5 numbers '
                                 'K,M,EI,J,Ih')
        report = stability_report(scenario, estimates)
    except (OSError, ValueError, TypeError) as error:
        print(f'timo stability: {error}', file=sys.stderr)
        return 2
    print(json.dumps(report, indent=2) if args.json else _format(report))
    return 0
