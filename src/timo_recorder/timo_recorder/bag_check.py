"""Integrity check of an MCAP file: every CRC the format has, every record's place, what a
damaged chunk held (no ROS).

:func:`check_file` reads a file once from the start, record by record, as a file cut short
or damaged must be read (the summary at the end cannot be trusted before it is checked):

* the magic at both ends, the header, every record's length against the file's end;
* each chunk: its record layout, its decompression (zstd, lz4, none) to the declared size,
  its ``uncompressed_crc`` (CRC32 of the records inside), the records inside (schemas,
  channels, messages) and its header's time range against its messages' log times;
* the message indexes after each chunk against the chunk's messages;
* attachments' CRCs; the data section CRC in ``DataEnd`` (when the writer computed one);
* the summary section's CRC in the footer, and the summary (chunk indexes, statistics)
  against what the data section holds.

A record whose length runs past the end of the file ends the readable data (the file was cut
short: a killed recorder, a full disk); with a valid summary, reading resumes at the next
chunk the summary indexes.  A chunk that fails a check is not read at all: it is reported as a
:class:`DamagedChunk` with its byte offset, its time range and the messages per channel it
held (from its message indexes, else from the summary's chunk index).

What is checked cannot be checked without CRCs: a chunk written with ``uncompressed_crc`` 0
is only checked for layout, and a data section CRC of 0 means none was written (the twin's
recorder and ``timo bag repair`` write all three).
"""
from __future__ import annotations

import mmap
import struct
import zlib
from collections.abc import Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    ChunkIndex,
    Footer,
    Header,
    Metadata,
    Schema,
    Statistics,
)

MAGIC = b'\x89MCAP0\r\n'
#: No record of a twin bag comes near this; a larger length is damage, not data.
RECORD_LIMIT = 1 << 32
#: Opcodes of the MCAP format (0x01-0x0F); 0x80-0xFF are private records, skipped.
_KNOWN = frozenset(int(op) for op in Opcode)
_RECORD_NAMES = {int(op): op.name.lower().replace('_', ' ') for op in Opcode}
_FOOTER_SIZE = 1 + 8 + 20


@dataclass(frozen=True)
class Problem:
    """One thing wrong with a bag, as one line; ``repairable``: ``timo bag repair`` makes a
    bag without it (it drops and counts what cannot be trusted)."""

    text: str
    repairable: bool = True


@dataclass
class DamagedChunk:
    """A chunk that failed a check: where it is and what it held."""

    offset: int
    length: int
    start_ns: int | None
    end_ns: int | None
    reason: str
    channel_counts: dict[int, int] | None = None   # channel id → messages (None: unknown)

    def describe(self, topics: dict[int, str]) -> str:
        """``chunk at byte 4096 (73112 bytes, log time 0.250000000-0.499500000 s): CRC ...;
        it held 2500 messages: /boundary_state 500, ...``"""
        if self.start_ns is not None and self.end_ns is not None:
            span = f', log time {self.start_ns / 1e9:.9f}-{self.end_ns / 1e9:.9f} s'
        else:
            span = ''
        if self.channel_counts is None:
            held = 'what it held is unknown (no readable message index)'
        else:
            total = sum(self.channel_counts.values())
            parts = ', '.join(f'{topics.get(cid, f"channel {cid}")} {n}'
                              for cid, n in sorted(self.channel_counts.items()))
            held = f'it held {total} messages' + (f': {parts}' if parts else '')
        return f'chunk at byte {self.offset} ({self.length} bytes{span}): {self.reason}; {held}'

    @property
    def message_count(self) -> int | None:
        return None if self.channel_counts is None else sum(self.channel_counts.values())


@dataclass
class GoodChunk:
    """A chunk that passed every check: its place, its messages' real time range and count,
    and the channels it has messages of."""

    offset: int
    length: int
    start_ns: int
    end_ns: int
    count: int
    channels: frozenset[int] = frozenset()


