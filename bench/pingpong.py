"""Ping-pong between two rclpy processes: which executor pattern gives the fastest lock-step loop.

``python bench/pingpong.py [--executor single|thread|spin_once|spin_once_ex|events|waitset|busy]
[--count N] [--fresh] [--raw] [--lean] [--stats] [--profile] [--repeat R]`` starts an echo process
and a ping process (both are subprocesses of this file: ``--role echo`` / ``--role ping``).
Ping sends a sensor_msgs/JointState (5 names, position[5], velocity[5], stamp); echo answers with
a JointState (3 names, effort[3], same stamp). QoS is reliable, KEEP_LAST 10, on a fresh topic for
each run. Both roles wait for the match (``pub.get_subscription_count()`` and
``node.count_publishers(topic)``). Then come 300 untimed round trips and ``count`` timed ones. The
script prints ``RESULT pingpong_per_s=<x>``. Other code can call ``measure_pingpong(count,
executor)``, which returns round trips/s and kills both processes if they run past the timeout.

Findings (2026-12, 2-core VM, rclpy 7.1.6, Fast DDS, 5000 round trips, two runs each):

| variant (both processes)                                              | round trips/s   |
|-----------------------------------------------------------------------|-----------------|
| single: rclpy.spin(node, SingleThreadedExecutor), answer in callback  | 1824 / 1607     |
| thread: executor.spin() in a thread, main thread waits on an Event    | 1589 / 1604     |
| spin_once: rclpy.spin_once(node, timeout_sec=1.0) polling             | 1435 / 1556     |
| spin_once, timeout_sec=None (no timeout timer)                        | 1531 / 1656     |
| spin_once_ex: persistent executor.spin_once(1.0)                      | 1484 / 1457     |
| events: rclpy.experimental.EventsExecutor, answer in callback         | 5278 / 5493     |
| waitset: one reused _rclpy.WaitSet, wait + take_message, no executor  | 4921 / 5891     |
| busy: take_message polled with no wait (both spin at 100 % CPU)       | 1549 / 2465     |
| single + fresh message every cycle                                    | 1684 / 1619     |
| single + raw=True on the ping subscription                            | 1765 / 1662     |
| single + lean nodes (no parameter services, no rosout)                | 1859 / 1727     |
| waitset + fresh message every cycle                                   | 5633 / 5517     |
| waitset + raw=True on the ping subscription                           | 5377 / 6886     |
| events + lean nodes                                                   | 4498 / 5640     |

Earlier figures for this setup were 2,700/s for spin_once and 3,900/s for thread. These runs did
not reproduce them: every rclpy executor variant gave 1,400-1,900/s. Runs vary by ±20 %, and a
single run of 2,800/s was seen once. Pinning both processes to one core (taskset -c 0) changes
little: 1883 single, 6075 waitset, 5653 events.

Where the time goes (``--stats``: medians in µs, perf_counter_ns and the rmw source/received
timestamps of the message info):
* single: RTT 607. On each side, the rmw received timestamp -> Python callback entry takes
  162-186: this is the executor rebuilding a wait set over every node entity (subscription,
  parameter services, guards), rcl_wait, Task/coroutine dispatch, take and deserialise. Writer
  stamp -> reader receive takes 66-68 and publish() about 70. Building the message takes 1-2.
* waitset: RTT 150. Receive -> handler takes 35, source -> receive 23-28, publish() 39-94.
* events: RTT 186, publish() 50-55 on each side.
* publish() to a topic with no remote reader costs about 5 µs (6 µs with an unspun local
  reader). Most of the 40-90 µs of a cross-process publish is Fast DDS's synchronous
  inter-process delivery (waking the peer), not Python.
* cProfile of the single ping: most of the time is in Executor._wait_for_ready_callbacks
  (ExitStack/enter_context for about 20 handles a spin, can_execute filtering), then Task.__call__
  and context.ok(). The rcl wait, take and publish calls are a minority.
So the stock Python executor costs about 250 µs of the ~600 µs round trip (about 125 µs a hop).
The events executor or a raw wait set removes most of it. What is left, about 150-190 µs, is DDS
transport plus 2 publishes. Reusing the message object instead of building one each cycle saves
only about 1 µs. raw=True on the ping subscription saves a few µs, within the noise.

EventsExecutor verdict: it does deliver across processes (above, and a separate 20-message test
with every combination of creating the subscription before or after add_node, spin_once(0),
spin_once(0.1) and rclpy.spin_once(node, executor=ex)). Three things look like "no messages":
(1) publishing before discovery has matched. The first message is then lost, and a lock-step
loop waits for ever; this happens with any executor. (2) A node holding a guard condition: the
executor raises RuntimeError('Guard conditions not supported') from spin, and in a spin thread
that error is easy to miss. (3) Creating a subscription or publisher from another thread while
ex.spin() runs in a thread deadlocks in Node._wake_executor -> EventsExecutor.wake(). Create
every entity before starting the spin thread (or spin in the main thread). Such a deadlocked
process ignores SIGTERM (timeout(1) does not end it); kill it with SIGKILL. Its callbacks also
ignore callback groups. It needs no special rmw feature beyond
rcl_subscription_set_on_new_message_callback, which rmw_fastrtps_cpp supports.
"""
from __future__ import annotations

