"""The recorder's check of a bag against the span the plant announced (timo_recorder.completeness).

No ROS graph here: plant statuses are built as the plant node builds them (its diagnostics
keys from the contract), and the stamp segments as the recorder's GapCounter collects them
from a stream of stamps.  The oracle of every case is counted by hand from the stamps.
The graph tests (tests/test_recorder.py) check the same against real nodes.
"""
from __future__ import annotations

from timo_msgs_py import topics
from timo_recorder.bag_writer import GapCounter
from timo_recorder.completeness import RunSpans, Segment, describe

TC = 500_000          # ns, the paper's control period
DECIMATION = 20


def status(run: int, samples: int, *, finished: bool = False, mode: str = 'lockstep',
           integrated: int | None = None) -> dict[str, str]:
    """A plant status announcing ``samples`` measurements of run ``run``."""
    profiles = 0 if not samples else (samples - 1) // DECIMATION + 1
    values = {'mode': mode, 'finished': str(finished), 'sim_time_s': f'{(samples - 1) * 5e-4:.6f}',
              topics.RUN_INDEX_KEY: str(run), topics.CONTROL_PERIOD_KEY: str(TC),
              topics.PROFILE_DECIMATION_KEY: str(DECIMATION)}
    for topic in (topics.BOUNDARY_STATE, topics.DISTURBANCE, topics.CLOCK):
        values[topics.published_key(topic)] = str(samples)
    for topic in (topics.DEFLECTION_PROFILE, topics.ENERGY):
        values[topics.published_key(topic)] = str(profiles)
    if integrated is not None:
        values[topics.published_key(topics.APPLIED_COMMAND)] = str(integrated)
    return values


def segments(stamps: list[int]) -> list[Segment]:
    gaps = GapCounter()
    for stamp in stamps:
        gaps.add(stamp)
    return [Segment(*s) for s in gaps.segments]


def periods(first: int, last: int, skip: set[int] = frozenset(), every: int = 1) -> list[int]:
    return [k * TC for k in range(first, last + 1, every) if k not in skip]


def test_gap_counter_segments_split_at_a_reset_and_ignore_repeats() -> None:
    """Stamps 0..4 with 2 missing and 3 repeated, then a reset to 0..1: two segments of unique
    stamps (first, last, count) and one gap."""
    gaps = GapCounter()
    for k in (0, 1, 3, 3, 4, 0, 1):
        gaps.add(k * TC)
    assert gaps.segments == [[0, 4 * TC, 4], [0, TC, 2]]
    assert gaps.missing() == 1


def test_a_whole_finished_run_is_complete() -> None:
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)                 # the status at t = 0
    spans.observe(status(0, 1001, finished=True), now=1.0)
    check = spans.check({'boundary_state': segments(periods(0, 1000)),
                         'command': segments(periods(0, 1000)),
                         'energy': segments(periods(0, 1000, every=DECIMATION))}, now=100.0)
    assert check['complete'] is True and check['span'] == 'finished'
    assert check['expected'] == {'boundary_state': 1001, 'command': 1001, 'energy': 51}
    assert check['missing'] == {'boundary_state': 0, 'command': 0, 'energy': 0}


