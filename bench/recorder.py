"""Benchmark of the recorder (timo_recorder): throughput and what it costs the loop.

Sections (each in a DDS domain and a namespace of its own, real processes):

1. lock-step loop, full rate, six set-ups run in turn ``--repeats`` times (interleaved, so a
   burst of outside load hits all of them): plant + controller alone (start_subscribers 1);
   with the recorder at its default CPU priority ``idle`` (SCHED_IDLE), started first
   (start_subscribers 2); the same recording only boundary_state and command
   (``topics``: then it is the only reader of no topic); with the recorder at
   ``cpu_priority:=normal``; and, in the pinned
   layout (:data:`PINNED`, ``cpu_affinity`` of each process), the loop alone and with the
   idle recorder.  The loop's cycles/s from the plant's log stamps ("starting the run" → "run
   finished"), the recorder's messages/s and MB/s (payload bytes over the run's wall time),
   drops from its report.
2. publish cost: one process publishes a disturbance message every 0.4 ms (about the loop's
   period) with 0, 1 and 2 idle-priority reader processes; the mean time of ``publish()``
   tells what a first and a further reader cost the writer.
3. flood: one publisher sends ``--flood`` small JointState messages as fast as rclpy can on a
   reliable twin topic; the recorder's receive rate (first to last receive wall time in the bag)
   and how many arrived.

Every process of the bench (nodes, recorder, the publish-cost and flood scripts) starts ROS
through ``timo_msgs_py.runtime.init``, i.e. with the twin's Fast DDS shared-memory sizing.

Two processes in lock-step on two cores run at a rate that varies by ±20 % from one start to
the next (where the scheduler puts their threads), so the figures are medians over the
repeats.  Ends with ``RESULT record_msgs_per_s=<x> loop_slowdown=<ratio>
loop_slowdown_pinned=<ratio> loop_slowdown_normal=<ratio> loop_slowdown_loop_topics=<ratio>``:
record_msgs_per_s is the median
rate of the default recorder at full lock-step rate, loop_slowdown = median cycles/s without /
median with the default recorder, loop_slowdown_pinned the same in the pinned layout (both
runs pinned), loop_slowdown_normal for cpu_priority normal.  Targets: no drops at full rate,
loop_slowdown <= 1.10.
Usage: ``.venv/bin/python bench/recorder.py [--duration 3] [--repeats 5] [--flood 50000]``.
"""
from __future__ import annotations

import argparse
import os
import re
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
for sub in ('timo_msgs_py', 'timo_sim_node', 'timo_controller_node', 'timo_bringup',
            'timo_recorder'):
    sys.path.insert(0, str(REPO / 'src' / sub))
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

from timo_bringup.twin import start_node, stop_process  # noqa: E402
from timo_offline.scenario import PAPER_SCENARIO  # noqa: E402

#: The recorder's ``topics`` in the set-up that records only what the loop's own nodes read
#: (it then adds a second reader to two topics and is the only reader of none).
LOOP_TOPICS = 'boundary_state,command'
STAMP = re.compile(r'\[(\d+\.\d+)\]')
_CPUS = sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else [0]
#: The pinned layout: plant and controller on CPUs of their own, the (SCHED_IDLE) recorder on
#: the controller's CPU, where its wake-ups by the controller are local and it fills the time
#: the controller waits for the plant.
PINNED = {'plant': str(_CPUS[0]), 'controller': str(_CPUS[-1]), 'recorder': str(_CPUS[-1])}


def _env(domain: int) -> dict:
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
               PYTHONUNBUFFERED='1')
    return env


def _wait(path: Path, text: str, timeout: float) -> str | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            for line in path.read_text(errors='replace').splitlines():
                if text in line:
                    return line
        time.sleep(0.02)
    return None


def _recorder(bag: Path, env, log: Path, ns: str, priority: str = 'idle',
              cpus: str = '', topics: str = '') -> subprocess.Popen:
    exe = shutil.which('recorder') or str(Path(sys.executable).parent / 'recorder')
    extra = os.environ.get('BENCH_RECORDER_PARAMS', '').split() + [f'cpu_priority:={priority}']
    if cpus:
        extra.append(f'cpu_affinity:={cpus}')
    if topics:
        extra.append(f'topics:={topics}')
    proc = subprocess.Popen([exe, '--ros-args', '-r', f'__ns:={ns}', '-p', f'output:={bag}']
                            + [a for p in extra for a in ('-p', p)],
                            stdout=open(log, 'w'), stderr=subprocess.STDOUT, env=env)
    if _wait(log, 'recording', 30) is None:
        raise RuntimeError(log.read_text())
    return proc