@dataclass
class FileCheck:
    """What :func:`check_file` found in one MCAP file."""

    path: Path
    size: int
    profile: str | None = None
    library: str = ''
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    chunks: list[GoodChunk] = field(default_factory=list)
    damaged: list[DamagedChunk] = field(default_factory=list)
    loose: list[int] = field(default_factory=list)      # offsets of messages outside chunks
    counts: dict[int, int] = field(default_factory=dict)  # readable messages per channel
    start_ns: int | None = None
    end_ns: int | None = None
    problems: list[Problem] = field(default_factory=list)
    readable_to: int | None = None      # the file was cut short (or unreadable) from here
    summary: bool = False               # a summary section whose CRC (if any) matched
    metadata: list[Metadata] = field(default_factory=list)
    attachments: list[int] = field(default_factory=list)   # offsets of sound attachments
    crcs: bool = False                  # chunks carry CRCs (they were checked)
    is_mcap: bool = True

    @property
    def message_count(self) -> int:
        return sum(self.counts.values())

    def topic_names(self) -> dict[int, str]:
        return {cid: channel.topic for cid, channel in self.channels.items()}

    def problem(self, text: str, repairable: bool = True) -> None:
        self.problems.append(Problem(text, repairable))

    def _extend(self, start: int, end: int) -> None:
        self.start_ns = start if self.start_ns is None else min(self.start_ns, start)
        self.end_ns = end if self.end_ns is None else max(self.end_ns, end)


def _parse(record_class, body) -> object:
    """A record's body parsed with mcap's own reader (any failure: ValueError)."""
    try:
        return record_class.read(ReadDataStream(BytesIO(bytes(body))))
    except Exception as error:  # noqa: BLE001 - EndOfFile, struct.error, UnicodeDecodeError
        raise ValueError(f'{type(error).__name__}: {error}'.rstrip(': ')) from None


class _ChunkDamage(Exception):
    pass


def _decompress(compression: str, data, size: int) -> bytes:
    if size > RECORD_LIMIT:
        raise _ChunkDamage(f'claims {size} uncompressed bytes')
    if compression == 'zstd':
        import zstandard
        try:
            content = zstandard.get_frame_parameters(bytes(data[:18])).content_size
            if content not in (size, zstandard.CONTENTSIZE_UNKNOWN):
                raise _ChunkDamage(f'zstd frame of {content} bytes, the chunk says {size}')
            return zstandard.ZstdDecompressor().decompress(bytes(data), max_output_size=size)
        except zstandard.ZstdError as error:
            raise _ChunkDamage(f'zstd cannot decompress it ({error})') from None
    if compression == 'lz4':
        try:
            import lz4.frame
        except ImportError:
            raise _ChunkDamage('lz4-compressed, and lz4 is not installed') from None
        try:
            return lz4.frame.decompress(bytes(data))
        except RuntimeError as error:
            raise _ChunkDamage(f'lz4 cannot decompress it ({error})') from None
    if compression == '':
        return bytes(data)
    raise _ChunkDamage(f'unknown compression {compression!r}')


_CHUNK_HEAD = struct.Struct('<QQQII')
_MESSAGE_HEAD = struct.Struct('<HIQQ')
_RECORD_HEAD = struct.Struct('<BQ')


def chunk_records(raw: bytes) -> Iterator[tuple[int, int, memoryview]]:
    """(opcode, offset in ``raw``, body) of the records inside a decompressed chunk.

    :raises ValueError: a record runs past the end of the chunk.
    """
    view = memoryview(raw)
    pos, end = 0, len(raw)
    while pos < end:
        if pos + 9 > end:
            raise ValueError(f'a record header at byte {pos} of {end} is cut')
        op, length = _RECORD_HEAD.unpack_from(view, pos)
        if pos + 9 + length > end:
            raise ValueError(f'a record at byte {pos} runs past the chunk ({length} bytes)')
        yield op, pos, view[pos + 9:pos + 9 + length]
        pos += 9 + length