import argparse
import array
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
VENV = REPO / '.venv'

EXECUTORS = ('single', 'thread', 'spin_once', 'spin_once_ex', 'events', 'waitset', 'busy')
PING_NAMES = ['j0', 'j1', 'j2', 'j3', 'j4']
PONG_NAMES = ['u0', 'u1', 'u2']
WARMUP = 300                    # untimed round trips before the clock starts
DISCOVERY_TIMEOUT_S = 20.0


class _Done(Exception):
    """Raised from a callback to leave rclpy.spin()."""


# --------------------------------------------------------------------------------------------
# parent side: start both roles, collect the result
# --------------------------------------------------------------------------------------------

def _child_env() -> dict:
    env = dict(os.environ)
    env.setdefault('AMENT_PREFIX_PATH', str(VENV))
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env.setdefault('ROS_DOMAIN_ID', '77')
    env['PYTHONUNBUFFERED'] = '1'
    return env


def _kill(proc: subprocess.Popen) -> None:
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()


def run_pingpong(count: int = 5000, executor: str = 'single', *, fresh: bool = False,
                 raw: bool = False, lean: bool = False, stats: bool = False,
                 profile: bool = False, spin_timeout: float | None = None,
                 timeout_s: float | None = None) -> dict:
    """Run one ping-pong (an echo process and a ping process); return the ping's result dict."""
    if executor not in EXECUTORS:
        raise ValueError(f'executor must be one of {EXECUTORS}')
    if timeout_s is None:
        timeout_s = 30.0 + count / 300.0
    topic = f'/pingpong_{os.getpid()}_{time.monotonic_ns() % 10**9}'
    common = [sys.executable, str(Path(__file__).resolve()), '--executor', executor,
              '--count', str(count), '--topic', topic]
    if fresh:
        common.append('--fresh')
    if lean:
        common.append('--lean')
    if stats:
        common.append('--stats')
    if spin_timeout is not None:
        common += ['--spin-timeout', str(spin_timeout)]
    env = _child_env()
    echo = subprocess.Popen(common + ['--role', 'echo'], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    ping_cmd = common + ['--role', 'ping'] + (['--raw'] if raw else []) + \
        (['--profile'] if profile else [])
    ping = subprocess.Popen(ping_cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, start_new_session=True)
    try:
        try:
            p_out, p_err = ping.communicate(timeout=timeout_s)
        except subprocess.TimeoutExpired:
            _kill(ping)
            _kill(echo)
            raise TimeoutError(
                f'ping-pong ({executor}) did not finish in {timeout_s:.0f} s') from None
        try:
            e_out, e_err = echo.communicate(timeout=10.0)
        except subprocess.TimeoutExpired:
            _kill(echo)
            e_out, e_err = '', 'echo killed after timeout'
    finally:
        _kill(ping)
        _kill(echo)
    result = None
    for line in p_out.splitlines():
        if line.startswith('PINGRESULT '):
            result = json.loads(line[len('PINGRESULT '):])
    if result is None:
        raise RuntimeError(f'ping failed (rc={ping.returncode}):\n{p_out}\n{p_err}\n'
                           f'echo:\n{e_out}\n{e_err}')
    for line in e_out.splitlines():
        if line.startswith('ECHORESULT '):
            result['echo'] = json.loads(line[len('ECHORESULT '):])
    if profile:
        result['profile'] = p_err
    return result


def measure_pingpong(count: int, executor: str) -> float:
    """Round trips per second of the ping-pong between two processes (see module docstring).

    Starts an echo process and a ping process (both subprocesses of this module), waits for
    discovery, runs ``WARMUP`` untimed round trips and then ``count`` timed ones. Raises
    TimeoutError if they do not finish in time (both processes are killed).
    """
    return float(run_pingpong(count, executor)['per_s'])


# --------------------------------------------------------------------------------------------
# child side: the two roles
# --------------------------------------------------------------------------------------------

def _now_ns() -> int:
    return time.perf_counter_ns()


class Role:
    """State shared by every executor variant: node, pub/sub, message builders, stamps."""

    def __init__(self, args):
        import rclpy
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState

        self.args = args
        self.rclpy = rclpy
        self.JointState = JointState
        self.is_ping = args.role == 'ping'
        rclpy.init()
        kw = {}
        if args.lean:
            kw = dict(start_parameter_services=False, enable_rosout=False)
        self.node = rclpy.create_node(f'pp_{args.role}_{os.getpid()}', **kw)
        qos = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                         history=HistoryPolicy.KEEP_LAST)
        ping_t, pong_t = args.topic + '/ping', args.topic + '/pong'
        self.out_topic, self.in_topic = (ping_t, pong_t) if self.is_ping else (pong_t, ping_t)
        self.pub = self.node.create_publisher(JointState, self.out_topic, qos)
        raw = bool(args.raw and self.is_ping)
        self.raw = raw
        self.sub = None
        self.qos = qos
        self.total = WARMUP + args.count
        self.n = 0                         # messages received so far
        self.t_start = self.t_end = 0
        self.stats = args.stats
        # per cycle stamps (ns): callback entry, publish start, publish end; DDS stamps
        self.st_cb, self.st_p0, self.st_p1 = [], [], []
        self.st_src, self.st_rcv, self.st_cbwall = [], [], []
        self.last_stamp = None
        # reusable outgoing message
        if self.is_ping:
            self.msg = JointState(name=list(PING_NAMES), position=[0.0] * 5, velocity=[0.0] * 5)
        else:
            self.msg = JointState(name=list(PONG_NAMES), effort=[0.0] * 3)

    # -- subscription --------------------------------------------------------------------
    def make_sub(self, callback):
        self.sub = self.node.create_subscription(self.JointState, self.in_topic, callback,
                                                 self.qos, raw=self.raw)
        return self.sub

    def wait_discovery(self) -> None:
        deadline = time.monotonic() + DISCOVERY_TIMEOUT_S
        while (self.pub.get_subscription_count() < 1
               or self.node.count_publishers(self.in_topic) < 1):
            if time.monotonic() > deadline:
                raise TimeoutError(f'{self.args.role}: discovery timed out')
            time.sleep(0.01)
        time.sleep(0.05)       # let the reverse direction settle too

    # -- message building ----------------------------------------------------------------
    def build(self, k: int, incoming):
        """Outgoing message number k (ping) or the answer to `incoming` (echo)."""
        if self.args.fresh:
            if self.is_ping:
                m = self.JointState(name=list(PING_NAMES), position=[0.001 * k] * 5,
                                    velocity=[0.002 * k] * 5)
                m.header.stamp.sec = k
                return m
            m = self.JointState(name=list(PONG_NAMES), effort=[0.5, 0.25, 0.125])
            m.header.stamp = incoming.header.stamp
            return m
        m = self.msg
        if self.is_ping:
            v = 0.001 * k
            m.position = array.array('d', (v, v, v, v, v))
            m.velocity = array.array('d', (v, v, v, v, v))
            m.header.stamp.sec = k
        else:
            m.effort = array.array('d', (0.5, 0.25, 0.125))
            m.header.stamp = incoming.header.stamp
        return m

    # -- per-message logic ---------------------------------------------------------------
    def on_message(self, msg, info=None) -> bool:
        """Handle one incoming message and publish the next one; return True when finished."""
        t_cb = _now_ns()
        if self.stats and info is not None:
            self.st_cbwall.append(time.time_ns())
            self.st_src.append(info['source_timestamp'])
            self.st_rcv.append(info['received_timestamp'])
        self.n += 1
        if self.is_ping:
            if not self.raw:
                k = msg.header.stamp.sec
                if k != self.n - 1:
                    raise RuntimeError(f'lock-step broken: got {k}, expected {self.n - 1}')
            if self.n == WARMUP:
                self.t_start = _now_ns()
            if self.n >= self.total:
                self.t_end = _now_ns()
                return True
            return self._send(self.n, None, t_cb)
        self._send(self.n, msg, t_cb)
        return self.n >= self.total

    def _send(self, k, incoming, t_cb=None) -> bool:
        t0 = _now_ns()
        out = self.build(k, incoming)
        self.pub.publish(out)
        if self.stats:
            self.st_cb.append(t_cb if t_cb is not None else t0)
            self.st_p0.append(t0)
            self.st_p1.append(_now_ns())
        return False

    def kick(self) -> None:
        """Ping: publish message 0."""
        self._send(0, None)

    # -- teardown and report -------------------------------------------------------------
    def finish(self) -> None:
        res = {'role': self.args.role, 'n': self.n}
        if self.is_ping and self.t_end:
            dt = (self.t_end - self.t_start) / 1e9
            res.update(per_s=self.args.count / dt, seconds=dt, count=self.args.count,
                       executor=self.args.executor, fresh=self.args.fresh, raw=self.raw,
                       lean=self.args.lean)
        if self.stats:
            res['stats'] = self._stats()
        if not self.is_ping:
            # let the last pong reach the ping before tearing the writer down
            deadline = time.monotonic() + 2.0
            while self.pub.get_subscription_count() > 0 and time.monotonic() < deadline:
                time.sleep(0.01)
        tag = 'PINGRESULT ' if self.is_ping else 'ECHORESULT '
        print(tag + json.dumps(res), flush=True)
        try:
            self.node.destroy_node()
        finally:
            self.rclpy.try_shutdown()

    def _stats(self) -> dict:
        import statistics as S

        def med(xs):
            xs = xs[WARMUP:] if len(xs) > WARMUP + 10 else xs
            return S.median(xs) / 1000.0 if xs else None     # us

        out = {}
        # user code: callback entry -> publish returned (build + publish)
        out['cb_to_pub_end_us'] = med([b - a for a, b in zip(self.st_cb, self.st_p1, strict=True)])
        out['build_us'] = med([b - a for a, b in zip(self.st_cb, self.st_p0, strict=True)])
        out['publish_call_us'] = med([b - a for a, b in zip(self.st_p0, self.st_p1, strict=True)])
        if self.st_src:
            # incoming message: writer stamp -> reader DDS receive -> Python callback entry
            out['dds_src_to_rcv_us'] = med(
                [r - s for s, r in zip(self.st_src, self.st_rcv, strict=True)])
            out['rcv_to_callback_us'] = med(
                [c - r for r, c in zip(self.st_rcv, self.st_cbwall, strict=True)])
            out['src_to_callback_us'] = med(
                [c - s for s, c in zip(self.st_src, self.st_cbwall, strict=True)])
        if self.is_ping and len(self.st_cb) > 1:
            # round trip: publish start of k -> callback entry of reply k
            out['rtt_us'] = med([c - p for p, c in zip(self.st_p0[:-1], self.st_cb[1:],
                                                                 strict=False)])
        return out


