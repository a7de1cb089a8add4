"""Benchmark of the live view (timo_live): what a bridge with one connected client costs the loop.

The lock-step paper scenario (``--duration`` s of simulation) is run with and without the
bridge, and with the bridge one client (a separate process speaking ``foxglove.sdk.v1``,
:class:`timo_live.probe_client.ProbeClient`) subscribed to every channel, reading all it gets.
Same layout, same run, ``--repeats`` times interleaved (medians):

* ``processes``: plant and controller as two processes (the bringup's), the bridge as a third
  (the ``live_bridge`` executable, SCHED_IDLE by default), raw DDS readers.
* ``composed_dds``: plant, controller (unchanged ``PlantNode()``, ``ControllerNode()``) and the
  bridge as three nodes of one process on one EventsExecutor driven by ``spin_once``
  (shared/FINDINGS: ``spin()`` busy-loops and ignores signals); the bridge's readers are
  in-process DDS readers.
* ``composed_intra``: the same process, the bridge fed by the intra-process hand-off of the
  nodes' publications (:class:`timo_msgs_py.intra.Publisher`; ``in_process_roles`` plant and
  controller: no DDS reader on the handed-off topics), as in ``twin_container plant
  controller live``.  This is the composed layout of the target.

The bridge thins as it does by default: every periodic topic at most ``max_rate_hz`` = 60
messages a second of wall time, the newest (``--thinning simulation`` for the simulation-time
grid of 60 Hz instead, as before issue 18, with which the client gets several hundred
messages a second per topic in lock-step).

The loop's rate: the plant log's "starting the run" → "run finished" (processes), or the wall
time from the plant's start to its last period (composed).  The client's drops: messages the
bridge sent towards the client (its per-subscription count) minus messages the client
received, after the run has drained.

Ends with ``RESULT live_slowdown=<ratio> forwarded_msgs_per_s=<n> client_drops=<n>`` for the
composed_intra layout (target live_slowdown <= 1.05), then the same figures of the other
layouts as ``live_slowdown_processes=...`` etc.
Usage: ``.venv/bin/python bench/live.py [--duration 6] [--repeats 3] [--layouts ...]``.
"""
from __future__ import annotations

import argparse
import json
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
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

STAMP = re.compile(r'\[(\d+\.\d+)\]')
URL = re.compile(r'Foxglove live view: (ws://\S+)')
LAYOUTS = ('processes', 'composed_dds', 'composed_intra')


def _thinning() -> str:
    """The bridge's thinning of this run (``--thinning``, handed to subprocesses)."""
    return os.environ.get('BENCH_LIVE_THINNING', 'wall')


def _env(domain: int) -> dict:
    return dict(os.environ, ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST',
                PYTHONUNBUFFERED='1')


def _wait(path: Path, pattern, timeout: float) -> str | None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists():
            for line in path.read_text(errors='replace').splitlines():
                if (pattern.search(line) if isinstance(pattern, re.Pattern) else pattern in line):
                    return line
        time.sleep(0.02)
    return None


def _scenario(tmp: Path, duration: float, **plant) -> Path:
    import yaml

    from timo_offline.scenario import PAPER_SCENARIO, set_value
    document = yaml.safe_load(PAPER_SCENARIO.read_text())
    set_value(document, 'timo_plant', 'duration', float(duration))
    for key, value in plant.items():
        set_value(document, 'timo_plant', key, value)
    path = tmp / 'scenario.yaml'
    path.write_text(yaml.safe_dump(document))
    return path


# --- the client process --------------------------------------------------------------------

def client_main(url: str, out: Path) -> int:
    """Subscribe to every channel, read everything; on SIGTERM write the counts to ``out``."""
    from timo_live.probe_client import ProbeClient
    stop = {'now': False}
    signal.signal(signal.SIGTERM, lambda *_: stop.update(now=True))
    client = ProbeClient(url, keep=False)
    client.wait(lambda: len(client.channels) >= 10, 10.0)
    client.subscribe()
    time.sleep(0.3)
    (out.parent / (out.name + '.ready')).write_text('ready')
    while not stop['now']:
        time.sleep(0.05)
    out.write_text(json.dumps({'received': sum(client.counts.values()),
                               'by_subscription': dict(client.counts)}))
    client.close()
    return 0


def _start_client(url: str, tmp: Path, env) -> tuple[subprocess.Popen, Path]:
    out = tmp / 'client.json'
    proc = subprocess.Popen([sys.executable, __file__, 'client', url, str(out)], env=env,
                            stdout=open(tmp / 'client.log', 'w'), stderr=subprocess.STDOUT)
    ready = out.parent / (out.name + '.ready')
    deadline = time.monotonic() + 30
    while not ready.exists():
        if time.monotonic() > deadline or proc.poll() is not None:
            raise RuntimeError((tmp / 'client.log').read_text())
        time.sleep(0.02)
    return proc, out


