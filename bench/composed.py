"""The one-process twin against the processes layout, and real time against the machine's floor,
in one run on one machine.

``python bench/composed.py [--duration S] [--repeats R] [--realtime-duration S] [--budget]
[--levers LIST] [--lever-study] [--skip-lockstep]``

Interleaved, ``--repeats`` times (medians reported):

1. the lock-step paper scenario (38000 periods) composed in one process (``twin_container
   plant controller``), and with the recorder in the container (``... recorder``);
2. the same as separate processes (``plant_node`` + ``controller_node``), and with the
   recorder as a third process (SCHED_IDLE, its default);
3. a bare rclpy ping-pong in one process: two nodes on one EventsExecutor exchanging
   JointState messages of the loop's sizes (5 names, 5 + 5 doubles; 3 names, 3 doubles) as
   Python message objects, lock-step, the transport's in-process limit;

then real time against the machine's floor, each pair back to back, alone and beside a
neighbour:

4. the floor: a bare Python loop on the twin's schedule in a process of its own (period k due
   at t0 + k·Tc, Tc = 0.5 ms, busy-polling, 100 µs of busy work a period, as long as the
   real-time run); a period is missed when its work ends after the next one is due;
5. the twin in real time at factor 1 of the whole scenario, composed, with the recorder in
   the container, with the real-time levers of ``--levers`` (the plant's parameters:
   ``realtime_priority``, ``realtime_cpu``, ``lock_memory``, ``freeze_gc``); its stale
   fraction is the periods whose command did not answer their own measurement;
6. both again beside a neighbour: a ``timo topic echo`` of ``boundary_state`` and ``clock``
   (against the running twin; idle beside the floor, whose schedule is the same) and a CPU
   hog at normal priority pinned to the last CPU.

The steal time of the VM over each measured run is read from ``/proc/stat`` (the hypervisor's
preemptions, which no lever inside the guest can remove), so a noisy run shows for what it
is.  ``--lever-study`` runs the real-time twin once per lever on its own and all together,
alone and with the neighbour, for bench/README.  Loop wall times come from the plant's own
log (``controller matched`` → ``run finished``), so process start-up is excluded.
``--budget`` adds the per-period cost split (plant, controller, DDS and executor, recorder)
from an instrumented in-process run.

Ends with ``RESULT composed_cycles_per_s=<x> processes_cycles_per_s=<y> speedup=<x/y>
pingpong_inprocess_per_s=<z> ratio_inprocess=<x/z> composed_rtf=<19 s / composed wall>
recorder_slowdown=<composed without / with recorder> realtime_stale_fraction=<f>
realtime_floor_fraction=<f> realtime_vs_floor=<stale / floor> steal_fraction=<f>
realtime_neighbour_stale_fraction=<f> realtime_neighbour_floor_fraction=<f>
realtime_neighbour_vs_floor=<x>``.  Targets: speedup >= 3, composed_rtf >= 3,
ratio_inprocess >= 0.5, recorder_slowdown <= 1.10, realtime_vs_floor <= 1.0,
realtime_neighbour_vs_floor <= 1.0.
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


FLOOR = r'''
import gc, sys, time
duration, period, work = float(sys.argv[1]), float(sys.argv[2]), float(sys.argv[3])
count = round(duration / period)
clock = time.perf_counter
late = []
missed = 0
t0 = clock() + 0.1
for k in range(count):
    due = t0 + k * period
    while clock() < due:                    # busy-polling, as the twin's default
        pass
    start = clock()
    while clock() - start < work:           # the period's work
        pass
    end = clock()
    late.append(start - due)
    if end > due + period:
        missed += 1
late.sort()
print('FLOOR missed=%d periods=%d p99_us=%.0f max_us=%.0f' % (
    missed, count, 1e6 * late[int(0.99 * (count - 1))], 1e6 * late[-1]), flush=True)
'''


def cpu_times() -> tuple[int, int]:
    """(steal, total) jiffies of all CPUs so far (/proc/stat; (0, 0) where there is none)."""
    try:
        fields = [int(v) for v in Path('/proc/stat').read_text().split('\n', 1)[0].split()[1:]]
    except (OSError, ValueError):
        return 0, 0
    # user nice system idle iowait irq softirq steal [guest guest_nice: already in user]
    return (fields[7] if len(fields) > 7 else 0), sum(fields[:8])


def steal_since(mark: tuple[int, int]) -> float:
    steal, total = cpu_times()
    return (steal - mark[0]) / max(total - mark[1], 1)


def run_floor(duration: float) -> dict[str, float]:
    """The machine's floor for real time (module docstring, 4): missed fraction, lateness
    p99 and max (µs), the steal fraction over it."""
    mark = cpu_times()
    out = subprocess.run([sys.executable, '-c', FLOOR, str(duration), '0.0005', '0.0001'],
                         capture_output=True, text=True, timeout=120 + 3 * duration)
    match = re.search(r'FLOOR missed=(\d+) periods=(\d+) p99_us=(\d+) max_us=(\d+)', out.stdout)
    if not match:
        raise RuntimeError(out.stdout + out.stderr)
    missed, count, p99, late_max = (int(g) for g in match.groups())
    return {'fraction': missed / count, 'periods': count, 'p99_us': p99,
            'max_us': late_max, 'steal': steal_since(mark)}


class Neighbour:
    """What a user runs beside the twin (module docstring, 6): ``timo topic echo`` of two
    topics and a CPU hog at normal priority on the last CPU; started and stopped here."""

    def __init__(self, domain: int) -> None:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
        timo = [sys.executable, '-m', 'timo_cli.cli', 'topic', 'echo']
        cpu = max(os.sched_getaffinity(0))
        self.procs = [subprocess.Popen(timo + [topic], env=env, stdout=subprocess.DEVNULL,
                                       stderr=subprocess.DEVNULL)
                      for topic in ('/boundary_state', '/clock')]
        self.procs.append(subprocess.Popen(
            [sys.executable, '-c', f'import os\nos.sched_setaffinity(0, {{{cpu}}})\n'
                                   'while True:\n    pass\n']))
        self.cpu = cpu

    def stop(self) -> None:
        for proc in self.procs:
            proc.kill()
        for proc in self.procs:
            proc.wait()


def run_realtime(duration: float, domain: int, levers: dict[str, object]) -> dict[str, float]:
    """The composed real-time twin with the recorder (module docstring, 5): stale fraction,
    lateness p50/p99/max (µs), the steal fraction over it."""
    mark = cpu_times()
    wall, log = run_layout('composed', True, duration, domain, mode='realtime', extra=levers)
    end = REALTIME_END.search(log)
    if end is None:
        raise RuntimeError(log[-3000:])
    periods, stale, p50, p99, late_max = (int(g) for g in end.groups())
    return {'fraction': stale / periods, 'stale': stale, 'periods': periods, 'p50_us': p50,
            'p99_us': p99, 'max_us': late_max, 'steal': steal_since(mark), 'wall': wall,
            'warnings': ' '.join(line.split(']: ', 1)[-1] for line in log.splitlines()
                                 if '[WARN]' in line and 'realtime_' in line)}


def parse_levers(text: str) -> dict[str, object]:
    """``priority=50,cpu=1,lock_memory=1,freeze_gc=1`` → the plant's parameters."""
    names = {'priority': 'realtime_priority', 'cpu': 'realtime_cpu',
             'lock_memory': 'lock_memory', 'freeze_gc': 'freeze_gc'}
    out: dict[str, object] = {}
    for item in filter(None, text.split(',')):
        key, _, value = item.partition('=')
        if key not in names:
            raise SystemExit(f'--levers: {key!r} is not a lever (one of {", ".join(names)})')
        out[names[key]] = (value in ('1', 'true', 'True')) if key in ('lock_memory',
                                                                      'freeze_gc') else int(value)
    return out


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


