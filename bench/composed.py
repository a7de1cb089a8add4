"""The one-process twin against the processes layout, in one run on one machine.

``python bench/composed.py [--duration S] [--repeats R] [--realtime-duration S] [--budget]``

Interleaved, ``--repeats`` times (medians reported):

1. the lock-step paper scenario (38000 periods) composed in one process (``twin_container
   plant controller``), and with the recorder in the container (``... recorder``);
2. the same as separate processes (``plant_node`` + ``controller_node``), and with the
   recorder as a third process (SCHED_IDLE, its default);
3. a bare rclpy ping-pong in one process: two nodes on one EventsExecutor exchanging
   JointState messages of the loop's sizes (5 names, 5 + 5 doubles; 3 names, 3 doubles) as
   Python message objects, lock-step, the transport's in-process limit;

then once a real-time run at factor 1 of the whole scenario, composed, with the recorder.
Loop wall times come from the plant's own log (``controller matched`` → ``run finished``),
so process start-up is excluded.  ``--budget`` adds the per-period cost split (plant,
controller, DDS and executor, recorder) from an instrumented in-process run.

Ends with ``RESULT composed_cycles_per_s=<x> processes_cycles_per_s=<y> speedup=<x/y>
pingpong_inprocess_per_s=<z> ratio_inprocess=<x/z> composed_rtf=<19 s / composed wall>
recorder_slowdown=<composed without / with recorder> realtime_stale_fraction=<f>``.
Targets: speedup >= 3, composed_rtf >= 3, ratio_inprocess >= 0.5, recorder_slowdown <= 1.10,
realtime_stale_fraction <= 0.001.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import statistics
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

LOG_TIME = re.compile(r'\[INFO\] \[(\d+\.\d+)\] \[[^\]]*timo_plant\]: (controller matched|run '
                      r'finished)')
REALTIME_END = re.compile(r'run finished at t = \S+ s \((\d+) periods\): (\d+) stale commands .*'
                          r'lateness p50 (\d+) µs, p99 (\d+) µs, max (\d+) µs')

PINGPONG = r'''
import sys, time, rclpy
from rclpy.experimental import EventsExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from timo_msgs_py import convert, runtime
runtime.init()
count = int(sys.argv[1])
qos = QoSProfile(depth=1000, reliability=ReliabilityPolicy.RELIABLE)
ping, echo = rclpy.create_node('ping'), rclpy.create_node('echo')
state = convert.measurement_to_msg([0.1] * 10, 0)
command = convert.command_to_msg([1.0, 2.0, 3.0], 0)
to_echo = ping.create_publisher(JointState, 'bench_state', qos)
to_ping = echo.create_publisher(JointState, 'bench_command', qos)
done = [0]
def on_state(msg):
    command.header.stamp = msg.header.stamp
    to_ping.publish(command)
def on_command(msg):
    done[0] += 1
    if done[0] < count:
        state.header.stamp.nanosec = done[0]
        to_echo.publish(state)
echo.create_subscription(JointState, 'bench_state', on_state, qos)
ping.create_subscription(JointState, 'bench_command', on_command, qos)
executor = EventsExecutor()
executor.add_node(ping); executor.add_node(echo)
while to_echo.get_subscription_count() < 1 or to_ping.get_subscription_count() < 1:
    executor.spin_once(timeout_sec=0.05)
t0 = time.perf_counter()
to_echo.publish(state)
while done[0] < count:
    executor.spin_once(timeout_sec=1.0)
print('PINGPONG', count / (time.perf_counter() - t0), flush=True)
'''


def _loop_wall(log: Path, timeout: float, proc: subprocess.Popen) -> float:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        text = log.read_text(errors='replace') if log.exists() else ''
        marks = {m.group(2): float(m.group(1)) for m in LOG_TIME.finditer(text)}
        if 'run finished' in marks:
            return marks['run finished'] - marks['controller matched']
        if proc.poll() is not None:
            raise RuntimeError(f'exited {proc.returncode}: {text[-2000:]}')
        time.sleep(0.05)
    raise TimeoutError(f'no end of run in {log}')


def run_layout(layout: str, record: bool, duration: float, domain: int, mode: str = 'lockstep'
               ) -> tuple[float, str]:
    """(loop wall s, the plant's log) of one run."""
    from timo_bringup.twin import executable, popen, start_container, start_node, stop_process
    from timo_offline.scenario import PAPER_SCENARIO

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    tmp = Path(tempfile.mkdtemp(prefix='timo_bench_'))
    plant = {'duration': duration, 'mode': mode}
    procs = []
    try:
        if layout == 'composed':
            roles = ['plant', 'controller'] + (['recorder'] if record else [])
            proc, log = start_container(roles, PAPER_SCENARIO, None,
                                        {'timo_plant': plant,
                                         'timo_recorder': {'output': str(tmp / 'bag')}},
                                        env, tmp)
            procs.append(proc)
            watched = proc
        else:
            wait = {'start_subscribers': 2, 'start_listeners': 1} if record else {}
            if record:
                procs.append(popen(executable('recorder') + [
                    '--ros-args', '-p', f'output:={tmp / "bag"}'],
                    open(tmp / 'recorder.log', 'w'), env))
            controller, _ = start_node('controller', PAPER_SCENARIO, None, wait, env, tmp)
            procs.append(controller)
            watched, log = start_node('plant', PAPER_SCENARIO, None, {**plant, **wait}, env, tmp)
            procs.append(watched)
        wall = _loop_wall(log, 120 + 20 * duration, watched)
        return wall, log.read_text(errors='replace')
    finally:
        for proc in procs:
            stop_process(proc, timeout=60.0)


def run_pingpong(count: int, domain: int) -> float:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    out = subprocess.run([sys.executable, '-c', PINGPONG, str(count)], env=env,
                         capture_output=True, text=True, timeout=300)
    match = re.search(r'PINGPONG ([0-9.]+)', out.stdout)
    if not match:
        raise RuntimeError(out.stdout + out.stderr)
    return float(match.group(1))


def budget(periods: int, record: bool) -> dict[str, float]:
    """µs per period of an instrumented in-process run: the plant's and the controller's
    callbacks without their publications, the publications (rclpy + DDS delivery into the
    other node's queue), and the remainder of the cycle (the executor's dispatch)."""
    code = BUDGET.replace('PERIODS', str(periods)).replace('RECORD', str(record))
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=600)
    match = re.search(r'BUDGET (.*)', out.stdout)
    if not match:
        raise RuntimeError(out.stdout[-3000:] + out.stderr[-3000:])
    return {k: float(v) for k, v in (item.split('=') for item in match.group(1).split())}


