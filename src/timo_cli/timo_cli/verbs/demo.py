"""``timo demo``: the main job — the paper's scenario over ROS, recorded, analysed.

For the open loop and then the closed loop: start the recorder (into ``<out>/paper_<loop>``),
the controller (``open_loop`` for the open loop) and the plant, as three processes in a DDS
domain of their own; the nodes wait for the recorder (``start_subscribers:=2``,
``start_listeners:=1``) so the bag holds every message from t = 0.  When the plant reports
the end of the run, stop the three with SIGINT (the recorder finishes the file), then write
the report of the two bags (the paper's figures 2-12, energy, metrics) and print where
everything is.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import subprocess
import sys
import time
from pathlib import Path

FINISHED = re.compile(r'run finished at t = ')
PROGRESS = re.compile(r'progress: t = ([0-9.e+-]+) s \((\d+)/(\d+) periods\)')


def add_demo_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'demo', help="the paper's scenario over ROS, open and closed loop, recorded and "
        'reported', description=__doc__.split('\n\n')[1])
    parser.add_argument('--scenario', metavar='FILE', help='scenario YAML (default: paper)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE', help='override one value')
    parser.add_argument('--out', default='bags', metavar='DIR',
                        help='where the bags and the report go (default: bags/)')
    parser.add_argument('--domain', type=int, default=None, metavar='ID',
                        help='ROS_DOMAIN_ID for the run (default: $ROS_DOMAIN_ID if set, '
                        'else one derived from the pid)')
    parser.set_defaults(func=_run)


def record_run(path: Path, bag: Path, open_loop: bool, env: dict[str, str],
               overrides: dict[str, dict[str, object]], label: str,
               periods: int) -> dict[str, int]:
    """Run one scenario over the graph with the recorder; return the exit codes."""
    from timo_bringup.twin import executable, start_node, stop_process

    log_dir = bag.parent / f'{bag.name}_logs'
    log_dir.mkdir(parents=True, exist_ok=True)
    if bag.exists():
        shutil.rmtree(bag)
    recorder_log = open(log_dir / 'recorder.log', 'w')
    recorder = subprocess.Popen(executable('recorder') + ['--ros-args', '-p', f'output:={bag}'],
                                stdout=recorder_log, stderr=subprocess.STDOUT, env=env,
                                stdin=subprocess.DEVNULL)
    wait = {'start_subscribers': 2, 'start_listeners': 1}
    controller, _ = start_node('controller', path, None,
                               {**wait, 'open_loop': open_loop,
                                **overrides.get('timo_controller', {})}, env, log_dir)
    plant, plant_log = start_node('plant', path, None,
                                  {**wait, **overrides.get('timo_plant', {})}, env, log_dir)
    start = time.monotonic()
    codes: dict[str, int] = {}
    try:
        last = -1
        while True:
            text = plant_log.read_text() if plant_log.exists() else ''
            if FINISHED.search(text):
                break
            for name, proc in (('plant', plant), ('controller', controller),
                               ('recorder', recorder)):
                if proc.poll() is not None:
                    raise RuntimeError(f'{name} exited early ({proc.returncode}); see {log_dir}')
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
        codes['plant'] = stop_process(plant)
        codes['controller'] = stop_process(controller)
        codes['recorder'] = stop_process(recorder, timeout=60.0)
        recorder_log.close()
    return codes


def _run(args: argparse.Namespace) -> int:
    from timo_analysis.report import write_report
    from timo_offline.scenario import PAPER_SCENARIO, load_scenario, node_overrides

    try:
        scenario = load_scenario(args.scenario, tuple(args.overrides))
        overrides = node_overrides(args.overrides)
    except (OSError, ValueError, TypeError) as error:
        print(f'timo demo: {error}', file=sys.stderr)
        return 2
    from timo_msgs_py import fastdds
    removed, held = fastdds.remove_zombies()
    if removed:
        print(f'timo demo: removed {removed} Fast DDS shared-memory files of killed processes '
              f'({held / 1e6:.0f} MB) from {fastdds.SHM_DIRECTORY}', file=sys.stderr)
    path = Path(args.scenario) if args.scenario else PAPER_SCENARIO
    out = Path(args.out)
    # a domain of its own (the run must not mix with another twin), unless one is given
    domain = args.domain if args.domain is not None else int(
        os.environ.get('ROS_DOMAIN_ID') or 100 + os.getpid() % 100)
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), PYTHONUNBUFFERED='1')
    env.setdefault('AMENT_PREFIX_PATH', sys.prefix)
    start = time.monotonic()
    bags = {}
    for label, open_loop in (('open loop', True), ('closed loop', False)):
        bag = out / f"paper_{label.replace(' ', '_')}"
        codes = record_run(path, bag, open_loop, env, overrides, label, scenario.periods)
        if any(codes.values()):
            print(f'timo demo: {label}: exit codes {codes}', file=sys.stderr)
            return 1
        bags[label] = bag
    print('report: writing figures and metrics', file=sys.stderr, flush=True)
    report = write_report([bags['closed loop'], bags['open loop']], out / 'paper_report',
                          theta_desired=scenario.gains.theta_desired)
    print(f'timo demo: done in {time.monotonic() - start:.0f} s')
    for label, bag in bags.items():
        print(f'  {label:12s} bag: {bag}/  (timo bag info {bag})')
    print(f'  report:          {report.out}/  (metrics.md, metrics.json, '
          f'{len(report.figures)} figures)')
    return 0