def _stop_client(proc: subprocess.Popen, out: Path) -> int:
    proc.send_signal(signal.SIGTERM)
    proc.wait(timeout=20)
    return json.loads(out.read_text())['received']


# --- processes layout ------------------------------------------------------------------------

def processes_run(tmp: Path, domain: int, duration: float, live: bool) -> dict:
    from timo_bringup.twin import start_node, stop_process
    env, ns = _env(domain), f'/live{domain}'
    tmp.mkdir(parents=True, exist_ok=True)
    scenario = _scenario(tmp, duration)
    procs, bridge, client = [], None, None
    try:
        if live:
            exe = shutil.which('live_bridge') or str(Path(sys.executable).parent / 'live_bridge')
            bridge = subprocess.Popen([exe, '--ros-args', '-r', f'__ns:={ns}', '-p', 'port:=0',
                                       '-p', f'thinning:={_thinning()}'],
                                      stdout=open(tmp / 'bridge.log', 'w'),
                                      stderr=subprocess.STDOUT, env=env)
            line = _wait(tmp / 'bridge.log', URL, 30)
            if line is None:
                raise RuntimeError((tmp / 'bridge.log').read_text())
            client, client_out = _start_client(URL.search(line).group(1), tmp, env)
        wait = {'start_subscribers': 2 if live else 1, 'start_listeners': 1 if live else 0}
        ctl, _ = start_node('controller', scenario, ns, wait, env=env, log_dir=tmp)
        plant, plant_log = start_node('plant', scenario, ns, wait, env=env, log_dir=tmp)
        procs += [ctl, plant]
        start = _wait(plant_log, 'starting the run', 60)
        end = _wait(plant_log, 'run finished', 60 + 30 * duration)
        if start is None or end is None:
            raise RuntimeError(plant_log.read_text())
        wall = float(STAMP.search(end).group(1)) - float(STAMP.search(start).group(1))
        out = {'wall_s': wall, 'cycles_per_s': round(duration / 5e-4) / wall}
        if live:
            time.sleep(1.0)                               # let the client drain
            received = _stop_client(client, client_out)
            client = None
            stop_process(bridge, timeout=10)
            report = _wait(tmp / 'bridge.log', 'LIVE_REPORT ', 20)
            stats = json.loads(report.split(' ', 1)[1])
            sent = sum(c['sent'] for c in stats['clients'].values())
            out.update(forwarded=stats['forwarded'], forwarded_per_s=stats['forwarded'] / wall,
                       sent=sent, received=received, drops=sent - received)
        return out
    finally:
        if client is not None:
            client.kill()
        for proc in ([bridge] if bridge else []) + procs:
            stop_process(proc, timeout=5)


# --- one process --------------------------------------------------------------------------------

def composed_main(duration: float, live: bool, intra: bool, tmp: Path) -> int:
    """One run in this process; prints ``COMPOSED {json}``."""
    import rclpy
    from rclpy.experimental import EventsExecutor

    from timo_controller_node.controller_node import ControllerNode
    from timo_msgs_py import runtime
    from timo_sim_node.plant_node import PlantNode

    # A DDS-fed bridge is a listener on every telemetry topic the plant waits for; a bridge
    # fed by the hand-off has no reader, and its sinks exist before the plant does.
    scenario = _scenario(tmp, duration, start_listeners=1 if live and not intra else 0)
    runtime.init(['--ros-args', '--params-file', str(scenario)])
    executor = EventsExecutor()
    bridge = client = None
    if live:
        from rclpy.parameter import Parameter

        from timo_live.bridge import start
        bridge = start(None, executor=executor, port=0, announce=None,
                       in_process_roles=('plant', 'controller') if intra else (),
                       parameter_overrides=[Parameter('thinning', value=_thinning())])
        # The client connects before the loop exists, so it sees the whole run.
        import threading
        box: dict = {}
        threading.Thread(target=lambda: box.update(c=_start_client(bridge.url, tmp,
                                                                   dict(os.environ))),
                         daemon=True).start()
        while 'c' not in box:
            executor.spin_once(timeout_sec=0.02)
        client, client_out = box['c']
    plant, controller = PlantNode(), ControllerNode()
    executor.add_node(controller)
    executor.add_node(plant)
    deadline = time.monotonic() + 60 + 30 * duration
    while not plant._started and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    start = time.monotonic()
    while not plant._finished and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.01)
    wall = time.monotonic() - start
    out = {'wall_s': wall, 'cycles_per_s': round(duration / 5e-4) / wall,
           'finished': bool(plant._finished)}
    if live:
        drain = time.monotonic() + 1.0
        while time.monotonic() < drain:
            executor.spin_once(timeout_sec=0.02)
        received = _stop_client(client, client_out)
        stats = bridge.close()
        sent = sum(c['sent'] for c in stats['clients'].values())
        out.update(forwarded=stats['forwarded'], forwarded_per_s=stats['forwarded'] / wall,
                   sent=sent, received=received, drops=sent - received,
                   in_process_topics=len(stats['in_process_topics']))
    print('COMPOSED ' + json.dumps(out), flush=True)
    executor.shutdown()
    rclpy.try_shutdown()
    return 0


