"""The bag's own MCAP framing (:mod:`timo_recorder.mcap_chunks` under
:class:`~timo_recorder.bag_writer.BagWriter`) against second implementations, no ROS graph:

* the file is byte for byte what the ``mcap`` package's reference writer writes for the same
  messages in the same order and the same chunk boundaries (zstd and uncompressed, sealed in
  the I/O thread and in the caller's);
* readers that are not ours (``mcap``'s indexed and streaming readers with CRC checks,
  mcap-ros2-support's decoder) read exactly the messages written, with their log times,
  channels, indexes and statistics;
* chunk for chunk, the records (schemas, channels, messages), time ranges, CRCs and message
  indexes are those foxglove-sdk's writer (the recorder's writer before this one) writes for
  the same batches;
* the batch functions (stamps, re-sends, stamp segments, record framing) equal their
  one-message-at-a-time versions on random input.
"""
from __future__ import annotations

import io
import random
import struct

import numpy as np
import pytest

from timo_msgs_py import convert, topics
from timo_msgs_py.cdr import JointStateLayout
from timo_recorder.bag_writer import (
    LIBRARY,
    BagWriter,
    GapCounter,
    cdr_stamp_ns,
    message_definition,
    qos_dict,
    qos_yaml,
)
from timo_recorder.mcap_chunks import FRAMED, NOT_STAMPED, frame_rows, message_record

PERIOD = 500_000
#: (topic, type, QoS) of the channels of the test bag, in the order they are added.
CHANNELS = [('/boundary_state', 'sensor_msgs/msg/JointState', topics.CONTROL_QOS),
            ('/command', 'sensor_msgs/msg/JointState', topics.CONTROL_QOS),
            ('/clock', 'rosgraph_msgs/msg/Clock', topics.CLOCK_QOS),
            ('/events', 'sensor_msgs/msg/JointState', topics.TELEMETRY_QOS),
            ('/diagnostics', 'diagnostic_msgs/msg/DiagnosticArray', topics.DIAGNOSTICS_QOS),
            ('/applied_command', 'sensor_msgs/msg/JointState', topics.CONTROL_QOS)]
STATE, COMMAND, CLOCK, EVENTS, DIAGNOSTICS, SILENT = range(len(CHANNELS))


def _operations(seed: int = 7) -> list[tuple]:
    """What a recorder does over a run with re-sends, a reset and odd messages: per timer
    call a batch per channel ('stamped', channel, messages), now and then a batch of a
    wall-stamped topic ('batch', channel, messages, log time), a single message ('one',
    channel, data) or a chunk closed by time ('flush',)."""
    rng = random.Random(seed)
    ops: list[tuple] = []
    stamp = 0
    for call in range(40):
        periods = rng.randint(1, 60)
        stamps = []
        for _ in range(periods):
            stamps.append(stamp)
            if rng.random() < 0.05:                  # a re-send: the stamp again
                stamps.append(stamp)
            stamp += PERIOD
        if call == 25:                               # a reset of the plant: back to t = 0
            stamp = 0
        ops.append(('stamped', STATE, [convert.measurement_to_cdr(
            [rng.uniform(-1, 1) for _ in range(10)], s) for s in stamps]))
        ops.append(('stamped', COMMAND, [convert.command_to_cdr(
            [rng.uniform(-5, 5) for _ in range(3)], s) for s in stamps]))
        ops.append(('stamped', CLOCK, [convert.clock_to_cdr(s) for s in stamps]))
        if call % 7 == 3:                            # messages of several sizes: one by one
            ops.append(('stamped', EVENTS, [JointStateLayout(['p'] * rng.randint(1, 4), 2)
                                            .encode(s, [0.5, rng.random()]) for s in stamps[:5]]))
        if call % 5 == 1:
            ops.append(('batch', DIAGNOSTICS, [bytes(rng.randrange(256) for _ in range(
                rng.randint(20, 90))) for _ in range(2)], stamps[-1]))
        if call % 11 == 10:
            ops.append(('one', EVENTS, JointStateLayout(['x'], 1).encode(stamps[0], [1.0])))
        if call % 9 == 4:
            ops.append(('flush',))
    return ops


def _write_ours(path, ops, **options) -> None:
    with BagWriter(path, chunk_interval=0, **options) as bag:
        for topic, type_name, qos in CHANNELS:
            bag.add_topic(topic, type_name, qos, type_hash=f'RIHS01_{topic.strip("/")}')
        for op in ops:
            if op[0] == 'stamped':
                bag.write_stamped(op[1], op[2])
            elif op[0] == 'batch':
                bag.write_batch(op[1], op[2], op[3])
            elif op[0] == 'one':
                bag.write(op[1], op[2])
            else:
                bag.flush()


