"""Is a bag the whole run?  What the recorder wrote, against the span the plant announced.

A recorder that falls behind (starved of CPU, stopped) can lose samples that it never hears
of: those after the last one it got, when the plant's writers are gone before it catches up.
Counting the gaps between the samples it has cannot see them.  So the plant announces its
run's span in every ``diagnostics`` status (:data:`timo_msgs_py.topics.RUN_INDEX_KEY`, the
control period, the profile decimation and, per periodic plant topic, the samples it
published in this run: :func:`timo_msgs_py.topics.published_key`), and the recorder, which
listens to the plant's statuses whatever topics it records, compares: :class:`RunSpans`
keeps the latest announcement of each run, :meth:`RunSpans.check` matches the runs with the
stamp segments of each recorded topic (a segment per run: the stamps go back at a reset) and
counts what is missing before the bag's first sample of a run, inside it and after its last.
Samples before the first one count as missing only for a run whose start the recorder saw
(the plant's status at t = 0, published right after the run's first sample): a recorder
started in the middle of a run holds the rest of it, and says where it started.

The span is only as recent as the last status that reached the recorder.  It is the whole
run when that status says the run finished, or when it came less than
:data:`STATUS_FRESH_S` before the recorder stopped (a recording stopped while the twin runs
on: the bag is checked up to then).  Otherwise the plant's statuses stopped reaching the
recorder before it stopped (the recorder fell behind and the plant is gone, or the plant was
killed): what came after is unknown, and the check says so (``complete`` None, or False when
samples are missing already).

Which topics are checked: every topic of :data:`timo_msgs_py.topics.CADENCE` the plant
announces, and, in lock-step (one command per measurement, by construction), ``command`` and
``controller_state`` against ``boundary_state``.  In real time a controller may leave a
measurement unanswered (it answers the newest), so the controller's topics are not checked.

Nothing here imports ROS; :mod:`timo_recorder.record_node` feeds it.
"""
from __future__ import annotations

import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

from timo_msgs_py import topics

#: metadata.yaml custom_data key of the recorder's check (JSON of :meth:`RunSpans.check`).
COMPLETENESS_KEY = 'timo_recorder.completeness'
#: The controller's topics: one sample per measurement in lock-step.
ANSWERS = (topics.COMMAND, topics.CONTROLLER_STATE)
#: A status at most this old (wall s) when the recorder stops vouches for the span: the
#: plant publishes one a second.
STATUS_FRESH_S = 2.5


@dataclass
class Segment:
    """The unique stamps of one topic between two resets, as the recorder wrote them."""

    first: int
    last: int
    count: int