# -- executor variants -------------------------------------------------------------------------

def _cb_factory(role, with_info):
    if with_info:
        def cb(msg, info):
            if role.on_message(msg, info):
                raise _Done()
    else:
        def cb(msg):
            if role.on_message(msg):
                raise _Done()
    return cb


def run_single(role) -> None:
    """rclpy.spin(node) on a SingleThreadedExecutor; the callback answers directly."""
    from rclpy.executors import SingleThreadedExecutor
    role.make_sub(_cb_factory(role, role.stats))
    role.wait_discovery()
    ex = SingleThreadedExecutor()
    if role.is_ping:
        role.kick()
    try:
        role.rclpy.spin(role.node, executor=ex)
    except _Done:
        pass
    ex.shutdown(timeout_sec=0)


def run_events(role) -> None:
    """rclpy.experimental.EventsExecutor; the callback answers directly."""
    from rclpy.experimental import EventsExecutor
    done = threading.Event()

    def cb(*a):
        if role.on_message(*a):
            done.set()
            raise _Done()

    role.make_sub(cb)
    ex = EventsExecutor()
    ex.add_node(role.node)
    role.wait_discovery()
    if role.is_ping:
        role.kick()
    try:
        while not done.is_set():
            ex.spin_once(timeout_sec=1.0)
    except _Done:
        pass
    try:
        ex.remove_node(role.node)
    except Exception:
        pass
    ex.shutdown(timeout_sec=0)