def unpack_chunk(record) -> tuple[int, int, int, int, str, memoryview]:
    """(start, end, uncompressed size, uncompressed CRC, compression, data) of a chunk
    record's body.  :raises _ChunkDamage: the layout does not add up."""
    try:
        start, end, size, crc, name_length = _CHUNK_HEAD.unpack_from(record, 0)
        pos = _CHUNK_HEAD.size
        compression = bytes(record[pos:pos + name_length]).decode()
        pos += name_length
        data_length, = struct.unpack_from('<Q', record, pos)
        pos += 8
    except (struct.error, UnicodeDecodeError) as error:
        raise _ChunkDamage(f'its header does not parse ({error})') from None
    if pos + data_length != len(record):
        raise _ChunkDamage(f'its header says {data_length} data bytes, the record has '
                           f'{len(record) - pos}')
    return start, end, size, crc, compression, record[pos:]


def decompress_chunk(record) -> tuple[bytes, int, int]:
    """The checked records of a chunk record's body: (records, header start, header end).

    :raises _ChunkDamage: layout, decompression, size or CRC fails.
    """
    start, end, size, crc, compression, data = unpack_chunk(record)
    raw = _decompress(compression, data, size)
    if len(raw) != size:
        raise _ChunkDamage(f'decompresses to {len(raw)} bytes, the chunk says {size}')
    if crc != 0:
        actual = zlib.crc32(raw)
        if actual != crc:
            raise _ChunkDamage(f'CRC mismatch (stored {crc:#010x}, computed {actual:#010x}): '
                               'its contents are corrupted')
    return raw, start, end


def chunk_messages(raw: bytes) -> Iterator[tuple[int, int, int, int, memoryview]]:
    """(channel id, sequence, log time, publish time, data) of the messages in checked chunk
    records (schemas and channels are skipped)."""
    for op, _, body in chunk_records(raw):
        if op == Opcode.MESSAGE:
            channel_id, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body, 0)
            yield channel_id, sequence, log_time, publish_time, body[_MESSAGE_HEAD.size:]


def _message_index(body) -> tuple[int, list[tuple[int, int]]]:
    channel_id, length = struct.unpack_from('<HI', body, 0)
    if 6 + length != len(body) or length % 16:
        raise ValueError('its length does not add up')
    entries = list(struct.iter_unpack('<QQ', body[6:]))
    return channel_id, entries


@dataclass
class _Summary:
    chunk_indexes: list[ChunkIndex] = field(default_factory=list)
    statistics: Statistics | None = None
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


