"""``make test-stress``: the timing-sensitive test modules with a CPU hog on every core, N times.

A test that passes only on a quiet machine fails on the next person's (a CI runner shares its
cores; this VM shows 8-15 % steal time).  This runs the modules that start real processes and
talk over DDS (recorder, live view, composed twin, graph, real time, replay, realism over ROS,
the controller node, two hosts) beside one busy loop per core, at normal priority, for the
whole run, and does that ``--runs`` times; every run must pass.

The hogs are this script's children: started before the first run, checked to be running
(state R in /proc) before each run, and killed when it ends, also on Ctrl-C or a failure.
Each run is a separate pytest process with its own DDS domain range, so runs never share
leftovers.  Exit status: 0 if every run passed, else 1 (the failing runs are listed).
"""
from __future__ import annotations

import argparse
import os
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
#: The modules that depend on timing: real processes, DDS, wall-clock pacing.
TIMING_MODULES = (
    'tests/test_recorder.py', 'tests/test_live.py', 'tests/test_composed.py',
    'tests/test_graph.py', 'tests/test_replay_and_topic.py', 'tests/test_realism_graph.py',
    'tests/test_controller_node.py', 'tests/test_two_hosts.py', 'tests/test_fastdds.py',
    'tests/test_realtime_levers.py', 'tests/test_recorder_bytes.py', 'tests/test_shadow_graph.py',
    # issue 24/25: real time with a stopped controller, a slow plug-in, the container's drain
    'tests/test_replay_exact.py', 'tests/test_plugin_node.py', 'tests/test_container_bag_end.py',
    'tests/test_plugin_graph.py',
)
HOG = 'while True:\n    pass\n'


def start_hogs(count: int) -> list[subprocess.Popen]:
    return [subprocess.Popen([sys.executable, '-c', HOG], stdin=subprocess.DEVNULL)
            for _ in range(count)]


def hogs_running(hogs: list[subprocess.Popen]) -> bool:
    """Every hog is alive and on a CPU or runnable (it never sleeps)."""
    for hog in hogs:
        if hog.poll() is not None:
            return False
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        states = []
        for hog in hogs:
            stat = Path(f'/proc/{hog.pid}/stat').read_text()
            states.append(stat[stat.rindex(')') + 2])
        if all(state == 'R' for state in states):
            return True
        time.sleep(0.01)
    return False


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--runs', type=int, default=int(os.environ.get('STRESS_RUNS', 3)),
                        help='how many times to run the modules (default 3, or $STRESS_RUNS)')
    parser.add_argument('--hogs', type=int, default=os.cpu_count() or 1,
                        help='busy loops beside the tests (default: one per core)')
    parser.add_argument('modules', nargs='*', default=list(TIMING_MODULES),
                        help='test modules (default: the timing-sensitive ones)')
    args = parser.parse_args(argv)
    if args.runs < 1 or args.hogs < 0:
        parser.error(f'--runs = {args.runs} must be >= 1 and --hogs = {args.hogs} >= 0')
    hogs = start_hogs(args.hogs)
    print(f'test-stress: CPU hogs {" ".join(str(h.pid) for h in hogs) or "none"}', flush=True)
    failed = []
    try:
        if hogs and not hogs_running(hogs):
            print('test-stress: the CPU hogs are not running', file=sys.stderr)
            return 1
        for run in range(1, args.runs + 1):
            print(f'== test-stress run {run}/{args.runs}: {len(args.modules)} modules beside '
                  f'{len(hogs)} CPU hog(s)', flush=True)
            env = dict(os.environ)
            # DDS domains of their own for each run (graph_support.next_domain_id)
            env['TIMO_TEST_DOMAIN_BASE'] = str(100 + 40 * (run % 3))
            started = time.monotonic()
            code = subprocess.call([sys.executable, '-m', 'pytest', '-q', '-p',
                                    'no:cacheprovider', *args.modules], cwd=REPO, env=env)
            print(f'== run {run}: exit {code} in {time.monotonic() - started:.0f} s', flush=True)
            if code != 0:
                failed.append(run)
            if hogs and not hogs_running(hogs):
                print('test-stress: a CPU hog stopped during the run', file=sys.stderr)
                return 1
    finally:
        for hog in hogs:
            hog.kill()
        for hog in hogs:
            hog.wait()
    if failed:
        print(f'test-stress: FAILED in run(s) {failed} of {args.runs}', file=sys.stderr)
        return 1
    print(f'test-stress: all {args.runs} runs passed')
    return 0


if __name__ == '__main__':
    sys.exit(main())