BUDGET = r'''
import os, tempfile, time
from timo_bringup import container
from timo_msgs_py import intra
from timo_sim_node.plant_node import PlantNode
from timo_controller_node.controller_node import ControllerNode
spent = {'plant': 0.0, 'controller': 0.0, 'publish': 0.0}
clock = time.perf_counter
def timed(cls, name, key):
    original = getattr(cls, name)
    def wrapper(self, data):
        t = clock(); p = spent['publish']
        original(self, data)
        spent[key] += clock() - t - (spent['publish'] - p)
    setattr(cls, name, wrapper)
timed(PlantNode, '_on_command', 'plant')
timed(ControllerNode, '_on_measurement', 'controller')
original_publish = intra.Publisher.publish_bytes
def publish(self, data):
    t = clock(); original_publish(self, data); spent['publish'] += clock() - t
intra.Publisher.publish_bytes = publish
state = {}
def started(nodes, executor):
    state['plant'] = next(n for n in nodes if isinstance(n, PlantNode))
def until():
    plant = state.get('plant')
    if plant is None or not plant._started:
        return False
    if 'start' not in state:
        state['start'] = clock(); state['cpu'] = time.process_time()
    return plant._finished
roles = ['plant', 'controller'] + (['recorder'] if RECORD else [])
bag = os.path.join(tempfile.mkdtemp(), 'bag')
args = ['x', '--ros-args', '--params-file', os.environ['SCENARIO'],
        '-p', 'duration:=%r' % (PERIODS * 5e-4), '-p', 'output:=' + bag]
container.run(roles, args, until=until, on_started=started)
wall = clock() - state['start']
cpu = time.process_time() - state['cpu']
n = PERIODS
print('BUDGET cycle=%.2f plant=%.2f controller=%.2f publish=%.2f process_cpu=%.2f' % (
    wall / n * 1e6, spent['plant'] / n * 1e6, spent['controller'] / n * 1e6,
    spent['publish'] / n * 1e6, cpu / n * 1e6), flush=True)
'''


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--duration', type=float, default=19.0)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--pingpong', type=int, default=20000)
    parser.add_argument('--realtime-duration', type=float, default=19.0)
    parser.add_argument('--budget', action='store_true',
                        help='also the per-period cost split (an instrumented run)')
    args = parser.parse_args()
    cpu = next((line.split(':', 1)[1].strip() for line in open('/proc/cpuinfo')
                if line.startswith('model name')), platform.processor())
    print(f'machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, '
          f'{datetime.now():%Y-%m-%d %H:%M}; load average {os.getloadavg()[0]:.2f}',
          flush=True)
    periods = round(args.duration / 0.5e-3)
    domain = 200 + os.getpid() % 30
    runs: dict[str, list[float]] = {}
    for repeat in range(args.repeats):
        for layout in ('composed', 'processes'):
            for record in (False, True):
                name = layout + ('+recorder' if record else '')
                wall, _ = run_layout(layout, record, args.duration, domain)
                runs.setdefault(name, []).append(periods / wall)
                print(f'[{repeat + 1}/{args.repeats}] {name:19s} {periods} cycles in '
                      f'{wall:6.2f} s = {periods / wall:7.0f} cycles/s', flush=True)
        rate = run_pingpong(args.pingpong, domain)
        runs.setdefault('pingpong', []).append(rate)
        print(f'[{repeat + 1}/{args.repeats}] in-process ping-pong {rate:7.0f} round trips/s',
              flush=True)
    median = {name: statistics.median(rates) for name, rates in runs.items()}
    wall, log = run_layout('composed', True, args.realtime_duration, domain, mode='realtime')
    end = REALTIME_END.search(log)
    if end is None:
        raise RuntimeError(log[-3000:])
    rt_periods, stale, p50, p99, late_max = (int(g) for g in end.groups())
    stale_fraction = stale / rt_periods
    print(f'real time, factor 1, composed + recorder: {rt_periods} periods in {wall:.2f} s '
          f'wall, {stale} stale ({100 * stale_fraction:.3f} %); period start lateness p50 '
          f'{p50} µs, p99 {p99} µs, max {late_max} µs', flush=True)
    if args.budget:
        os.environ['SCENARIO'] = str(Path(__file__).resolve().parent.parent / 'src' /
                                     'timo_bringup' / 'config' / 'paper_scenario.yaml')
        for record in (False, True):
            parts = budget(min(periods, 20000), record)
            rest = parts['cycle'] - parts['plant'] - parts['controller'] - parts['publish']
            print(f'budget per period ({"with" if record else "without"} recorder), µs: '
                  + ', '.join(f'{k} {v:.1f}' for k, v in parts.items())
                  + f"; executor and DDS dispatch {rest:.1f}",
                  flush=True)
    composed, processes = median['composed'], median['processes']
    result = {
        'composed_cycles_per_s': round(composed),
        'processes_cycles_per_s': round(processes),
        'speedup': round(composed / processes, 2),
        'pingpong_inprocess_per_s': round(median['pingpong']),
        'ratio_inprocess': round(composed / median['pingpong'], 2),
        'composed_rtf': round(composed * 0.5e-3, 2),
        'recorder_slowdown': round(composed / median['composed+recorder'], 3),
        'realtime_stale_fraction': round(stale_fraction, 5),
    }
    print('medians (cycles/s): ' + ', '.join(f'{k} {v:.0f}' for k, v in median.items())
          + f"; processes recorder slowdown {processes / median['processes+recorder']:.3f}")
    targets = {'speedup': 3, 'composed_rtf': 3, 'ratio_inprocess': 0.5}
    checks = [f'{k} >= {v}: {"PASS" if result[k] >= v else "MISS"}' for k, v in targets.items()]
    checks.append(f'recorder_slowdown <= 1.10: '
                  f'{"PASS" if result["recorder_slowdown"] <= 1.10 else "MISS"}')
    checks.append(f'realtime_stale_fraction <= 0.001: '
                  f'{"PASS" if stale_fraction <= 0.001 else "MISS"}')
    print('CHECK ' + '; '.join(checks))
    print('RESULT ' + ' '.join(f'{k}={v}' for k, v in result.items()), flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
