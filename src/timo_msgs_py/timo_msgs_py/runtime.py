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
:mod:`timo_msgs_py.fastdds` first (how long a reader may stall without losses), then
``rclpy.init``.
"""
from __future__ import annotations

import os
from collections.abc import Callable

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


#: What :func:`init` did about Fast DDS (for the node's start-up log).
middleware_setup = ''


def init(args: list[str] | None = None, **kwargs) -> str:
    """``rclpy.init(args, **kwargs)`` after :func:`timo_msgs_py.fastdds.configure`; returns
    (and keeps in :data:`middleware_setup`) what was done about Fast DDS."""
    global middleware_setup
    middleware_setup = fastdds.configure()
    rclpy.init(args=args, **kwargs)
    return middleware_setup


def make_executor(kind: str | None = None) -> Executor:
    """An executor of ``kind`` ('events' or 'single'; default ``$TIMO_EXECUTOR`` or events)."""
    kind = kind or os.environ.get('TIMO_EXECUTOR', 'events')
    if kind not in EXECUTORS:
        raise ValueError(f'TIMO_EXECUTOR = {kind!r} is not known: must be one of {EXECUTORS}')
    if kind == 'events':
        from rclpy.experimental import EventsExecutor
        return EventsExecutor()
    return SingleThreadedExecutor()


def spin(node: Node, kind: str | None = None) -> None:
    """Spin ``node`` until shutdown; exceptions raised in callbacks propagate."""
    executor = make_executor(kind)
    executor.add_node(node)
    try:
        # spin_once in a loop rather than spin(): this rclpy's EventsExecutor.spin() starved
        # the node's timers in a trial here (they never fired), spin_once serves them.
        while node.context.ok():
            executor.spin_once(timeout_sec=0.1)
    finally:
        executor.shutdown()
