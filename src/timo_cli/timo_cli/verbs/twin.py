"""``timo twin``: the pip-only bringup — the twin's nodes composed in one process (default) or
as separate processes over DDS, the scenario run, its outcome reported."""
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
        'twin', help='run the scenario on the ROS graph (plant and controller nodes) and report',
        description='Run plant and controller with the scenario as their --params-file until '
        'the end of the scenario (watching the topics), stop them cleanly and report the '
        'outcome. --layout composed (default): both nodes in this process on one executor, '
        'as twin_container runs them; --layout processes: two processes over DDS, as '
        'ros2 run starts them. Mirrors launch/twin.launch.py. Ctrl-C stops the run cleanly.')
    parser.add_argument('--scenario', metavar='FILE', help='scenario YAML (default: paper)')
    parser.add_argument('--set', dest='overrides', action='append', default=[],
                        metavar='SECTION.NAME=VALUE',
                        help='override a value of that node (timo_plant.duration=5.0)')
    parser.add_argument('--controller', metavar='SPEC',
                        help='the controller (timo_controller_node.plugins: paper, the '
                        'default, a short name, package.module:Class or path/to/file.py:Class); '
                        'the same as --set timo_controller.controller=SPEC. A plug-in that '
                        'fails stops the run: one line, exit status 6')
    parser.add_argument('--layout', choices=('composed', 'processes'), default='composed',
                        help='composed (default): one process; processes: one per node')
    parser.add_argument('--mode', choices=('lockstep', 'realtime'), default=None,
                        help="plant mode (default: the scenario's, lockstep)")
    parser.add_argument('--namespace', metavar='NS', help='run the twin in a namespace')
    parser.add_argument('--record', metavar='BAG',
                        help='also record every twin topic into this bag (composed: the '
                        'recorder in the same process)')
    parser.add_argument('--live', action='store_true',
                        help='serve the running twin to Foxglove over a WebSocket (the live '
                        'bridge; composed: in the same process)')
    parser.add_argument('--port', type=int, default=8765, metavar='N',
                        help='--live: TCP port of the WebSocket server (default 8765; 0: any)')
    parser.add_argument('--host', default='127.0.0.1', metavar='ADDRESS',
                        help="--live: address to bind (default 127.0.0.1; '0.0.0.0' exposes "
                        'it to the network)')
    parser.add_argument('--controller-first', action='store_true',
                        help='processes layout: start the controller before the plant')
    parser.add_argument('--timeout', type=float, default=None, metavar='S',
                        help='wall-clock limit (default: generous, from the scenario)')
    parser.add_argument('--log-dir', metavar='DIR', help='where the nodes write their logs')
    parser.add_argument('--json', action='store_true', help='print the outcome as JSON')
    parser.add_argument('--outcome', metavar='FILE.json', help='also write the outcome here')
    parser.add_argument('--quiet', action='store_true', help='no progress line')
    parser.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from timo_offline.closed_loop import ProgressLine
    from timo_offline.scenario import (
        CONTROLLER_SECTION,
        PAPER_SCENARIO,
        PLANT_SECTION,
        load_scenario,
        node_overrides,
    )

    overrides = list(args.overrides)
    if args.controller is not None:
        from timo_cli.verbs.sim import controller_override
        overrides.insert(0, controller_override(args.controller))
    try:
        if args.namespace:
            from timo_cli.arguments import checked_namespace
            args.namespace = checked_namespace(args.namespace, '--namespace')
        overrides_by_node = node_overrides(overrides)
        endless = float(overrides_by_node[PLANT_SECTION].get('duration', 1.0)) == 0.0
        # duration 0 (until stopped) is for the nodes: check the rest with a finite one
        scenario = load_scenario(args.scenario, tuple(
            o for o in overrides if not (endless and o.startswith(f'{PLANT_SECTION}.duration'))))
    except (OSError, ValueError, TypeError) as error:
        print(f'timo twin: {error}', file=sys.stderr)
        return 2
    if args.record and Path(args.record).exists():
        print(f'timo twin: --record {args.record} exists: name a new bag directory',
              file=sys.stderr)
        return 2
    path = Path(args.scenario) if args.scenario else PAPER_SCENARIO
    plant_params = overrides_by_node[PLANT_SECTION]
    ctrl_params = overrides_by_node[CONTROLLER_SECTION]
    if args.mode:
        plant_params['mode'] = args.mode
    mode = plant_params.get('mode', 'lockstep')
    final_stamp = None if endless else round(scenario.duration * 1e9)
    timeout = args.timeout or (None if endless else 60.0 + (
        20.0 if mode == 'lockstep' else 2.0) * scenario.duration)
    log_dir = Path(args.log_dir) if args.log_dir else Path(tempfile.mkdtemp(prefix='timo_twin_'))
    log_dir.mkdir(parents=True, exist_ok=True)          # a new --log-dir (the overrides go there)
    progress = None if args.quiet else ProgressLine(f'timo twin ({args.layout}, {mode})')
    run = _composed if args.layout == 'composed' else _processes
    result = run(args, path, plant_params, ctrl_params, final_stamp, timeout, log_dir,
                 progress, scenario.periods)
    failure = result.pop('controller_failure', None)
    result = _report(result, args, scenario, mode, log_dir, final_stamp)
    from timo_bringup.twin import run_status
    if failure:
        from timo_controller_node.plugins import FAULT_EXIT_CODE
        print(f'timo twin: the run stopped: {failure} (logs in {log_dir})', file=sys.stderr)
        return FAULT_EXIT_CODE

    ok = result['completed'] or result['stopped_by_signal']
    return run_status(result['exit_codes']) or (0 if ok else 1)


