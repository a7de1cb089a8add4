"""Finishing a cut-short MCAP file where it lies: what the recorder does when the disk fills.

A full disk stops the recorder's writes part-way through a chunk.  Rewriting the file (what
``timo bag repair`` does) needs as much free space again as the file holds; this needs only
the few kilobytes of a summary, which the recorder keeps free for the purpose in a reserve
file (:data:`timo_recorder.bag_writer.RESERVE_BYTES`) that it deletes when a write fails:

1. the file is checked as every reader checks it (:func:`timo_recorder.bag_check.check_file`):
   only a file whose records are sound up to where it stops is finished (a damaged one is
   left for ``timo bag repair``);
2. it is truncated after the last chunk that is complete with its message indexes (the
   chunk being written when the disk filled, and any bytes of it, go);
3. the ``rosbag2`` metadata record, the data end (with the data-section CRC), the summary
   (schemas, channels, statistics, chunk and metadata indexes, summary offsets, with its CRC),
   the footer and the magic are appended, as an MCAP writer's ``finish`` writes them;
4. the result is checked again and must pass every check.

Nothing that was sound before is changed: the bytes kept are the file's own, CRCs included.
"""
from __future__ import annotations

import os
import struct
import zlib
from pathlib import Path

from mcap.data_stream import RecordBuilder
from mcap.opcode import Opcode
from mcap.records import (
    ChunkIndex,
    DataEnd,
    Footer,
    Metadata,
    MetadataIndex,
    Statistics,
    SummaryOffset,
)

from timo_recorder.bag_check import MAGIC, FileCheck, _message_index, check_file

__all__ = ['FinishError', 'finish_in_place', 'summary_section']

_HEAD = struct.Struct('<BQ')


class FinishError(RuntimeError):
    """The file cannot be finished where it lies (it is damaged, not MCAP, or already
    finished); ``timo bag repair`` is the way then."""


def _records(path: Path, end: int):
    """(opcode, offset, total length, body) of the records from byte 8 to ``end``."""
    with open(path, 'rb') as stream:
        data = stream.read(end)
    pos = 8
    while pos + 9 <= end:
        op, length = _HEAD.unpack_from(data, pos)
        if pos + 9 + length > end:
            return
        yield op, pos, 9 + length, memoryview(data)[pos + 9:pos + 9 + length]
        pos += 9 + length


def finish_in_place(path: str | Path, ros_distro: str = 'jazzy') -> FileCheck:
    """Finish the cut-short MCAP file ``path`` in place (see the module docstring).

    :return: the check of the finished file (its ``counts`` are the messages it holds).
    :raises FinishError: the file is not a sound, cut-short MCAP file.
    """
    path = Path(path)
    check = check_file(path)
    if not check.is_mcap or check.damaged:
        raise FinishError(f'{path}: not a sound MCAP file ({check.problems[0].text})'
                          if check.problems else f'{path}: not a sound MCAP file')
    if check.summary:
        raise FinishError(f'{path}: already finished (it has its summary)')
    good = {chunk.offset: chunk for chunk in check.chunks}
    # the chunks in file order with their message indexes; a chunk is kept with all of them
    kept: list[tuple[int, int, bytes, dict[int, tuple[int, int]]]] = []
    cut = 8
    current = None
    for op, pos, length, body in _records(path, check.readable_to or check.size):
        if op == Opcode.CHUNK and pos in good:
            if current is not None:
                kept.append(current)
            current = (pos, length, bytes(body[:_chunk_head_length(body)]), {})
        elif op == Opcode.MESSAGE_INDEX and current is not None:
            channel_id, entries = _message_index(body)
            current[3][channel_id] = (pos, len(entries))
            if len(current[3]) >= len(good[current[0]].channels):
                kept.append(current)
                cut = pos + length
                current = None
        elif op in (Opcode.HEADER, Opcode.SCHEMA, Opcode.CHANNEL) and current is None:
            cut = pos + length
        else:
            break                           # anything else: the file is not ours to finish
    if cut == 8:
        raise FinishError(f'{path}: cut short inside its header record: nothing was recorded')
    records = RecordBuilder()
    metadata_at = cut
    Metadata(name='rosbag2', metadata={'ROS_DISTRO': ros_distro}).write(records)
    metadata = records.end()
    with open(path, 'r+b') as stream:
        stream.truncate(cut)               # frees the cut-short chunk's bytes first
        crc = 0
        stream.seek(0)
        remaining = cut
        while remaining:
            block = stream.read(min(remaining, 1 << 20))
            crc = zlib.crc32(block, crc)
            remaining -= len(block)
        crc = zlib.crc32(metadata, crc)
        tail = RecordBuilder()
        DataEnd(data_section_crc=crc).write(tail)
        data_end = tail.end()
        summary_start = cut + len(metadata) + len(data_end)
        summary = _summary(check, kept, summary_start, metadata_at, len(metadata))
        stream.seek(cut)
        stream.write(metadata + data_end + summary)
        stream.flush()
        os.fsync(stream.fileno())
    finished = check_file(path)
    if finished.problems or not finished.summary:
        raise FinishError(f'{path}: finished in place, the check still finds: '
                          + '; '.join(p.text for p in finished.problems))
    return finished