def run_layout(layout: str, record: bool, duration: float, domain: int, mode: str = 'lockstep',
               extra: dict[str, object] | None = None) -> tuple[float, str]:
    """(loop wall s, the plant's log) of one run; ``extra``: more plant parameters."""
    from timo_bringup.twin import executable, popen, start_container, start_node, stop_process
    from timo_offline.scenario import PAPER_SCENARIO

    env = dict(os.environ, ROS_DOMAIN_ID=str(domain))
    tmp = Path(tempfile.mkdtemp(prefix='timo_bench_'))
    plant = {'duration': duration, 'mode': mode, **(extra or {})}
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
    parser.add_argument('--levers', default=DEFAULT_LEVERS,
                        help='real-time levers of the real-time runs (default '
                        f'{DEFAULT_LEVERS!r}; names: priority, cpu, lock_memory, freeze_gc)')
    parser.add_argument('--lever-study', action='store_true',
                        help='also each lever on its own and all together, alone and with '
                        'the neighbour')
    parser.add_argument('--skip-lockstep', action='store_true',
                        help='only the real-time part (no lock-step runs, no ping-pong)')
    args = parser.parse_args()
    levers = parse_levers(args.levers)
    cpu = next((line.split(':', 1)[1].strip() for line in open('/proc/cpuinfo')
                if line.startswith('model name')), platform.processor())
    print(f'machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, '
          f'{datetime.now():%Y-%m-%d %H:%M}; load average {os.getloadavg()[0]:.2f}',
          flush=True)
    periods = round(args.duration / 0.5e-3)
    domain = 200 + os.getpid() % 30
    runs: dict[str, list[float]] = {}
    for repeat in range(0 if args.skip_lockstep else args.repeats):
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
    realtime = realtime_against_floor(args.realtime_duration, domain, levers)
    if args.lever_study:
        lever_study(args.realtime_duration, domain)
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
    result: dict[str, object] = {}
    if not args.skip_lockstep:
        composed, processes = median['composed'], median['processes']
        result.update({
            'composed_cycles_per_s': round(composed),
            'processes_cycles_per_s': round(processes),
            'speedup': round(composed / processes, 2),
            'pingpong_inprocess_per_s': round(median['pingpong']),
            'ratio_inprocess': round(composed / median['pingpong'], 2),
            'composed_rtf': round(composed * 0.5e-3, 2),
            'recorder_slowdown': round(composed / median['composed+recorder'], 3),
        })
        print('medians (cycles/s): ' + ', '.join(f'{k} {v:.0f}' for k, v in median.items())
              + f"; processes recorder slowdown {processes / median['processes+recorder']:.3f}")
    result.update(realtime)
    checks = []
    if not args.skip_lockstep:
        targets = {'speedup': 3, 'composed_rtf': 3, 'ratio_inprocess': 0.5}
        checks = [f'{k} >= {v}: {"PASS" if result[k] >= v else "MISS"}'
                  for k, v in targets.items()]
        checks.append(f'recorder_slowdown <= 1.10: '
                      f'{"PASS" if result["recorder_slowdown"] <= 1.10 else "MISS"}')
    for key in ('realtime_vs_floor', 'realtime_neighbour_vs_floor'):
        checks.append(f'{key} <= 1.0: {"PASS" if result[key] <= 1.0 else "MISS"}')
    print('CHECK ' + '; '.join(checks))
    print('RESULT ' + ' '.join(f'{k}={v}' for k, v in result.items()), flush=True)
    return 0


