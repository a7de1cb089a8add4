"""CPU placement (parameter ``cpu_affinity`` of plant, controller and recorder): every thread of
the running process, DDS's included, is pinned; a bad list is refused by name, with the CPUs
allowed on this machine.  Real processes; the thread affinities are read from /proc."""
from __future__ import annotations

import os
import signal
import subprocess
import time

import pytest
from graph_support import graph_env, next_domain_id, wait_for_text

from timo_bringup.twin import node_command, start_node, stop_process
from timo_msgs_py.runtime import parse_cpu_list
from timo_offline.scenario import PAPER_SCENARIO

pytestmark = pytest.mark.skipif(not hasattr(os, 'sched_getaffinity'),
                                reason='CPU affinity is Linux only')
ALLOWED = sorted(os.sched_getaffinity(0))
LAST = ALLOWED[-1]


def test_cpu_lists_parse_like_taskset_and_bad_ones_are_named() -> None:
    assert parse_cpu_list('') == ()
    assert parse_cpu_list(f'{ALLOWED[0]}') == (ALLOWED[0],)
    if len(ALLOWED) >= 2 and ALLOWED[1] == ALLOWED[0] + 1:
        assert parse_cpu_list(f'{ALLOWED[0]}-{ALLOWED[1]}') == (ALLOWED[0], ALLOWED[1])
        assert parse_cpu_list(f'{ALLOWED[1]},{ALLOWED[0]}') == (ALLOWED[0], ALLOWED[1])
    for bad in ('x', '2-1', '1,,2'):
        with pytest.raises(ValueError, match=r"cpu_affinity = .* is not a CPU list: must read "
                                             r"like '1', '0,2' or '0-3' \(CPUs allowed here"):
            parse_cpu_list(bad)
    with pytest.raises(ValueError, match=rf"cpu_affinity = '{LAST + 1}' is out of range: CPU "
                                         rf"{LAST + 1} cannot be used \(CPUs allowed here"):
        parse_cpu_list(str(LAST + 1))


def _affinities(pid: int) -> set[frozenset[int]]:
    found = set()
    for tid in os.listdir(f'/proc/{pid}/task'):
        try:
            found.add(frozenset(os.sched_getaffinity(int(tid))))
        except ProcessLookupError:
            pass
    return found


@pytest.mark.ros
def test_every_thread_of_each_node_is_pinned(tmp_path) -> None:
    env = graph_env(next_domain_id())
    ns = f'/cpu{os.getpid()}'
    procs = {}
    try:
        procs['controller'] = start_node('controller', PAPER_SCENARIO, ns,
                                         {'cpu_affinity': str(LAST)}, env=env,
                                         log_dir=tmp_path)
        procs['plant'] = start_node('plant', PAPER_SCENARIO, ns,
                                    {'cpu_affinity': str(ALLOWED[0])}, env=env,
                                    log_dir=tmp_path)
        recorder_log = tmp_path / 'recorder.log'
        recorder = subprocess.Popen(
            node_command('recorder', PAPER_SCENARIO, ns,
                         {'output': tmp_path / 'bag', 'cpu_affinity': str(LAST)}),
            env=env, stdout=open(recorder_log, 'w'), stderr=subprocess.STDOUT)
        procs['recorder'] = (recorder, recorder_log)
        expected = {'controller': (LAST, 'on CPU'), 'plant': (ALLOWED[0], 'on CPU'),
                    'recorder': (LAST, f'CPU {LAST}')}
        for role, (proc, log) in procs.items():
            cpu, text = expected[role]
            assert wait_for_text(log, text, 60.0, proc), log.read_text()
            time.sleep(0.3)                                 # threads started after the log line
            assert _affinities(proc.pid) == {frozenset({cpu})}, role
            assert len(os.listdir(f'/proc/{proc.pid}/task')) > 3, role     # rmw/DDS threads
    finally:
        for proc, _ in procs.values():
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
            stop_process(proc, timeout=10.0)


@pytest.mark.ros
def test_a_bad_cpu_list_stops_each_node_with_its_name(tmp_path) -> None:
    env = graph_env(next_domain_id())
    bad = str(LAST + 1)
    message = f"cpu_affinity = '{bad}' is out of range"
    for role, code in (('plant', 2), ('controller', 2), ('recorder', 2)):
        params = {'cpu_affinity': bad}
        if role == 'recorder':
            params['output'] = tmp_path / 'bag'
        result = subprocess.run(node_command(role, PAPER_SCENARIO, None, params), env=env,
                                capture_output=True, text=True, timeout=60)
        assert result.returncode == code, (role, result.stdout, result.stderr)
        assert message in result.stdout + result.stderr, role
    assert not (tmp_path / 'bag').exists()