def composed_run(tmp: Path, domain: int, duration: float, live: bool, intra: bool) -> dict:
    tmp.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, __file__, 'composed', '--duration', str(duration), '--tmp', str(tmp)]
    cmd += (['--live'] if live else []) + (['--intra'] if intra else [])
    result = subprocess.run(cmd, env=_env(domain), capture_output=True, text=True,
                            timeout=120 + 30 * duration)
    for line in result.stdout.splitlines():
        if line.startswith('COMPOSED '):
            return json.loads(line.split(' ', 1)[1])
    raise RuntimeError(result.stdout + result.stderr)


# --- main -------------------------------------------------------------------------------------

def run(layout: str, tmp: Path, domain: int, duration: float, live: bool) -> dict:
    if layout == 'processes':
        return processes_run(tmp, domain, duration, live)
    return composed_run(tmp, domain, duration, live, intra=layout == 'composed_intra')


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n', 1)[0])
    parser.add_argument('--duration', type=float, default=6.0)
    parser.add_argument('--repeats', type=int, default=3)
    parser.add_argument('--layouts', nargs='+', choices=LAYOUTS, default=list(LAYOUTS))
    parser.add_argument('--thinning', choices=('wall', 'simulation'), default='wall',
                        help="the bridge's thinning (default wall: 60 messages a wall second "
                        'per topic, the newest)')
    args = parser.parse_args()
    os.environ['BENCH_LIVE_THINNING'] = args.thinning
    base_domain = int(os.environ.get('BENCH_DOMAIN_BASE', '190'))
    results: dict[str, dict[bool, list[dict]]] = {k: {False: [], True: []} for k in args.layouts}
    with tempfile.TemporaryDirectory(prefix='timo_live_bench_') as folder:
        n = 0
        for repeat in range(args.repeats):
            for layout in args.layouts:
                for live in (False, True):
                    n += 1
                    out = run(layout, Path(folder) / f'{layout}_{live}_{repeat}',
                              base_domain + n % 40, args.duration, live)
                    results[layout][live].append(out)
                    print(f'{layout:15s} live={live!s:5s} repeat {repeat}: '
                          + json.dumps(out), flush=True)
    figures = {}
    for layout, runs in results.items():
        alone = statistics.median(r['cycles_per_s'] for r in runs[False])
        with_live = statistics.median(r['cycles_per_s'] for r in runs[True])
        figures[layout] = {
            'alone_cycles_per_s': alone, 'live_cycles_per_s': with_live,
            'live_slowdown': alone / with_live,
            'forwarded_msgs_per_s': statistics.median(r['forwarded_per_s'] for r in runs[True]),
            'client_drops': max(r['drops'] for r in runs[True]),
        }
        print(f'{layout}: ' + json.dumps(figures[layout]), flush=True)
    main_layout = 'composed_intra' if 'composed_intra' in figures else args.layouts[0]
    head = figures[main_layout]
    extra = ' '.join(f'live_slowdown_{k}={v["live_slowdown"]:.3f} '
                     f'forwarded_msgs_per_s_{k}={v["forwarded_msgs_per_s"]:.0f} '
                     f'client_drops_{k}={v["client_drops"]}'
                     for k, v in figures.items() if k != main_layout)
    print(f'RESULT live_slowdown={head["live_slowdown"]:.3f} '
          f'forwarded_msgs_per_s={head["forwarded_msgs_per_s"]:.0f} '
          f'client_drops={head["client_drops"]} {extra}'.rstrip(), flush=True)
    return 0


if __name__ == '__main__':
    if len(sys.argv) > 1 and sys.argv[1] == 'client':
        sys.exit(client_main(sys.argv[2], Path(sys.argv[3])))
    if len(sys.argv) > 1 and sys.argv[1] == 'composed':
        sub = argparse.ArgumentParser()
        sub.add_argument('mode')
        sub.add_argument('--duration', type=float)
        sub.add_argument('--tmp', type=Path)
        sub.add_argument('--live', action='store_true')
        sub.add_argument('--intra', action='store_true')
        a = sub.parse_args()
        sys.exit(composed_main(a.duration, a.live, a.intra, a.tmp))
    sys.exit(main())