@dataclass
class RunSpans:
    """The plant's latest announcement of each run (see the module docstring)."""

    #: run index → {topic: samples published in that run}
    runs: dict[int, dict[str, int]] = field(default_factory=dict)
    control_period_ns: int | None = None
    profile_decimation: int | None = None
    mode: str | None = None
    statuses: int = 0
    #: Runs whose first status (at t = 0: one sample published) reached the recorder.
    seen_from_start: set[int] = field(default_factory=set)
    #: Runs whose status said they finished, or that the plant stopped (their span is final).
    finished: set[int] = field(default_factory=set)
    #: run → periods the run was set to last (0: until stopped), from its statuses.
    planned: dict[int, int] = field(default_factory=dict)
    #: Wall time (monotonic s) the latest status arrived, and its simulation time (s).
    last_status_at: float | None = None
    last_status_sim_s: str = ''

    def observe(self, values: Mapping[str, str], now: float | None = None) -> bool:
        """Take one plant status (its diagnostic key/values), received at ``now``
        (monotonic s; default: now); False if it announces no span (a plant of an older
        version, a malformed status), which is then ignored."""
        try:
            run = int(values[topics.RUN_INDEX_KEY])
            period = int(values[topics.CONTROL_PERIOD_KEY])
            decimation = int(values[topics.PROFILE_DECIMATION_KEY])
            counts = {topic: int(values[topics.published_key(topic)])
                      for topic in topics.CADENCE if topics.published_key(topic) in values}
        except (KeyError, TypeError, ValueError):
            return False
        if period <= 0 or decimation <= 0 or run < 0:
            return False
        self.statuses += 1
        self.last_status_at = time.monotonic() if now is None else now
        self.last_status_sim_s = str(values.get('sim_time_s', ''))
        if str(values.get('finished', '')) == 'True' or str(values.get('stopped', '')) == 'True':
            self.finished.add(run)           # its span is final
        try:
            self.planned[run] = int(values.get('periods_total', 0))
        except (TypeError, ValueError):
            pass
        self.control_period_ns, self.profile_decimation = period, decimation
        self.mode = str(values.get('mode', self.mode))
        if counts.get(topics.BOUNDARY_STATE) == 1:
            self.seen_from_start.add(run)
        known = self.runs.setdefault(run, {})
        for topic, count in counts.items():        # statuses of a run can arrive out of order
            known[topic] = max(count, known.get(topic, 0))
        return True

    def expected(self, run: int, topic: str) -> int | None:
        """Samples of ``topic`` the plant's announcement of ``run`` implies, None if none."""
        counts = self.runs.get(run, {})
        if topic in ANSWERS:
            return counts.get(topics.BOUNDARY_STATE) if self.mode == 'lockstep' else None
        return counts.get(topic)

    def period_ns(self, topic: str) -> int | None:
        cadence = topics.CADENCE.get(topic)
        if cadence is None or self.control_period_ns is None:
            return None
        if cadence == 'profile':
            return self.control_period_ns * (self.profile_decimation or 1)
        return self.control_period_ns

    def check(self, segments: Mapping[str, Sequence[Segment]], now: float | None = None
              ) -> dict:
        """Compare each recorded topic's stamp segments with the announced runs, for a
        recorder that stopped taking messages at ``now`` (monotonic s; default: now).

        The last segment is the last announced run, the one before it the run before, and so
        on (earlier runs the bag does not reach are left out: the recorder was not there).

        :param segments: relative topic name → its segments, oldest first.
        :return: ``{'complete': bool | None, 'runs': n, 'span': 'finished' | 'running' |
            'stale' | None, 'expected': {topic: n}, 'missing': {topic: n}, 'missing_before':
            ..., 'missing_after': ..., 'reason': text}``; ``complete`` is None when no status
            announced a span, or the last one is stale and nothing is missing up to it.
        """
        out: dict = {'complete': None, 'runs': len(self.runs), 'statuses': self.statuses,
                     'span': None, 'expected': {}, 'missing': {}, 'missing_before': {},
                     'missing_after': {}, 'reason': ''}
        if not self.runs:
            out['reason'] = ('no status of the plant announced the run\'s span (its '
                             'diagnostics never reached the recorder): completeness unknown')
            return out
        order = sorted(self.runs)
        #: topic → (first sample owed, samples held, samples missing) of the last run
        last_run: dict[str, tuple[int, int, int]] = {}
        for topic, topic_segments in segments.items():
            period = self.period_ns(topic)
            if period is None:
                continue
            pairs: list[tuple[int, Segment | None]]
            if topic_segments:
                pairs = list(zip(reversed(order), reversed(topic_segments), strict=False))
            else:
                pairs = [(order[-1], None)]
            expected = missing = before = after = joined = 0
            checked = False
            for run, segment in pairs:
                published = self.expected(run, topic)
                if published is None:
                    continue
                checked = True
                if segment is None:             # nothing of this run reached the bag
                    expected += published
                    missing += published
                    after += published
                    last_run[topic] = (0, 0, published)
                    continue
                first, last = segment.first // period, segment.last // period
                # samples 0 .. published - 1 on the topic's grid; a recorder that joined the
                # run later owes what came from its first sample on
                start = 0 if run in self.seen_from_start else min(first, published)
                joined += start
                expected += published - start
                before += first - start
                after += max(0, published - 1 - last)
                missing += max(0, published - start - segment.count)
                if run == order[-1]:
                    last_run[topic] = (start, segment.count,
                                       max(0, published - start - segment.count))
            if checked:
                out['expected'][topic] = expected
                out['missing'][topic] = missing
                out['missing_before'][topic] = before
                out['missing_after'][topic] = after
                if joined:
                    out.setdefault('joined_after', {})[topic] = joined
        now = time.monotonic() if now is None else now
        age = now - (self.last_status_at if self.last_status_at is not None else now)
        if order[-1] in self.finished:
            out['span'] = 'finished'
        elif age <= STATUS_FRESH_S:
            out['span'] = 'running'
        else:
            out['span'] = 'stale'
        if out['span'] == 'stale' and self.planned.get(order[-1]):
            # the last run may have published up to its planned length after the last status:
            # of that, the bag holds what it holds
            planned = self.planned[order[-1]]
            out['missing_at_most'] = {}
            for topic, missing in out['missing'].items():
                cadence = topics.CADENCE[topic]
                if topic == topics.APPLIED_COMMAND:
                    total = planned
                elif cadence == 'profile':
                    total = planned // (self.profile_decimation or 1) + 1
                else:
                    total = planned + 1
                start, held, short = last_run.get(topic, (0, 0, 0))
                out['missing_at_most'][topic] = (missing - short
                                                 + max(short, total - start - held))
        lost = any(out['missing'].values())
        if lost:
            out['complete'] = False
            out['reason'] = describe(out)
        elif out['span'] != 'stale':
            out['complete'] = True
        if out['span'] == 'stale':
            stale = (f'the plant\'s statuses stopped reaching the recorder {age:.1f} s before '
                     f'it stopped (its last: t = {self.last_status_sim_s or "?"} s, run not '
                     'finished)')
            out['reason'] = (f'{out["reason"]}; and {stale}: more may be missing' if lost
                             else f'{stale}: what the plant published after that is unknown')
            if any(out.get('missing_at_most', {}).values()):
                out['reason'] += ('; at most ' + ', '.join(
                    f'{topic} {n}' for topic, n in out['missing_at_most'].items() if n)
                    + ' missing (the run\'s planned length)')
        return out


def describe(check: Mapping) -> str:
    """One line for a check with missing samples (what the recorder logs and the report says)."""
    parts = []
    for topic, missing in check['missing'].items():
        if not missing:
            continue
        before = check['missing_before'].get(topic, 0)
        after = check['missing_after'].get(topic, 0)
        where = [f'{before} before its first sample'] if before else []
        inside = missing - before - after
        if inside > 0:
            where.append(f'{inside} inside')
        if after:
            where.append(f'{after} after its last')
        parts.append(f'{topic} {missing} of {check["expected"][topic]} ({", ".join(where)})')
    return ('INCOMPLETE: the plant published more than the bag holds: ' + '; '.join(parts)
            if parts else '')