def _report(log: Path, bag: Path) -> dict:
    """The recorder's report from the bag's metadata.yaml (once the recorder logged it)."""
    if _wait(log, 'drops:', 30) is None:
        raise RuntimeError(log.read_text())
    from timo_recorder.record_node import read_report
    return read_report(bag)


def loop_run(tmp: Path, domain: int, duration: float, record: str | None,
             pinned: bool = False, topics: str = '') -> dict:
    """One lock-step run; ``record``: None (no recorder) or the recorder's cpu_priority;
    ``pinned``: the layout of :data:`PINNED` (cpu_affinity of each process); ``topics``: the
    recorder's ``topics`` parameter ('': all)."""
    env, ns = _env(domain), f'/bench{domain}'
    tmp.mkdir(parents=True, exist_ok=True)
    layout = PINNED if pinned else {}
    procs = []
    rec = None
    try:
        if record:
            rec = _recorder(tmp / 'bag', env, tmp / 'recorder.log', ns, record,
                            layout.get('recorder', ''), topics)
        subs = 2 if record else 1
        wait = {'start_subscribers': subs, 'start_listeners': 1 if record and not topics else 0}
        ctl, _ = start_node('controller', PAPER_SCENARIO, ns, wait
                            | ({'cpu_affinity': layout['controller']} if layout else {}),
                            env=env, log_dir=tmp)
        plant, plant_log = start_node('plant', PAPER_SCENARIO, ns,
                                      {**wait, 'duration': duration}
                                      | ({'cpu_affinity': layout['plant']} if layout else {}),
                                      env=env, log_dir=tmp)
        procs += [ctl, plant]
        start = _wait(plant_log, 'starting the run', 60)
        end = _wait(plant_log, 'run finished', 60 + 30 * duration)
        if start is None or end is None:
            raise RuntimeError(plant_log.read_text())
        wall = float(STAMP.search(end).group(1)) - float(STAMP.search(start).group(1))
        out = {'wall_s': wall, 'cycles_per_s': round(duration / 5e-4) / wall}
        if rec is not None:
            rec.send_signal(signal.SIGINT)
            rec.wait(timeout=30)
            report = _report(tmp / 'recorder.log', tmp / 'bag')
            from timo_recorder.bag_reader import open_bag
            with open_bag(tmp / 'bag') as bag:
                payload = sum(len(m.data) for m in bag.messages())
            out.update(messages=report['message_count'], drops=report['drops'],
                       msgs_per_s=report['message_count'] / wall,
                       mb_per_s=payload / wall / 1e6, counts=report['counts'])
        return out
    finally:
        for proc in ([rec] if rec else []) + procs:
            stop_process(proc, timeout=5)


def flood_run(tmp: Path, domain: int, count: int) -> dict:
    env, ns = _env(domain), f'/flood{domain}'
    tmp.mkdir(parents=True, exist_ok=True)
    rec = _recorder(tmp / 'bag', env, tmp / 'recorder.log', ns)
    code = f'''
import time, rclpy
from sensor_msgs.msg import JointState
from timo_msgs_py import runtime, topics
runtime.init()
node = rclpy.create_node('flood', namespace={ns!r})
pub = node.create_publisher(JointState, topics.DISTURBANCE, topics.CONTROL_QOS)
deadline = time.monotonic() + 20
while pub.get_subscription_count() < 1 and time.monotonic() < deadline:
    time.sleep(0.01)
msg = JointState(name=['a'], effort=[0.0])
t0 = time.perf_counter()
for k in range({count}):
    msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(k * 500000, 1000000000)
    pub.publish(msg)
print('PUBLISHED', {count} / (time.perf_counter() - t0), flush=True)
time.sleep(1.0)
'''
    try:
        out = subprocess.run([sys.executable, '-c', code], env=env, capture_output=True,
                             text=True, timeout=120)
        published_rate = float(out.stdout.split('PUBLISHED')[1].split()[0])
        time.sleep(0.5)
        rec.send_signal(signal.SIGINT)
        rec.wait(timeout=60)
        report = _report(tmp / 'recorder.log', tmp / 'bag')
        from timo_recorder.bag_reader import open_bag
        with open_bag(tmp / 'bag') as bag:
            received = sum(1 for _ in bag.messages(topics=[f'{ns}/disturbance']))
            payload = sum(len(m.data) for m in bag.messages(topics=[f'{ns}/disturbance']))
        # the bag's publish time is its log time (the stamps): the rate is the publisher's,
        # over the messages that arrived
        span = count / published_rate
        return {'published': count, 'publish_rate': published_rate,
                'received': received, 'msgs_per_s': received / span,
                'mb_per_s': payload / span / 1e6, 'lost_events': report['lost_events']}
    finally:
        stop_process(rec, timeout=5)


