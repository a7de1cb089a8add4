"""The bag's MCAP framing, written by the project: messages appended as bytes, a batch of
fixed-layout messages framed in one numpy call, chunks sealed (CRC32, zstd, message
indexes) where the bytes go to the disk (no ROS).

Why not a library writer.  foxglove-sdk's writer (Rust) takes one Python call per message,
about 1.6 µs with the recorder's bookkeeping, in the composed loop's thread: a quarter of the
loop's cycle for its five messages a period.  The twin's messages are fixed-layout CDR bytes
(:mod:`timo_msgs_py.cdr`), so a topic's messages of one writer call are rows of one size,
and their MCAP Message records (opcode, length, channel, sequence, log time, publish time,
the CDR bytes) are the rows of one numpy structured array: :func:`message_records`.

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

import functools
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
    Footer,
    Header,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)

__all__ = ['MAGIC', 'MESSAGE_OVERHEAD', 'ChunkJob', 'FinishJob', 'OpenChunk', 'Sealer',
           'header_bytes', 'message_record', 'message_records']

MAGIC = b'\x89MCAP0\r\n'
#: Bytes of a Message record before its data: opcode, length, channel id, sequence, log time,
#: publish time.
MESSAGE_OVERHEAD = 1 + 8 + 2 + 4 + 8 + 8
_MESSAGE_HEAD = struct.Struct('<BQHIQQ')
_HEAD = struct.Struct('<BQ')
_CHUNK_HEAD = struct.Struct('<BQQQQI')          # opcode, length, start, end, size, CRC
_INDEX_HEAD = struct.Struct('<BQHI')            # opcode, length, channel id, entries' bytes
#: zstd level of the chunks: the ``mcap`` package's (``zstandard.compress``'s default).
ZSTD_LEVEL = 3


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


@functools.lru_cache(maxsize=64)
def _record_dtype(size: int) -> np.dtype:
    """A Message record of ``size`` data bytes as a packed numpy structured type."""
    return np.dtype([('op', 'u1'), ('length', '<u8'), ('channel', '<u2'), ('sequence', '<u4'),
                     ('log_time', '<u8'), ('publish_time', '<u8'), ('data', 'u1', (size,))])


def message_records(channel_id: int, rows: np.ndarray, log_times: np.ndarray,
                    first_sequence: int) -> bytes:
    """The Message records of ``rows`` (messages of one size: a ``(m, size)`` uint8 array)
    on one channel, logged (and published) at ``log_times`` (ns), with the sequence numbers
    ``first_sequence``, ``first_sequence + 1``, ... (mod 2**32): the bytes that
    :func:`message_record` gives one message at a time, in one pass."""
    count, size = rows.shape
    records = np.empty(count, _record_dtype(size))
    records['op'] = Opcode.MESSAGE
    records['length'] = 22 + size
    records['channel'] = channel_id
    records['sequence'] = np.arange(first_sequence, first_sequence + count,
                                    dtype=np.uint64) & 0xFFFF_FFFF
    records['log_time'] = log_times
    records['publish_time'] = log_times
    records['data'] = rows
    return records.tobytes()


@dataclass
class ChunkJob:
    """A closed chunk, not yet sealed: its records, uncompressed, and their index."""

    data: bytes
    start: int
    end: int
    messages: int
    #: (channel id, (k, 2) uint64 array of [log time, offset in ``data``]) in the order of
    #: each channel's first message in the chunk
    index: list[tuple[int, np.ndarray]]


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
    """The chunk being filled, in the caller's thread: record bytes in pieces, and per
    channel the log times and offsets of its messages."""

    def __init__(self) -> None:
        self._parts: list[bytes] = []
        self.size = 0
        self.messages = 0
        self.start = 0
        self.end = 0
        # channel id → (pieces of [log time, offset] arrays, pending scalar entries)
        self._index: dict[int, tuple[list[np.ndarray], list[int]]] = {}

    def add_definition(self, record: bytes) -> None:
        """A schema or channel record (it goes into the chunk, as the reference writers')."""
        self._parts.append(record)
        self.size += len(record)

    def _entries(self, channel_id: int) -> tuple[list[np.ndarray], list[int]]:
        entries = self._index.get(channel_id)
        if entries is None:
            entries = self._index[channel_id] = ([], [])
        return entries

    def _span(self, first: int, last: int) -> None:
        if self.messages == 0:
            self.start, self.end = first, last
        else:
            self.start = min(self.start, first)
            self.end = max(self.end, last)

    def add_message(self, channel_id: int, log_time: int, record: bytes) -> None:
        """One message record (:func:`message_record`) logged at ``log_time``."""
        self._span(log_time, log_time)
        self._entries(channel_id)[1].extend((log_time, self.size))
        self._parts.append(record)
        self.size += len(record)
        self.messages += 1

    def add_records(self, channel_id: int, records: bytes, log_times: np.ndarray) -> None:
        """Records of one size (:func:`message_records`) logged at ``log_times``."""
        count = len(log_times)
        if not count:
            return
        record_size = len(records) // count
        self._span(int(log_times.min()), int(log_times.max()))
        pieces, scalars = self._entries(channel_id)
        if scalars:
            pieces.append(np.array(scalars, dtype=np.uint64).reshape(-1, 2))
            scalars.clear()
        entries = np.empty((count, 2), dtype='<u8')
        entries[:, 0] = log_times
        entries[:, 1] = np.arange(self.size, self.size + count * record_size, record_size,
                                  dtype=np.uint64)
        pieces.append(entries)
        self._parts.append(records)
        self.size += len(records)
        self.messages += count

    def take(self) -> ChunkJob | None:
        """The chunk as a job, and a fresh chunk in its place; None (and the chunk kept, with
        its definitions) if it holds no message, as the reference writer does."""
        if not self.messages:
            return None
        index = []
        for channel_id, (pieces, scalars) in self._index.items():
            if scalars:
                pieces.append(np.array(scalars, dtype=np.uint64).reshape(-1, 2))
            index.append((channel_id, pieces[0] if len(pieces) == 1 else np.concatenate(pieces)))
        data = self._parts[0] if len(self._parts) == 1 else b''.join(self._parts)
        job = ChunkJob(bytes(data), self.start, self.end, self.messages, index)
        self.__init__()
        return job


@dataclass
class Sealer:
    """The file's bytes from what the writer queued (bytes, :class:`ChunkJob`,
    :class:`FinishJob`), in file order, in the thread that writes the file: it compresses
    and checksums the chunks, and keeps the file's position, the data section's CRC and the
    chunk indexes for the summary."""

    compression: str = 'zstd'
    position: int = 0
    data_crc: int = 0
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    _compressor: object = None

    def __post_init__(self) -> None:
        if self.compression not in ('zstd', ''):
            raise ValueError(f'compression = {self.compression!r}: zstd or none')
        if self.compression == 'zstd':
            import zstandard
            self._compressor = zstandard.ZstdCompressor(level=ZSTD_LEVEL)

    def emit(self, item: bytes | ChunkJob | FinishJob) -> bytes:
        """The file's next bytes for ``item`` (the caller writes them, in this order)."""
        if isinstance(item, ChunkJob):
            data = self._seal(item)
        elif isinstance(item, FinishJob):
            data = self._finish(item)
        else:
            data = item
        self.data_crc = zlib.crc32(data, self.data_crc)
        self.position += len(data)
        return data

    def _seal(self, job: ChunkJob) -> bytes:
        raw = job.data
        crc = zlib.crc32(raw)
        packed = self._compressor.compress(raw) if self._compressor is not None else raw
        name = self.compression.encode()
        body_length = 8 + 8 + 8 + 4 + 4 + len(name) + 8 + len(packed)
        parts = [_CHUNK_HEAD.pack(Opcode.CHUNK, body_length, job.start, job.end, len(raw), crc),
                 struct.pack('<I', len(name)), name, struct.pack('<Q', len(packed)), packed]
        chunk_length = 9 + body_length
        offsets = {}
        at = self.position + chunk_length
        index_start = at
        for channel_id, entries in job.index:
            entry_bytes = entries.tobytes()
            parts.append(_INDEX_HEAD.pack(Opcode.MESSAGE_INDEX, 2 + 4 + len(entry_bytes),
                                          channel_id, len(entry_bytes)))
            parts.append(entry_bytes)
            offsets[channel_id] = at
            at += 9 + 2 + 4 + len(entry_bytes)
        self.chunk_indexes.append(ChunkIndex(
            message_start_time=job.start, message_end_time=job.end,
            chunk_start_offset=self.position, chunk_length=chunk_length,
            message_index_offsets=offsets, message_index_length=at - index_start,
            compression=self.compression, compressed_size=len(packed),
            uncompressed_size=len(raw)))
        return b''.join(parts)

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
        summary = RecordBuilder()
        offsets: list[SummaryOffset] = []

        def group(opcode: Opcode, records) -> None:
            start = summary.count
            for record in records:
                record.write(summary)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=summary.count - start))

        group(Opcode.SCHEMA, job.schemas)
        group(Opcode.CHANNEL, job.channels)
        group(Opcode.STATISTICS, [Statistics(
            message_count=sum(job.channel_counts.values()), schema_count=len(job.schemas),
            channel_count=len(job.channels), attachment_count=0,
            metadata_count=len(job.metadata), chunk_count=len(self.chunk_indexes),
            message_start_time=job.start, message_end_time=job.end,
            channel_message_counts=dict(job.channel_counts))])
        group(Opcode.CHUNK_INDEX, self.chunk_indexes)
        group(Opcode.METADATA_INDEX, metadata_indexes)
        summary_offset_start = summary_start + summary.count
        for offset in offsets:
            offset.write(summary)
        summary_data = summary.end()
        summary_crc = zlib.crc32(summary_data)
        summary_crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                             summary_offset_start), summary_crc)
        footer = RecordBuilder()
        Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
               summary_crc=summary_crc).write(footer)
        return head + summary_data + footer.end() + MAGIC