def _kept(ops) -> list[tuple[int, int, bytes]]:
    """(channel index, log time, data) of every message the bag must hold, in file order:
    the first message of each stamp, a message by message loop of its own."""
    last: dict[int, int] = {}
    out = []
    for op in ops:
        if op[0] == 'stamped':
            for data in op[2]:
                stamp = cdr_stamp_ns(data)
                if last.get(op[1]) != stamp:
                    out.append((op[1], stamp, data))
                last[op[1]] = stamp
        elif op[0] == 'batch':
            out += [(op[1], op[3], data) for data in op[2]]
        elif op[0] == 'one':
            out.append((op[1], cdr_stamp_ns(op[2]), op[2]))   # write(): no re-send check
        else:
            out.append(None)                      # a chunk closed here
    return out


def _write_reference(ops, compression: str) -> bytes:
    """The same bag by the mcap package's writer, with the same chunk boundaries."""
    from mcap.writer import CompressionType, IndexType, Writer
    stream = io.BytesIO()
    writer = Writer(stream, chunk_size=CHUNK_SIZE,
                    compression=CompressionType.ZSTD if compression == 'zstd' else
                    CompressionType.NONE,
                    index_types=IndexType.CHUNK | IndexType.MESSAGE | IndexType.METADATA,
                    enable_data_crcs=True)
    writer.start(profile='ros2', library=LIBRARY)
    schemas: dict[str, int] = {}
    ids: dict[int, int] = {}
    sequence = [0] * len(CHANNELS)
    for item in _kept(ops):
        if item is None:
            writer._Writer__finalize_chunk()      # noqa: SLF001 - our flush(): no public API
            continue
        channel, log_time, data = item
        if channel not in ids:                    # schema and channel with the first message
            topic, type_name, qos = CHANNELS[channel]
            if type_name not in schemas:
                schemas[type_name] = writer.register_schema(
                    type_name, 'ros2msg', message_definition(type_name).encode())
            ids[channel] = writer.register_channel(topic, 'cdr', schemas[type_name], metadata={
                'offered_qos_profiles': qos_yaml([qos_dict(qos)]),
                'topic_type_hash': f'RIHS01_{topic.strip("/")}'})
        sequence[channel] += 1
        writer.add_message(ids[channel], log_time, data, log_time, sequence[channel])
    writer._Writer__finalize_chunk()              # noqa: SLF001 - BagWriter.close's last chunk
    writer.add_metadata('rosbag2', {'ROS_DISTRO': 'jazzy'})
    writer.finish()
    return stream.getvalue()


CHUNK_SIZE = 6000


@pytest.fixture(scope='module')
def ops():
    return _operations()


@pytest.mark.parametrize('compression, options', [
    ('zstd', {}),
    ('none', {}),
    ('zstd', {'background_io': True, 'seal_in_io_thread': True}),
    ('zstd', {'background_io': True, 'seal_in_io_thread': False}),
])
def test_the_file_is_byte_for_byte_the_mcap_reference_writers(tmp_path, ops, compression,
                                                               options) -> None:
    """Several chunks (by size and by flush), re-sends dropped, a reset, batches of several
    sizes and single messages: the same bytes as mcap's Writer for the same messages."""
    bag = tmp_path / 'bag'
    # zstd level 3: the mcap package's (the bags' default is rosbag2's, 1)
    _write_ours(bag, ops, chunk_size=CHUNK_SIZE, compression=compression, zstd_level=3,
                **options)
    ours = (bag / 'bag_0.mcap').read_bytes()
    reference = _write_reference(ops, compression)
    assert ours.count(b'\x89MCAP0\r\n') == 2 and len(ours) > 10 * CHUNK_SIZE // 4
    assert ours == reference


