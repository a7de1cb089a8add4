"""Two "hosts" on one machine for the ROS 2 tests: Linux network namespaces and a veth link.

As a module (imported by ``tests/test_two_hosts.py``):

* :class:`VethPair` creates two namespaces joined by a veth pair (addresses ``10.231.<x>.1/24``
  and ``10.231.<x>.2/24``, loopback up, a multicast route ``224.0.0.0/4`` on the veth so that
  SPDP multicast discovery leaves through it) and deletes them again; :meth:`VethPair.isolated`
  adds a namespace with loopback only (a "host" with no link to anyone).
* :func:`udp_only_env` is the environment of a ROS process that may only talk UDPv4.
* :func:`veth_bytes` reads the traffic counters of a veth end.

As a script, run inside a namespace with ``ip netns exec``::

    python tests/netns_support.py monitor --out FILE.npz --final-stamp NS --timeout S

runs a :class:`timo_bringup.twin.LoopMonitor` and prints one line per event on stdout:
``READY`` once its ``boundary_state`` subscription is matched to a publisher (the plant),
``FIRST <stamp>`` at the first measurement, ``DONE`` once every measurement and command from
stamp 0 to ``--final-stamp`` (a multiple of ``--period``) was seen, ``TIMEOUT`` otherwise.
The arrays (stamps, measurement (K+1, 10), command (K+1, 3), counters) are saved to ``--out``.

If the monitor's ``command`` subscription matched the controller only after the controller
had answered the first measurements (discovery of the two readers by the controller is not
ordered), those commands are lost to the monitor (volatile durability).  ``--reset-if-missed``
then calls the plant's ``reset`` service once: the lock-step loop is deterministic, so the
second pass repeats every value bit for bit and fills in what was missed; the number of
resets is saved as ``resets``.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(['ip', *args], check=check, capture_output=True, text=True)


def netns_available() -> str | None:
    """None if this process can create network namespaces, else the reason it cannot."""
    if os.geteuid() != 0:
        return 'needs root (ip netns add)'
    try:
        result = ip('netns', 'list', check=False)
    except FileNotFoundError:
        return 'iproute2 (ip) is not installed'
    if result.returncode != 0:
        return f'ip netns is unavailable: {result.stderr.strip()}'
    return None


@dataclass
class VethPair:
    """Namespaces ``a`` and ``b`` joined by veth ``dev_a`` (10.231.x.1) ↔ ``dev_b`` (.2)."""

    tag: str
    subnet: int
    a: str = ''
    b: str = ''
    dev_a: str = ''
    dev_b: str = ''
    multicast_route: bool = True
    extra: list[str] = field(default_factory=list)

    def __post_init__(self) -> None:
        self.a, self.b = f'timo-{self.tag}-a', f'timo-{self.tag}-b'
        self.dev_a, self.dev_b = f'vt{self.tag}a'[:15], f'vt{self.tag}b'[:15]

    @property
    def addr_a(self) -> str:
        return f'10.231.{self.subnet}.1'

    @property
    def addr_b(self) -> str:
        return f'10.231.{self.subnet}.2'

    def create(self) -> None:
        ip('netns', 'add', self.a)
        ip('netns', 'add', self.b)
        # Both ends are created directly inside their namespaces: they never exist in the
        # root namespace, so no address or route of the machine's own network is touched.
        ip('link', 'add', self.dev_a, 'netns', self.a, 'type', 'veth',
           'peer', 'name', self.dev_b, 'netns', self.b)
        for ns, dev, addr in ((self.a, self.dev_a, self.addr_a),
                              (self.b, self.dev_b, self.addr_b)):
            ip('-n', ns, 'link', 'set', 'lo', 'up')
            ip('-n', ns, 'addr', 'add', f'{addr}/24', 'dev', dev)
            ip('-n', ns, 'link', 'set', dev, 'up')
            if self.multicast_route:
                ip('-n', ns, 'route', 'add', '224.0.0.0/4', 'dev', dev)

    def isolated(self, name: str) -> str:
        """A further namespace with loopback only (not linked to anything)."""
        ns = f'timo-{self.tag}-{name}'
        ip('netns', 'add', ns)
        self.extra.append(ns)
        ip('-n', ns, 'link', 'set', 'lo', 'up')
        return ns

    def destroy(self) -> None:
        # Deleting a namespace deletes its veth end, and with it the peer.
        for ns in (*self.extra, self.a, self.b):
            ip('netns', 'del', ns, check=False)

    def exec_prefix(self, ns: str) -> list[str]:
        return ['ip', 'netns', 'exec', ns]


def veth_bytes(ns: str, dev: str) -> dict[str, int]:
    """rx/tx bytes and packets of ``dev`` in namespace ``ns`` (``ip -s -j link show``)."""
    data = json.loads(ip('-n', ns, '-s', '-j', 'link', 'show', 'dev', dev).stdout)[0]
    stats = data['stats64']
    return {'rx_bytes': stats['rx']['bytes'], 'tx_bytes': stats['tx']['bytes'],
            'rx_packets': stats['rx']['packets'], 'tx_packets': stats['tx']['packets']}


def udp_only_env(domain_id: int, base: dict[str, str] | None = None) -> dict[str, str]:
    """Environment of a ROS process restricted to UDPv4 on the given domain.

    ``FASTDDS_BUILTIN_TRANSPORTS=UDPv4`` (Fast DDS >= 2.13) drops the shared-memory transport
    that Fast DDS adds by default between processes of one machine (/dev/shm is common to
    all network namespaces, so it would bypass them); discovery range SUBNET (the default),
    i.e. SPDP multicast on every interface, no localhost-only restriction.
    """
    env = dict(os.environ if base is None else base)
    for key in ('ROS_LOCALHOST_ONLY', 'ROS_STATIC_PEERS', 'FASTRTPS_DEFAULT_PROFILES_FILE',
                'FASTDDS_DEFAULT_PROFILES_FILE', 'RMW_FASTRTPS_USE_QOS_FROM_XML',
                'ROS_DISCOVERY_SERVER'):
        env.pop(key, None)
    env.update(AMENT_PREFIX_PATH=sys.prefix, ROS_DOMAIN_ID=str(domain_id),
               RMW_IMPLEMENTATION='rmw_fastrtps_cpp', FASTDDS_BUILTIN_TRANSPORTS='UDPv4',
               ROS_AUTOMATIC_DISCOVERY_RANGE='SUBNET', PYTHONUNBUFFERED='1')
    return env


def shm_segments(pid: int) -> list[str]:
    """Fast DDS shared-memory files mapped by process ``pid`` (empty under UDPv4 only)."""
    try:
        maps = Path(f'/proc/{pid}/maps').read_text()
    except OSError:
        return []
    return sorted({line.split()[-1] for line in maps.splitlines()
                   if '/dev/shm/' in line and 'fast' in line.lower()})


# --- the monitor script --------------------------------------------------------------------

def _say(text: str) -> None:
    print(text, flush=True)


def run_monitor(args: argparse.Namespace) -> int:
    import numpy as np
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from std_srvs.srv import Trigger

    from timo_bringup.twin import LoopMonitor
    from timo_msgs_py import topics

    context = Context()
    rclpy.init(context=context)
    executor = SingleThreadedExecutor(context=context)
    monitor = LoopMonitor(args.namespace, context=context)
    executor.add_node(monitor.node)
    subs = {s.topic_name.rsplit('/', 1)[-1]: s for s in monitor.node.subscriptions}
    reset_client = monitor.node.create_client(Trigger, topics.RESET_SERVICE)
    expected = list(range(0, args.final_stamp + 1, args.period))
    resets = 0
    status = 'TIMEOUT'
    deadline = time.monotonic() + args.timeout
    try:
        monitor.spin_until(lambda: subs[topics.BOUNDARY_STATE].get_publisher_count() > 0,
                           max(deadline - time.monotonic(), 0.0), executor)
        if subs[topics.BOUNDARY_STATE].get_publisher_count() > 0:
            _say('READY')
        monitor.spin_until(lambda: bool(monitor.measurements),
                           max(deadline - time.monotonic(), 0.0), executor)
        if monitor.measurements:
            _say(f'FIRST {min(monitor.measurements)}')

        def complete() -> bool:
            return (args.final_stamp in monitor.commands
                    and len(monitor.commands) >= len(expected)
                    and len(monitor.measurements) >= len(expected))

        while time.monotonic() < deadline and not complete():
            executor.spin_once(timeout_sec=0.05)
            missed = monitor.commands and (0 not in monitor.commands
                                           or 0 not in monitor.measurements)
            if missed and args.reset_if_missed and resets == 0:
                resets += 1
                _say(f'RESET first command seen at stamp {min(monitor.commands)}')
                reset_client.call_async(Trigger.Request())
        if complete():
            status = 'DONE'
        _say(status)
    finally:
        stamps = sorted(set(monitor.measurements) & set(monitor.commands))
        np.savez(args.out,
                 stamps=np.array(stamps, dtype=np.int64),
                 measurement=np.array([monitor.measurements[s] for s in stamps]).reshape(-1, 10),
                 command=np.array([monitor.commands[s] for s in stamps]).reshape(-1, 3),
                 measurement_count=len(monitor.measurements),
                 command_count=len(monitor.commands),
                 duplicates=monitor.duplicates, malformed=monitor.malformed, resets=resets,
                 status=status)
        _say('SAVED')             # the result is on disk; what follows is only tear-down
        executor.shutdown()
        monitor.destroy()
        rclpy.try_shutdown(context=context)
    return 0 if status == 'DONE' else 1


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='verb', required=True)
    mon = sub.add_parser('monitor', help='record boundary_state/command until the final stamp')
    mon.add_argument('--out', required=True, type=Path)
    mon.add_argument('--final-stamp', required=True, type=int, help='ns')
    mon.add_argument('--period', type=int, default=500_000, help='control period, ns')
    mon.add_argument('--timeout', type=float, default=60.0, help='wall s')
    mon.add_argument('--namespace', default=None, help='ROS namespace of the twin')
    mon.add_argument('--reset-if-missed', action='store_true',
                     help="call the plant's reset once if the first samples were missed")
    args = parser.parse_args(argv)
    return run_monitor(args)


if __name__ == '__main__':
    sys.exit(main())
