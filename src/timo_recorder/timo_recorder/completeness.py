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

The span is only as recent as the last status that reached the recorder, and only the run's
end vouches for a whole run: ``complete`` is True only when the last run's latest status says
it finished, or that the plant stopped.  Any earlier status (the start announcement at t = 0,
a status of the 1 Hz timer) says what the plant had published by then, not what came after:
the bag is checked up to it, and ``complete`` is None with the reason (False when samples are
missing already).  The reason tells a recording stopped while the twin runs on (the last
status less than :data:`STATUS_FRESH_S` old, ``span`` ``'running'``) from statuses that
stopped reaching the recorder before it stopped (``'stale'``: it fell behind and the plant is
gone, or the plant was killed).  :meth:`RunSpans.end_pending` tells the recorder's drain to
wait for the end's status: a reliable reader that lost one status (its queue was full) gets
the later ones only once the lost one is repaired, at the writer's next heartbeat.

What the recorder counted itself (stamp gaps, its full cache's drops, rmw lost events) is
missing whatever the span says, so such a bag is never complete: the check's ``missing``
is, per topic, the larger of the two (``counted`` holds the recorder's own count).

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
    #: The latest status said the run had started / was paused.
    started: bool = False
    paused: bool = False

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
        self.started = str(values.get('started', '')) == 'True' or counts.get(
            topics.BOUNDARY_STATE, 0) > 0
        self.paused = str(values.get('paused', '')) == 'True'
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

    def end_pending(self) -> bool:
        """The latest run was announced started, not paused, and its end's status has not
        come: a recorder whose topics went quiet should wait for it (see the module
        docstring)."""
        return bool(self.runs) and max(self.runs) not in self.finished and self.started \
            and not self.paused

    def counted(self, gaps: Mapping[str, int] | None = None,
                dropped: Mapping[str, int] | None = None) -> dict[str, int]:
        """The samples the recorder itself counted missing, per topic (only those > 0): the
        larger of its stamp gaps and what it dropped (full cache, rmw lost events; both can
        count one sample).  A controller topic's gaps in real time are no loss: the
        controller answers the newest measurement and may leave one unanswered."""
        out: dict[str, int] = {}
        for topic in set(gaps or {}) | set(dropped or {}):
            gap = int((gaps or {}).get(topic, 0))
            if topic in ANSWERS and self.mode == 'realtime':
                gap = 0
            count = max(gap, int((dropped or {}).get(topic, 0)))
            if count > 0:
                out[topic] = count
        return out

    def period_ns(self, topic: str) -> int | None:
        cadence = topics.CADENCE.get(topic)
        if cadence is None or self.control_period_ns is None:
            return None
        if cadence == 'profile':
            return self.control_period_ns * (self.profile_decimation or 1)
        return self.control_period_ns

    def check(self, segments: Mapping[str, Sequence[Segment]], now: float | None = None,
              gaps: Mapping[str, int] | None = None, dropped: Mapping[str, int] | None = None
              ) -> dict:
        """Compare each recorded topic's stamp segments with the announced runs, for a
        recorder that stopped taking messages at ``now`` (monotonic s; default: now).

        The last segment is the last announced run, the one before it the run before, and so
        on (earlier runs the bag does not reach are left out: the recorder was not there).

        :param segments: relative topic name → its segments, oldest first.
        :param gaps: relative topic → samples missing from its stamps, as the recorder counted
            them; ``dropped``: → samples it lost itself (cache drops, rmw lost events).  Both
            are missing whatever the span says (:meth:`counted`).
        :return: ``{'complete': bool | None, 'runs': n, 'span': 'finished' | 'running' |
            'stale' | None, 'final': bool, 'announced': 'start' | 'mid-run' | 'end' | None,
            'expected': {topic: n}, 'missing': {topic: n}, 'missing_before': ...,
            'missing_after': ..., 'counted': ..., 'reason': text}``; ``complete`` is True only
            for a final span (the run's end) with nothing missing, False when something is
            missing (by the span or by the recorder's own count), else None.
        """
        counted = self.counted(gaps, dropped)
        out: dict = {'complete': None, 'runs': len(self.runs), 'statuses': self.statuses,
                     'span': None, 'final': False, 'announced': None, 'expected': {},
                     'missing': {}, 'missing_before': {}, 'missing_inside': {},
                     'missing_after': {}, 'counted': counted, 'reason': ''}
        if not self.runs:
            out['reason'] = ('no status of the plant announced the run\'s span (its '
                             'diagnostics never reached the recorder): completeness unknown')
            if counted:
                out['missing'] = dict(counted)
                out['complete'] = False
                out['reason'] = f'{describe(out)}; and {out["reason"]}'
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
                out['missing_inside'][topic] = max(0, missing - before - after)
                if joined:
                    out.setdefault('joined_after', {})[topic] = joined
        for topic, count in counted.items():      # the recorder's own count: missing anyway
            if count > out['missing'].get(topic, 0):
                out['missing'][topic] = count
        now = time.monotonic() if now is None else now
        age = now - (self.last_status_at if self.last_status_at is not None else now)
        final = out['final'] = order[-1] in self.finished
        announced = self.runs[order[-1]].get(topics.BOUNDARY_STATE, 0)
        out['announced'] = 'end' if final else ('start' if announced <= 1 else 'mid-run')
        if final:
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
                cadence = topics.CADENCE.get(topic)
                if cadence is None:
                    continue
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
        elif final:
            out['complete'] = True
        if not final:
            last = f't = {self.last_status_sim_s or "?"} s'
            if out['span'] == 'stale':
                why = (f'the plant\'s statuses stopped reaching the recorder {age:.1f} s before '
                       f'it stopped (its last: {last}, run not finished)')
            elif out['announced'] == 'start':
                why = ('only the plant\'s start announcement of the run (t = 0) reached the '
                       'recorder, not its end')
            else:
                why = (f'the run had not ended when the recorder stopped (the plant\'s last '
                       f'status: {last}, {age:.1f} s before): the bag is checked up to it')
            out['reason'] = (f'{out["reason"]}; and {why}: more may be missing' if lost
                             else f'{why}: what the plant published after that is unknown, '
                             'completeness unknown')
            if any(out.get('missing_at_most', {}).values()):
                out['reason'] += ('; at most ' + ', '.join(
                    f'{topic} {n}' for topic, n in out['missing_at_most'].items() if n)
                    + ' missing (the run\'s planned length)')
        return out


def describe(check: Mapping) -> str:
    """One line for a check with missing samples (what the recorder logs and the report says)."""
    parts = []
    counted = check.get('counted') or {}
    for topic, missing in check['missing'].items():
        if not missing:
            continue
        before = check['missing_before'].get(topic, 0)
        after = check['missing_after'].get(topic, 0)
        inside = check.get('missing_inside', {}).get(topic, missing - before - after)
        if topic not in check['expected'] or counted.get(topic, 0) > before + inside + after:
            # more than the span accounts for (it may be older than the bag's end)
            parts.append(f'{topic} {missing} (counted by the recorder: gaps in its stamps '
                         'or its own drops)')
            continue
        where = [f'{before} before its first sample'] if before else []
        if inside > 0:
            where.append(f'{inside} inside')
        if after:
            where.append(f'{after} after its last')
        parts.append(f'{topic} {missing} of {check["expected"][topic]} ({", ".join(where)})')
    return ('INCOMPLETE: the plant published more than the bag holds: ' + '; '.join(parts)
            if parts else '')