#: The levers of the real-time runs unless --levers says otherwise (what bench/README's lever
#: study kept): see timo_msgs_py.realtime.
DEFAULT_LEVERS = 'priority=50,cpu=1,lock_memory=1,freeze_gc=1'
#: Each lever on its own, and all together (--lever-study).
STUDY = (('none', 'freeze_gc=0'), ('freeze_gc', 'freeze_gc=1'),
         ('cpu', 'cpu=1,freeze_gc=0'), ('priority', 'priority=50,freeze_gc=0'),
         ('lock_memory', 'lock_memory=1,freeze_gc=0'),
         ('all', 'priority=50,cpu=1,lock_memory=1,freeze_gc=1'))


def _ratio(twin: dict, floor: dict) -> float:
    """The twin's stale fraction over the floor loop's miss fraction; a floor that missed
    nothing is read as one missed period of its run (its resolution: no division by zero)."""
    return round(twin['fraction'] / max(floor['fraction'], 1 / floor['periods']), 2)


def realtime_against_floor(duration: float, domain: int, levers: dict[str, object]
                           ) -> dict[str, object]:
    """Floor then twin, alone, then both beside the neighbour (module docstring, 4-6)."""
    out: dict[str, object] = {}
    for label, key in (('alone', 'realtime'), ('neighbour', 'realtime_neighbour')):
        neighbour = Neighbour(domain) if label == 'neighbour' else None
        try:
            floor = run_floor(duration)
            twin = run_realtime(duration, domain, levers)
        finally:
            if neighbour is not None:
                neighbour.stop()
        print(f'real time {label}: floor missed {100 * floor["fraction"]:.3f} % (lateness p99 '
              f'{floor["p99_us"]:.0f} µs, max {floor["max_us"]:.0f} µs; steal '
              f'{100 * floor["steal"]:.1f} %); twin {twin["stale"]} of {twin["periods"]} stale '
              f'({100 * twin["fraction"]:.3f} %; lateness p50 {twin["p50_us"]:.0f} µs, p99 '
              f'{twin["p99_us"]:.0f} µs, max {twin["max_us"]:.0f} µs; steal '
              f'{100 * twin["steal"]:.1f} %)' + (f'; {twin["warnings"]}' if twin['warnings']
                                                  else ''), flush=True)
        out[f'{key}_stale_fraction'] = round(twin['fraction'], 5)
        if label == 'alone':
            out['realtime_floor_fraction'] = round(floor['fraction'], 5)
            out['realtime_vs_floor'] = _ratio(twin, floor)
            out['steal_fraction'] = round(max(floor['steal'], twin['steal']), 4)
        else:
            out['realtime_neighbour_floor_fraction'] = round(floor['fraction'], 5)
            out['realtime_neighbour_vs_floor'] = _ratio(twin, floor)
            out['neighbour_steal_fraction'] = round(max(floor['steal'], twin['steal']), 4)
    return out


def lever_study(duration: float, domain: int) -> None:
    """Each lever on its own and all together, alone and beside the neighbour; a floor run
    beside each pair (bench/README)."""
    for label in ('alone', 'neighbour'):
        neighbour = Neighbour(domain) if label == 'neighbour' else None
        try:
            for name, text in STUDY:
                floor = run_floor(duration)
                twin = run_realtime(duration, domain, parse_levers(text))
                print(f'lever study, {label}, {name:11s}: stale {100 * twin["fraction"]:.3f} % '
                      f'(p99 {twin["p99_us"]:.0f} µs, max {twin["max_us"]:.0f} µs, steal '
                      f'{100 * twin["steal"]:.1f} %) against floor '
                      f'{100 * floor["fraction"]:.3f} % (steal {100 * floor["steal"]:.1f} %): '
                      f'ratio {_ratio(twin, floor)}', flush=True)
        finally:
            if neighbour is not None:
                neighbour.stop()


if __name__ == '__main__':
    sys.exit(main())
