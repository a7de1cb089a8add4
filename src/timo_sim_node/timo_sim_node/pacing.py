"""Wall-clock pacing of the real-time plant: the schedule of its periods and how late each
one started (no ROS import).

The schedule is fixed: period k is due at t_start + k·Tc/real_time_factor, so one late period
does not shift the ones after it.  A period that starts more than :data:`RESYNC_S` late
(the process was stopped, the machine stalled) restarts the schedule from now instead of
running a burst of periods back to back to catch up.
"""
from __future__ import annotations

import math

import numpy as np

#: Lateness above which the schedule restarts from now instead of catching up, s.
RESYNC_S = 0.1


class LatenessHistogram:
    """How late periods started: a histogram of 1 µs bins up to ``limit_s`` (one overflow bin
    beyond), so memory stays bounded however long the run; percentiles to the bin, the
    maximum exact."""

    def __init__(self, limit_s: float = 0.05, bin_s: float = 1e-6) -> None:
        self.bin_s = bin_s
        self.counts = np.zeros(int(round(limit_s / bin_s)) + 1, dtype=np.int64)
        self.total = 0
        self.maximum = 0.0

    def add(self, lateness_s: float) -> None:
        """Record one period that started ``lateness_s`` after it was due (< 0 counts as 0)."""
        if lateness_s > self.maximum:
            self.maximum = lateness_s
        index = int(lateness_s / self.bin_s) if lateness_s > 0 else 0
        last = self.counts.size - 1
        self.counts[index if index < last else last] += 1
        self.total += 1

    def percentile(self, q: float) -> float:
        """The ``q``-th percentile (0-100) in s: the upper edge of the bin holding it
        (``nan`` before the first period; the exact maximum for q = 100)."""
        if self.total == 0:
            return math.nan
        if q >= 100:
            return self.maximum
        rank = math.ceil(q / 100 * self.total)
        index = int(np.searchsorted(np.cumsum(self.counts), max(rank, 1)))
        return min((index + 1) * self.bin_s, self.maximum)

    def summary_us(self) -> dict[str, float]:
        """{'p50', 'p99', 'max'} in µs (rounded to 0.1 µs)."""
        return {name: round(self.percentile(q) * 1e6, 1)
                for name, q in (('p50', 50), ('p99', 99), ('max', 100))}


class Schedule:
    """The due times of the real-time periods on the monotonic clock."""

    def __init__(self) -> None:
        self.due: float | None = None
        #: How often the schedule restarted after a stall, and the wall time it gave up (s):
        #: a run takes its simulated time over the factor plus this.
        self.restarts = 0
        self.skipped_s = 0.0

    def start(self, now: float, interval: float) -> None:
        """The first period is due one ``interval`` after ``now``."""
        self.due = now + interval

    def stop(self) -> None:
        self.due = None

    def advance(self, now: float, interval: float) -> float:
        """Account for the period that starts at ``now``: returns how late it is (s) and sets
        the next due time (restarting the schedule after a stall of > RESYNC_S)."""
        assert self.due is not None
        late = now - self.due
        if late > RESYNC_S:
            self.restarts += 1
            self.skipped_s += late
            self.due = now + interval
        else:
            self.due += interval
        return late
