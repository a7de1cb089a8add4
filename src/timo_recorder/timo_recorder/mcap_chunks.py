"""The bag's MCAP framing, written by the project: messages appended as bytes, a batch of
fixed-layout messages framed in one compiled call, chunks sealed (CRC32, zstd, message
indexes) where the bytes go to the disk (no ROS).

Why not a library writer.  foxglove-sdk's writer (Rust) takes one Python call per message,
about 1.6 µs with the recorder's bookkeeping, in the composed loop's thread, and compresses
each closed chunk in that thread too.  The twin's messages are fixed-layout CDR bytes
(:mod:`timo_msgs_py.cdr`), so a topic's messages of one writer call are rows of one size
(``b''.join`` of them is one copy), and :func:`frame_rows`, compiled by numba, turns them
into MCAP Message records (opcode, length, channel, sequence, log time = publish time = the
stamp read at its offset, the CDR bytes) in the chunk's buffer in one call, dropping re-sent
stamps on the way and noting each record's index entry: no Python object and no Python step
per message.

The layout is that of the ``mcap`` package's reference writer (:class:`mcap.writer.Writer`
with data-section CRCs, the indexes but the attachment index): byte for byte the same file
for the same messages in the same order and the same chunk boundaries; and chunk for chunk
the same records, time ranges and CRCs as foxglove-sdk's writer, the recorder's writer before
(tests/test_mcap_chunks.py writes all three and compares); with rosbag2's profile and records:

* the magic, the header (profile ``ros2``), then chunks; a channel's schema (once per type)
  and channel records in the open chunk right before the channel's first message (a topic
  without messages has none, as in rosbag2's and foxglove-sdk's files); each message record
  in the chunk in the order written; a chunk closed once it holds more than ``chunk_size``
  bytes (after the record that crosses it) or when the caller says so (``chunk_interval``);
* after each chunk its message indexes (one per channel in the chunk, in the order of the
  channel's first message there; entries in file order);
* the ``rosbag2`` metadata record, the data end (CRC32 of everything before it), the summary
  (schemas, channels, statistics, chunk indexes, the metadata index, summary offsets), the
  footer (summary CRC) and the magic.

Threads.  :class:`OpenChunk` is filled in the caller's thread (the recorder's writer timer,
in the executor's thread).  A closed chunk is a :class:`ChunkJob` (its uncompressed bytes and
index arrays); :class:`Sealer` turns jobs into the file's bytes (CRC32 by zlib, zstd by
``zstandard``, both C calls that let go of the GIL) in the thread that writes the file, and
knows the file's position, its data CRC and the chunk indexes for the summary.
"""
from __future__ import annotations

import struct
import zlib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np
from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    Channel,
    ChunkIndex,
    DataEnd,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
)
from numba import njit

from timo_recorder.bag_check import MAGIC
from timo_recorder.finish import summary_section

__all__ = ['MAGIC', 'MESSAGE_OVERHEAD', 'ChunkJob', 'FinishJob', 'OpenChunk', 'Sealer',
           'frame_rows', 'header_bytes', 'message_record', 'warm_up']

#: Bytes of a Message record before its data: opcode, length, channel id, sequence, log time,
#: publish time.
MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_MESSAGE_HEAD = struct.Struct('<BQHIQQ')
_HEAD = struct.Struct('<BQ')
_CHUNK_HEAD = struct.Struct('<BQQQQI')          # opcode, length, start, end, size, CRC
_INDEX_HEAD = struct.Struct('<BQHI')            # opcode, length, channel id, entries' bytes
#: zstd level of the chunks: rosbag2's (the mcap C++ writer's CompressionLevel::Default is
#: zstd level 1); the ``mcap`` package's Python writer uses 3 (``zstandard.compress``'s
#: default): 2x the time for ~1 % less size on the twin's messages (measured here).
ZSTD_LEVEL = 1


def header_bytes(profile: str, library: str) -> bytes:
    """The magic and the header record."""
    builder = RecordBuilder()
    Header(profile=profile, library=library).write(builder)
    return MAGIC + builder.end()


def definition_bytes(record: Schema | Channel) -> bytes:
    builder = RecordBuilder()
    record.write(builder)
    return builder.end()


def message_record(channel_id: int, sequence: int, log_time: int, data: bytes) -> bytes:
    """One Message record (publish time = log time)."""
    return _MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id,
                              sequence & 0xFFFF_FFFF, log_time, log_time) + data