class _Walker:
    """The one pass over a file (see the module docstring)."""

    def __init__(self, path: Path, view: memoryview, check: FileCheck) -> None:
        self.path, self.view, self.check = path, view, check
        self.size = len(view)
        self.summary: _Summary | None = None
        self.summary_start = 0
        self.footer_at: int | None = None
        self.pending: tuple[int, dict[int, list[tuple[int, int]]]] | None = None
        self.index_counts: dict[int, dict[int, int]] = {}     # chunk offset → channel counts
        self.data_end_at: int | None = None

    # -- the summary, from the end
    def read_footer(self) -> None:
        view, size, check = self.view, self.size, self.check
        at = size - 8 - _FOOTER_SIZE
        if at < 8 or bytes(view[size - 8:]) != MAGIC or view[at] != Opcode.FOOTER:
            return
        op, length = _RECORD_HEAD.unpack_from(view, at)
        if length != 20:
            return
        try:
            footer: Footer = _parse(Footer, view[at + 9:at + 29])
        except ValueError:
            return
        self.footer_at = at
        if footer.summary_start == 0:
            return
        if not 8 <= footer.summary_start <= at:
            check.problem(f'the footer points at a summary at byte {footer.summary_start}, '
                          f'outside the file ({size} bytes)')
            return
        if footer.summary_crc != 0:
            actual = zlib.crc32(view[footer.summary_start:size - 8 - 4])
            if actual != footer.summary_crc:
                check.problem(f'summary section CRC mismatch (stored {footer.summary_crc:#010x}'
                              f', computed {actual:#010x}): the summary (bytes '
                              f'{footer.summary_start}-{at}) is corrupted')
                return
        summary = _Summary()
        try:
            for op, _, body in self._records(footer.summary_start, at):
                if op == Opcode.CHUNK_INDEX:
                    summary.chunk_indexes.append(_parse(ChunkIndex, body))
                elif op == Opcode.STATISTICS:
                    summary.statistics = _parse(Statistics, body)
                elif op == Opcode.SCHEMA:
                    schema = _parse(Schema, body)
                    summary.schemas[schema.id] = schema
                elif op == Opcode.CHANNEL:
                    channel = _parse(Channel, body)
                    summary.channels[channel.id] = channel
        except ValueError as error:
            check.problem(f'the summary section does not parse ({error})')
            return
        self.summary, self.summary_start = summary, footer.summary_start
        check.summary = True

    def _records(self, start: int, end: int) -> Iterator[tuple[int, int, memoryview]]:
        pos = start
        while pos < end:
            if pos + 9 > end:
                raise ValueError(f'a record header at byte {pos} is cut')
            op, length = _RECORD_HEAD.unpack_from(self.view, pos)
            if pos + 9 + length > end:
                raise ValueError(f'the record at byte {pos} runs past byte {end}')
            yield op, pos, self.view[pos + 9:pos + 9 + length]
            pos += 9 + length

    # -- the data section, from the start
    def walk(self) -> None:
        view, check = self.view, self.check
        limit = self.summary_start if self.summary else (self.footer_at or self.size)
        resync = sorted(ci.chunk_start_offset for ci in self.summary.chunk_indexes) \
            if self.summary else []
        crc = zlib.crc32(view[:8])
        crc_valid = True
        pos = 8
        first = True
        while pos < limit:
            if pos + 9 > limit:
                nxt = self._broken(pos, f'a record header at byte {pos} is cut short', resync)
                if nxt is None:
                    return
                pos, crc_valid = nxt, False
                continue
            op, length = _RECORD_HEAD.unpack_from(view, pos)
            end = pos + 9 + length
            if length > RECORD_LIMIT or end > limit or (op not in _KNOWN and op < 0x80):
                what = _RECORD_NAMES.get(op, f'opcode {op:#04x}')
                if op not in _KNOWN and op < 0x80:
                    reason = f'byte {pos} holds no record (opcode {op:#04x})'
                elif end > self.size:
                    reason = (f'the {what} record at byte {pos} needs {length} bytes, the file '
                              f'ends {self.size - pos - 9} bytes after its start')
                else:
                    reason = (f'the {what} record at byte {pos} claims {length} bytes, past '
                              f'the data section (byte {limit})')
                nxt = self._broken(pos, reason, resync)
                if nxt is None:
                    return
                pos, crc_valid = nxt, False
                continue
            body = view[pos + 9:end]
            if first:
                first = False
                if op != Opcode.HEADER:
                    check.problem(f'the file does not start with a header record (byte 8 '
                                  f'holds a {_RECORD_NAMES.get(op, "private")} record)')
            if op == Opcode.DATA_END:
                self.data_end_at = pos
                stored, = struct.unpack_from('<I', body, 0) if len(body) >= 4 else (0,)
                # a damaged chunk breaks this CRC too: it is reported as the chunk it is
                if stored != 0 and crc_valid and stored != crc and not check.damaged:
                    check.problem(f'data section CRC mismatch (stored {stored:#010x}, computed '
                                  f'{crc:#010x}): bytes outside the chunks\' contents are '
                                  'corrupted (headers or indexes)')
                break
            crc = zlib.crc32(view[pos:end], crc)
            self._record(op, pos, end, body)
            pos = end
        self._close_pending()
        if self.data_end_at is None:
            check.readable_to = pos
            if self.footer_at is None:
                check.problem(f'cut short: the file ends at byte {self.size}, after its last '
                              'complete record, without the end of its data and its summary '
                              '(the recording did not finish: recorder killed, or disk full)')
            else:
                check.problem('the data section has no end record before the summary')
        elif self.footer_at is None:
            check.problem(f'cut short in the summary section (the file ends at byte '
                          f'{self.size}): every message is readable, the summary (indexes, '
                          'statistics) is lost')

    def _broken(self, pos: int, reason: str, resync: list[int]) -> int | None:
        """Reading cannot go on at ``pos``: resume at the next indexed chunk (returns its
        offset), or end the readable data here (None)."""
        self._close_pending()
        nxt = next((offset for offset in resync if offset > pos), None)
        lost = [ci for ci in self.summary.chunk_indexes
                if pos <= ci.chunk_start_offset < (nxt or self.summary_start)] \
            if self.summary else []
        for ci in lost:
            counts = self._indexed_counts(ci)
            why = ('unreadable: its record length is damaged' if ci.chunk_start_offset == pos
                   else 'unreadable: it lies in the damaged bytes')
            self.check.damaged.append(DamagedChunk(
                ci.chunk_start_offset, ci.chunk_length, ci.message_start_time,
                ci.message_end_time, why, counts))
        if nxt is not None:
            self.check.problem(f'bytes {pos}-{nxt} are unreadable: {reason}; reading resumed '
                               'at the next chunk the summary indexes')
            return nxt
        self.check.readable_to = pos
        cut = 'cut short' if self.footer_at is None else 'unreadable from there on'
        self.check.problem(f'{cut}: {reason}')
        return None

    def _indexed_counts(self, ci: ChunkIndex) -> dict[int, int] | None:
        counts: dict[int, int] = {}
        try:
            for offset in ci.message_index_offsets.values():
                op, length = _RECORD_HEAD.unpack_from(self.view, offset)
                if op != Opcode.MESSAGE_INDEX or offset + 9 + length > self.size:
                    return None
                cid, entries = _message_index(self.view[offset + 9:offset + 9 + length])
                counts[cid] = len(entries)
        except (struct.error, ValueError):
            return None
        return counts

    def _record(self, op: int, pos: int, end: int, body: memoryview) -> None:
        check = self.check
        if op != Opcode.MESSAGE_INDEX:
            self._close_pending()
        try:
            if op == Opcode.HEADER:
                header: Header = _parse(Header, body)
                check.profile, check.library = header.profile, header.library
            elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                self._define(op, body)
            elif op == Opcode.CHUNK:
                self._chunk(pos, end - pos, body)
            elif op == Opcode.MESSAGE_INDEX:
                self._index(pos, body)
            elif op == Opcode.MESSAGE:
                channel_id, _, log_time, _ = _MESSAGE_HEAD.unpack_from(body, 0)
                check.loose.append(pos)
                check.counts[channel_id] = check.counts.get(channel_id, 0) + 1
                check._extend(log_time, log_time)
            elif op == Opcode.METADATA:
                check.metadata.append(_parse(Metadata, body))
            elif op == Opcode.ATTACHMENT:
                self._attachment(pos, body)
        except (ValueError, struct.error) as error:
            check.problem(f'the {_RECORD_NAMES.get(op, "private")} record at byte {pos} does '
                          f'not parse ({error})')

    def _define(self, op: int, body: memoryview) -> None:
        """Keep the first schema or channel record of each id (in or between chunks)."""
        if op == Opcode.SCHEMA:
            schema = _parse(Schema, body)
            self.check.schemas.setdefault(schema.id, schema)
        else:
            channel = _parse(Channel, body)
            self.check.channels.setdefault(channel.id, channel)

    def _attachment(self, pos: int, body: memoryview) -> None:
        stored, = struct.unpack_from('<I', body, len(body) - 4)
        attachment: Attachment = _parse(Attachment, body)
        actual = zlib.crc32(body[:-4])
        if stored != 0 and stored != actual:
            self.check.problem(f'attachment {attachment.name!r} at byte {pos}: CRC mismatch '
                               f'(stored {stored:#010x}, computed {actual:#010x})')
        else:
            self.check.attachments.append(pos)

    def _chunk(self, pos: int, length: int, body: memoryview) -> None:
        check = self.check
        start = end = None
        try:
            start, end, _, crc, _, _ = unpack_chunk(body)
            raw, start, end = decompress_chunk(body)
            check.crcs = check.crcs or crc != 0
            entries: dict[int, list[tuple[int, int]]] = {}
            counts: dict[int, int] = {}
            first = last = None
            try:
                for op, offset, inner in chunk_records(raw):
                    if op == Opcode.MESSAGE:
                        cid, _, log_time, _ = _MESSAGE_HEAD.unpack_from(inner, 0)
                        entries.setdefault(cid, []).append((log_time, offset))
                        counts[cid] = counts.get(cid, 0) + 1
                        first = log_time if first is None else min(first, log_time)
                        last = log_time if last is None else max(last, log_time)
                    elif op in (Opcode.SCHEMA, Opcode.CHANNEL):
                        self._define(op, inner)
            except (ValueError, struct.error) as error:
                raise _ChunkDamage(f'the records inside do not parse ({error})') from None
        except _ChunkDamage as damage:
            self.pending = (pos, None)
            check.damaged.append(DamagedChunk(pos, length, start, end, str(damage)))
            return
        if first is not None and (first != start or last != end):
            check.problem(f'chunk at byte {pos}: its header says log time {start}-{end} ns, '
                          f'its messages span {first}-{last} ns (the header is damaged; the '
                          'messages passed the CRC)')
        total = sum(counts.values())
        for cid, n in counts.items():
            check.counts[cid] = check.counts.get(cid, 0) + n
        if first is not None:
            check._extend(first, last)
        check.chunks.append(GoodChunk(pos, length, first if first is not None else start,
                                      last if last is not None else end, total,
                                      frozenset(counts)))
        self.pending = (pos, entries)

    def _index(self, pos: int, body: memoryview) -> None:
        if self.pending is None:
            return
        chunk_at, entries = self.pending
        try:
            channel_id, indexed = _message_index(body)
        except (ValueError, struct.error) as error:
            self.check.problem(f'the message index at byte {pos} does not parse ({error})')
            return
        if entries is None:                         # the damaged chunk's index: its counts
            damaged = next(d for d in reversed(self.check.damaged) if d.offset == chunk_at)
            if damaged.channel_counts is None:
                damaged.channel_counts = {}
            damaged.channel_counts[channel_id] = len(indexed)
            return
        actual = entries.pop(channel_id, [])
        if sorted(indexed) != sorted(actual):
            self.check.problem(f'the message index at byte {pos} (channel {channel_id}) does '
                               f'not match chunk at byte {chunk_at}: its {len(indexed)} entries '
                               f'are not the times and places of the chunk\'s {len(actual)} '
                               'messages (the index is damaged; the messages passed the CRC)')

    def _close_pending(self) -> None:
        if self.pending is not None and self.pending[1]:
            chunk_at, entries = self.pending
            missing = {cid: len(v) for cid, v in entries.items() if v}
            if missing and self._indexed(chunk_at):
                self.check.problem(f'chunk at byte {chunk_at}: no message index for channel(s) '
                                   f'{sorted(missing)}')
        self.pending = None

    def _indexed(self, chunk_at: int) -> bool:
        """Whether the writer indexes this chunk's messages (a summary chunk index with
        message index offsets; without a summary, whether any chunk so far had an index)."""
        if self.summary:
            return any(ci.chunk_start_offset == chunk_at and ci.message_index_offsets
                       for ci in self.summary.chunk_indexes)
        return False

    # -- the summary against the data
    def compare_summary(self) -> None:
        check, summary = self.check, self.summary
        if summary is None:
            return
        found = {c.offset for c in check.chunks} | {d.offset for d in check.damaged}
        indexed = {ci.chunk_start_offset for ci in summary.chunk_indexes}
        if indexed != found and check.readable_to is None:
            check.problem(f'the summary indexes {len(indexed)} chunks, the data section holds '
                          f'{len(found)}')
        stats = summary.statistics
        if stats is not None and not check.damaged and check.readable_to is None:
            counted = dict(check.counts)
            if stats.message_count != sum(counted.values()) or {
                    k: v for k, v in stats.channel_message_counts.items() if v} != {
                    k: v for k, v in counted.items() if v}:
                check.problem(f'the summary statistics count {stats.message_count} messages, '
                              f'the chunks hold {sum(counted.values())}')
        for cid, channel in summary.channels.items():
            check.channels.setdefault(cid, channel)
        for sid, schema in summary.schemas.items():
            check.schemas.setdefault(sid, schema)


