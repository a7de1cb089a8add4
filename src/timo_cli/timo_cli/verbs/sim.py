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
        'are written. A controller plug-in that fails (raises, returns the wrong shape or a '
        'command that is not finite) stops the run with exit status 6 and one line.')
    parser.add_argument('--scenario', metavar='FILE',
                        help='scenario YAML (params-file layout); default: the paper scenario')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override one value, e.g. timo_plant.tip_mass=3.0 (repeatable)')
    parser.add_argument('--controller', metavar='SPEC',
                        help="the controller: a short name (paper, the default; see timo "
                        "controller list), package.module:Class or path/to/file.py:Class "
                        '(timo_controller_node.plugins); the same as --set '
                        'timo_controller.controller=SPEC')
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
    from timo_controller_node.plugins import ControllerFault
    from timo_offline.closed_loop import (
        ARRAY_DOCS,
        ControllerFailed,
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
    overrides = list(args.overrides)
    if args.controller is not None:
        overrides.insert(0, controller_override(args.controller))
    try:
        scenario = load_scenario(args.scenario, tuple(overrides))
    except (OSError, ValueError, TypeError) as error:
        print(f'timo sim: {error}', file=sys.stderr)
        return 2
    loop = args.loop
    if loop == 'compiled' and not args.open_loop:
        from timo_offline.batch_loop import controller_form
        if controller_form(scenario) is None:
            print(f'timo sim: controller {scenario.controller!r} has no compiled form: '
                  'running the Python loop', file=sys.stderr)
            loop = 'python'
    label = 'open loop' if args.open_loop else 'closed loop'
    progress = None if args.quiet else ProgressLine(f'timo sim ({label})')
    try:
        if loop == 'compiled':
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
    except ControllerFailed as failed:
        path = save_run(args.out, failed.record)
        print(f'timo sim: {failed} (the rows before it are in {path})', file=sys.stderr)
        return failed.exit_code
    except ControllerFault as fault:              # the compiled step raised: no rows
        print(f'timo sim: {fault}', file=sys.stderr)
        return fault.exit_code
    path = save_run(args.out, record)
    t, w = record['t'], record['w_tip']
    window = t >= 0.5 * t[-1]
    rms = math.sqrt(float((w[window] ** 2).mean()))
    print(f'wrote {path} ({label}, {t[-1]:g} s, {t.size} samples); '
          f'RMS ω(l) over the second half {rms:.3e} m; '
          f'final e = {record["theta"][-1] - scenario.gains.theta_desired:+.3e} rad')
    return 0


def controller_override(spec: str) -> str:
    """``--controller SPEC`` as the ``--set`` text it stands for (the spec kept a string)."""
    import json
    return f'timo_controller.controller={json.dumps(spec) if _needs_quotes(spec) else spec}'


def _needs_quotes(spec: str) -> bool:
    """A spec that rcl's YAML typing would not read as that string."""
    from timo_offline.params import parse_value
    try:
        return parse_value(spec, '--controller') != spec
    except ValueError:
        return True