#: :func:`frame_rows` status: the rows were framed; a row is not little-endian CDR with a
#: stamp (``sec`` >= 0) at offset 4, nothing was framed.
FRAMED, NOT_STAMPED = 0, 1


@njit(cache=True)
def _put(out, at, value, size):  # pragma: no cover - compiled
    for i in range(size):
        out[at + i] = (value >> (8 * i)) & 0xFF


@njit(cache=True)
def frame_rows(src, size, start, channel_id, sequence, previous, has_previous, first_of_stamp,
               out, at, limit, entries, entry_at):  # pragma: no cover - compiled
    """Frame the rows ``start, start + 1, ...`` of ``src`` (messages of ``size`` bytes, one
    after the other: ``b''.join`` of a batch) as MCAP Message records in ``out`` from byte
    ``at``, each logged and published at its stamp (CDR: int32 sec, uint32 nanosec at offset
    4), with the sequence numbers after ``sequence``; with ``first_of_stamp``, a row whose
    stamp equals the one of the row before it (``previous`` before the first, if
    ``has_previous``) is dropped (a re-send).  Each record's [log time, offset] goes to
    ``entries[entry_at:]``.  Stops after the record that takes ``at`` past ``limit`` (the
    chunk is full), or after the last row; ``out`` and ``entries`` must have room for that.
    The GIL is kept (a numpy copy of the rows would let it go, and the bag's I/O thread, which
    waits for it, would take it for as long as its Python step lasts: ~80 µs a call here).

    :return: (next row, records written, at, entry_at, last stamp, has_previous, smallest
        and largest stamp written, smallest and largest step from one written stamp to the
        next (the first one from ``previous``, if ``has_previous``; 0, 0 if none), status
        :data:`FRAMED`, or :data:`NOT_STAMPED` when a row from ``start`` on is not
        little-endian CDR with a stamp: then nothing is framed).
    """
    count = src.shape[0] // size
    for k in range(start, count):
        base = k * size
        if (src[base + 1] & 1) == 0 or src[base + 7] >= 0x80:
            return start, 0, at, entry_at, previous, has_previous, 0, 0, 0, 0, NOT_STAMPED
    record = 31 + size
    length = np.int64(22 + size)
    k = start
    written = 0
    low = high = 0
    step_low = step_high = 0
    stepped = False
    while k < count:
        base = k * size
        sec = (np.int64(src[base + 4]) | (np.int64(src[base + 5]) << 8)
               | (np.int64(src[base + 6]) << 16) | (np.int64(src[base + 7]) << 24))
        nanosec = (np.int64(src[base + 8]) | (np.int64(src[base + 9]) << 8)
                   | (np.int64(src[base + 10]) << 16) | (np.int64(src[base + 11]) << 24))
        stamp = sec * 1_000_000_000 + nanosec
        if first_of_stamp and has_previous and stamp == previous:
            k += 1
            continue
        if has_previous:
            step = stamp - previous
            if stepped:
                step_low = min(step_low, step)
                step_high = max(step_high, step)
            else:
                step_low = step_high = step
                stepped = True
        previous = stamp
        has_previous = True
        sequence += 1
        out[at] = 5                                    # Opcode.MESSAGE
        _put(out, at + 1, length, 8)
        _put(out, at + 9, np.int64(channel_id), 2)
        _put(out, at + 11, sequence & 0xFFFF_FFFF, 4)
        _put(out, at + 15, stamp, 8)                   # log time
        _put(out, at + 23, stamp, 8)                   # publish time
        data = out[at + 31:at + record]                # a loop of bytes over views: as fast
        row = src[base:base + size]                    # as numpy's copy, without its slicing
        for i in range(size):
            data[i] = row[i]
        entries[entry_at, 0] = stamp
        entries[entry_at, 1] = at
        entry_at += 1
        if written == 0:
            low = high = stamp
        else:
            low = min(low, stamp)
            high = max(high, stamp)
        written += 1
        at += record
        k += 1
        if at > limit:
            break
    return (k, written, at, entry_at, previous, has_previous, low, high, step_low, step_high,
            FRAMED)


def warm_up() -> None:
    """Load (or, the first time on a machine, compile) :func:`frame_rows` now: ~0.6 s from
    numba's cache in a fresh process here, which a recorder pays before the run, not in its
    first writer call."""
    row = np.zeros(12, dtype=np.uint8)
    row[1] = 1
    frame_rows(row, 12, 0, 1, 0, 0, False, True, np.zeros(64, dtype=np.uint8), 0, 64,
               np.zeros((1, 2), dtype=np.uint64), 0)