def test_foreign_readers_read_exactly_what_was_written(tmp_path, ops) -> None:
    """mcap's readers (summary and indexes; a stream read checking every CRC) and
    mcap-ros2-support's decoder: every message with its channel, log and publish time and
    sequence, the statistics and the chunk and message indexes as written."""
    from mcap.reader import make_reader
    from mcap.records import Chunk, DataEnd, Message, MessageIndex
    from mcap.stream_reader import StreamReader
    from mcap_ros2.decoder import DecoderFactory

    bag = tmp_path / 'bag'
    _write_ours(bag, ops, chunk_size=CHUNK_SIZE)
    path = bag / 'bag_0.mcap'
    expected = [item for item in _kept(ops) if item is not None]
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        in_file_order = [(c.topic, m.log_time, m.data) for _, c, m in
                         reader.iter_messages(log_time_order=False)]
        assert in_file_order == [(CHANNELS[c][0], t, d) for c, t, d in expected]
        by_time = list(reader.iter_messages(log_time_order=True))
        assert [m.log_time for _, _, m in by_time] == sorted(t for _, t, _ in expected)
        sequences: dict[int, int] = {}
        for _, channel, message in reader.iter_messages(log_time_order=False):
            sequences[channel.id] = sequences.get(channel.id, 0) + 1
            assert message.publish_time == message.log_time
            assert message.sequence == sequences[channel.id]
        window = [m.log_time for _, _, m in reader.iter_messages(
            topics=['/command'], starting_at=10 * PERIOD, ending_before=20 * PERIOD)]
        assert window and all(10 * PERIOD <= t < 20 * PERIOD for t in window)
        assert len(window) == sum(1 for c, t, _ in expected
                                  if c == COMMAND and 10 * PERIOD <= t < 20 * PERIOD)
        decoded = [(c.topic, d) for _, c, _, d in reader.iter_decoded_messages(
            topics=['/boundary_state'], log_time_order=False)]
        assert [list(d.position) for _, d in decoded] == [
            list(convert.MEASUREMENT.decode(data)[1]) for c, _, data in expected if c == STATE]
    stats = summary.statistics
    counts = {CHANNELS[c][0]: sum(1 for k, _, _ in expected if k == c) for c in range(SILENT)}
    assert stats.message_count == len(expected)
    assert {summary.channels[i].topic: n for i, n in stats.channel_message_counts.items()} == \
        counts                                   # a topic without messages has no channel
    assert sorted(summary.channels) == list(range(1, SILENT + 1))
    assert (stats.message_start_time, stats.message_end_time) == (
        min(t for _, t, _ in expected), max(t for _, t, _ in expected))
    assert stats.chunk_count == len(summary.chunk_indexes) > 5
    assert {c.topic: c.metadata['topic_type_hash'] for c in summary.channels.values()} == {
        t: f'RIHS01_{t.strip("/")}' for t, _, _ in CHANNELS[:SILENT]}
    assert summary.schemas[summary.channels[1].schema_id].encoding == 'ros2msg'
    # every record of the file read in a stream, the chunks' and data section's CRCs checked
    with open(path, 'rb') as stream:
        streamed = [(summary.channels[r.channel_id].topic, r.log_time, r.data) for r in
                    StreamReader(stream, validate_crcs=True).records if isinstance(r, Message)]
    assert streamed == in_file_order
    with open(path, 'rb') as stream:
        records = list(StreamReader(stream, emit_chunks=True).records)
    chunks = [r for r in records if isinstance(r, Chunk)]
    indexes = [r for r in records if isinstance(r, MessageIndex)]
    data_end = next(r for r in records if isinstance(r, DataEnd))
    assert len(chunks) == stats.chunk_count and all(c.compression == 'zstd' for c in chunks)
    assert data_end.data_section_crc != 0
    assert sum(len(i.records) for i in indexes) == len(expected)
    data = path.read_bytes()
    for index in summary.chunk_indexes:              # each index points at its chunk's records
        for channel_id, offset in index.message_index_offsets.items():
            assert data[offset] == 0x07
            assert struct.unpack_from('<H', data, offset + 9)[0] == channel_id