def check_file(path: str | Path) -> FileCheck:
    """Check one MCAP file (see the module docstring); never raises for its contents."""
    path = Path(path)
    size = path.stat().st_size
    check = FileCheck(path, size)
    if size == 0:
        check.is_mcap = False
        check.problem('empty file (0 bytes): nothing was recorded', repairable=False)
        return check
    with open(path, 'rb') as stream:
        head = stream.read(8)
        if head != MAGIC:
            check.is_mcap = False
            if MAGIC.startswith(head):
                check.problem(f'cut short after {size} bytes, inside the MCAP magic: nothing '
                              'was recorded', repairable=False)
            else:
                check.problem('not an MCAP file (it does not start with the MCAP magic '
                              'bytes)', repairable=False)
            return check
        with mmap.mmap(stream.fileno(), 0, access=mmap.ACCESS_READ) as mapped:
            view = memoryview(mapped)
            walker = _Walker(path, view, check)
            try:
                walker.read_footer()
                walker.walk()
                walker.compare_summary()
            finally:
                walker.view = None
                view.release()
    _report_damaged(check)
    return check


def _report_damaged(check: FileCheck) -> None:
    """One problem line per damaged chunk (after the whole file is read: the channels that
    name its topics may come after it)."""
    names = check.topic_names()
    for damaged in check.damaged:
        check.problem('damaged ' + damaged.describe(names))


