"""``timo demo``: the main job — the paper's scenario over ROS, recorded, analysed.

For the open loop and then the closed loop, in a DDS domain of its own: plant, controller
(``open_loop`` for the open loop) and recorder composed in one process (``twin_container``,
``--layout composed``, the default), or as three processes (``--layout processes``; the nodes
then wait for the recorder, ``start_subscribers:=2``, ``start_listeners:=1``), so the bag holds
every message from t = 0.  When the plant reports the end of the run, stop them with SIGINT
(the recorder finishes the file), then write the report of the two bags (the paper's figures
2-12, energy, metrics) and print where everything is.

Nothing recorded is lost: the scenario is checked before anything starts; each run records
into ``<out>/.partial/<bag>`` and only complete runs move to ``<out>/<bag>``; earlier bags and
reports in ``--out`` are replaced only with ``--overwrite`` (``make demo`` passes it), else the
demo refuses to start.  A node's refusal (a parameter out of range) is printed with its reason.

``--controller SPEC`` (:mod:`timo_controller_node.plugins`; the same as ``--set
timo_controller.controller=SPEC``) runs the closed loop with another controller: the same
scenario, bags and report.  A plug-in that fails (raises, returns the wrong shape or a command
that is not finite) stops the demo at once with the controller's line (the stamp and the
reason) and exit status 6; its bag stays in ``.partial``, never taken for a run.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import sys
import time
from pathlib import Path

FINISHED = re.compile(r'run finished at t = ')
PROGRESS = re.compile(r'progress: t = ([0-9.e+-]+) s \((\d+)/(\d+) periods\)')
#: Log lines that say why a node stopped (a refused parameter, a divergence, a conflict).
REASONS = re.compile(r'\[(?:ERROR|FATAL)\] \[[^]]*\] \[[^]]*\]: (.*)')
#: The controller node's line for a plug-in's fault (``plugins.ControllerFault``): the node
#: stays up for a reset, so the demo stops on the line, not on an exit.
FAULT = re.compile(r"\[ERROR\] \[[^]]*\] \[[^]]*\]: (controller '.*' failed.*)")
LABELS = (('open loop', True), ('closed loop', False))


def add_demo_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'demo', help="the paper's scenario over ROS, open and closed loop, recorded and "
        'reported', description=__doc__.split('\n\n')[1])
    parser.add_argument('--scenario', metavar='FILE', help='scenario YAML (default: paper)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE', help='override one value')
    parser.add_argument('--controller', metavar='SPEC',
                        help="the closed loop's controller: paper (the default), a short name "
                        '(timo controller list), package.module:Class or path/to/file.py:Class; '
                        'the same as --set timo_controller.controller=SPEC')
    parser.add_argument('--out', default='bags', metavar='DIR',
                        help='where the bags and the report go (default: bags/)')
    parser.add_argument('--domain', type=int, default=None, metavar='ID',
                        help='ROS_DOMAIN_ID for the run (default: $ROS_DOMAIN_ID if set, '
                        'else one derived from the pid)')
    parser.add_argument('--layout', choices=('composed', 'processes'), default='composed',
                        help='composed (default): plant, controller and recorder in one '
                        'process; processes: three processes')
    parser.add_argument('--live', action='store_true',
                        help='serve each run to Foxglove over a WebSocket while it runs (the '
                        'live bridge); lock-step runs as fast as the loop goes')
    parser.add_argument('--port', type=int, default=8765, metavar='N',
                        help='--live: TCP port of the WebSocket server (default 8765)')
    parser.add_argument('--overwrite', action='store_true',
                        help="replace the bags and report of an earlier demo in --out")
    parser.set_defaults(func=_run)


def bag_of(out: Path, label: str) -> Path:
    return out / f"paper_{label.replace(' ', '_')}"


def record_run(path: Path, bag: Path, open_loop: bool, env: dict[str, str],
               overrides: dict[str, dict[str, object]], label: str,
               periods: int, layout: str = 'composed', live_port: int | None = None
               ) -> dict[str, int]:
    """Run one scenario over the graph with the recorder into ``bag`` (which must not exist);
    return the exit codes.  Raises RuntimeError with the nodes' own reasons if one stops."""
    from timo_bringup.twin import executable, start_container, start_node, stop_process
    from timo_offline.scenario import params_file_values

    log_dir = bag.parent / f'{bag.name}_logs'
    log_dir.mkdir(parents=True, exist_ok=True)
    plant_params = dict(overrides.get('timo_plant', {}))
    ctrl_params = {'open_loop': open_loop, **overrides.get('timo_controller', {})}
    procs: dict = {}
    live = live_port is not None
    if layout == 'composed':
        procs['container'], watched = start_container(
            ['plant', 'controller', 'recorder'] + (['live'] if live else []), path, None,
            {'timo_plant': params_file_values(plant_params),
             'timo_controller': params_file_values(ctrl_params),
             'timo_recorder': {'output': str(bag)},
             'timo_live': {'port': live_port} if live else {}}, env, log_dir)
    else:
        from timo_bringup.twin import popen
        procs['recorder'] = popen(executable('recorder') + ['--ros-args', '-p',
                                                           f'output:={bag}'],
                                  open(log_dir / 'recorder.log', 'w'), env)
        if live:
            procs['live'] = popen(executable('live') + ['--ros-args', '-p',
                                                       f'port:={live_port}'],
                                  open(log_dir / 'live.log', 'w'), env)
        # wait for every reader started here, so the bag starts at t = 0
        wait = {'start_subscribers': 2 + live, 'start_listeners': 1 + live}
        procs['controller'], _ = start_node('controller', path, None,
                                            {**wait, **ctrl_params}, env, log_dir)
        procs['plant'], watched = start_node('plant', path, None, {**wait, **plant_params},
                                             env, log_dir)
    start = time.monotonic()
    codes: dict[str, int] = {}
    announced = not live
    try:
        last = -1
        while True:
            text = watched.read_text() if watched.exists() else ''
            if not announced:
                announced = _announce(log_dir, label)
            if FINISHED.search(text):
                break
            fault = _plugin_fault(log_dir)
            if fault:
                from timo_controller_node.plugins import FAULT_EXIT_CODE
                raise NodeStopped(f'the controller stopped the run: {fault}', FAULT_EXIT_CODE)
            for name, proc in procs.items():
                if proc.poll() is not None:
                    raise NodeStopped(_why(name, proc.returncode, log_dir), proc.returncode)
            elapsed = time.monotonic() - start
            marks = PROGRESS.findall(text)
            done = int(marks[-1][1]) if marks else 0
            if done != last:
                last = done
                print(f'{label}: {100 * done // periods:3d}% ({done}/{periods} periods over ROS, '
                      f'{elapsed:.1f} s)', file=sys.stderr, flush=True)
            time.sleep(0.1)
        print(f'{label}: 100% ({periods} periods over ROS in {time.monotonic() - start:.1f} s; '
              'recorder finishing the bag)', file=sys.stderr, flush=True)
    finally:
        for name in ('plant', 'controller', 'container', 'recorder', 'live'):
            if name in procs:
                codes[name] = stop_process(procs[name], timeout=60.0 if name in (
                    'recorder', 'container') else 10.0)
    return codes