def test_samples_after_the_last_one_received_are_counted() -> None:
    """A recorder that got t = 0 .. 367 of a 38,000-period run (the issue's starved recorder)
    misses 37,633 samples after its last one; and 5 inside a second topic."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    spans.observe(status(0, 38_001, finished=True), now=1.0)
    check = spans.check({'boundary_state': segments(periods(0, 367)),
                         'clock': segments(periods(0, 38_000, skip={5, 6, 7, 8, 9}))},
                        now=2.0)
    assert check['complete'] is False
    assert check['missing'] == {'boundary_state': 37_633, 'clock': 5}
    assert check['missing_after'] == {'boundary_state': 37_633, 'clock': 0}
    assert check['missing_before'] == {'boundary_state': 0, 'clock': 0}
    text = describe(check)
    assert 'boundary_state 37633 of 38001 (37633 after its last)' in text
    assert 'clock 5 of 38001 (5 inside)' in text


def test_a_topic_with_no_sample_at_all_misses_the_whole_run() -> None:
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    spans.observe(status(0, 101, finished=True), now=1.0)
    check = spans.check({'boundary_state': []}, now=2.0)
    assert check['missing'] == {'boundary_state': 101} and check['complete'] is False


def test_the_first_samples_count_only_when_the_recorder_saw_the_run_start() -> None:
    """Seen from its start (the status at t = 0 arrived), a bag whose first sample is t = 10 Tc
    misses 10; joined later (no such status), it holds the rest of the run, complete."""
    seen = RunSpans()
    seen.observe(status(0, 1), now=0.0)
    seen.observe(status(0, 101, finished=True), now=1.0)
    check = seen.check({'boundary_state': segments(periods(10, 100))}, now=2.0)
    assert check['missing'] == {'boundary_state': 10}
    assert check['missing_before'] == {'boundary_state': 10}
    joined = RunSpans()
    joined.observe(status(0, 51), now=0.0)
    joined.observe(status(0, 101, finished=True), now=1.0)
    check = joined.check({'boundary_state': segments(periods(10, 100))}, now=2.0)
    assert check['complete'] is True
    assert check['expected'] == {'boundary_state': 91}
    assert check['joined_after'] == {'boundary_state': 10}


def test_runs_after_a_reset_are_matched_from_the_end() -> None:
    """Run 0 (cut short at 50 periods by a reset) and run 1 (finished at 100): the bag's two
    segments are checked against them in order; run 1 lacks its last 3 samples."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    spans.observe(status(0, 51), now=1.0)                   # published before the reset
    spans.observe(status(1, 1), now=1.1)
    spans.observe(status(1, 101, finished=True), now=2.0)
    check = spans.check({'boundary_state': segments(periods(0, 50) + periods(0, 97))},
                        now=3.0)
    assert check['expected'] == {'boundary_state': 152}
    assert check['missing'] == {'boundary_state': 3}
    assert check['missing_after'] == {'boundary_state': 3}


def test_the_controllers_topics_are_checked_in_lock_step_only() -> None:
    lockstep, realtime = RunSpans(), RunSpans()
    lockstep.observe(status(0, 101, finished=True), now=0.0)
    realtime.observe(status(0, 101, finished=True, mode='realtime'), now=0.0)
    recorded = {'command': segments(periods(0, 90)),
                'controller_state': segments(periods(0, 100))}
    assert lockstep.check(recorded, now=1.0)['missing'] == {'command': 10,
                                                           'controller_state': 0}
    assert realtime.check(recorded, now=1.0)['missing'] == {}


def test_applied_inputs_are_one_per_integrated_period() -> None:
    """Actuators: one applied input per integrated period, stamped with its start: 0 .. 99 Tc
    for 100 periods (101 measurements)."""
    spans = RunSpans()
    spans.observe(status(0, 1, integrated=0), now=0.0)
    spans.observe(status(0, 101, finished=True, integrated=100), now=1.0)
    check = spans.check({'applied_command': segments(periods(0, 99))}, now=2.0)
    assert check['complete'] is True and check['expected'] == {'applied_command': 100}


