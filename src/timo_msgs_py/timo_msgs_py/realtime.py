"""What a real-time twin does to the thread that runs its periods, as far as Python allows.

ros2_control's controller manager runs read → update → write in one thread at ``SCHED_FIFO``
(priority 50, even without a real-time kernel), pins it to a CPU of its own when asked, locks
its memory and leaves the ROS executor to another thread.  The twin's periods already run in
one thread (:func:`timo_msgs_py.runtime.spin`: the periods between the executor's callbacks);
:func:`apply` gives that thread the rest, each lever on its own switch (the plant's
parameters ``realtime_priority``, ``realtime_cpu``, ``lock_memory``, ``freeze_gc``), and
:func:`release` undoes what must not outlive the run:

* ``SCHED_FIFO`` at ``priority`` (1-99) for the calling thread only; the threads DDS started
  stay at normal priority.  Needs CAP_SYS_NICE or an RLIMIT_RTPRIO (``ulimit -r``); without
  it, one warning line and the run goes on at normal priority.  Linux throttles real-time
  threads to ``sched_rt_runtime_us`` of every ``sched_rt_period_us`` (95 %: 50 ms of every
  second) so that a runaway one cannot freeze the machine; a busy-polling FIFO loop would hit
  that limit and lose 100 periods each second, so at FIFO the twin waits for its periods by
  sleeping (timed waits of a real-time thread get no timer slack and preempt normal threads
  at once).  On two vCPUs a FIFO loop owns its CPU whenever it has work, so DDS, the
  controller's callbacks of another process and every other program share the second one.
* ``cpu``: the calling thread on that CPU, every other thread of the process on the others
  (threads started later inherit their starter's placement).
* ``lock_memory``: ``mlockall(MCL_CURRENT | MCL_FUTURE)``, so no page of the process is paged
  out or faulted in during the run (needs CAP_IPC_LOCK or a large enough RLIMIT_MEMLOCK;
  otherwise a warning).
* ``freeze_gc``: ``gc.freeze()`` (what start-up allocated is never scanned again) and the
  cyclic collector off for the run: it stops the world for a time that grows with the live
  objects, far longer than a 0.5 ms period.  :func:`release` turns it back on.  Reference
  counting still frees everything that is not in a cycle; the loop makes no cycles.

Nothing here imports ROS.
"""
from __future__ import annotations

import ctypes
import gc
import os
import threading
from dataclasses import dataclass

_MCL_CURRENT, _MCL_FUTURE = 1, 2


@dataclass(frozen=True)
class Levers:
    """Which levers to pull (see the module docstring); the defaults pull none but the
    garbage collector's."""

    priority: int = 0
    cpu: int = -1
    lock_memory: bool = False
    freeze_gc: bool = True

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= 99:
            raise ValueError(f'realtime_priority = {self.priority} is out of range: must be 0 '
                             '(off) or a SCHED_FIFO priority 1-99')
        allowed = sorted(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else []
        if self.cpu != -1 and self.cpu not in allowed:
            raise ValueError(f'realtime_cpu = {self.cpu} is out of range: must be -1 (off) or '
                             f'a CPU this process may use ({allowed})')

    @property
    def sleeps(self) -> bool:
        """A FIFO loop waits for its periods by sleeping, never by polling (throttling)."""
        return self.priority > 0


def _threads() -> list[int]:
    try:
        return sorted(int(tid) for tid in os.listdir('/proc/self/task'))
    except OSError:
        return []


def apply(levers: Levers) -> tuple[list[str], list[str]]:
    """Pull the levers for the calling thread; returns (what was applied, warnings: one line
    each for a lever that was not permitted)."""
    applied: list[str] = []
    warnings: list[str] = []
    if levers.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(levers.priority))
            applied.append(f'SCHED_FIFO {levers.priority}')
        except (PermissionError, OSError, AttributeError) as error:
            warnings.append(f'realtime_priority = {levers.priority}: SCHED_FIFO is not '
                            f'permitted here ({error.__class__.__name__}: needs CAP_SYS_NICE '
                            'or an rtprio limit); running at normal priority')
    if levers.cpu >= 0:
        own = threading.get_native_id()
        others = set(os.sched_getaffinity(0)) - {levers.cpu}
        os.sched_setaffinity(0, {levers.cpu})
        if others:
            for tid in _threads():
                if tid != own:
                    try:
                        os.sched_setaffinity(tid, others)
                    except (ProcessLookupError, OSError):
                        pass
        applied.append(f'loop on CPU {levers.cpu}, other threads on '
                       f'{",".join(map(str, sorted(others))) or "the same"}')
    if levers.lock_memory:
        libc = ctypes.CDLL(None, use_errno=True)
        if libc.mlockall(_MCL_CURRENT | _MCL_FUTURE) == 0:
            applied.append('memory locked')
        else:
            warnings.append(f'lock_memory: mlockall failed ({os.strerror(ctypes.get_errno())}:'
                            ' needs CAP_IPC_LOCK or a larger memlock limit); running unlocked')
    if levers.freeze_gc:
        gc.collect()
        gc.freeze()
        gc.disable()
        applied.append(f'gc frozen ({gc.get_freeze_count()} objects), off for the run')
    return applied, warnings


def release(levers: Levers) -> None:
    """What must not outlive the run: the cyclic collector back on (frozen objects stay
    frozen), normal priority for the thread."""
    if levers.freeze_gc:
        gc.enable()
    if levers.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except (PermissionError, OSError, AttributeError):
            pass