def _chunk_head_length(body) -> int:
    """Bytes of a chunk record's body before its compressed records: start, end, size, CRC,
    the compression's name (length-prefixed) and the records' length."""
    name_length, = struct.unpack_from('<I', body, 28)
    return 32 + name_length + 8


def summary_section(summary_start: int, groups) -> bytes:
    """The summary section from byte ``summary_start`` on, as mcap's ``Writer.finish`` writes
    it: each group of records (``(opcode, records)``, mcap record objects) with its summary
    offset, the footer with the summary's CRC, and the magic."""
    builder = RecordBuilder()
    offsets: list[SummaryOffset] = []
    for opcode, records in groups:
        start = builder.count
        for record in records:
            record.write(builder)
        offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                     group_length=builder.count - start))
    summary_offset_start = summary_start + builder.count
    for offset in offsets:
        offset.write(builder)
    summary = builder.end()
    crc = zlib.crc32(summary)
    crc = zlib.crc32(struct.pack('<BQQQ', Opcode.FOOTER, 8 + 8 + 4, summary_start,
                                 summary_offset_start), crc)
    footer = RecordBuilder()
    Footer(summary_start=summary_start, summary_offset_start=summary_offset_start,
           summary_crc=crc).write(footer)
    return summary + footer.end() + MAGIC


def _summary(check: FileCheck, kept, summary_start: int, metadata_at: int,
             metadata_length: int) -> bytes:
    """The summary section, footer and magic for the ``kept`` chunks (mcap's Writer.finish)."""
    counts: dict[int, int] = {}
    indexes = []
    first = last = None
    for pos, length, head, message_indexes in kept:
        start, end, size, _, compression, compressed = _chunk_fields(head)
        chunk = next(c for c in check.chunks if c.offset == pos)
        for channel_id, (_, n) in message_indexes.items():
            counts[channel_id] = counts.get(channel_id, 0) + n
        if chunk.count:
            first = chunk.start_ns if first is None else min(first, chunk.start_ns)
            last = chunk.end_ns if last is None else max(last, chunk.end_ns)
        index_start = min(at for at, _ in message_indexes.values()) if message_indexes \
            else pos + length
        index_end = max(at for at, _ in message_indexes.values()) if message_indexes else None
        indexes.append(ChunkIndex(
            message_start_time=start, message_end_time=end, chunk_start_offset=pos,
            chunk_length=length,
            message_index_offsets={cid: at for cid, (at, _) in message_indexes.items()},
            message_index_length=0 if index_end is None else
            _index_end(check.path, index_end) - index_start,
            compression=compression, compressed_size=compressed, uncompressed_size=size))
    return summary_section(summary_start, [
        (Opcode.SCHEMA, [s for _, s in sorted(check.schemas.items())]),
        (Opcode.CHANNEL, [c for _, c in sorted(check.channels.items())]),
        (Opcode.STATISTICS, [Statistics(
            message_count=sum(counts.values()), schema_count=len(check.schemas),
            channel_count=len(check.channels), attachment_count=0, metadata_count=1,
            chunk_count=len(kept), message_start_time=first or 0, message_end_time=last or 0,
            channel_message_counts={cid: counts.get(cid, 0) for cid in sorted(check.channels)},
        )]),
        (Opcode.CHUNK_INDEX, indexes),
        (Opcode.METADATA_INDEX, [MetadataIndex(offset=metadata_at, length=metadata_length,
                                               name='rosbag2')]),
    ])


def _chunk_fields(head: bytes) -> tuple[int, int, int, int, str, int]:
    """(start, end, uncompressed size, CRC, compression, compressed size) of a chunk from
    its body's header (:func:`_chunk_head_length`)."""
    start, end, size, crc, name_length = struct.unpack_from('<QQQII', head, 0)
    compression = head[32:32 + name_length].decode()
    compressed, = struct.unpack_from('<Q', head, 32 + name_length)
    return start, end, size, crc, compression, compressed


def _index_end(path: Path, at: int) -> int:
    """The end of the record at byte ``at``."""
    with open(path, 'rb') as stream:
        stream.seek(at)
        _, length = _HEAD.unpack(stream.read(9))
    return at + 9 + length