class NodeStopped(RuntimeError):
    """A node of the run stopped before the run's end; ``status`` is its exit code."""

    def __init__(self, text: str, status: int) -> None:
        super().__init__(text)
        self.status = status


def _announce(log_dir: Path, label: str) -> bool:
    """Print the live view's address once a log holds it; True when printed."""
    for log in sorted(log_dir.glob('*.log')):
        text = log.read_text(errors='replace')
        if 'ws://' in text and 'foxglove://' in text:
            lines = [line.strip() for line in text.splitlines()
                     if line.startswith(('Foxglove live view', '  open in', '  or in the'))]
            print(f'{label}: ' + '\n  '.join(lines), file=sys.stderr, flush=True)
            return True
    return False


def _plugin_fault(log_dir: Path) -> str | None:
    """The controller node's fault line in the run's logs, if a plug-in failed."""
    for log in sorted(log_dir.glob('*.log')):
        found = FAULT.search(log.read_text(errors='replace'))
        if found:
            return found.group(1)
    return None


def _why(name: str, code: int, log_dir: Path) -> str:
    """'<name> exited early (<code>): <the error lines of the logs>'."""
    reasons = []
    for log in sorted(log_dir.glob('*.log')):
        reasons += REASONS.findall(log.read_text(errors='replace'))
    text = f'{name} exited early ({code})'
    return text + (': ' + '; '.join(dict.fromkeys(reasons)) if reasons else
                   f'; see {log_dir}')