_READER = r"""
import os, sys, time
if hasattr(os, 'SCHED_IDLE'):
    os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))       # as the recorder
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.experimental import EventsExecutor
from sensor_msgs.msg import JointState
from timo_msgs_py import runtime, topics
runtime.init()
node = rclpy.create_node(f'reader{os.getpid()}', namespace=sys.argv[1])
node.create_subscription(JointState, topics.DISTURBANCE, lambda data: None,
                         topics.CONTROL_QOS, raw=True)
executor = EventsExecutor()
executor.add_node(node)
print('ready', flush=True)
end = time.monotonic() + float(sys.argv[2])
try:
    while time.monotonic() < end:
        executor.spin_once(timeout_sec=0.1)
except (KeyboardInterrupt, ExternalShutdownException):      # the bench's SIGINT: stop
    pass
"""
_WRITER = r"""
import sys, time, rclpy
from sensor_msgs.msg import JointState
from timo_msgs_py import convert, runtime, topics
runtime.init()
node = rclpy.create_node('writer', namespace=sys.argv[1])
pub = node.create_publisher(JointState, topics.DISTURBANCE, topics.CONTROL_QOS)
readers = int(sys.argv[2])
deadline = time.monotonic() + 20
while pub.get_subscription_count() < readers and time.monotonic() < deadline:
    time.sleep(0.01)
time.sleep(0.5)
msg = JointState()
spent = 0.0
count = 6000
for k in range(count):
    convert.disturbance_to_msg([0.1, 0.2, 0.3], k * 500000, msg)
    start = time.perf_counter()
    pub.publish(msg)
    spent += time.perf_counter() - start
    while time.perf_counter() - start < 0.0004:                      # about the loop's period
        pass
print(spent / count * 1e6, flush=True)
"""


