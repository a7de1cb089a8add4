"""How every twin process spins: the executor is part of the loop's timing contract.

rclpy's SingleThreadedExecutor rebuilds its wait set and dispatches a coroutine per callback,
about 125 µs per hop; the EventsExecutor of rclpy.experimental dispatches from rmw
on-new-message events in C++ and runs the lock-step loop about three times faster
(bench/pingpong.py: ~5,300 vs ~1,700 round trips/s here).  Rules for it: create every entity
before spinning (creating one from another thread while it spins deadlocks), and no guard
conditions on the node.  ``TIMO_EXECUTOR=single`` selects the standard executor instead.

CPU placement (parameter ``cpu_affinity`` of every twin process, default '': unchanged): a
lock-step period is a chain of hand-offs between processes, and where the scheduler puts
their threads changes the loop's rate by ±20 % from one start to the next on two cores.
:func:`apply_cpu_affinity` pins every thread of the calling process (rmw's and DDS's
included) to the CPUs of a list in ``taskset -c`` form ('1', '0,2', '0-3').

Every twin process starts ROS through :func:`init`: the Fast DDS shared-memory sizing of
:mod:`timo_msgs_py.fastdds` first (how long a reader may stall without losses), one BLAS
thread (:func:`single_threaded_blas`), a timer slack
of 1 ns (Linux: a thread's short sleeps and waits otherwise overshoot by the default 50 µs
slack; measured here, an idle ``spin_once(0)`` costs 90 µs with it and 35 µs without), then
``rclpy.init`` without rclpy's signal handlers: :func:`spin` ends on SIGINT or SIGTERM by
returning, so that every node is destroyed and every file closed before the context goes
(rclpy's handlers shut the context down at once, and a node still publishing then fails
with "publisher's context is invalid").

:func:`spin` drives one executor for any number of nodes of one process (a node alone, or a
composed twin) and the nodes that pace themselves by the wall clock (:class:`Paced`: the
real-time plant): it runs their due periods between executor events, in the same thread, so
no period and no callback ever run at the same time.
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Iterable
from typing import Protocol, runtime_checkable

import rclpy
from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node

from timo_msgs_py import fastdds

EXECUTORS = ('events', 'single')
#: Name of the CPU-placement parameter of the plant, controller and recorder nodes.
CPU_AFFINITY = 'cpu_affinity'
CPU_AFFINITY_DESCRIPTION = ("CPUs for every thread of this process, as for taskset -c: '1', "
                            "'0,2', '0-3' ('': leave the placement to the scheduler)")


def process_threads() -> list[int]:
    """Thread ids of this process (Linux ``/proc/self/task``; elsewhere [0]: the caller)."""
    try:
        return sorted(int(tid) for tid in os.listdir('/proc/self/task'))
    except OSError:
        return [0]


def for_every_thread(setting: Callable[[int], None]) -> None:
    """Call ``setting(tid)`` for each thread of this process (skipping one that just ended).

    For per-thread scheduling settings (affinity, policy): threads started later inherit
    them from the thread that starts them.
    """
    for tid in process_threads():
        try:
            setting(tid)
        except ProcessLookupError:
            pass


def _ranges(cpus: list[int]) -> str:
    parts, start = [], None
    for k, cpu in enumerate(cpus):
        if start is None:
            start = cpu
        if k + 1 == len(cpus) or cpus[k + 1] != cpu + 1:
            parts.append(str(start) if start == cpu else f'{start}-{cpu}')
            start = None
    return ','.join(parts)


def cpu_list_text(value: object) -> str:
    """The ``cpu_affinity`` value as text: ``-p cpu_affinity:=1`` arrives as an integer and
    ``[0, 1]`` as an integer array (the parameter is declared with dynamic typing)."""
    if isinstance(value, (list, tuple)):
        return ','.join(str(v) for v in value)
    return str(value)


def parse_cpu_list(text: object, name: str = CPU_AFFINITY) -> tuple[int, ...]:
    """CPUs of a ``taskset -c`` list ('' → ()), each one this process may use.

    Raises ValueError naming ``name``, the value and the CPUs allowed here.
    """
    allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else []
    where = f'CPUs allowed here: {_ranges(allowed)}' if allowed else 'no CPU affinity here'
    text = cpu_list_text(text).strip()
    if not text:
        return ()
    cpus: set[int] = set()
    try:
        for part in text.split(','):
            low, _, high = part.partition('-')
            first, last = int(low), int(high) if high else int(low)
            if first > last:
                raise ValueError
            cpus.update(range(first, last + 1))
    except ValueError:
        raise ValueError(f"{name} = {text!r} is not a CPU list: must read like '1', '0,2' or "
                         f"'0-3' ({where})") from None
    outside = sorted(cpus - set(allowed))
    if outside:
        raise ValueError(f'{name} = {text!r} is out of range: CPU {_ranges(outside)} cannot '
                         f'be used ({where})')
    return tuple(sorted(cpus))


def apply_cpu_affinity(text: object, name: str = CPU_AFFINITY) -> tuple[int, ...]:
    """Pin every thread of this process to the CPUs of ``text``; return them (() : unchanged).

    Threads started later inherit the placement of the thread that starts them.
    """
    cpus = parse_cpu_list(text, name)
    if cpus:
        for_every_thread(lambda tid: os.sched_setaffinity(tid, cpus))
    return cpus


def declare_cpu_affinity(node: Node) -> str:
    """Declare the read-only ``cpu_affinity`` parameter on ``node`` (dynamic typing, so that
    ``-p cpu_affinity:=1`` works) and return its value as text, checked by
    :func:`parse_cpu_list` (ValueError naming it)."""
    from rcl_interfaces.msg import ParameterDescriptor
    value = cpu_list_text(node.declare_parameter(CPU_AFFINITY, '', ParameterDescriptor(
        description=CPU_AFFINITY_DESCRIPTION, read_only=True, dynamic_typing=True)).value)
    parse_cpu_list(value)
    return value


def warn_undeclared(node: Node) -> list[str]:
    """Warn once about the parameters given to ``node`` (params file, ``-p``) that it does not
    declare: rclpy ignores them and the node runs its default, so a typo (``tip_mas``) would
    pass unnoticed.  Call after the node's last declaration; returns the names."""
    import difflib
    declared = set(getattr(node, '_parameters', {}))
    extra = sorted(set(getattr(node, '_parameter_overrides', {})) - declared)
    if extra:
        hints = []
        for name in extra:
            close = difflib.get_close_matches(name, sorted(declared), n=1)
            hints.append(f'{name} (did you mean {close[0]}?)' if close else name)
        node.get_logger().warning(
            f'ignoring parameters {node.get_name()} does not declare: {", ".join(hints)}; '
            'it runs with its defaults for them')
    return extra