def read_chunk_messages(path: Path, chunk: GoodChunk) -> list[tuple[int, int, int, int, bytes]]:
    """The messages of a checked chunk: (log time, channel id, sequence, publish time,
    data), in file order; the chunk is checked again (its CRC) as it is read."""
    with open(path, 'rb') as stream:
        stream.seek(chunk.offset)
        record = stream.read(chunk.length)
    if len(record) != chunk.length:
        raise _ChunkDamage(f'the file changed: chunk at byte {chunk.offset} is cut')
    raw, _, _ = decompress_chunk(memoryview(record)[9:])
    return [(log_time, cid, sequence, publish_time, bytes(data))
            for cid, sequence, log_time, publish_time, data in chunk_messages(raw)]


def read_loose_messages(path: Path, offsets: list[int]
                        ) -> list[tuple[int, int, int, int, bytes]]:
    """Messages written outside chunks, as :func:`read_chunk_messages` gives them."""
    out = []
    with open(path, 'rb') as stream:
        for offset in offsets:
            stream.seek(offset)
            op, length = _RECORD_HEAD.unpack(stream.read(9))
            body = stream.read(length)
            cid, sequence, log_time, publish_time = _MESSAGE_HEAD.unpack_from(body, 0)
            out.append((log_time, cid, sequence, publish_time, body[_MESSAGE_HEAD.size:]))
    return out


ChunkDamage = _ChunkDamage
