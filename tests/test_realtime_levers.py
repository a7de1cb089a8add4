"""The real-time levers (timo_msgs_py.realtime) and the plant that pulls them for its periods.

The scheduling levers change the process they run in, so each case runs in a child process
and reads back what the kernel says (/proc and sched_getscheduler), not what the code meant.
Without permission (CAP_SYS_NICE dropped with util-linux's setpriv) SCHED_FIFO is refused:
one warning line, and the run goes on at normal priority.
"""
from __future__ import annotations

import gc
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from graph_support import graph_env, next_domain_id

from timo_msgs_py import realtime

SETPRIV = shutil.which('setpriv')
#: A child that pulls the levers given as its argument and prints what the kernel then says of
#: each of its threads: its own policy and CPUs, the others' CPUs, the collector's state.
CHILD = r'''
import gc, json, os, sys, threading, time
from timo_msgs_py import realtime
helper = threading.Thread(target=time.sleep, args=(5,), daemon=True)
helper.start()                                   # a thread that exists before the levers
levers = realtime.Levers(**json.loads(sys.argv[1]))
applied, warnings = realtime.apply(levers)
own = threading.get_native_id()
others = [int(t) for t in os.listdir('/proc/self/task') if int(t) != own]
print(json.dumps({
    'applied': applied, 'warnings': warnings,
    'policy': os.sched_getscheduler(0), 'cpus': sorted(os.sched_getaffinity(0)),
    'other_cpus': sorted({c for t in others for c in os.sched_getaffinity(t)}),
    'other_policies': sorted({os.sched_getscheduler(t) for t in others}),
    'gc_enabled': gc.isenabled(), 'frozen': gc.get_freeze_count()}))
realtime.release(levers)
print(json.dumps({'policy': os.sched_getscheduler(0), 'gc_enabled': gc.isenabled()}))
'''


def _child(levers: dict, prefix: list[str] | None = None) -> tuple[dict, dict]:
    import json
    out = subprocess.run((prefix or []) + [sys.executable, '-c', CHILD, json.dumps(levers)],
                         capture_output=True, text=True, timeout=60, check=True)
    during, after = (json.loads(line) for line in out.stdout.splitlines())
    return during, after


def _fifo_permitted() -> bool:
    probe = subprocess.run([sys.executable, '-c', 'import os; os.sched_setscheduler(0, '
                            'os.SCHED_FIFO, os.sched_param(1))'], capture_output=True)
    return probe.returncode == 0


def test_levers_out_of_range_are_named() -> None:
    with pytest.raises(ValueError, match=r'realtime_priority = 100 is out of range: must be 0'):
        realtime.Levers(priority=100)
    cpus = sorted(os.sched_getaffinity(0))
    with pytest.raises(ValueError, match=rf'realtime_cpu = {cpus[-1] + 1} is out of range'):
        realtime.Levers(cpu=cpus[-1] + 1)


def test_the_collector_is_frozen_and_off_for_the_run_and_back_after() -> None:
    """In a child: after apply, gc is disabled and start-up's objects are frozen; release
    turns it back on."""
    during, after = _child({'freeze_gc': True})
    assert during['gc_enabled'] is False and during['frozen'] > 1000, during
    assert after['gc_enabled'] is True
    assert gc.isenabled()                       # (this process untouched)


@pytest.mark.skipif(not _fifo_permitted(), reason='SCHED_FIFO needs CAP_SYS_NICE here')
def test_fifo_for_the_loop_thread_only_and_the_others_on_the_other_cpus() -> None:
    """priority 50 and the loop on the last CPU: the calling thread is SCHED_FIFO on that CPU,
    the thread started before it stays SCHED_OTHER on the other CPUs; release gives it
    normal scheduling back."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        pytest.skip('needs two CPUs')
    during, after = _child({'priority': 50, 'cpu': cpus[-1], 'freeze_gc': False})
    assert during['warnings'] == []
    assert during['policy'] == os.SCHED_FIFO and during['cpus'] == [cpus[-1]]
    assert during['other_policies'] == [os.SCHED_OTHER]
    assert during['other_cpus'] == cpus[:-1]
    assert after['policy'] == os.SCHED_OTHER


@pytest.mark.skipif(SETPRIV is None, reason="util-linux's setpriv drops the capability")
def test_fifo_not_permitted_is_one_warning_and_normal_priority() -> None:
    during, _ = _child({'priority': 50, 'freeze_gc': False},
                       [SETPRIV, '--bounding-set=-sys_nice', '--inh-caps=-sys_nice'])
    assert during['policy'] == os.SCHED_OTHER and during['applied'] == []
    assert len(during['warnings']) == 1
    assert during['warnings'][0].startswith('realtime_priority = 50: SCHED_FIFO is not '
                                            'permitted here')


@pytest.mark.ros
@pytest.mark.skipif(SETPRIV is None, reason="util-linux's setpriv drops the capability")
def test_a_real_time_twin_without_the_permission_warns_once_and_runs(tmp_path) -> None:
    """The composed twin in real time with realtime_priority 50, without CAP_SYS_NICE: one
    warning line naming the parameter, and the 1 s run is complete (2000 periods) with the
    other levers pulled."""
    env = graph_env(next_domain_id())
    out = subprocess.run(
        [SETPRIV, '--bounding-set=-sys_nice', '--inh-caps=-sys_nice', sys.executable, '-m',
         'timo_cli.cli', 'twin', '--mode', 'realtime', '--quiet', '--set',
         'timo_plant.duration=1.0', '--set', 'timo_plant.realtime_priority=50',
         '--log-dir', str(tmp_path)], env=env, capture_output=True, text=True, timeout=180)
    text = out.stdout + out.stderr
    assert out.returncode == 0, text[-3000:]
    warnings = [line for line in text.splitlines() if 'SCHED_FIFO is not permitted' in line]
    assert len(warnings) == 1, text[-3000:]
    assert 'realtime_priority = 50' in warnings[0] and '[WARN]' in warnings[0]
    assert 'run finished at t = 1 s (2000 periods)' in text
    assert 'gc frozen' in text


@pytest.mark.ros
@pytest.mark.skipif(not _fifo_permitted(), reason='SCHED_FIFO needs CAP_SYS_NICE here')
def test_a_real_time_plant_runs_its_periods_at_fifo(tmp_path) -> None:
    """A real-time plant node (its own process) with realtime_priority 30 and a controller:
    while it runs, exactly one of its threads is SCHED_FIFO (the one that runs the periods),
    the others are not."""
    from graph_support import wait_for_text

    from timo_bringup.twin import start_node, stop_process
    from timo_offline.scenario import PAPER_SCENARIO
    env = graph_env(next_domain_id())
    controller, _ = start_node('controller', PAPER_SCENARIO, None, None, env, tmp_path)
    plant, log = start_node('plant', PAPER_SCENARIO, None,
                            {'mode': 'realtime', 'duration': 0.0, 'realtime_priority': 30},
                            env, tmp_path)
    try:
        assert wait_for_text(log, 'real time: SCHED_FIFO 30', 120.0, plant), log.read_text()
        policies = []
        for tid in os.listdir(f'/proc/{plant.pid}/task'):
            try:
                policies.append(os.sched_getscheduler(int(tid)))
            except ProcessLookupError:
                pass
        assert policies.count(os.SCHED_FIFO) == 1, policies
        assert Path(f'/proc/{plant.pid}').exists() and plant.poll() is None
    finally:
        for proc in (plant, controller):
            stop_process(proc, timeout=10.0)