def test_a_stale_span_is_not_called_complete() -> None:
    """The statuses stopped reaching the recorder 10 s before it stopped, the run not finished:
    nothing missing up to the last status, yet completeness unknown; with samples missing up
    to there, incomplete, saying that more may be missing.  A status 1 s old is no better."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    spans.observe(status(0, 401), now=1.0)
    check = spans.check({'boundary_state': segments(periods(0, 400))}, now=11.0)
    assert check['complete'] is None and check['span'] == 'stale'
    assert 'stopped reaching the recorder 10.0 s before it stopped' in check['reason']
    check = spans.check({'boundary_state': segments(periods(0, 300))}, now=11.0)
    assert check['complete'] is False and check['missing'] == {'boundary_state': 100}
    assert check['reason'].endswith('more may be missing')
    # a recording stopped while the twin runs on (its last status 1 s old) is checked up to
    # it, but that status is not the run's end: unknown, not complete
    fresh = spans.check({'boundary_state': segments(periods(0, 420))}, now=2.0)
    assert fresh['complete'] is None and fresh['span'] == 'running'
    assert fresh['announced'] == 'mid-run' and 'had not ended' in fresh['reason']


def test_without_any_status_completeness_is_unknown() -> None:
    spans = RunSpans()
    assert spans.observe({'mode': 'lockstep'}) is False          # no span in it: ignored
    check = spans.check({'boundary_state': segments(periods(0, 10))}, now=0.0)
    assert check['complete'] is None and 'never reached the recorder' in check['reason']


def test_a_stale_span_bounds_what_is_missing_by_the_planned_run() -> None:
    """A run planned for 6000 periods whose statuses stopped at 2000: up to that status
    nothing is missing, but at most 4000 samples (its planned end) may be."""
    spans = RunSpans()
    values = status(0, 1)
    values['periods_total'] = '6000'
    spans.observe(values, now=0.0)
    values = status(0, 2001)
    values['periods_total'] = '6000'
    spans.observe(values, now=1.0)
    check = spans.check({'boundary_state': segments(periods(0, 2000)),
                         'energy': segments(periods(0, 2000, every=DECIMATION))}, now=9.0)
    assert check['complete'] is None
    assert check['missing_at_most'] == {'boundary_state': 4000, 'energy': 200}
    assert 'at most boundary_state 4000, energy 200 missing' in check['reason']


def test_a_stopped_plants_last_status_makes_its_span_final() -> None:
    """A run until stopped (duration 0): the status the plant publishes when it is stopped
    says so, and the span is final however long after it the recorder stops."""
    spans = RunSpans()
    values = status(0, 801)
    values['stopped'] = 'True'
    spans.observe(values, now=0.0)
    check = spans.check({'boundary_state': segments(periods(0, 800))}, now=60.0)
    assert check['complete'] is True and check['span'] == 'finished'


def test_the_bound_of_a_stale_span_counts_what_the_bag_holds() -> None:
    """The statuses stopped at t = 0 (one sample announced) while the bag holds 101 samples of
    a run planned for 6000 periods: at most 5900 missing; and a topic with none at all (one
    missing for certain, so incomplete): at most the whole planned run."""
    spans = RunSpans()
    values = status(0, 1)
    values['periods_total'] = '6000'
    spans.observe(values, now=0.0)
    check = spans.check({'boundary_state': segments(periods(0, 100)), 'clock': []}, now=30.0)
    assert check['complete'] is False and check['missing'] == {'boundary_state': 0, 'clock': 1}
    assert check['missing_at_most'] == {'boundary_state': 5900, 'clock': 6001}


#: The issue's bag (issue 24, part 7): /clock 1,800 of 2,001 written, 201 stamp gaps counted by
#: the recorder, and only the plant's start announcement (one sample of each topic) heard.
ISSUE_CLOCK = periods(0, 2000, skip=set(range(500, 701)))


def test_what_the_recorder_counted_lost_is_never_complete() -> None:
    """Stamp gaps or drops the recorder counted itself make a bag incomplete whatever the span
    says: the issue's bag (the start announcement only, 1 s old: a span that once passed for
    the whole run) is False with the 201 gaps, and so is a finished span with 3 samples the
    recorder's full cache dropped before the bag's first (seen from the run's start, the span
    counts them too: 3, not 6); the controller's topics in real time (it may leave a
    measurement unanswered) are the one exception, but never their drops."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    held = segments(ISSUE_CLOCK)
    assert sum(s.count for s in held) == 1800
    check = spans.check({'clock': held, 'boundary_state': segments(periods(0, 2000))},
                        now=1.0, gaps={'clock': 201, 'boundary_state': 0})
    assert check['expected'] == {'clock': 1, 'boundary_state': 1}       # as in the issue
    assert check['complete'] is False and check['missing'] == {'clock': 201,
                                                               'boundary_state': 0}
    assert check['counted'] == {'clock': 201}
    assert 'clock 201 (counted by the recorder' in check['reason']
    assert 'only the plant\'s start announcement' in check['reason']
    assert check['reason'].endswith('more may be missing')

    spans.observe(status(0, 2001, finished=True), now=2.0)
    check = spans.check({'boundary_state': segments(periods(3, 2000))}, now=3.0,
                        dropped={'boundary_state': 3})
    assert check['complete'] is False and check['missing'] == {'boundary_state': 3}
    assert 'boundary_state 3 of 2001 (3 before its first sample)' in check['reason']
    check = spans.check({'clock': held}, now=3.0, gaps={'clock': 201})   # the span agrees
    assert check['missing'] == {'clock': 201} and 'clock 201 of 2001 (201 inside)' in \
        check['reason']

    realtime = RunSpans()
    realtime.observe(status(0, 2001, finished=True, mode='realtime'), now=0.0)
    answered = segments(periods(0, 2000, skip={7, 8}))
    check = realtime.check({'command': answered}, now=1.0, gaps={'command': 2})
    assert check['complete'] is True and check['counted'] == {}
    check = realtime.check({'command': answered}, now=1.0, gaps={'command': 2},
                           dropped={'command': 1})
    assert check['complete'] is False and check['missing'] == {'command': 1}
    # counted losses with no status at all: incomplete, and the span unknown
    check = RunSpans().check({'clock': held}, now=0.0, gaps={'clock': 201})
    assert check['complete'] is False and check['missing'] == {'clock': 201}
    assert 'never reached the recorder' in check['reason']