def _plugin_failure(message: str | None) -> str | None:
    """The controller's ERROR message if it says a plug-in failed (the node's
    ``plugins.ControllerFault`` text), else None (a divergence or a conflict: its own status)."""
    if message and message.startswith('controller ') and ' failed' in message:
        return message
    return None


def _done(monitor, final_stamp, progress, total, last_report: list[int]) -> bool:
    """True once the command answering the final measurement was seen."""
    latest = monitor.latest_stamp()
    if latest >= 0 and not hasattr(monitor, 'loop_start'):
        monitor.loop_start = time.monotonic()          # the first answer: the loop runs
    if progress is not None and total and latest >= 0:
        k = round(latest / final_stamp * total) if final_stamp else 0
        if k > last_report[0] and (k - last_report[0] >= total // 50 or k >= total):
            last_report[0] = k
            progress(k, total)
    return final_stamp is not None and latest >= final_stamp


def _composed(args, path, plant_params, ctrl_params, final_stamp, timeout, log_dir, progress,
              total) -> dict:
    """Plant and controller (and the recorder) in this process: timo_bringup.container."""
    from timo_bringup import container
    from timo_bringup.twin import LoopMonitor, overrides_file

    roles = (['plant', 'controller'] + (['recorder'] if args.record else [])
             + (['live'] if args.live else []))
    from timo_offline.scenario import params_file_values

    parameters = {'timo_plant': params_file_values(plant_params),
                  'timo_controller': params_file_values(ctrl_params)}
    if args.record:
        parameters['timo_recorder'] = {'output': str(Path(args.record).resolve())}
    if args.live:
        parameters['timo_live'] = {'port': args.port, 'host': args.host}
    ros_args = ['timo_twin', '--ros-args', '--params-file', str(path), '--params-file',
                str(overrides_file(parameters, log_dir))]
    if args.namespace:
        ros_args += ['-r', f'__ns:={args.namespace}']
    state: dict = {}
    last_report = [-1]
    start = time.monotonic()

    def started(nodes, executor) -> None:
        state['nodes'] = nodes
        state['monitor'] = LoopMonitor(args.namespace, nodes[0].context, in_process=True)

    def until() -> bool:
        monitor = state.get('monitor')
        if monitor is None:
            return False
        if timeout is not None and time.monotonic() - start > timeout:
            state['timed_out'] = True
            return True
        failure = next((n.failure for n in state['nodes'] if getattr(n, 'failure', None)),
                       None)
        if failure:                             # a plug-in failed: do not wait for the end
            state['controller_failure'] = failure
            return True
        return _done(monitor, final_stamp, progress, total, last_report)

    code = container.run(roles, ros_args, until=until, on_started=started)
    monitor = state.get('monitor')
    wall = time.monotonic() - getattr(monitor, 'loop_start', start)
    if monitor is None:
        return {'exit_codes': {'container': code}, 'wall_s': wall, 'arrays': None,
                'diagnostics': {}, 'duplicates': 0}
    plant = next((n for n in state['nodes'] if hasattr(n, 'diagnostics_values')), None)
    diagnostics = plant.diagnostics_values() if plant is not None else {}
    monitor.destroy()
    return {'exit_codes': {'container': code}, 'wall_s': wall,
            'arrays': monitor.arrays(exact=True),
            'diagnostics': diagnostics, 'duplicates': monitor.duplicates,
            'diverged': getattr(plant, 'diverged', None),
            'controller_failure': state.get('controller_failure')}


def _processes(args, path, plant_params, ctrl_params, final_stamp, timeout, log_dir, progress,
               total) -> dict:
    """Plant and controller (and a recorder) as processes; this process watches over DDS."""
    import rclpy

    from timo_bringup.twin import LoopMonitor, executable, popen, start_node, stop_process
    from timo_msgs_py import runtime

    # the monitor of this command listens too, and the recorder and the live bridge if asked
    # for: both nodes wait for all of them before t = 0 (so the bag starts at t = 0 whichever
    # reader is matched first)
    readers = 2 + bool(args.record) + bool(args.live)
    plant_params.setdefault('start_subscribers', readers)
    ctrl_params.setdefault('start_subscribers', readers)
    listeners = int(bool(args.record)) + int(bool(args.live))
    if listeners:
        plant_params.setdefault('start_listeners', listeners)
        ctrl_params.setdefault('start_listeners', listeners)
    runtime.init(signals='flag')
    try:
        monitor = LoopMonitor(args.namespace)
    except BaseException:
        rclpy.try_shutdown()
        raise
    order = ['controller', 'plant'] if args.controller_first else ['plant', 'controller']
    procs = {}
    last_report = [-1]
    start = time.monotonic()
    try:
        if args.record:
            cmd = executable('recorder') + ['--ros-args', '-p',
                                            f'output:={Path(args.record).resolve()}']
            if args.namespace:
                cmd += ['-r', f'__ns:={args.namespace}']
            procs['recorder'] = popen(cmd, open(log_dir / 'recorder.log', 'w'),
                                      dict(os.environ))
        if args.live:
            cmd = executable('live') + ['--ros-args', '-p', f'port:={args.port}', '-p',
                                        f'host:={args.host}']
            if args.namespace:
                cmd += ['-r', f'__ns:={args.namespace}']
            procs['live'] = popen(cmd, open(log_dir / 'live.log', 'w'), dict(os.environ))
            _announce_live(log_dir / 'live.log', procs['live'])
        for role in order:
            procs[role], _ = start_node(role, path, args.namespace,
                                        plant_params if role == 'plant' else ctrl_params,
                                        dict(os.environ), log_dir)

        def done() -> bool:
            if runtime.stop_requested.is_set() or any(
                    p.poll() is not None for p in procs.values()):
                return True
            if _plugin_failure(monitor.controller_error):   # do not wait for the end
                return True
            return _done(monitor, final_stamp, progress, total, last_report)

        monitor.spin_until(done, timeout if timeout is not None else float('inf'))
        wall = time.monotonic() - getattr(monitor, 'loop_start', start)
        if final_stamp is not None and monitor.latest_stamp() >= final_stamp:
            # the final command can be taken before the final measurement (two writers in
            # two processes): wait a moment for that one too
            monitor.spin_until(lambda: final_stamp in monitor.measurements, 2.0)
    finally:
        codes = {}
        for role in ('controller', 'plant', 'recorder', 'live'):
            if role in procs:
                codes[role] = stop_process(procs[role], timeout=60.0 if role == 'recorder'
                                           else 10.0)
        arrays = monitor.arrays(exact=True)
        diagnostics = dict(monitor.plant_diagnostics)
        failure = _plugin_failure(monitor.controller_error)
        monitor.destroy()
        rclpy.try_shutdown()
    return {'exit_codes': codes, 'wall_s': wall, 'arrays': arrays, 'diagnostics': diagnostics,
            'duplicates': monitor.duplicates, 'controller_failure': failure}


def _announce_live(log: Path, proc) -> None:
    """Print the live bridge's address lines once it serves (or its error)."""
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline and proc.poll() is None:
        text = log.read_text(errors='replace') if log.exists() else ''
        if 'ws://' in text and 'foxglove://' in text:
            print('\n'.join(line for line in text.splitlines()
                            if 'ws://' in line or 'foxglove' in line.lower()), flush=True)
            return
        time.sleep(0.05)
    print(f'timo twin: the live bridge did not start; see {log}', file=sys.stderr)


def _report(result: dict, args, scenario, mode: str, log_dir: Path,
            final_stamp: int | None) -> dict:
    from timo_bringup.twin import outcome
    from timo_msgs_py import runtime

    arrays = result.pop('arrays')
    t, measurement, _ = arrays if arrays is not None else ([], None, None)
    summary = outcome(t, measurement, scenario.gains.theta_desired) if len(t) else {
        'samples': 0}
    completed = (final_stamp is not None and bool(len(t))
                 and round(float(t[-1]) * 1e9) >= final_stamp)
    wall = result['wall_s']
    diagnostics = result.pop('diagnostics') or {}
    summary.update(completed=completed, layout=args.layout, mode=mode,
                   wall_s=round(wall, 3),
                   cycles_per_s=round(len(t) / wall, 1) if wall > 0 else 0.0,
                   exit_codes=result['exit_codes'], logs=str(log_dir),
                   duplicates=result['duplicates'],
                   stopped_by_signal=runtime.stop_requested.is_set() and not completed
                   and not any(result['exit_codes'].values()))
    for key in ('answered', 'stale_commands', 'fallback_periods', 'refused_commands',
                'lateness_p50_us', 'lateness_p99_us', 'lateness_max_us', 'stale_fraction',
                'diverged'):
        if diagnostics.get(key) not in (None, ''):
            summary[key] = _number(diagnostics[key])
    if result.get('diverged'):
        summary['diverged'] = result['diverged']
    if args.record:
        summary['bag'] = str(Path(args.record))
    if args.outcome:
        Path(args.outcome).parent.mkdir(parents=True, exist_ok=True)
        Path(args.outcome).write_text(json.dumps(summary, indent=2) + '\n')
    if args.json:
        print(json.dumps(summary, indent=2))
    else:
        if completed:
            state = 'completed'
        elif summary['stopped_by_signal']:
            state = 'stopped (signal) after'
        else:
            state = 'DID NOT complete'
        line = (f'timo twin: {state} {summary.get("final_time_s", 0):g} s of simulation in '
                f'{wall:.1f} s wall ({summary["cycles_per_s"]} cycles/s, {args.layout}, '
                f'{mode}); final e = {summary.get("final_angle_error_rad", float("nan")):+.3e}'
                f' rad; tip RMS over the second half '
                f'{summary.get("tip_rms_second_half_m", float("nan")):.3e} m')
        if mode == 'realtime' and 'stale_commands' in summary:
            line += (f'; {summary["stale_commands"]} stale commands ('
                     f'{100 * float(summary.get("stale_fraction", 0)):.3f} %), period start '
                     f'lateness p50 {summary.get("lateness_p50_us", 0):.0f} µs, p99 '
                     f'{summary.get("lateness_p99_us", 0):.0f} µs, max '
                     f'{summary.get("lateness_max_us", 0):.0f} µs')
        where = '' if args.layout == 'composed' else f'; logs in {log_dir}'
        print(line + f'; exit codes {result["exit_codes"]}{where}')
        if summary.get('diverged'):
            print(f'timo twin: {summary["diverged"]}')
    return summary


def _number(text):
    try:
        value = float(text)
    except (TypeError, ValueError):
        return text
    return int(value) if value.is_integer() and 'e' not in str(text) and '.' not in str(
        text) else value