def _run(args: argparse.Namespace) -> int:
    from timo_analysis.report import write_report
    from timo_bringup.twin import run_status
    from timo_offline.scenario import PAPER_SCENARIO, load_scenario, node_overrides

    if args.domain is not None and not 0 <= args.domain <= 232:
        print(f'timo demo: --domain {args.domain} is out of range: a ROS_DOMAIN_ID is 0 to 232',
              file=sys.stderr)
        return 2
    if args.controller is not None:
        from timo_cli.verbs.sim import controller_override
        args.overrides.insert(0, controller_override(args.controller))
    try:
        scenario = load_scenario(args.scenario, tuple(args.overrides))
        overrides = node_overrides(args.overrides)
    except (OSError, ValueError, TypeError) as error:
        print(f'timo demo: {error}', file=sys.stderr)
        return 2
    out = Path(args.out)
    report_dir = out / 'paper_report'
    targets = [bag_of(out, label) for label, _ in LABELS] + [report_dir]
    existing = [t for t in targets if t.exists()]
    if existing and not args.overwrite:
        print(f'timo demo: {", ".join(map(str, existing))} exist(s): pass --overwrite to '
              'replace them (only once the new runs are complete), or --out DIR',
              file=sys.stderr)
        return 2
    from timo_msgs_py import fastdds
    removed, held = fastdds.remove_zombies()
    if removed:
        print(f'timo demo: removed {removed} Fast DDS shared-memory files of killed processes '
              f'({held / 1e6:.0f} MB) from {fastdds.SHM_DIRECTORY}', file=sys.stderr)
    path = Path(args.scenario) if args.scenario else PAPER_SCENARIO
    # a domain of its own (the run must not mix with another twin), unless one is given
    domain = args.domain if args.domain is not None else int(
        os.environ.get('ROS_DOMAIN_ID') or 100 + os.getpid() % 100)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    start = time.monotonic()
    partial = {}
    try:
        for label, open_loop in LABELS:
            partial[label] = bag_of(out / '.partial', label)
            for stale in (partial[label], partial[label].with_name(
                    partial[label].name + '_logs')):
                if stale.exists():
                    shutil.rmtree(stale)           # an incomplete run of ours, never a bag
            codes = record_run(path, partial[label], open_loop, env, overrides, label,
                               scenario.periods, args.layout,
                               args.port if args.live else None)
            if any(codes.values()):
                print(f'timo demo: {label}: exit codes {codes}', file=sys.stderr)
                return run_status(codes)
    except NodeStopped as error:
        print(f'timo demo: {error}', file=sys.stderr)
        from timo_controller_node.plugins import FAULT_EXIT_CODE
        if error.status == FAULT_EXIT_CODE:
            return FAULT_EXIT_CODE
        return run_status({'node': error.status})
    except RuntimeError as error:
        print(f'timo demo: {error}', file=sys.stderr)
        return 1
    bags = {}
    for label, _ in LABELS:                # both runs complete: they take the bags' names
        bag = bag_of(out, label)
        if bag.exists():
            shutil.rmtree(bag)
        partial[label].rename(bag)
        logs = partial[label].with_name(bag.name + '_logs')
        if logs.exists():
            target = bag.with_name(bag.name + '_logs')
            if target.exists():
                shutil.rmtree(target)
            logs.rename(target)
        bags[label] = bag
    shutil.rmtree(out / '.partial', ignore_errors=True)
    print('report: writing figures and metrics', file=sys.stderr, flush=True)
    if report_dir.exists():
        shutil.rmtree(report_dir)
    report = write_report([bags['closed loop'], bags['open loop']], report_dir,
                          theta_desired=scenario.gains.theta_desired)
    controller = '' if scenario.controller == 'paper' else f', controller {scenario.controller}'
    print(f'timo demo: done in {time.monotonic() - start:.0f} s ({args.layout}{controller})')
    for label, bag in bags.items():
        print(f'  {label:12s} bag: {bag}/  (timo bag info {bag})')
    print(f'  report:          {report.out}/  (metrics.md, metrics.json, '
          f'{len(report.figures)} figures)')
    return 0