@dataclass
class ChunkJob:
    """A closed chunk, not yet compressed: its records, uncompressed, their CRC32, and its
    message index records (all made in the writer's thread, so that the thread that seals it
    has one compression and one write to do, and few turns of the GIL to take)."""

    data: np.ndarray                   # uint8: the records
    crc: int
    start: int
    end: int
    messages: int
    #: the message index records, one after the other
    index: bytes
    #: (channel id, offset of its message index record in ``index``), in the order of each
    #: channel's first message in the chunk
    index_offsets: list[tuple[int, int]]


@dataclass
class FinishJob:
    """The end of the file: what the summary needs from the writer's thread."""

    schemas: Sequence[Schema]
    channels: Sequence[Channel]
    #: channel id → messages written, in the order of each channel's first message
    channel_counts: Mapping[int, int]
    start: int
    end: int
    metadata: Sequence[tuple[str, Mapping[str, str]]] = ()


class OpenChunk:
    """The chunk being filled, in the caller's thread: the records in one growing uint8
    buffer (handed over as it is when the chunk closes: no copy), and per channel a growing
    (k, 2) uint64 array of their [log time, offset]."""

    def __init__(self, capacity: int = 1 << 16) -> None:
        self.buffer = np.empty(max(capacity, 64), dtype=np.uint8)
        self.size = 0
        self.messages = 0
        self.start = 0
        self.end = 0
        #: channel id → [entries array, entries used], in the order of first messages
        self.index: dict[int, list] = {}

    def reserve(self, extra: int) -> np.ndarray:
        """The buffer, with room for ``extra`` more bytes."""
        need = self.size + extra
        if need > self.buffer.shape[0]:
            grown = np.empty(max(need, 2 * self.buffer.shape[0]), dtype=np.uint8)
            grown[:self.size] = self.buffer[:self.size]
            self.buffer = grown
        return self.buffer

    def entries(self, channel_id: int, extra: int) -> list:
        """[entries array, used] of a channel, with room for ``extra`` more entries."""
        slot = self.index.get(channel_id)
        if slot is None:
            slot = self.index[channel_id] = [np.empty((max(extra, 16), 2), dtype='<u8'), 0]
        elif slot[1] + extra > slot[0].shape[0]:
            grown = np.empty((max(slot[1] + extra, 2 * slot[0].shape[0]), 2), dtype='<u8')
            grown[:slot[1]] = slot[0][:slot[1]]
            slot[0] = grown
        return slot

    def _append(self, record: bytes) -> None:
        self.reserve(len(record))[self.size:self.size + len(record)] = np.frombuffer(
            record, dtype=np.uint8)
        self.size += len(record)

    def add_definition(self, record: bytes) -> None:
        """A schema or channel record (it goes into the chunk, as the reference writers')."""
        self._append(record)

    def span(self, written: int, low: int, high: int) -> None:
        """Count ``written`` messages logged between ``low`` and ``high``."""
        if not written:
            return
        if self.messages == 0:
            self.start, self.end = low, high
        else:
            self.start = min(self.start, low)
            self.end = max(self.end, high)
        self.messages += written

    def add_message(self, channel_id: int, log_time: int, record: bytes) -> None:
        """One message record (:func:`message_record`) logged at ``log_time``."""
        slot = self.entries(channel_id, 1)
        slot[0][slot[1]] = (log_time, self.size)
        slot[1] += 1
        self._append(record)
        self.span(1, log_time, log_time)

    def take(self) -> ChunkJob | None:
        """The chunk as a job (its CRC32 and message index records made here), and a fresh
        chunk in its place; None (and the chunk kept, with its definitions) if it holds no
        message, as the reference writer does."""
        if not self.messages:
            return None
        data = self.buffer[:self.size]
        parts, offsets, at = [], [], 0
        for channel_id, (entries, used) in self.index.items():
            entry_bytes = entries[:used].tobytes()
            parts += [_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(entry_bytes),
                                       channel_id, len(entry_bytes)), entry_bytes]
            offsets.append((channel_id, at))
            at += 9 + 2 + 4 + len(entry_bytes)
        job = ChunkJob(data, zlib.crc32(data), self.start, self.end, self.messages,
                       b''.join(parts), offsets)
        self.__init__(self.buffer.shape[0])
        return job