def test_chunks_are_foxglove_sdks_for_the_same_batches(tmp_path, ops) -> None:
    """foxglove-sdk's MCAP writer (the recorder's writer before this one), fed as the recorder
    fed it (the first message of a stamp, one log call a message, log time = the stamp, its
    chunk closed by flush() where ours is): chunk for chunk the same records (schemas and
    channels before their first message, then every Message record: channel, sequence, log
    and publish time, bytes), time ranges and CRCs, and the same message indexes (foxglove-sdk
    orders them by channel id, ours by first message: the spec leaves it open)."""
    import foxglove
    from foxglove.mcap import MCAPCompression, MCAPWriteOptions
    from mcap.records import Chunk, MessageIndex
    from mcap.stream_reader import StreamReader, breakup_chunk

    bag = tmp_path / 'bag'
    _write_ours(bag, ops, chunk_size=CHUNK_SIZE)
    context = foxglove.Context()
    sdk_path = tmp_path / 'sdk.mcap'
    writer = foxglove.open_mcap(str(sdk_path), context=context, writer_options=MCAPWriteOptions(
        compression=MCAPCompression.Zstd, profile='ros2', chunk_size=CHUNK_SIZE,
        compression_threads=0))
    channels = []
    for topic, type_name, qos in CHANNELS:
        schema = foxglove.Schema(name=type_name, encoding='ros2msg',
                                 data=message_definition(type_name).encode())
        channels.append(foxglove.Channel(topic, message_encoding='cdr', schema=schema,
                                         context=context, metadata={
                                             'offered_qos_profiles': qos_yaml([qos_dict(qos)]),
                                             'topic_type_hash': f'RIHS01_{topic.strip("/")}'}))
    for item in _kept(ops):
        if item is None:
            writer.flush()
        else:
            channels[item[0]].log(item[2], log_time=item[1])
    writer.close()

    def chunks(path):
        out = []
        with open(path, 'rb') as stream:
            for record in StreamReader(stream, emit_chunks=True).records:
                if isinstance(record, Chunk):
                    out.append([(record.message_start_time, record.message_end_time,
                                 record.uncompressed_size, record.uncompressed_crc),
                                breakup_chunk(record, validate_crc=True), set()])
                elif isinstance(record, MessageIndex):
                    out[-1][2].add((record.channel_id, tuple(record.records)))
        return out
    ours, sdk = chunks(bag / 'bag_0.mcap'), chunks(sdk_path)
    assert len(ours) == len(sdk) > 10
    for k, (mine, theirs) in enumerate(zip(ours, sdk, strict=True)):
        assert mine == theirs, f'chunk {k}'


# --- the batch functions against their scalar versions --------------------------------------

def test_frame_rows_gives_the_records_of_one_message_at_a_time() -> None:
    """The compiled framing of a batch (re-sends, a reset, sequence numbers wrapping at
    2**32, a chunk limit crossed) against :func:`message_record` and a loop of its own."""
    rng = np.random.default_rng(3)
    stamps = np.repeat(np.arange(300) * PERIOD, rng.integers(1, 3, 300))
    stamps[150:] -= stamps[150] - 3 * PERIOD                          # a reset
    messages = [convert.measurement_to_cdr(rng.uniform(-1, 1, 10).tolist(), int(s))
                for s in stamps]
    size = len(messages[0])
    source = np.frombuffer(b''.join(messages), dtype=np.uint8)
    kept, last = [], stamps[0]                                       # the first one repeats
    for k, s in enumerate(stamps.tolist()):
        if s != last:
            kept.append(k)
        last = s
    expected = b''.join(message_record(9, 2**32 - 4 + n, int(stamps[k]), messages[k])
                        for n, k in enumerate(kept, start=1))
    out = np.zeros(len(messages) * (31 + size) + 100, dtype=np.uint8)   # room for all rows
    entries = np.zeros((len(messages), 2), dtype=np.uint64)
    limit = len(expected) // 2
    first = frame_rows(source, size, 0, 9, 2**32 - 4, int(stamps[0]), True, True, out, 100,
                       limit, entries, 0)
    row, written, at, entry_at, previous, has_previous, low, high, least, most, status = first
    assert status == FRAMED and has_previous and at == 100 + written * (31 + size) > limit
    rest = frame_rows(source, size, row, 9, 2**32 - 4 + written, previous, True, True, out, at,
                      10**9, entries, entry_at)
    assert rest[0] == len(messages) and rest[10] == FRAMED and rest[4] == int(stamps[-1])
    assert bytes(out[100:rest[2]]) == expected
    assert entries[:rest[3], 0].tolist() == [int(stamps[k]) for k in kept]
    assert entries[:rest[3], 1].tolist() == [100 + n * (31 + size) for n in range(len(kept))]
    assert (low, high) == (min(int(stamps[k]) for k in kept[:written]),
                           max(int(stamps[k]) for k in kept[:written]))
    steps = np.diff([int(stamps[0])] + [int(stamps[k]) for k in kept])   # from `previous`
    assert (least, most) == (steps[:written].min(), steps[:written].max())
    assert (rest[8], rest[9]) == (steps[written:].min(), steps[written:].max())
    assert min(least, rest[8]) < 0 < max(most, rest[9]) == PERIOD        # the reset: back
    # without first_of_stamp every row is a record, in one block
    every = frame_rows(source, size, 0, 9, 0, 0, False, False, out, 0, 10**9, entries, 0)
    assert every[1] == len(messages) and bytes(out[:every[2]]) == b''.join(
        message_record(9, n + 1, int(t), m)
        for n, (t, m) in enumerate(zip(stamps, messages, strict=True)))
    # rows that are not little-endian CDR with a stamp: nothing framed
    big_endian = bytearray(messages[5])
    big_endian[1] = 0
    negative = bytearray(messages[5])
    negative[7] = 0xFF                                               # sec < 0
    for odd in (big_endian, negative):
        bad = np.frombuffer(b''.join(messages[:5] + [bytes(odd)]), dtype=np.uint8)
        result = frame_rows(bad, size, 0, 9, 0, 0, False, True, out, 0, 10**9, entries, 0)
        assert result[10] == NOT_STAMPED and result[1] == 0 and result[2] == 0