def test_the_start_announcement_alone_leaves_completeness_unknown() -> None:
    """Only the plant's status at t = 0 reached the recorder (the end's was lost or came too
    late) and the bag holds 2,001 gap-free samples: nothing is missing up to that status, but
    it is not the run's end, fresh (1 s) or stale (10 s): None, with the reason."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    for now, span in ((1.0, 'running'), (10.0, 'stale')):
        check = spans.check({'boundary_state': segments(periods(0, 2000)),
                             'clock': segments(periods(0, 2000))}, now=now)
        assert check['complete'] is None, check
        assert check['span'] == span and check['announced'] == 'start'
        assert check['final'] is False and check['missing'] == {'boundary_state': 0,
                                                                 'clock': 0}
        if span == 'running':
            assert check['reason'].startswith('only the plant\'s start announcement of the run')
        assert check['reason'].endswith('completeness unknown'), check['reason']


def test_a_status_before_the_last_period_never_makes_a_bag_complete() -> None:
    """A 2000-period run: statuses at 1000 periods and at 1999 (one before the last period),
    fresh, never finished: the bag, whether it ends at either status or holds the whole run,
    is unknown; the run's end (finished, 2001 samples) makes the same bag complete, and one
    sample short of it incomplete."""
    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    spans.observe(status(0, 1001), now=1.0)
    for last in (1000, 2000):
        check = spans.check({'boundary_state': segments(periods(0, last))}, now=1.5)
        assert check['complete'] is None and check['announced'] == 'mid-run', check
        assert 'the run had not ended when the recorder stopped' in check['reason']
    spans.observe(status(0, 2000), now=2.0)
    check = spans.check({'boundary_state': segments(periods(0, 2000))}, now=2.1)
    assert check['complete'] is None and check['missing'] == {'boundary_state': 0}
    assert 't = 0.999500 s' in check['reason']
    spans.observe(status(0, 2001, finished=True), now=2.2)
    check = spans.check({'boundary_state': segments(periods(0, 2000))}, now=2.3)
    assert check['complete'] is True and check['announced'] == 'end' and check['final']
    check = spans.check({'boundary_state': segments(periods(0, 1999))}, now=2.3)
    assert check['complete'] is False and check['missing_after'] == {'boundary_state': 1}


def test_the_recorder_waits_for_the_end_only_of_a_started_running_run() -> None:
    """end_pending (the recorder's drain waits for the end's status while it holds): not
    before any status, not before the run started, yes while it runs, not while paused, not
    once it finished or the plant stopped."""
    spans = RunSpans()
    assert not spans.end_pending()
    spans.observe({**status(0, 0), 'started': 'False'}, now=0.0)
    assert not spans.end_pending()
    spans.observe({**status(0, 1), 'started': 'True'}, now=0.1)
    assert spans.end_pending()
    spans.observe({**status(0, 500), 'started': 'True', 'paused': 'True'}, now=1.0)
    assert not spans.end_pending()
    spans.observe({**status(0, 900), 'started': 'True'}, now=2.0)
    assert spans.end_pending()
    spans.observe({**status(0, 1001, finished=True), 'started': 'True'}, now=2.5)
    assert not spans.end_pending()
    stopped = RunSpans()
    stopped.observe({**status(0, 300), 'started': 'True', 'stopped': 'True'}, now=0.0)
    assert not stopped.end_pending()


def test_analysis_reads_an_unknown_completeness_as_not_complete() -> None:
    """timo report's input check (timo_analysis.analysis.input_check) of a bag whose recorder
    said neither complete nor incomplete (only the start announcement): not complete, and the
    recorder's reason among the warnings; and the counted losses of the issue's bag, with
    that span, are missing samples in its account."""
    import json
    from types import SimpleNamespace

    from timo_analysis.analysis import input_check
    from timo_recorder.completeness import COMPLETENESS_KEY

    spans = RunSpans()
    spans.observe(status(0, 1), now=0.0)
    unknown = spans.check({'clock': segments(periods(0, 2000))}, now=1.0)
    lossy = spans.check({'clock': segments(ISSUE_CLOCK)}, now=1.0, gaps={'clock': 201})
    for check, missing in ((unknown, {}), (lossy, {'clock': 201})):
        run = SimpleNamespace(custom_data={COMPLETENESS_KEY: json.dumps(check)},
                              joint_states={}, raw={})
        verdict = input_check(run)
        assert not verdict.complete and verdict.missing == missing, verdict
        assert verdict.warnings == (f'the recorder: {check["reason"]}',), verdict.warnings