@dataclass
class Sealer:
    """The file's bytes from what the writer queued (bytes, :class:`ChunkJob`,
    :class:`FinishJob`), in file order, in the thread that writes the file: it compresses
    and checksums the chunks, and keeps the file's position, the data section's CRC and the
    chunk indexes for the summary."""

    compression: str = 'zstd'
    level: int = ZSTD_LEVEL
    position: int = 0
    data_crc: int = 0
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    _compressor: object = None

    def __post_init__(self) -> None:
        if self.compression not in ('zstd', ''):
            raise ValueError(f'compression = {self.compression!r}: zstd or none')
        if self.compression == 'zstd':
            import zstandard
            self._compressor = zstandard.ZstdCompressor(level=self.level)

    def emit(self, item: bytes | ChunkJob | FinishJob) -> bytes:
        """The file's next bytes for ``item`` (the caller writes them, in this order)."""
        return self.emit_all([item])

    def emit_all(self, items: Sequence[bytes | ChunkJob | FinishJob]) -> bytes:
        """The file's next bytes for ``items``, in this order: the chunks among them
        compressed by one call (``multi_compress_to_buffer``: the GIL let go once for all)."""
        chunks = [item.data for item in items if isinstance(item, ChunkJob)]
        if self._compressor is not None and len(chunks) > 1:
            packed = iter(self._compressor.multi_compress_to_buffer(chunks))
        elif self._compressor is not None:
            packed = iter([self._compressor.compress(chunk) for chunk in chunks])
        else:
            packed = iter(chunks)
        parts = []
        checked = 0                       # parts[:checked] are in data_crc
        for item in items:
            if isinstance(item, ChunkJob):
                data = self._seal(item, next(packed))
            elif isinstance(item, FinishJob):
                for part in parts[checked:]:
                    self.data_crc = zlib.crc32(part, self.data_crc)
                checked = len(parts) + 1              # the end is no data to check
                data = self._finish(item)
            else:
                data = item
            self.position += len(data)
            parts.append(data)
        data = parts[0] if len(parts) == 1 else b''.join(parts)
        if checked == 0:
            self.data_crc = zlib.crc32(data, self.data_crc)
        else:
            for part in parts[checked:]:
                self.data_crc = zlib.crc32(part, self.data_crc)
        return data

    def _seal(self, job: ChunkJob, packed) -> bytes:
        """The chunk record and its message index records, at :attr:`position`."""
        name = self.compression.encode()
        body_length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(packed)
        chunk_length = 9 + body_length
        index_start = self.position + chunk_length
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=job.start, message_end_time=job.end,
            chunk_start_offset=self.position, chunk_length=chunk_length,
            message_index_offsets={channel_id: index_start + at
                                   for channel_id, at in job.index_offsets},
            message_index_length=len(job.index), compression=self.compression,
            compressed_size=len(packed), uncompressed_size=len(job.data)))
        return b''.join([_CHUNK_HEAD.pack(Opcode.CHUNK, body_length, job.start, job.end,
                                          len(job.data), job.crc),
                         struct.pack('<I', len(name)), name, struct.pack('<Q', len(packed)),
                         packed, job.index])

    def _finish(self, job: FinishJob) -> bytes:
        """Metadata records, data end, summary, footer and magic (mcap's Writer.finish)."""
        builder = RecordBuilder()
        metadata_indexes = []
        at = self.position
        for name, values in job.metadata:
            start = builder.count
            Metadata(name=name, metadata=dict(values)).write(builder)
            metadata_indexes.append(MetadataIndex(offset=at + start,
                                                  length=builder.count - start, name=name))
        head = builder.end()
        crc = zlib.crc32(head, self.data_crc)
        DataEnd(data_section_crc=crc).write(builder)
        head += builder.end()
        summary_start = self.position + len(head)
        return head + summary_section(summary_start, [
            (Opcode.SCHEMA, job.schemas),
            (Opcode.CHANNEL, job.channels),
            (Opcode.STATISTICS, [Statistics(
                message_count=sum(job.channel_counts.values()), schema_count=len(job.schemas),
                channel_count=len(job.channels), attachment_count=0,
                metadata_count=len(job.metadata), chunk_count=len(self.chunk_indexes),
                message_start_time=job.start, message_end_time=job.end,
                channel_message_counts=dict(job.channel_counts))]),
            (Opcode.CHUNK_INDEX, self.chunk_indexes),
            (Opcode.METADATA_INDEX, metadata_indexes),
        ])
