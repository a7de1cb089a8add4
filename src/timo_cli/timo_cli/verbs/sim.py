"""``timo sim``: the paper's offline simulation, closed or open loop, in one process (no ROS)."""
from __future__ import annotations

import argparse
import math
import sys


def add_sim_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'sim', help='run a scenario in one process (no ROS graph) and write a .npz',
        description='Couple the plant core and the controller core with sampled control and '
        'write the run to a .npz (array names: timo_offline.closed_loop.ARRAY_DOCS, or '
        '--list-arrays). A run whose state leaves |x| <= 1e6 (DIVERGENCE_BOUND) stops with '
        'exit status 4 (as the nodes) and one line saying when and why; the rows up to it '
        'are written.')
    parser.add_argument('--scenario', metavar='FILE',
                        help='scenario YAML (params-file layout); default: the paper scenario')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override one value, e.g. timo_plant.tip_mass=3.0 (repeatable)')
    parser.add_argument('--open-loop', action='store_true',
                        help='u = γ1 = γ2 = 0 with the same disturbances (paper figs. 2-3)')
    parser.add_argument('--loop', choices=('compiled', 'python'), default='compiled',
                        help='compiled (default): the numba batch loop, the same arrays bit '
                        'for bit in ~1/30 of the time; python: the reference loop the ROS graph '
                        'is tested against')
    parser.add_argument('--out', metavar='FILE.npz', help='where to write the run')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    parser.add_argument('--list-arrays', action='store_true',
                        help='print the documented array names of the .npz and exit')
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from timo_offline.closed_loop import (
        ARRAY_DOCS,
        Diverged,
        ProgressLine,
        run_scenario,
        save_run,
    )
    from timo_offline.scenario import load_scenario

    if args.list_arrays:
        for name, doc in ARRAY_DOCS.items():
            print(f'{name:20s} {doc}')
        return 0
    if not args.out:
        print('timo sim: --out FILE.npz is required', file=sys.stderr)
        return 2
    from timo_cli.arguments import checked_output_file
    checked_output_file(args.out)               # before the run, not after it
    try:
        scenario = load_scenario(args.scenario, tuple(args.overrides))
    except (OSError, ValueError, TypeError) as error:
        print(f'timo sim: {error}', file=sys.stderr)
        return 2
    label = 'open loop' if args.open_loop else 'closed loop'
    progress = None if args.quiet else ProgressLine(f'timo sim ({label})')
    try:
        if args.loop == 'compiled':
            from timo_offline.batch_loop import run_compiled
            record = run_compiled(scenario, open_loop=args.open_loop)
            if progress is not None:        # done in a blink: one line, as the Python loop's last
                progress(scenario.periods, scenario.periods)
        else:
            record = run_scenario(scenario, open_loop=args.open_loop, progress=progress)
    except Diverged as diverged:
        path = save_run(args.out, diverged.record)
        print(f'timo sim: {diverged.reason} (the rows up to it are in {path})',
              file=sys.stderr)
        return 4
    path = save_run(args.out, record)
    t, w = record['t'], record['w_tip']
    window = t >= 0.5 * t[-1]
    rms = math.sqrt(float((w[window] ** 2).mean()))
    print(f'wrote {path} ({label}, {t[-1]:g} s, {t.size} samples); '
          f'RMS ω(l) over the second half {rms:.3e} m; '
          f'final e = {record["theta"][-1] - scenario.gains.theta_desired:+.3e} rad')
    return 0
