"""The one-process twin (timo_bringup.container, ``twin_container``) against the same oracles as
the processes layout: the in-process closed loop bit for bit, the same graph from outside, the
recorder in the container, clean signals.  Real processes over DDS; nothing mocked."""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from graph_support import OutputLines, Probe, graph_domain, wait_for

from timo_analysis.analysis import load_bag
from timo_bringup.twin import (
    container_command,
    start_container,
    start_node,
    stop_process,
)
from timo_msgs_py import topics
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import PAPER_SCENARIO, load_scenario
from timo_recorder.record_node import read_report

pytestmark = pytest.mark.ros


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


def _final(probe: Probe, duration: float, timeout: float) -> None:
    final = round(duration * 1e9)
    assert probe.spin_until(lambda: final in probe.commands and final in probe.measurements,
                            timeout), f'reached t = {probe.latest_stamp() * 1e-9:.4f} s'


@pytest.mark.slow
def test_composed_lockstep_paper_scenario_equals_the_in_process_loop(domain) -> None:
    """The whole paper scenario (38000 periods) with plant, controller and recorder in one
    process: what a DDS probe in another process hears, and what the in-container recorder
    (intra-process hand-off) wrote, both equal the one-process loop bit for bit."""
    env, procs, tmp_path = domain
    probe = Probe()
    bag = tmp_path / 'composed'
    proc, log = start_container(
        ['plant', 'controller', 'recorder'], PAPER_SCENARIO, None,
        {'timo_plant': {'start_subscribers': 2}, 'timo_controller': {'start_subscribers': 2},
         'timo_recorder': {'output': str(bag)}}, env, tmp_path)
    procs.append(proc)
    _final(probe, 19.0, 240.0)
    reference = run_scenario(load_scenario())
    _, measurement, command = probe.arrays()
    assert measurement.shape == (38001, 10)
    assert np.array_equal(measurement, reference['measurement'])
    assert np.array_equal(command, np.column_stack(
        [reference['u'], reference['gamma1'], reference['gamma2']]))
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0, log.read_text()[-3000:]
    report = read_report(bag)
    # 8, the realism pair and the shadow's residual
    assert report['drops'] == 0 and report['in_process_topics'] == 11
    arrays = load_bag(bag).arrays()
    for name in ('measurement', 'u', 'gamma1', 'gamma2', 'K_hat', 'M_hat', 'EI_hat', 'J_hat',
                 'Ih_hat', 'D_hat', 'disturbance', 'w_profile', 'phi_profile'):
        assert np.array_equal(arrays[name], reference[name]), name
    text = log.read_text()
    assert 'Traceback' not in text and 'FATAL' not in text


def _graph(probe: Probe, namespace: str = '') -> dict:
    """Nodes, topics with types, and per twin node its services and parameters."""
    from rcl_interfaces.srv import ListParameters
    node = probe.node
    nodes = sorted((name, ns) for name, ns in node.get_node_names_and_namespaces()
                   if name.startswith('timo_') and name != 'timo_monitor')
    topics_ = sorted((name, tuple(types)) for name, types in node.get_topic_names_and_types()
                     if not name.startswith('/parameter_events') and name != '/rosout')
    services, parameters = {}, {}
    for name, ns in nodes:
        services[name] = sorted(s for s, _ in node.get_service_names_and_types_by_node(name, ns))
        response = probe.call(ListParameters, f'{ns.rstrip("/")}/{name}/list_parameters',
                              ListParameters.Request())
        parameters[name] = sorted(response.result.names)
    return {'nodes': nodes, 'topics': topics_, 'services': services, 'parameters': parameters}