#: What :func:`init` did about Fast DDS (for the node's start-up log).
middleware_setup = ''
#: Set by SIGINT or SIGTERM once :func:`init` ran: :func:`spin` returns, the caller cleans up.
stop_requested = threading.Event()
#: Signals received since :func:`init` (a second one lets callers skip slow clean-up steps).
signals_received = 0

_PR_SET_TIMERSLACK = 29


def set_timer_slack(nanoseconds: int = 1) -> bool:
    """Linux timer slack of the calling thread (threads started later inherit it)."""
    if not sys.platform.startswith('linux'):
        return False
    try:
        return ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_TIMERSLACK, nanoseconds,
                                                       0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def single_threaded_blas() -> None:
    """One BLAS thread in a twin process: the nodes' BLAS calls are on vectors of ~20 entries,
    and OpenBLAS's idle worker threads spin after each call on the CPU the loop's other
    threads need (``blas_thread_server`` in the profile of a composed run).  For libraries
    loaded now (threadpoolctl) and later (the environment variables they read at load)."""
    for name in ('OPENBLAS_NUM_THREADS', 'OMP_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ.setdefault(name, '1')
    try:
        from threadpoolctl import threadpool_limits
        threadpool_limits(1)
    except Exception:  # noqa: BLE001 - optional: without threadpoolctl the env vars still act
        pass


def _on_signal(signum, frame) -> None:
    global signals_received
    signals_received += 1
    stop_requested.set()


#: 'flag' once :func:`init` installed the twin's own handlers (nodes, the container).
_signal_mode = 'rclpy'


def install_signal_handlers() -> None:
    """SIGINT and SIGTERM set :data:`stop_requested` (main thread only; else a no-op), when
    :func:`init` was called with ``signals='flag'``."""
    if _signal_mode == 'flag' and threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            signal.signal(sig, _on_signal)


def init(args: list[str] | None = None, signals: str = 'rclpy', **kwargs) -> str:
    """``rclpy.init(args, **kwargs)`` after :func:`timo_msgs_py.fastdds.configure` and the
    timer slack; returns (and keeps in :data:`middleware_setup`) what was done about Fast DDS.

    :param signals: ``'flag'`` (the nodes and the container): no rclpy signal handlers, SIGINT
        and SIGTERM set :data:`stop_requested` and :func:`spin` returns; ``'rclpy'`` (tools and
        tests): rclpy's handlers as usual (a KeyboardInterrupt on SIGINT).
    """
    global middleware_setup, _signal_mode
    from rclpy.signals import SignalHandlerOptions

    if signals not in ('flag', 'rclpy'):
        raise ValueError(f"signals = {signals!r} is not known: 'flag' or 'rclpy'")
    middleware_setup = fastdds.configure()
    set_timer_slack()
    single_threaded_blas()
    _signal_mode = signals
    if signals == 'flag':
        kwargs.setdefault('signal_handler_options', SignalHandlerOptions.NO)
    rclpy.init(args=args, **kwargs)
    install_signal_handlers()
    return middleware_setup


def make_executor(kind: str | None = None, context=None) -> Executor:
    """An executor of ``kind`` ('events' or 'single'; default ``$TIMO_EXECUTOR`` or events)."""
    kind = kind or os.environ.get('TIMO_EXECUTOR', 'events')
    if kind not in EXECUTORS:
        raise ValueError(f'TIMO_EXECUTOR = {kind!r} is not known: must be one of {EXECUTORS}')
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor(context=context)
        # It installs asio handlers for SIGINT and SIGTERM that shut the context down at the
        # next spin_once (before the nodes are destroyed, and only for the first signal): the
        # twin's own handlers go back on top.
        install_signal_handlers()
        return executor
    return SingleThreadedExecutor(context=context)


@runtime_checkable
class Paced(Protocol):
    """A node with periods of its own on the wall clock (the real-time plant).  An attribute
    ``busy_wait = True`` makes :func:`spin` poll for its periods instead of sleeping."""

    def next_deadline(self) -> float | None:
        """Monotonic time (s) of the next period, or None while there is none."""

    def on_deadline(self, now: float) -> None:
        """Run the period that is due at ``now`` (monotonic s)."""


#: Longest wait of :func:`spin` between two looks at the stop flag and the deadlines, s.
MAX_WAIT_S = 0.1
#: A paced node with ``busy_wait`` is polled (``spin_once(0)``) when its next period is this
#: close, s, instead of the executor sleeping until it.
BUSY_WAIT_WINDOW_S = 0.01


def spin(nodes: Node | Iterable[Node], kind: str | None = None,
         until: Callable[[], bool] | None = None, executor: Executor | None = None) -> None:
    """Spin ``nodes`` on one executor until shutdown, :data:`stop_requested` or ``until()``.

    Between executor events the due periods of :class:`Paced` nodes run in this thread; with
    no period due, the executor waits for events until the nearest deadline.  Exceptions
    raised in callbacks and periods propagate.

    spin_once in a loop rather than spin(): this rclpy's EventsExecutor.spin() busy-loops,
    ignores signals and has no time-out; spin_once serves timers and returns.
    """
    nodes = [nodes] if isinstance(nodes, Node) else list(nodes)
    own = executor is None
    if own:
        executor = make_executor(kind, context=nodes[0].context if nodes else None)
        for node in nodes:
            executor.add_node(node)
    paced = [node for node in nodes if isinstance(node, Paced)]
    busy = [node for node in paced if getattr(node, 'busy_wait', False)]
    context = nodes[0].context if nodes else rclpy.get_default_context()
    monotonic = time.monotonic
    try:
        while context.ok() and not stop_requested.is_set() and not (until and until()):
            wait = MAX_WAIT_S
            polling = False
            for node in paced:
                deadline = node.next_deadline()
                if deadline is None:
                    continue
                now = monotonic()
                if deadline <= now:
                    node.on_deadline(now)
                    wait = 0.0
                else:
                    wait = min(wait, deadline - now)
                    polling = polling or (node in busy and deadline - now < BUSY_WAIT_WINDOW_S)
            executor.spin_once(timeout_sec=0.0 if polling else wait)
    finally:
        if own:
            executor.shutdown()


#: Longest wait at shutdown for the readers of a node's reliable publishers to acknowledge
#: what was published (:func:`flush_publishers`), s.
FLUSH_TIMEOUT_S = 2.0


def stopping(nodes: Iterable[Node]) -> None:
    """Call each node's ``on_stop()`` (if it has one) before the nodes are flushed and
    destroyed: the plant publishes its final status there."""
    for node in nodes:
        on_stop = getattr(node, 'on_stop', None)
        if on_stop is not None:
            on_stop()


def flush_publishers(nodes: Iterable[Node], timeout_s: float = FLUSH_TIMEOUT_S) -> bool:
    """Wait until every reliable reader of the nodes' publishers has acknowledged all that
    was published, at most ``timeout_s`` in all (a second signal cuts it short): a reader that
    fell behind (a recorder starved of CPU) then gets the end of the run, the plant's final
    status included, before the writers and their histories are gone.  Readers that keep up
    have acknowledged already, so this costs nothing then.  Best-effort publishers (``clock``)
    return at once.  True if everything was acknowledged."""
    from rclpy.duration import Duration

    deadline = time.monotonic() + timeout_s
    for node in nodes:
        for publisher in list(node.publishers):
            remaining = deadline - time.monotonic()
            if remaining <= 0 or signals_received >= 2:
                return False
            try:
                if not publisher.wait_for_all_acked(Duration(nanoseconds=int(remaining * 1e9))):
                    return False
            except Exception:  # noqa: BLE001 - a publisher already destroyed, a context gone
                continue
    return True


def run_nodes(build: Callable[[], list[Node]], args: list[str] | None = None,
              name: str = 'timo') -> int:
    """The ``main`` of a twin executable: :func:`init`, ``build()`` the nodes, :func:`spin`
    them until a signal or shutdown, then destroy them and shut down; returns the exit code.

    Exit codes: 0 after a signal or a normal end; 2 if the nodes refuse their parameters
    (the reason is logged, no traceback); a node's own ``exit_code`` attribute if it set one
    (e.g. the plant's 3 = gave up on a silent controller, 4 = the loop diverged).
    """
    from rclpy.exceptions import ParameterException
    from rclpy.executors import ExternalShutdownException

    init(args, signals='flag')
    nodes: list[Node] = []
    code = 0
    try:
        nodes = build()
        spin(nodes)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except (ValueError, TypeError, ParameterException) as error:
        rclpy.logging.get_logger(name).error(f'invalid parameters: {error}')
        code = 2
    finally:
        if nodes and rclpy.ok():
            stopping(nodes)
            flush_publishers(nodes)
        for node in reversed(nodes):
            code = code or int(getattr(node, 'exit_code', 0) or 0)
            node.destroy_node()
        rclpy.try_shutdown()
    return code
