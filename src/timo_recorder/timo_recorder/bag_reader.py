"""ROS-free reader of the bags the recorder writes (and of other rosbag2 MCAP bags).

API::

    from timo_recorder.bag_reader import open_bag

    with open_bag('bags/run1') as bag:              # a bag directory or a .mcap file
        print(bag.summary())                        # BagSummary: counts, start/end, size...
        for m in bag.messages(topics=['/boundary_state']):
            m.topic, m.type, m.log_time_ns, m.publish_time_ns, m.data, m.qos

``messages()`` yields :class:`BagMessage` in log-time order (log time = the message's
simulation-time stamp for the twin's topics; publish time = the recorder's receive wall time).
``m.data`` is the CDR bytes; decode them with ``rclpy.serialization.deserialize_message`` (ROS)
or ``mcap_ros2.decoder.DecoderFactory`` (no ROS).  ``m.qos`` is the channel's offered QoS
profiles as a list of dicts (rosbag2's keys).

Every bag is checked when it is opened (:mod:`timo_recorder.bag_check`: every CRC, every
record's place, the summary against the data; ``metadata.yaml`` against the MCAP files; CDR
channels with ROS 2 schemas).  ``open_bag(path)`` raises :class:`BagError` with one line
naming the first problem (and pointing at ``timo bag repair`` where that helps) unless the bag
passes every check, so no reader of this module (``timo play``, ``timo report``, analysis)
ever reads a corrupted, cut-short or foreign file as if it were whole.
``open_bag(path, strict=False)`` opens what can be read and lists the problems
(:attr:`Bag.problems`): what ``timo bag info`` shows.  Only chunks that passed their checks
are ever read.
"""
from __future__ import annotations

import datetime as _dt
import heapq
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from timo_recorder.bag_check import (
    ChunkDamage,
    FileCheck,
    Problem,
    check_file,
    read_chunk_messages,
    read_loose_messages,
)

__all__ = ['Bag', 'BagError', 'BagMessage', 'BagSummary', 'TopicInfo', 'bag_files',
           'format_info', 'open_bag', 'raw_messages']

#: Schema encodings of ROS 2 message types (rosbag2 writes ros2msg).
ROS2_SCHEMA_ENCODINGS = ('ros2msg', 'ros2idl')


class BagError(ValueError):
    """A bag that cannot be used as it is; the message (one line) says which file, what is
    wrong and where, and what to do.  ``timo`` prints it and exits with :attr:`exit_code`."""

    exit_code = 1


@dataclass(frozen=True)
class BagMessage:
    topic: str
    type: str
    log_time_ns: int
    publish_time_ns: int
    data: bytes
    qos: list = field(repr=False)


@dataclass(frozen=True)
class TopicInfo:
    name: str
    type: str
    count: int
    qos: list                       # offered QoS profiles (dicts)
    qos_text: str                   # the channel's offered_qos_profiles text
    serialization_format: str = 'cdr'
    type_hash: str = ''


@dataclass(frozen=True)
class BagSummary:
    path: Path                      # the (first) .mcap file
    directory: Path | None          # the bag directory (None for a bare file)
    size_bytes: int
    storage_id: str
    ros_distro: str
    message_count: int              # messages that passed every check
    start_ns: int
    end_ns: int
    topics: dict[str, TopicInfo]
    chunk_count: int
    has_summary: bool               # False: a file was cut short (repair it)
    metadata: dict | None           # the parsed metadata.yaml, if any
    problems: tuple[str, ...] = ()  # what the checks found (empty: the bag is whole)
    files: tuple[Path, ...] = ()

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns


def bag_files(path: str | Path) -> list[Path]:
    """The ``.mcap`` files of a bag: a directory's files in recording order (as its
    ``metadata.yaml`` lists them, else by split index ``<name>_<k>.mcap``), or the file itself.

    :raises BagError: nothing there, or a directory without ``.mcap`` files.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.exists():
        raise BagError(f'{path}: no such bag (neither a bag directory nor a file)')
    if not path.is_dir():
        raise BagError(f'{path}: not a bag (neither a directory nor a regular file)')
    document = _metadata_document(path / 'metadata.yaml')[0]
    if document is not None:
        names = document.get('relative_file_paths') or []
        files = [path / name for name in names if isinstance(name, str)]
        if files and all(f.is_file() for f in files):
            return files
    files = sorted(path.glob('*.mcap'), key=_split_index)
    if not files:
        raise BagError(f'{path}: no .mcap file in this directory: not a bag')
    return files


def _split_index(path: Path) -> tuple[int, str]:
    tail = path.stem.rsplit('_', 1)[-1]
    return (int(tail) if tail.isdigit() else 0, path.name)


def _metadata_document(path: Path) -> tuple[dict | None, str | None]:
    """(rosbag2_bagfile_information, None) or (None, what is wrong with the file)."""
    try:
        text = path.read_bytes().decode('utf-8')
    except FileNotFoundError:
        return None, 'missing'
    except UnicodeDecodeError:
        return None, 'not a text file'
    except OSError as error:
        return None, f'cannot be read ({error.strerror or error})'
    try:
        document = yaml.safe_load(text)
    except yaml.YAMLError as error:
        mark = getattr(error, 'problem_mark', None)
        where = f' at line {mark.line + 1}' if mark is not None else ''
        return None, f'not YAML{where}'
    info = document.get('rosbag2_bagfile_information') if isinstance(document, dict) else None
    if not isinstance(info, dict):
        return None, 'has no rosbag2_bagfile_information mapping'
    for key, kind in (('message_count', int), ('relative_file_paths', list),
                      ('topics_with_message_count', list)):
        if key in info and not isinstance(info[key], kind):
            return None, f'its {key} is not a {kind.__name__}'
    return info, None


def _qos_of(text: str) -> list:
    try:
        profiles = yaml.safe_load(text) if text else []
    except yaml.YAMLError:
        return []
    if isinstance(profiles, dict):
        profiles = [profiles]
    return [p for p in profiles or [] if isinstance(p, dict)]


class Bag:
    """An open, checked bag (see the module docstring).

    :param strict: raise :class:`BagError` unless the bag passes every check.
    """

    def __init__(self, path: str | Path, strict: bool = True) -> None:
        self.path = Path(path)
        self.files = bag_files(self.path)
        self.directory = self.path if self.path.is_dir() else None
        self.checks: list[FileCheck] = []
        for file in self.files:
            try:
                self.checks.append(check_file(file))
            except OSError as error:
                raise BagError(f'{file}: cannot be read ({error.strerror or error})') from None
        self.path_of_first = self.files[0]
        self.metadata: dict | None = None
        self.problems: list[Problem] = []
        for check in self.checks:
            prefix = f'{check.path.name}: ' if len(self.files) > 1 or self.directory else ''
            self.problems += [Problem(prefix + p.text, p.repairable) for p in check.problems]
        self.problems += self._ros2_problems()
        if self.directory is not None:
            self.problems += self._metadata_problems()
        if strict:
            self.check()

    # -- the checks
    @property
    def mcap(self) -> bool:
        """At least one file is an MCAP file (something can be read)."""
        return any(check.is_mcap for check in self.checks)

    @property
    def whole(self) -> bool:
        return not self.problems

    def problem_line(self) -> str:
        """The problems as one line: the first, how many more, and what to do."""
        first = self.problems[0].text
        more = len(self.problems) - 1
        readable = ''
        if self.mcap and any(c.readable_to is not None or c.damaged for c in self.checks):
            count = sum(c.message_count for c in self.checks)
            readable = f'; {count} messages pass the checks'
        also = f' (and {more} more: timo bag info {self.path})' if more else ''
        hint = ''
        if all(p.repairable for p in self.problems):
            hint = f'; run `timo bag repair {self.path}`'
        return f'{self.path}: {first}{readable}{also}{hint}'

    def check(self) -> None:
        """:raises BagError: unless the bag passed every check (see :meth:`problem_line`)."""
        if self.problems:
            raise BagError(self.problem_line())

    def _ros2_problems(self) -> list[Problem]:
        for check in self.checks:
            for channel in check.channels.values():
                schema = check.schemas.get(channel.schema_id)
                if channel.message_encoding != 'cdr':
                    what = f'message encoding {channel.message_encoding!r}'
                elif schema is None:
                    what = 'no schema'
                elif schema.encoding not in ROS2_SCHEMA_ENCODINGS:
                    what = f'a {schema.encoding!r} schema'
                else:
                    continue
                return [Problem(f'not a ROS 2 bag: channel {channel.topic!r} has {what} (a ROS '
                                f'2 bag has CDR messages with ros2msg schemas; file profile '
                                f'{check.profile!r})', repairable=False)]
        return []

    def _metadata_problems(self) -> list[Problem]:
        document, wrong = _metadata_document(self.directory / 'metadata.yaml')
        if wrong == 'missing':
            return [Problem('metadata.yaml is missing (the recorder did not finish the bag: '
                            'killed, or the disk full)')]
        if document is None:
            return [Problem(f'metadata.yaml is not rosbag2 metadata ({wrong})')]
        self.metadata = {'rosbag2_bagfile_information': document}
        problems = []
        for name in document.get('relative_file_paths') or []:
            if not (self.directory / str(name)).is_file():
                problems.append(Problem(f'metadata.yaml lists {name}, which is missing'))
        if any(c.problems for c in self.checks) or problems:
            return problems
        listed = document.get('message_count')
        actual = sum(c.message_count for c in self.checks)
        if listed is not None and listed != actual:
            problems.append(Problem(f'metadata.yaml says {listed} messages, the MCAP files '
                                    f'hold {actual} (it does not describe these files)'))
        return problems

    @property
    def custom_data(self) -> dict[str, str]:
        """``metadata.yaml``'s ``custom_data`` (the recorder's and repair's notes), or {}."""
        info = (self.metadata or {}).get('rosbag2_bagfile_information') or {}
        data = info.get('custom_data')
        return {str(k): str(v) for k, v in data.items()} if isinstance(data, dict) else {}

    # -- context
    def close(self) -> None:
        pass

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -- contents
    @property
    def topics(self) -> dict[str, TopicInfo]:
        """Every channel's topic (across the files, counts summed), by name, in id order."""
        out: dict[str, TopicInfo] = {}
        for check in self.checks:
            for cid, channel in sorted(check.channels.items()):
                schema = check.schemas.get(channel.schema_id)
                count = check.counts.get(cid, 0)
                known = out.get(channel.topic)
                if known is not None:
                    out[channel.topic] = TopicInfo(
                        known.name, known.type, known.count + count, known.qos,
                        known.qos_text, known.serialization_format, known.type_hash)
                    continue
                text = channel.metadata.get('offered_qos_profiles', '')
                out[channel.topic] = TopicInfo(
                    channel.topic, schema.name if schema else '', count, _qos_of(text), text,
                    channel.message_encoding, channel.metadata.get('topic_type_hash', ''))
        return out

    @property
    def message_count(self) -> int:
        return sum(check.message_count for check in self.checks)

    @property
    def start_ns(self) -> int | None:
        starts = [c.start_ns for c in self.checks if c.start_ns is not None]
        return min(starts) if starts else None

    @property
    def end_ns(self) -> int | None:
        ends = [c.end_ns for c in self.checks if c.end_ns is not None]
        return max(ends) if ends else None

    def summary(self) -> BagSummary:
        """Counts per topic, start/end (log time), size, QoS, of what passed the checks."""
        distro = ''
        if self.metadata:
            distro = str(self.metadata['rosbag2_bagfile_information'].get('ros_distro') or '')
        if not distro:
            for check in self.checks:
                for record in check.metadata:
                    if record.name == 'rosbag2':
                        distro = record.metadata.get('ROS_DISTRO', '')
        size = (sum(p.stat().st_size for p in self.directory.iterdir() if p.is_file())
                if self.directory else self.files[0].stat().st_size)
        return BagSummary(
            self.files[0], self.directory, size, 'mcap', distro, self.message_count,
            self.start_ns or 0, self.end_ns or 0, self.topics,
            sum(len(c.chunks) for c in self.checks),
            all(c.summary and c.readable_to is None for c in self.checks), self.metadata,
            tuple(p.text for p in self.problems), tuple(self.files))

    def messages(self, topics: list[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None, ordered: bool = True) -> Iterator[BagMessage]:
        """The messages that passed the checks, optionally only ``topics`` and log times in
        [start_ns, end_ns); in log-time order (file order with ``ordered=False``).

        :raises BagError: a chunk changed since the bag was opened.
        """
        streams = [self._file_messages(check, topics, start_ns, end_ns, ordered)
                   for check in self.checks]
        merged = heapq.merge(*streams, key=lambda item: item[0]) if ordered and len(
            streams) > 1 else (item for stream in streams for item in stream)
        for _, message in merged:
            yield message

    def _file_messages(self, check: FileCheck, topics: list[str] | None,
                       start_ns: int | None, end_ns: int | None, ordered: bool
                       ) -> Iterator[tuple[int, BagMessage]]:
        wanted = None if topics is None else set(topics)
        channels = {cid: c for cid, c in check.channels.items()
                    if wanted is None or c.topic in wanted}
        types = {cid: (check.schemas[c.schema_id].name if c.schema_id in check.schemas else '')
                 for cid, c in channels.items()}
        qos = {cid: _qos_of(c.metadata.get('offered_qos_profiles', ''))
               for cid, c in channels.items()}
        for log_time, cid, _, publish_time, data in raw_messages(
                check, set(channels), start_ns, end_ns, ordered):
            yield log_time, BagMessage(channels[cid].topic, types[cid], log_time,
                                       publish_time, data, qos[cid])


def raw_messages(check: FileCheck, channel_ids: set[int] | None = None,
                 start_ns: int | None = None, end_ns: int | None = None, ordered: bool = True
                 ) -> Iterator[tuple[int, int, int, int, bytes]]:
    """(log time, channel id, sequence, publish time, data) of the messages of one checked
    file that passed the checks: of ``channel_ids`` (None: every channel, also those without
    a channel record) and log times in [start_ns, end_ns); in log-time order (ties in file
    order), or in file order.

    :raises BagError: a chunk changed since the file was checked.
    """
    def keep(cid: int, log_time: int) -> bool:
        return (channel_ids is None or cid in channel_ids) and (
            start_ns is None or log_time >= start_ns) and (end_ns is None or log_time < end_ns)

    groups = [c for c in check.chunks
              if (channel_ids is None or channel_ids & c.channels)
              and (start_ns is None or c.end_ns >= start_ns)
              and (end_ns is None or c.start_ns < end_ns)]

    def load(chunk) -> list:
        try:
            return read_chunk_messages(check.path, chunk)
        except (ChunkDamage, OSError) as error:
            raise BagError(f'{check.path}: chunk at byte {chunk.offset} can no longer be '
                           f'read ({error})') from None

    loose = [m for m in read_loose_messages(check.path, check.loose) if keep(m[1], m[0])] \
        if check.loose else []
    if not ordered:
        yield from loose
        for chunk in groups:
            for item in load(chunk):
                if keep(item[1], item[0]):
                    yield item
        return
    # Chunks may overlap in time: a chunk is loaded once the earliest message not yet yielded
    # is no earlier than the chunk's first message (its checked start).
    groups.sort(key=lambda c: (c.start_ns, c.offset))
    heap = [(item[0], -1, n, item) for n, item in enumerate(loose)]
    heapq.heapify(heap)
    index = 0
    while index < len(groups) or heap:
        if index < len(groups) and (not heap or groups[index].start_ns <= heap[0][0]):
            chunk = groups[index]
            for n, item in enumerate(load(chunk)):
                if keep(item[1], item[0]):
                    heapq.heappush(heap, (item[0], chunk.offset, n, item))
            index += 1
            continue
        yield heapq.heappop(heap)[3]


def open_bag(path: str | Path, strict: bool = True) -> Bag:
    """Open a bag directory (with metadata.yaml) or a bare .mcap file, checked (see the
    module docstring); ``strict``: raise :class:`BagError` unless it passes every check."""
    return Bag(path, strict=strict)


def _size(n: int) -> str:
    units = ['B', 'KiB', 'MiB', 'GiB', 'TiB']
    value, unit = float(n), 0
    while value >= 1024 and unit < len(units) - 1:
        value /= 1024
        unit += 1
    return f'{int(value)} B' if unit == 0 else f'{value:.1f} {units[unit]}'


def _time(ns: int) -> str:
    moment = _dt.datetime.fromtimestamp(ns / 1e9)
    return (f'{moment:%b} {moment.day:2d} {moment:%Y %H:%M:%S}.{moment.microsecond // 1000:03d} '
            f'({ns // 1_000_000_000}.{ns % 1_000_000_000:09d})')


def format_info(summary: BagSummary, verbose_qos: bool = False) -> str:
    """The summary laid out as ``ros2 bag info`` (Jazzy) prints it, then the problems."""
    files = [f.name for f in summary.files] or [summary.path.name]
    indent = ' ' * 19
    lines = ['', f'Files:             {files[0]}']
    lines += [indent + f for f in files[1:]]
    lines += [f'Bag size:          {_size(summary.size_bytes)}',
              f'Storage id:        {summary.storage_id}',
              f'ROS Distro:        {summary.ros_distro or "unknown"}',
              f'Duration:          {summary.duration_ns / 1e9:.9f}s',
              f'Start:             {_time(summary.start_ns)}',
              f'End:               {_time(summary.end_ns)}',
              f'Messages:          {summary.message_count}']
    width = max((len(t) for t in summary.topics), default=0)
    type_width = max((len(t.type) for t in summary.topics.values()), default=0)
    prefix = 'Topic information: '
    for k, t in enumerate(summary.topics.values()):
        lines.append(f'{prefix if k == 0 else indent}Topic: {t.name:<{width}} | '
                     f'Type: {t.type:<{type_width}} | Count: {t.count} | '
                     f'Serialization Format: {t.serialization_format}')
        if verbose_qos:
            for p in t.qos:
                lines.append(indent + '    QoS: ' + ', '.join(
                    f'{k}={v.get("sec")}.{v.get("nsec", 0):09d}s' if isinstance(v, dict)
                    else f'{k}={v}' for k, v in p.items()))
    if not summary.topics:
        lines.append(prefix)
    lines += ['Service:           0', 'Service information: ']
    if summary.problems:
        lines.append(f'PROBLEMS ({len(summary.problems)}; counts above are of what passed the '
                     'checks):')
        lines += ['  ' + text for text in summary.problems]
    return '\n'.join(lines)