class _FewSegments(GapCounter):
    MAX_SEGMENTS = 4


@pytest.mark.parametrize('seed', range(6))
def test_gap_counter_of_batches_equals_one_stamp_at_a_time(tmp_path, seed) -> None:
    """Random streams with gaps, repeats and resets (more resets than segments kept), cut
    into random batches: add_many, and add_many with the steps write_stamped found for the
    batches it wrote, give add's steps, segments and missing count."""
    rng = random.Random(seed)
    stream, stamp = [], rng.randrange(5) * PERIOD
    for _ in range(rng.randint(50, 3000)):
        stream.append(stamp)
        roll = rng.random()
        stamp = (0 if roll < 0.004 else stamp - rng.randint(1, 9) * PERIOD if roll < 0.008
                 else stamp if roll < 0.1 else stamp + rng.choice([1, 1, 1, 1, 2, 5]) * PERIOD)
        stamp = max(stamp, 0)
    one, batches, hinted = _FewSegments(), _FewSegments(), _FewSegments()
    for s in stream:
        one.add(s)
    kept_reference = _FewSegments()
    last = None
    for s in stream:                              # what the bag keeps: first of each stamp
        if s != last:
            kept_reference.add(s)
        last = s
    position = 0
    with BagWriter(tmp_path / 'gaps', chunk_size=4000) as bag:
        clock = bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock', topics.CLOCK_QOS)
        while position < len(stream):
            size = rng.choice([1, 2, 3, 5, 8, 40, 400])
            piece = stream[position:position + size]
            batches.add_many(np.array(piece, dtype=np.int64))
            done = bag.write_stamped(clock, [convert.clock_to_cdr(s) for s in piece])
            hinted.add_many(done.stamps, done.steps)
            position += size
    for counter, reference in ((batches, one), (hinted, kept_reference)):
        assert counter.segments == reference.segments
        assert counter._steps == reference._steps            # noqa: SLF001 - the state itself
        assert counter.missing() == reference.missing()
        assert all(type(v) is int for segment in counter.segments for v in segment)
    assert one.missing() == kept_reference.missing()          # repeats are no gaps


def test_write_stamped_takes_odd_batches_message_by_message(tmp_path) -> None:
    """A batch the numpy path refuses (sizes differ; a stamp that cannot be read) is written
    one message at a time with the same rules: repeats dropped and counted, a message without
    a stamp logged at the stamp before it and no repeat."""
    bad = convert.clock_to_cdr(0)[:4] + struct.pack('<iI', -1, 0)
    with BagWriter(tmp_path / 'odd') as bag:
        clock = bag.add_topic('/clock', 'rosgraph_msgs/msg/Clock', topics.CLOCK_QOS)
        first = bag.write_stamped(clock, [convert.clock_to_cdr(5), convert.clock_to_cdr(5),
                                          bad, convert.clock_to_cdr(6)], log_time=99)
        second = bag.write_stamped(clock, [convert.clock_to_cdr(6), convert.clock_to_cdr(7)])
        third = bag.write_stamped(clock, [bad])
    assert (first.written, first.repeats, first.stamps.tolist(), first.last) == (3, 1, [5, 6], 6)
    assert (second.written, second.repeats, second.stamps.tolist()) == (1, 1, [7])
    assert (third.written, third.stamps.tolist(), third.last) == (1, [], None)
    from mcap.reader import make_reader
    with open(tmp_path / 'odd' / 'odd_0.mcap', 'rb') as stream:
        logged = [m.log_time for _, _, m in make_reader(stream).iter_messages(
            log_time_order=False)]
    assert logged == [5, 5, 6, 7, 0]