def test_composed_graph_looks_like_the_processes_graph(domain) -> None:
    """From outside, the container (as timo twin and the launch file start it) shows the same
    node names, topics, types, services and parameters as the processes layout."""
    env, procs, tmp_path = domain
    probe = Probe()
    hold = {'start_subscribers': 50}                # the run waits: nothing changes meanwhile

    def settled() -> dict:
        previous: dict = {}
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:
            probe.spin(1.0)
            graph = _graph(probe)
            if graph == previous and len(graph['nodes']) == 2:
                return graph
            previous = graph
        raise AssertionError(f'graph did not settle: {previous}')

    proc, _ = start_container(['plant', 'controller'], PAPER_SCENARIO, None,
                              {'timo_plant': hold, 'timo_controller': hold}, env, tmp_path)
    procs.append(proc)
    composed = settled()
    stop_process(proc)
    assert wait_for(lambda: len(_graph(probe)['nodes']) == 0, 20.0)
    for role in ('plant', 'controller'):
        p, _ = start_node(role, PAPER_SCENARIO, None, hold, env, tmp_path)
        procs.append(p)
    separate = settled()
    assert composed == separate
    assert ('/boundary_state', ('sensor_msgs/msg/JointState',)) in composed['topics']
    assert '/reset' in composed['services']['timo_plant']
    assert 'theta_desired' in composed['parameters']['timo_controller']


def test_parameters_and_services_act_on_each_composed_node(domain) -> None:
    """param set/get on each node of the container, and the plant's pause service."""
    from std_srvs.srv import SetBool
    env, procs, tmp_path = domain
    probe = Probe()
    proc, _ = start_container(['plant', 'controller'], PAPER_SCENARIO, None,
                              {'timo_plant': {'duration': 0.0, 'start_subscribers': 2},
                               'timo_controller': {'start_subscribers': 2}}, env, tmp_path)
    procs.append(proc)
    assert probe.spin_until(lambda: len(probe.commands) > 100, 60.0)
    assert probe.set_parameter(topics.CONTROLLER_NODE, 'theta_desired', 0.5).successful
    assert probe.get_parameter(topics.CONTROLLER_NODE, 'theta_desired') == 0.5
    refused = probe.set_parameter(topics.CONTROLLER_NODE, 'k1', -1.0)
    assert not refused.successful and 'k1' in refused.reason
    refused = probe.set_parameter(topics.PLANT_NODE, 'segments', 100_000)
    assert not refused.successful and 'segments' in refused.reason
    assert probe.get_parameter(topics.PLANT_NODE, 'segments') == 20
    assert probe.call(SetBool, '/pause', SetBool.Request(data=True)).success
    probe.spin(0.3)
    count = len(probe.commands)
    probe.spin(0.5)
    assert len(probe.commands) == count                         # paused: nothing more
    assert probe.call(SetBool, '/pause', SetBool.Request(data=False)).success
    assert probe.spin_until(lambda: len(probe.commands) > count + 100, 30.0)
    assert proc.poll() is None                                 # duration 0: still running


def _stop_cleanly(proc: subprocess.Popen, sig: int, log: Path | None) -> str:
    proc.send_signal(sig)
    code = proc.wait(timeout=60)
    text = log.read_text(errors='replace') if log else ''
    assert code == 0, text[-3000:]
    assert 'Traceback' not in text and 'FATAL' not in text, text[-3000:]
    return text


@pytest.mark.parametrize('mode', ['lockstep', 'realtime'])
@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
def test_container_and_nodes_stop_cleanly_on_signals(domain, mode, sig) -> None:
    """Mid-run, SIGINT or SIGTERM ends the container (with its recorder: the bag gets its
    summary) and each node run alone: exit 0, no traceback, no FATAL line."""
    from mcap.reader import make_reader
    env, procs, tmp_path = domain
    run = {'duration': 0.0, 'mode': mode}
    bag = tmp_path / 'bag'
    proc, log = start_container(['plant', 'controller', 'recorder'], PAPER_SCENARIO, None,
                                {'timo_plant': run, 'timo_recorder': {'output': str(bag)}},
                                env, tmp_path / 'container')
    procs.append(proc)
    assert wait_for(lambda: 'progress: t = 1 s' in log.read_text(), 60.0), log.read_text()
    _stop_cleanly(proc, sig, log)
    with open(bag / 'bag_0.mcap', 'rb') as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None and summary.statistics.message_count > 2000
    alone = {}
    for role in ('controller', 'plant'):
        alone[role] = start_node(role, PAPER_SCENARIO, None, run if role == 'plant' else None,
                                 env, tmp_path / 'alone')
        procs.append(alone[role][0])
    plant_log = alone['plant'][1]
    assert wait_for(lambda: 'progress: t = 1 s' in plant_log.read_text(), 60.0), \
        plant_log.read_text()
    for role in ('plant', 'controller'):
        _stop_cleanly(alone[role][0], sig, alone[role][1])


