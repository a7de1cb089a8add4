"""The closed loop across two "hosts": plant and controller in two network namespaces.

Namespace A holds the plant and a monitor, namespace B the controller; a veth pair is the only
link between them.  Helpers (namespaces, environment, the monitor script) live in
``tests/netns_support.py``.  Needs root and ``ip netns``; skipped otherwise.
"""
from __future__ import annotations

import os
import queue
import subprocess
import sys
import threading
import time
from pathlib import Path

# Before rclpy is imported: the ament index of our pip-installed ROS is the venv prefix.
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)

import numpy as np  # noqa: E402
import pytest  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import netns_support as netns  # noqa: E402

from timo_bringup.twin import node_command, stop_process  # noqa: E402
from timo_offline.closed_loop import run_scenario  # noqa: E402
from timo_offline.scenario import PAPER_SCENARIO, load_scenario  # noqa: E402

pytestmark = pytest.mark.ros

DURATION = 1.0                       # s of simulated time: 2000 control periods
PERIOD_NS = 500_000                  # the paper scenario's Tc
FINAL_STAMP = round(DURATION * 1e9)
SAMPLES = FINAL_STAMP // PERIOD_NS + 1
NEGATIVE_WAIT = 4.0                  # wall s the plant must stay unanswered without a link
RUN_TIMEOUT = 30.0                   # wall s for the 2001 round trips over the veth


class Lines:
    """The stdout lines of a process, read by a thread, waited for by prefix."""

    def __init__(self, proc: subprocess.Popen) -> None:
        self.seen: list[str] = []
        self.times: dict[str, float] = {}      # first word of a line -> monotonic arrival
        self._queue: queue.Queue[str | None] = queue.Queue()
        threading.Thread(target=self._read, args=(proc.stdout,), daemon=True).start()

    def _read(self, stream) -> None:
        for line in stream:
            self.times.setdefault(line.split(' ', 1)[0].strip(), time.monotonic())
            self._queue.put(line.strip())
        self._queue.put(None)

    def wait_for(self, prefixes: tuple[str, ...], timeout: float) -> str | None:
        deadline = time.monotonic() + timeout
        while (left := deadline - time.monotonic()) > 0:
            try:
                line = self._queue.get(timeout=left)
            except queue.Empty:
                break
            if line is None:
                return None
            self.seen.append(line)
            if line.startswith(prefixes):
                return line
        return None


@pytest.fixture
def two_hosts():
    """Namespaces A, B (veth link) and C (loopback only); processes started in them are
    stopped (SIGINT, then SIGKILL) before the namespaces are deleted."""
    reason = netns.netns_available()
    if reason:
        pytest.skip(f'two-host test: {reason}')
    pid = os.getpid()
    pair = netns.VethPair(tag=str(pid), subnet=pid % 250)
    procs: list[subprocess.Popen] = []
    try:
        pair.create()
        yield pair, procs
    finally:
        for proc in reversed(procs):
            stop_process(proc, timeout=5.0)
        pair.destroy()


def _serialized_size(msg) -> int:
    from rclpy.serialization import serialize_message
    return len(serialize_message(msg))


