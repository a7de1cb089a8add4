"""Lock-step closed loop over DDS against the transport's own limit, in one run.

``python bench/closed_loop.py [--duration S] [--pingpong N]``

1. The paper scenario (38000 periods by default) in lock-step: ``plant_node`` and
   ``controller_node`` as two processes, started like ``timo twin`` does, for each executor
   (``TIMO_EXECUTOR=events``, the default, and ``single``); the loop's wall time is read from
   the plant's own log (``controller matched`` → ``run finished``), so start-up is excluded.
2. The same with a third process listening to every twin topic (what a recorder adds).
3. A bare rclpy ping-pong between two processes with messages of the same sizes
   (bench/pingpong.py, EventsExecutor), the transport's limit on this machine.

Ends with ``RESULT cycles_per_s=<x> pingpong_per_s=<y> ratio=<x/y> scenario_wall_s=<s>`` for
the default executor without a listener.  Targets: ratio >= 0.7, the 38000-cycle scenario in
<= 10 s of wall time.
"""
from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from datetime import datetime
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'

LOG_TIME = re.compile(r'\[INFO\] \[(\d+\.\d+)\] \[[^\]]*timo_plant\]: (controller matched|run '
                      r'finished)')

LISTENER = r'''
import sys, time, rclpy
from rclpy.qos import QoSProfile
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker
from diagnostic_msgs.msg import DiagnosticArray
from timo_msgs_py import topics, runtime
types = {'sensor_msgs/msg/JointState': JointState, 'rosgraph_msgs/msg/Clock': Clock,
         'visualization_msgs/msg/Marker': Marker,
         'diagnostic_msgs/msg/DiagnosticArray': DiagnosticArray}
rclpy.init()
node = rclpy.create_node('bench_listener')
counts = {}
for name, (type_name, qos) in topics.TOPICS.items():
    deep = QoSProfile(depth=100000, reliability=qos.reliability, durability=qos.durability)
    counts[name] = 0
    node.create_subscription(types[type_name], name,
                             lambda m, n=name: counts.__setitem__(n, counts[n] + 1), deep)
print('READY', flush=True)
from rclpy.executors import ExternalShutdownException
try:
    runtime.spin(node)
except (KeyboardInterrupt, ExternalShutdownException):
    pass
print(counts, flush=True)
'''


def run_loop(duration: float, executor: str, listener: bool, domain: int) -> float:
    """Wall seconds of the lock-step loop, from the plant's log."""
    from timo_bringup.twin import start_node, stop_process
    from timo_offline.scenario import PAPER_SCENARIO
    env = dict(os.environ, ROS_DOMAIN_ID=str(domain), TIMO_EXECUTOR=executor)
    log_dir = Path(tempfile.mkdtemp(prefix='timo_bench_'))
    procs = []
    try:
        subscribers = 1
        if listener:
            lst = subprocess.Popen([sys.executable, '-c', LISTENER], env=env,
                                   stdout=subprocess.PIPE, text=True)
            procs.append(lst)
            assert lst.stdout.readline().strip() == 'READY'
            subscribers = 2
        controller, _ = start_node('controller', PAPER_SCENARIO, env=env, log_dir=log_dir)
        procs.append(controller)
        plant, log = start_node('plant', PAPER_SCENARIO,
                                parameters={'duration': duration,
                                            'start_subscribers': subscribers},
                                env=env, log_dir=log_dir)
        procs.append(plant)
        deadline = time.monotonic() + 60 + 30 * duration
        while time.monotonic() < deadline:
            marks = dict((m.group(2), float(m.group(1)))
                         for m in LOG_TIME.finditer(log.read_text()))
            if 'run finished' in marks:
                return marks['run finished'] - marks['controller matched']
            time.sleep(0.1)
        raise TimeoutError(f'loop did not finish; see {log_dir}')
    finally:
        for proc in reversed(procs):
            stop_process(proc)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--duration', type=float, default=19.0)
    parser.add_argument('--pingpong', type=int, default=5000)
    args = parser.parse_args()
    from pingpong import measure_pingpong

    cpu = next((line.split(':', 1)[1].strip() for line in open('/proc/cpuinfo')
                if line.startswith('model name')), platform.processor())
    print(f'machine: {cpu}, {os.cpu_count()} cores, Python {platform.python_version()}, '
          f'{datetime.now():%Y-%m-%d %H:%M}')
    periods = round(args.duration / 0.5e-3)
    domain = 200 + os.getpid() % 30
    results = {}
    for executor in ('events', 'single'):
        for listener in (False, True):
            wall = run_loop(args.duration, executor, listener, domain)
            results[(executor, listener)] = wall
            print(f'loop  executor={executor:6s} listener={"yes" if listener else "no ":3s} '
                  f'{periods} cycles in {wall:6.2f} s = {periods / wall:7.0f} cycles/s '
                  f'(real-time factor {args.duration / wall:.2f})')
    os.environ['ROS_DOMAIN_ID'] = str(domain)
    pingpong = measure_pingpong(args.pingpong, 'events')
    print(f'pingpong (EventsExecutor, same message sizes): {pingpong:.0f} round trips/s')
    wall = results[('events', False)]
    cycles = periods / wall
    ratio = cycles / pingpong
    print(f'CHECK ratio >= 0.7: {"PASS" if ratio >= 0.7 else "MISS"} ({ratio:.2f}); '
          f'scenario <= 10 s: {"PASS" if wall * 19.0 / args.duration <= 10 else "MISS"} '
          f'({wall * 19.0 / args.duration:.1f} s for 19 s)')
    print(f'RESULT cycles_per_s={cycles:.0f} pingpong_per_s={pingpong:.0f} ratio={ratio:.2f} '
          f'scenario_wall_s={wall:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