@pytest.mark.parametrize('layout', ['composed', 'processes'])
def test_timo_twin_stops_cleanly_on_ctrl_c(domain, layout) -> None:
    """Ctrl-C (SIGINT) in the middle of `timo twin` (once the loop ran its first 2000
    periods): exit 0, the outcome says it was stopped, no traceback."""
    env, procs, tmp_path = domain
    proc = subprocess.Popen(
        [sys.executable, '-m', 'timo_cli.cli', 'twin', '--layout', layout, '--quiet',
         '--set', 'timo_plant.duration=0.0', '--log-dir', str(tmp_path)],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env)
    procs.append(proc)
    output = OutputLines(proc)
    plant_log = tmp_path / 'plant.log'
    assert wait_for(lambda: 'progress: t = 1 s' in output.text or (
        plant_log.exists() and 'progress: t = 1 s' in plant_log.read_text()), 120.0), \
        output.text[-3000:]
    proc.send_signal(signal.SIGINT)
    proc.wait(timeout=60)
    out = output.finish()
    assert proc.returncode == 0, out[-3000:]
    assert 'stopped (signal)' in out and 'Traceback' not in out and 'FATAL' not in out, out


def test_a_killed_timo_twin_leaves_no_node_running(domain) -> None:
    """SIGKILL of `timo twin --layout processes`: its plant and controller get SIGTERM from
    the kernel (PR_SET_PDEATHSIG) and end."""
    env, procs, tmp_path = domain
    proc = subprocess.Popen(
        [sys.executable, '-m', 'timo_cli.cli', 'twin', '--layout', 'processes', '--quiet',
         '--set', 'timo_plant.duration=0.0', '--log-dir', str(tmp_path)],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, env=env)
    procs.append(proc)

    def children() -> list[int]:
        out = subprocess.run(['ps', '-o', 'pid=', '--ppid', str(proc.pid)],
                             capture_output=True, text=True).stdout
        return [int(p) for p in out.split()]
    assert wait_for(lambda: len(children()) >= 2, 60.0)
    kids = children()
    proc.kill()
    proc.wait()

    def alive(pid: int) -> bool:
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        return Path(f'/proc/{pid}/stat').exists() and ') Z ' not in Path(
            f'/proc/{pid}/stat').read_text()
    assert wait_for(lambda: not any(alive(p) for p in kids), 20.0), kids


def test_container_refuses_an_unknown_role_and_bad_parameters(domain, tmp_path) -> None:
    env, _, _ = domain
    bad = subprocess.run(container_command(['plant', 'arm'], PAPER_SCENARIO), env=env,
                         capture_output=True, text=True, timeout=60)
    assert bad.returncode == 2 and "unknown role(s) ['arm']" in bad.stderr
    refused = subprocess.run(
        container_command(['plant', 'controller'], PAPER_SCENARIO, None,
                          {'timo_plant': {'segments': 1}}, tmp_path),
        env=env, capture_output=True, text=True, timeout=60)
    assert refused.returncode == 2
    assert 'segments' in refused.stderr and 'Traceback' not in refused.stderr


