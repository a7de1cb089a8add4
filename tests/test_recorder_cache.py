"""The recorder's cache and its disk thread, in one process (no DDS needed: the messages come
through the intra-process hand-off, as in the container).  A slow disk (the bag's file writes
slowed down in the test) must never block the publisher, and what the full cache drops is
counted exactly: published = in the bag + dropped.  A failing disk ends the recording with
the error in the report, the messages written so far kept."""
from __future__ import annotations

import errno
import time

import pytest
import rclpy
from graph_support import next_domain_id
from rclpy.context import Context
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from timo_msgs_py import convert, intra, runtime, topics
from timo_recorder import bag_writer
from timo_recorder.bag_reader import open_bag
from timo_recorder.record_node import RecorderNode

pytestmark = pytest.mark.ros


@pytest.fixture()
def context():
    ctx = Context()
    rclpy.init(context=ctx, domain_id=next_domain_id())
    yield ctx
    rclpy.shutdown(context=ctx)


def _record(context, tmp_path, count: int, before_finish=None, **params):
    """Publish ``count`` boundary_state messages through the hand-off into a recorder of that
    topic, call ``before_finish()`` (if given), finish; returns (report, longest publish call
    in s)."""
    plant = rclpy.create_node('timo_plant', context=context)
    publisher = intra.Publisher(plant, JointState, topics.BOUNDARY_STATE, topics.CONTROL_QOS)
    overrides = [Parameter('output', value=str(tmp_path / 'bag')),
                 Parameter('topics', value='boundary_state'),
                 *(Parameter(k, value=v) for k, v in params.items())]
    recorder = RecorderNode(in_process_roles=['plant'], context=context,
                            parameter_overrides=overrides)
    executor = runtime.make_executor('single', context=context)
    executor.add_node(recorder)
    longest = 0.0
    try:
        for k in range(count):
            data = convert.measurement_to_cdr([float(k)] * 10, k * 500_000)
            start = time.perf_counter()
            publisher.publish_bytes(data)
            longest = max(longest, time.perf_counter() - start)
            if k % 50 == 0:
                executor.spin_once(timeout_sec=0.0)      # the recorder's encoding timer
                time.sleep(0.001)
        if before_finish is not None:
            before_finish()
        return recorder.finish(), longest
    finally:
        executor.shutdown()
        recorder.destroy_node()
        plant.destroy_node()


def test_a_stalled_disk_drops_from_the_cache_counted_exactly(context, tmp_path, monkeypatch):
    """The bag's disk stops: every file write waits until the test lets the disk go on.  The
    bytes waiting for it pass max_pending_bytes, encoding pauses, the 200-message cache
    overflows.  All 6000 messages are published while the disk stands still (a publisher
    that waited for the disk would never get there: a watchdog lets the disk go after 120 s
    and the test fails), then the disk goes on: the bag's count plus the counted drops is
    every message published; the bag holds them in order, no stamp twice."""
    import threading
    disk_goes_on = threading.Event()

    class StoppedDisk(bag_writer.BackgroundFile):
        def _write_all(self, data: bytes) -> None:
            disk_goes_on.wait()
            super()._write_all(data)
    monkeypatch.setattr(bag_writer, 'BackgroundFile', StoppedDisk)
    watchdog = threading.Timer(120.0, disk_goes_on.set)
    watchdog.start()
    published_while_stopped = []

    def release() -> None:
        published_while_stopped.append(not disk_goes_on.is_set())
        disk_goes_on.set()
    count = 6000
    try:
        report, _ = _record(context, tmp_path, count, before_finish=release, cache_depth=200,
                            max_pending_bytes=20_000, chunk_size=8192, writer_period=0.002)
    finally:
        watchdog.cancel()
    assert published_while_stopped == [True], 'the publisher waited for the stopped disk'
    written = report['counts']['/boundary_state']
    dropped = report['cache_drops']['boundary_state']
    assert dropped > 0 and written + dropped == count
    assert report['drops'] == dropped
    with open_bag(tmp_path / 'bag') as bag:
        stamps = [m.log_time_ns for m in bag.messages()]
    assert len(stamps) == written and stamps == sorted(set(stamps))
    assert set(stamps) <= {k * 500_000 for k in range(count)}


def test_without_a_stall_nothing_is_dropped(context, tmp_path) -> None:
    """The same run with a normal disk: every message in the bag, no drop (the control)."""
    report, _ = _record(context, tmp_path, 3000, cache_depth=200, chunk_size=8192,
                        writer_period=0.002)
    assert report['counts']['/boundary_state'] == 3000 and report['drops'] == 0


def test_a_failing_disk_ends_the_recording_with_a_finished_bag(context, tmp_path, monkeypatch):
    """The disk fills after 40 kB (every later write fails with ENOSPC): the report names the
    error, the recording stops, and the bag is finished where the disk stopped it (a summary
    after the last complete chunk, metadata.yaml): every reader takes it without repair, it
    holds the first messages in order, and the report's counts are what it holds."""
    from timo_recorder.bag_writer import RESERVE_NAME

    class FullDisk(bag_writer.BackgroundFile):
        def _write_all(self, data: bytes) -> None:
            # as a real disk: what fits is written, then ENOSPC
            room = max(0, 40_000 - self._written)
            super()._write_all(data[:room])
            if len(data) > room:
                raise OSError(errno.ENOSPC, 'No space left on device')
    monkeypatch.setattr(bag_writer, 'BackgroundFile', FullDisk)
    report, _ = _record(context, tmp_path, 3000, chunk_size=8192, writer_period=0.002)
    assert report['error'] and 'No space left on device' in report['error']
    assert 'finished with the' in report['error']
    saved = report['counts']['/boundary_state']
    assert 0 < saved < report['encoded_counts']['/boundary_state'] <= 3000
    with open_bag(tmp_path / 'bag') as bag:                 # strict: every check passes
        stamps = [m.log_time_ns for m in bag.messages()]
        assert bag.topics['/boundary_state'].count == saved
    assert stamps == [k * 500_000 for k in range(saved)]
    assert not (tmp_path / 'bag' / RESERVE_NAME).exists()
