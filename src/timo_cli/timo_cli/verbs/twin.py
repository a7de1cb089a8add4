"""``timo twin``: the pip-only bringup — plant and controller as two processes over DDS."""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path


def add_twin_parser(subparsers: argparse._SubParsersAction) -> None:
    parser = subparsers.add_parser(
        'twin', help='start plant and controller nodes, run the scenario, stop them cleanly',
        description='Start plant_node and controller_node as separate processes with the '
        'scenario as their --params-file, wait for the end of the scenario (watching the '
        'topics), stop both with SIGINT and report the outcome. Mirrors '
        'launch/twin.launch.py.')
    parser.add_argument('--scenario', metavar='FILE', help='scenario YAML (default: paper)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override a value (passed to that node as -p NAME:=VALUE)')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default=None,
                        help="plant mode (default: the scenario's, lockstep)")
    parser.add_argument('--namespace', metavar='NS', help='run the twin in a namespace')
    parser.add_argument('--controller-first', action='store_true',
                        help='start the controller before the plant')
    parser.add_argument('--timeout', type=float, default=None, metavar='S',
                        help='wall-clock limit (default: generous, from the scenario)')
    parser.add_argument('--log-dir', metavar='DIR', help='where the nodes write their logs')
    parser.add_argument('--json', action='store_true', help='print the outcome as JSON')
    parser.add_argument('--outcome', metavar='FILE.json', help='also write the outcome here')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from timo_bringup.twin import LoopMonitor, outcome, start_node
    from timo_offline.closed_loop import ProgressLine
    from timo_offline.scenario import (
        CONTROLLER_SECTION,
        PAPER_SCENARIO,
        PLANT_SECTION,
        load_scenario,
        node_overrides,
    )

    try:
        scenario = load_scenario(args.scenario, tuple(args.overrides))
        overrides = node_overrides(args.overrides)
    except (OSError, ValueError, TypeError) as error:
        print(f'timo twin: {error}', file=sys.stderr)
        return 2
    path = Path(args.scenario) if args.scenario else PAPER_SCENARIO
    plant_params = overrides[PLANT_SECTION]
    ctrl_params = overrides[CONTROLLER_SECTION]
    if args.mode:
        plant_params['mode'] = args.mode
    # the monitor of this command listens too: both nodes wait for it before t = 0
    plant_params.setdefault('start_subscribers', 2)
    ctrl_params.setdefault('start_subscribers', 2)
    mode = plant_params.get('mode', 'lockstep')
    final_stamp = round(scenario.duration * 1e9)
    timeout = args.timeout or (60.0 + (20.0 if mode == 'lockstep' else 2.0) * scenario.duration)
    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix='timo_twin_'))

    import rclpy

    from timo_msgs_py import runtime
    runtime.init()
    monitor = LoopMonitor(args.namespace)
    order = ['controller', 'plant'] if args.controller_first else ['plant', 'controller']
    procs = {}
    start = time.monotonic()
    progress = None if args.quiet else ProgressLine(f'timo twin ({mode})')
    try:
        for role in order:
            procs[role], _ = start_node(role, path, args.namespace,
                                        plant_params if role == 'plant' else ctrl_params,
                                        dict(os.environ), log_dir)
        total = scenario.periods
        last_report = -1

        def done() -> bool:
            nonlocal last_report
            if progress is not None:
                k = round(monitor.latest_stamp() / (scenario.control_period * 1e9))
                if k > last_report and (k - last_report >= total // 50 or k >= total):
                    last_report = k
                    progress(max(k, 0), total)
            return ((final_stamp in monitor.commands and final_stamp in monitor.measurements)
                    or any(p.poll() is not None for p in procs.values()))

        completed = monitor.spin_until(done, timeout) and final_stamp in monitor.commands
        wall = time.monotonic() - start
    finally:
        codes = {role: _stop(proc) for role, proc in procs.items()}
        t, measurement, _ = monitor.arrays()
        monitor.destroy()
        rclpy.try_shutdown()
    result = outcome(t, measurement, scenario.gains.theta_desired)
    result.update(completed=completed, mode=mode, wall_s=round(wall, 3),
                  cycles_per_s=round(len(t) / wall, 1) if wall > 0 else 0.0,
                  exit_codes=codes, logs=str(log_dir), duplicates=monitor.duplicates)
    if args.outcome:
        Path(args.outcome).parent.mkdir(parents=True, exist_ok=True)
        Path(args.outcome).write_text(json.dumps(result, indent=2) + '\n')
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        state = 'completed' if completed else 'DID NOT complete'
        print(f'timo twin: {state} {result.get("final_time_s", 0):g} s of simulation in '
              f'{wall:.1f} s wall ({result["cycles_per_s"]} cycles/s, {mode}); final e = '
              f'{result.get("final_angle_error_rad", float("nan")):+.3e} rad; tip RMS over '
              f'the second half {result.get("tip_rms_second_half_m", float("nan")):.3e} m; '
              f'exit codes {codes}; logs in {log_dir}')
    return 0 if completed and all(c == 0 for c in codes.values()) else 1


def _stop(proc) -> int:
    from timo_bringup.twin import stop_process
    return stop_process(proc)