def test_closed_loop_across_two_network_namespaces(two_hosts, tmp_path):
    """The lock-step loop run over a real (virtual) network equals the in-process loop.

    What it proves: plant (+ monitor) in network namespace A and controller in namespace B,
    talking only over a veth link (10.231.x.1 ↔ 10.231.x.2) with SPDP multicast discovery
    (ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET, a 224.0.0.0/4 route on the veth), complete the
    paper scenario for 1 s (2001 measurements and 2001 commands), and the measurements and
    commands recorded in A equal ``run_scenario`` of the same scenario bit for bit.

    How isolation is ensured and checked:
    * ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` removes Fast DDS's shared-memory transport
      (/dev/shm is common to all network namespaces and would bypass them); the test checks
      that no node process maps a Fast DDS /dev/shm segment;
    * negative control: the same plant with a controller in namespace C (loopback only, no
      link) never starts -- no ``boundary_state`` reaches the monitor in NEGATIVE_WAIT s;
    * the veth counters of A grow, during the run, by at least 2001 packets and 2001
      serialized commands received and 2001 packets and serialized measurements sent.
    """
    pair, procs = two_hosts
    isolated = pair.isolated('c')
    domain = 150 + os.getpid() % 50
    env = netns.udp_only_env(domain)
    logs = {}

    def start(role: str, ns: str, cmd: list[str], stdout=None) -> subprocess.Popen:
        logs[role] = tmp_path / f'{role}.log'
        out = stdout if stdout is not None else logs[role].open('w')
        proc = subprocess.Popen(pair.exec_prefix(ns) + cmd, env=env, stdin=subprocess.DEVNULL,
                                stdout=out, stderr=subprocess.STDOUT if stdout is None
                                else logs[role].open('w'), text=True)
        procs.append(proc)
        return proc

    def log(role: str) -> str:
        return logs[role].read_text() if role in logs and logs[role].exists() else ''

    reference = run_scenario(load_scenario(overrides=(f'timo_plant.duration={DURATION}',)))
    t0 = time.monotonic()
    record = tmp_path / 'monitor.npz'
    monitor = start('monitor', pair.a, [
        sys.executable, str(HERE / 'netns_support.py'), 'monitor', '--out', str(record),
        '--final-stamp', str(FINAL_STAMP), '--period', str(PERIOD_NS),
        '--timeout', str(NEGATIVE_WAIT + RUN_TIMEOUT + 15.0), '--reset-if-missed'],
        stdout=subprocess.PIPE)
    lines = Lines(monitor)
    # start_subscribers = 2: t = 0 waits for the controller's and the monitor's readers.
    plant = start('plant', pair.a, node_command('plant', PAPER_SCENARIO, parameters={
        'duration': DURATION, 'start_subscribers': 2}))
    assert lines.wait_for(('READY',), 15.0), (
        f'monitor never matched the plant in namespace A: {lines.seen}\n{log("plant")}')

    # Negative control: a controller on a host without a link is never found.
    lonely = start('controller_isolated', isolated, node_command('controller', PAPER_SCENARIO))
    first = lines.wait_for(('FIRST',), NEGATIVE_WAIT)
    assert first is None, f'the plant found a controller without a link: {first}'
    assert 'controller matched' not in log('plant')
    assert lonely.poll() is None, f'isolated controller died:\n{log("controller_isolated")}'
    assert stop_process(lonely, 5.0) == 0
    t_negative = time.monotonic() - t0

    before = netns.veth_bytes(pair.a, pair.dev_a)
    t1 = time.monotonic()
    # start_subscribers = 2 on the controller too: it answers no measurement before the
    # monitor's command reader is matched as well.  Without it the run (1.5 s) could be over
    # before the controller in B and the monitor in A had discovered each other: the plant's
    # 2001 commands all arrived, the monitor's none (seen in a clean-clone CI run:
    # measurement_count 2001, command_count 0, TIMEOUT).
    controller = start('controller', pair.b, node_command('controller', PAPER_SCENARIO,
                                                          parameters={'start_subscribers': 2}))
    status = lines.wait_for(('DONE', 'TIMEOUT'), RUN_TIMEOUT)
    t_run = time.monotonic() - t1
    t_loop = lines.times.get('DONE', np.nan) - lines.times.get('FIRST', np.nan)
    after = netns.veth_bytes(pair.a, pair.dev_a)
    shm = {role: netns.shm_segments(proc.pid)
           for role, proc in (('plant', plant), ('controller', controller),
                              ('monitor', monitor))}
    # The result file is complete once the monitor says SAVED; its DDS tear-down has been seen
    # to take more than 10 s on a loaded machine, so it is stopped rather than waited for.
    assert lines.wait_for(('SAVED',), 30.0), f'monitor did not save its result: {lines.seen}'
    stop_process(monitor, 10.0)
    codes = {'controller': stop_process(controller, 5.0), 'plant': stop_process(plant, 5.0)}
    assert status == 'DONE', (f'run did not complete in {RUN_TIMEOUT} s: {lines.seen}\n'
                              f'plant:\n{log("plant")}\ncontroller:\n{log("controller")}')
    assert codes == {'controller': 0, 'plant': 0}, f'unclean SIGINT shutdown: {codes}'

    # No shared-memory path between the hosts.
    assert shm == {'plant': [], 'controller': [], 'monitor': []}, shm

    # Bit-for-bit equality with the in-process loop.
    data = np.load(record)
    assert int(data['measurement_count']) == SAMPLES
    assert int(data['command_count']) == SAMPLES
    assert int(data['malformed']) == 0
    np.testing.assert_array_equal(data['stamps'], np.arange(SAMPLES, dtype=np.int64) * PERIOD_NS)
    assert reference['measurement'].shape == (SAMPLES, 10)
    assert np.array_equal(data['measurement'], reference['measurement'])
    expected_command = np.column_stack([reference['u'], reference['gamma1'],
                                        reference['gamma2']])
    assert np.array_equal(data['command'], expected_command)

    # The run's traffic went over the veth: A sent every measurement, received every command.
    from timo_msgs_py import convert
    measurement_size = _serialized_size(convert.measurement_to_msg([0.0] * 10, 0))
    command_size = _serialized_size(convert.command_to_msg([0.0] * 3, 0))
    delta = {key: after[key] - before[key] for key in after}
    assert delta['tx_packets'] >= SAMPLES and delta['rx_packets'] >= SAMPLES, delta
    assert delta['tx_bytes'] >= SAMPLES * measurement_size, (delta, measurement_size)
    assert delta['rx_bytes'] >= SAMPLES * command_size, (delta, command_size)

    print(f'\ntwo hosts {pair.a} ({pair.addr_a}) <-> {pair.b} ({pair.addr_b}), domain {domain}: '
          f'negative control {t_negative:.1f} s; controller start to last command '
          f'{t_run:.2f} s, first to last sample {t_loop:.2f} s ({SAMPLES / t_loop:.0f} '
          f'cycles/s); veth A {delta}; '
          f'payload >= {SAMPLES * measurement_size} B out, {SAMPLES * command_size} B in; '
          f'monitor resets {int(data["resets"])}, duplicates {int(data["duplicates"])}')
