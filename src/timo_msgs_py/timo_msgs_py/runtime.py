"""How every twin process spins: the executor is part of the loop's timing contract.

rclpy's SingleThreadedExecutor rebuilds its wait set and dispatches a coroutine per callback,
about 125 µs per hop; the EventsExecutor of rclpy.experimental dispatches from rmw
on-new-message events in C++ and runs the lock-step loop about three times faster
(bench/pingpong.py: ~5,300 vs ~1,700 round trips/s here).  Rules for it: create every entity
before spinning (creating one from another thread while it spins deadlocks), and no guard
conditions on the node.  ``TIMO_EXECUTOR=single`` selects the standard executor instead.
"""
from __future__ import annotations

import os

from rclpy.executors import Executor, SingleThreadedExecutor
from rclpy.node import Node

EXECUTORS = ('events', 'single')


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
