"""The recorder's CPU priority: ``normal`` (the default) or ``idle``, a background process that
never takes a core from the loop.

On two cores, a recorder at normal priority slows the lock-step loop by 1.3-1.5x although
the machine is not saturated (bench/recorder.py): the scheduler places the recorder's
threads where the plant's or the controller's thread is about to run, and the loop, whose
period is a chain of hand-offs, waits.  Under ``SCHED_IDLE`` (Linux) the recorder runs only
on a CPU that nothing else wants, and a waking loop thread preempts it at once.  Nothing is
lost while the loop leaves CPU time over (it uses about one of two cores here): the readers
are reliable with deep histories, and drops would be counted and reported.  But under CPU
contention (two hogs on two cores) an idle recorder gets no CPU at all: 368 of 38,001
periods recorded.  Hence ``normal`` by default (it kept up there), ``idle`` on request.
"""
from __future__ import annotations

import os

#: Allowed values of the recorder parameter ``cpu_priority``.
CPU_PRIORITIES = ('idle', 'normal')


def check(value: str) -> str:
    """``value`` if it is one of :data:`CPU_PRIORITIES`, else ValueError naming the choices."""
    if value not in CPU_PRIORITIES:
        raise ValueError(f'cpu_priority = {value!r} is not allowed: must be one of '
                         f'{", ".join(CPU_PRIORITIES)}')
    return value


def apply(value: str) -> str:
    """Give every thread of this process the priority ``value``; return what was applied.

    'idle': ``SCHED_IDLE`` for each thread that exists now (rmw's and DDS's threads are
    started with the context); threads created later inherit it.  Where ``SCHED_IDLE`` is
    not available, ``nice(19)``.  'normal': nothing is changed.
    """
    from timo_msgs_py.runtime import for_every_thread  # (rclpy is imported lazily)

    check(value)
    if value == 'normal':
        return 'normal'
    if hasattr(os, 'sched_setscheduler') and hasattr(os, 'SCHED_IDLE'):
        param = os.sched_param(0)

        def idle(tid: int) -> None:
            try:
                os.sched_setscheduler(tid, os.SCHED_IDLE, param)
            except PermissionError:
                pass

        for_every_thread(idle)
        return 'SCHED_IDLE'
    os.nice(19 - os.nice(0))
    return 'nice 19'