def run_thread(role) -> None:
    """SingleThreadedExecutor spinning in its own thread.

    Ping: the main thread publishes and blocks on a threading.Event set by the callback.
    Echo: the callback answers directly; the main thread waits for the end.
    """
    from rclpy.executors import SingleThreadedExecutor
    ev = threading.Event()
    done = threading.Event()
    box = [None, None]
    if role.is_ping:
        def cb(*a):
            box[0] = a
            ev.set()
    else:
        def cb(*a):
            if role.on_message(*a):
                done.set()
    role.make_sub(cb if not role.stats else (lambda m, i: cb(m, i)))
    role.wait_discovery()
    ex = SingleThreadedExecutor()
    ex.add_node(role.node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    if role.is_ping:
        role.kick()
        while True:
            ev.wait()
            ev.clear()
            if role.on_message(*box[0]):
                break
    else:
        done.wait()
    ex.shutdown(timeout_sec=1.0)
    th.join(timeout=2.0)


def run_spin_once(role, persistent: bool) -> None:
    """Polling: publish, then rclpy.spin_once() until the answer has been handled."""
    from rclpy.executors import SingleThreadedExecutor
    flag = [False, False]              # got, finished

    def cb(*a):
        flag[0] = True
        flag[1] = role.on_message(*a)

    role.make_sub(cb if not role.stats else (lambda m, i: cb(m, i)))
    role.wait_discovery()
    if persistent:
        ex = SingleThreadedExecutor()
        ex.add_node(role.node)
        spin = ex.spin_once
    else:
        node = role.node
        spin_once = role.rclpy.spin_once

        def spin(timeout_sec):
            spin_once(node, timeout_sec=timeout_sec)
    if role.is_ping:
        role.kick()
    timeout = None if role.args.spin_timeout < 0 else role.args.spin_timeout
    while not flag[1]:
        spin(timeout_sec=timeout)
    if persistent:
        ex.shutdown(timeout_sec=0)


def run_waitset(role, busy: bool) -> None:
    """Raw loop on one reused rcl wait set: wait -> take_message -> handle (no executor)."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
    role.make_sub(lambda m: None)          # callback never used
    role.wait_discovery()
    sub = role.sub
    h = sub.handle
    msg_type = sub.msg_type
    raw = sub.raw
    ctx = role.node.context
    ws = _rclpy.WaitSet(1, 0, 0, 0, 0, 0, ctx.handle)
    want_info = role.stats
    on_message = role.on_message
    if role.is_ping:
        role.kick()
    with h:
        while True:
            if not busy:
                ws.clear_entities()
                ws.add_subscription(h)
                ws.wait(1_000_000_000)
            taken = h.take_message(msg_type, raw)
            if taken is None:
                continue
            if (on_message(taken[0], taken[1]) if want_info else on_message(taken[0])):
                break
    ws.destroy_when_not_in_use()


def _child_main(args) -> int:
    role = Role(args)
    prof = None
    if args.profile and role.is_ping:
        import cProfile
        prof = cProfile.Profile()
    try:
        if prof:
            prof.enable()
        ex = args.executor
        if ex == 'single':
            run_single(role)
        elif ex == 'events':
            run_events(role)
        elif ex == 'thread':
            run_thread(role)
        elif ex == 'spin_once':
            run_spin_once(role, persistent=False)
        elif ex == 'spin_once_ex':
            run_spin_once(role, persistent=True)
        elif ex == 'waitset':
            run_waitset(role, busy=False)
        elif ex == 'busy':
            run_waitset(role, busy=True)
        if prof:
            prof.disable()
    finally:
        role.finish()
    if prof:
        import pstats
        pstats.Stats(prof, stream=sys.stderr).sort_stats('tottime').print_stats(25)
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description='rclpy ping-pong between two processes')
    ap.add_argument('--executor', default='single', choices=EXECUTORS)
    ap.add_argument('--count', type=int, default=5000)
    ap.add_argument('--role', choices=('ping', 'echo'))
    ap.add_argument('--topic', default='/pingpong')
    ap.add_argument('--fresh', action='store_true', help='new message object every cycle')
    ap.add_argument('--raw', action='store_true', help='ping subscribes with raw=True')
    ap.add_argument('--lean', action='store_true',
                    help='nodes without parameter services and rosout')
    ap.add_argument('--stats', action='store_true', help='per-cycle time stamps (medians)')
    ap.add_argument('--profile', action='store_true', help='cProfile the ping process')
    ap.add_argument('--spin-timeout', type=float, default=1.0,
                    help='timeout_sec of spin_once (negative: None, i.e. no timeout timer)')
    ap.add_argument('--repeat', type=int, default=1)
    args = ap.parse_args(argv)
    if args.role:
        return _child_main(args)
    for _ in range(args.repeat):
        res = run_pingpong(args.count, args.executor, fresh=args.fresh, raw=args.raw,
                           lean=args.lean, stats=args.stats, profile=args.profile,
                           spin_timeout=args.spin_timeout)
        if args.stats:
            print('stats ping:', json.dumps(res.get('stats')))
            print('stats echo:', json.dumps(res.get('echo', {}).get('stats')))
        if args.profile:
            print(res['profile'])
        print(f"RESULT pingpong_per_s={res['per_s']:.0f}")
    return 0


if __name__ == '__main__':
    sys.exit(main())