def test_a_diverging_composed_loop_ends_the_container_with_its_reason(domain) -> None:
    """tip_mass = 0 (allowed) with the paper's gains diverges: the container exits with 4 and
    the plant's error says when and with which parameters; the bag keeps what came before."""
    env, procs, tmp_path = domain
    bag = tmp_path / 'diverged'
    proc, log = start_container(['plant', 'controller', 'recorder'], PAPER_SCENARIO, None,
                                {'timo_plant': {'tip_mass': 0.0},
                                 'timo_recorder': {'output': str(bag)}}, env, tmp_path)
    procs.append(proc)
    assert proc.wait(timeout=240) == 4, log.read_text()[-3000:]
    text = log.read_text()
    assert 'closed loop diverged at t = ' in text and 'tip_mass = 0.0' in text
    assert 'Traceback' not in text
    arrays = load_bag(bag).arrays()
    assert len(arrays['t']) > 2 and np.all(np.isfinite(arrays['measurement']))
    assert math.isfinite(float(arrays['t'][-1]))


def test_a_second_twin_in_the_same_namespace_stops_both_with_a_clear_error(domain) -> None:
    """Two twins on the same topics would mix two loops (both used to report completed, with
    the controllers resetting their estimates hundreds of times): a plant or controller that
    sees a second publisher on boundary_state / command exits with status 5, naming the
    publishing nodes.  Which twin sees the other first depends on discovery; one that is
    alone again (the other stopped) goes on."""
    env, procs, tmp_path = domain
    run = {'timo_plant': {'duration': 0.0}}
    first, first_log = start_container(['plant', 'controller'], PAPER_SCENARIO, None, run, env,
                                       tmp_path / 'first')
    procs.append(first)
    assert wait_for(lambda: 'progress: t = 1 s' in first_log.read_text(), 60.0)
    second, second_log = start_container(['plant', 'controller'], PAPER_SCENARIO, None, run,
                                         env, tmp_path / 'second')
    procs.append(second)
    assert wait_for(lambda: first.poll() is not None or second.poll() is not None, 60.0)
    stopped = [(proc, log) for proc, log in ((first, first_log), (second, second_log))
               if proc.poll() is not None]
    for proc, log in stopped:
        assert proc.returncode == 5, log.read_text()[-3000:]
        text = log.read_text()
        assert '2 publishers on /boundary_state' in text or '2 publishers on /command' in text
        assert 'Traceback' not in text


def test_timo_play_into_a_live_twin_is_refused_by_the_twin(domain) -> None:
    """A bag replayed onto the topics of a running twin: the twin stops (status 5) instead of
    taking the bag's measurements as its plant's."""
    env, procs, tmp_path = domain
    from timo_analysis.analysis import write_run_bag
    bag = write_run_bag(tmp_path / 'old', run_scenario(load_scenario(
        overrides=('timo_plant.duration=0.5',))))
    proc, log = start_container(['plant', 'controller'], PAPER_SCENARIO, None,
                                {'timo_plant': {'duration': 0.0}}, env, tmp_path / 'twin')
    procs.append(proc)
    assert wait_for(lambda: 'progress: t = 1 s' in log.read_text(), 60.0)
    player = subprocess.Popen([sys.executable, '-m', 'timo_cli.cli', 'play', str(bag),
                               '--loop'], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL)
    procs.append(player)
    assert proc.wait(timeout=60) == 5, log.read_text()[-3000:]
    assert 'publishers on /boundary_state' in log.read_text()


@pytest.mark.parametrize('layout', ['composed', 'processes'])
def test_timo_twin_exits_with_the_status_of_a_diverged_loop(domain, layout) -> None:
    """`timo twin` passes the nodes' status on: 4 for a loop that diverged (tip_mass = 0 with
    the paper's gains), with the plant's reason on its stderr, in both layouts."""
    env, _, tmp_path = domain
    proc = subprocess.run(
        [sys.executable, '-m', 'timo_cli.cli', 'twin', '--layout', layout, '--quiet',
         '--set', 'timo_plant.tip_mass=0.0', '--log-dir', str(tmp_path / 'logs')],
        env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 4, proc.stderr[-3000:] + proc.stdout[-2000:]
    assert 'Traceback' not in proc.stderr
    # composed: the nodes log on this command's stderr; processes: into their log files
    logs = proc.stderr + ''.join(p.read_text() for p in (tmp_path / 'logs').glob('*.log'))
    assert 'closed loop diverged at t = ' in logs