def publish_cost(domain: int, readers: int) -> float:
    """Mean µs of one publish() of a disturbance message (CONTROL_QOS) every 0.4 ms, with
    ``readers`` idle-priority reader processes."""
    env, ns = _env(domain), f'/cost{domain}'
    procs = [subprocess.Popen([sys.executable, '-c', _READER, ns, '40'], env=env,
                              stdout=subprocess.PIPE, text=True) for _ in range(readers)]
    try:
        for proc in procs:
            proc.stdout.readline()
        out = subprocess.run([sys.executable, '-c', _WRITER, ns, str(readers)], env=env,
                             capture_output=True, text=True, timeout=120)
        return float(out.stdout.split()[0])
    finally:
        for proc in procs:                  # SIGINT: a normal exit, no files left in /dev/shm
            proc.send_signal(signal.SIGINT)
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--duration', type=float, default=3.0, help='simulated s per loop run')
    parser.add_argument('--repeats', type=int, default=5)
    parser.add_argument('--flood', type=int, default=50_000)
    parser.add_argument('--domain', type=int, default=60 + os.getpid() % 5)
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix='timo_bench_recorder_'))
    setups = {'without': (None, False, ''), 'idle': ('idle', False, ''),
              'loop-topics': ('idle', False, LOOP_TOPICS),
              'normal': ('normal', False, ''),
              'pinned': (None, True, ''), 'pinned+idle': ('idle', True, '')}
    print(f'recorder benchmark: lock-step {args.duration} s simulated '
          f'({round(args.duration / 5e-4)} periods) x {args.repeats} x {len(setups)} set-ups, '
          f'flood {args.flood}; cpus {os.cpu_count()}', flush=True)
    runs: dict[str, list[dict]] = {name: [] for name in setups}
    for k in range(args.repeats):
        line = [f'  run {k}:']
        for name, (priority, pinned, topics) in setups.items():
            result = loop_run(tmp / f'{name}{k}', args.domain, args.duration, priority, pinned,
                              topics)
            runs[name].append(result)
            line.append(f'{name} {result["cycles_per_s"]:5.0f}')
            if priority:
                line[-1] += f' (drops {result["drops"]})'
        print(' | '.join(line), flush=True)
    median = {name: statistics.median(r['cycles_per_s'] for r in rs) for name, rs in runs.items()}
    reference = {'idle': 'without', 'loop-topics': 'without', 'normal': 'without',
                 'pinned+idle': 'pinned'}
    for name, rs in runs.items():
        values = [r['cycles_per_s'] for r in rs]
        base = reference.get(name)
        print(f'loop {name:>11}: median {median[name]:5.0f} cycles/s (min {min(values):5.0f}, '
              f'max {max(values):5.0f})' + ('' if base is None else
                                             f', slowdown {median[base] / median[name]:.3f}'
                                             f' vs {base}'))
    slowdown = median['without'] / median['idle']
    slowdown_normal = median['without'] / median['normal']
    slowdown_pinned = median['pinned'] / median['pinned+idle']
    slowdown_loop_topics = median['without'] / median['loop-topics']
    drops = sum(r['drops'] for name in ('idle', 'loop-topics', 'normal', 'pinned+idle')
                for r in runs[name])
    rate = statistics.median(r['msgs_per_s'] for r in runs['idle'])
    mb = statistics.median(r['mb_per_s'] for r in runs['idle'])
    print(f'recorder (idle) at full rate: {rate:.0f} msg/s, {mb:.2f} MB/s, '
          f'{runs["idle"][0]["messages"]} messages per run; pinned layout {PINNED}')
    print(f'CHECK loop slowdown with the recorder {slowdown:.3f} <= 1.10: '
          f'{"PASS" if slowdown <= 1.10 else "MISS"} (pinned layout: {slowdown_pinned:.3f}; '
          f'cpu_priority normal: {slowdown_normal:.3f}; recording only {LOOP_TOPICS}: '
          f'{slowdown_loop_topics:.3f})')
    print(f'CHECK drops at full rate {drops} == 0: {"PASS" if drops == 0 else "MISS"}')
    print(f'topic mix of one recorded run: {runs["idle"][0]["counts"]}')
    costs: dict[int, list[float]] = {0: [], 1: [], 2: []}
    for _ in range(3):
        for readers in costs:
            costs[readers].append(publish_cost(args.domain, readers))
    cost = {k: statistics.median(v) for k, v in costs.items()}
    first, further = cost[1] - cost[0], cost[2] - cost[1]
    print(f'publish() of one message every 0.4 ms: {cost[0]:.1f} us with no reader, '
          f'{cost[1]:.1f} with one, {cost[2]:.1f} with two (idle-priority reader processes): '
          f'the first reader costs the writer {first:.1f} us, a further one {further:.1f} us')
    per_period = 3 * first + 2 * further
    print(f'  the recorder is the only reader of disturbance, clock and controller_state and a '
          f'second reader of boundary_state and command: ~{per_period:.0f} us more per period; '
          f'measured {1e6 / median["idle"] - 1e6 / median["without"]:.0f} us')
    flood = flood_run(tmp / 'flood', args.domain, args.flood)
    print(f'flood: published {flood["published"]} at {flood["publish_rate"]:.0f} msg/s, '
          f'recorded {flood["received"]} at {flood["msgs_per_s"]:.0f} msg/s '
          f'({flood["mb_per_s"]:.2f} MB/s), lost events {flood["lost_events"]}')
    shutil.rmtree(tmp, ignore_errors=True)
    from timo_msgs_py import fastdds
    fastdds.remove_zombies(min_age_s=2.0)     # of processes stopped the hard way
    print(f'RESULT record_msgs_per_s={rate:.0f} loop_slowdown={slowdown:.3f} '
          f'loop_slowdown_pinned={slowdown_pinned:.3f} loop_slowdown_normal={slowdown_normal:.3f} '
          f'loop_slowdown_loop_topics={slowdown_loop_topics:.3f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
