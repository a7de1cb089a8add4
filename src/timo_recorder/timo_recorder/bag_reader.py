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
profiles as a list of dicts (rosbag2's keys).  A file without a summary (a recording that was
killed) is read in file order up to its last complete chunk; ``timo bag repair`` fixes it.
"""
from __future__ import annotations

import datetime as _dt
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import yaml

__all__ = ['Bag', 'BagMessage', 'BagSummary', 'TopicInfo', 'format_info', 'open_bag']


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
    path: Path                      # the .mcap file
    directory: Path | None          # the bag directory (None for a bare file)
    size_bytes: int
    storage_id: str
    ros_distro: str
    message_count: int
    start_ns: int
    end_ns: int
    topics: dict[str, TopicInfo]
    chunk_count: int
    has_summary: bool               # False: the file was cut short (repair it)
    metadata: dict | None           # the parsed metadata.yaml, if any

    @property
    def duration_ns(self) -> int:
        return self.end_ns - self.start_ns


def bag_files(path: str | Path) -> list[Path]:
    """The ``.mcap`` files of a bag: a directory's files in recording order (as its
    ``metadata.yaml`` lists them, else by split index ``<name>_<k>.mcap``), or the file itself.
    """
    path = Path(path)
    if path.is_file():
        return [path]
    if not path.is_dir():
        raise FileNotFoundError(f'no bag at {path}')
    metadata = path / 'metadata.yaml'
    if metadata.is_file():
        try:
            info = (yaml.safe_load(metadata.read_text()) or {}).get(
                'rosbag2_bagfile_information', {})
            files = [path / name for name in info.get('relative_file_paths') or []
                     if (path / name).is_file()]
            if files:
                return files
        except (yaml.YAMLError, AttributeError):
            pass                      # a broken metadata.yaml: fall back to the directory
    files = sorted(path.glob('*.mcap'), key=_split_index)
    if not files:
        raise FileNotFoundError(f'no .mcap file in {path}')
    return files


def _split_index(path: Path) -> tuple[int, str]:
    tail = path.stem.rsplit('_', 1)[-1]
    return (int(tail) if tail.isdigit() else 0, path.name)


def _resolve(path: str | Path) -> tuple[Path, Path | None]:
    path = Path(path)
    return bag_files(path)[0], (path if path.is_dir() else None)


class Bag:
    """An open bag (see the module docstring)."""

    def __init__(self, path: str | Path) -> None:
        from mcap.reader import make_reader

        self.path, self.directory = _resolve(path)
        meta = (self.directory / 'metadata.yaml') if self.directory else None
        self.metadata = yaml.safe_load(meta.read_text()) if meta and meta.exists() else None
        self._stream = open(self.path, 'rb')
        self._reader = make_reader(self._stream)
        try:
            self._summary = self._reader.get_summary()
        except Exception:  # noqa: BLE001 - truncated file: no footer to find the summary by
            self._summary = None

    def close(self) -> None:
        self._stream.close()

    def __enter__(self) -> Bag:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _channels_and_schemas(self):
        if self._summary is not None:
            return self._summary.channels, self._summary.schemas
        channels, schemas = {}, {}
        for schema, channel, _ in self._scan():
            channels.setdefault(channel.id, channel)
            if schema is not None:
                schemas.setdefault(schema.id, schema)
        return channels, schemas

    def _scan(self):
        """(schema, channel, message) in file order, to the last complete record."""
        from mcap.records import Channel, Message, Schema
        from mcap.stream_reader import StreamReader

        schemas, channels = {}, {}
        with open(self.path, 'rb') as stream:
            try:
                for record in StreamReader(stream, emit_chunks=False).records:
                    if isinstance(record, Schema):
                        schemas[record.id] = record
                    elif isinstance(record, Channel):
                        channels[record.id] = record
                    elif isinstance(record, Message):
                        channel = channels[record.channel_id]
                        yield schemas.get(channel.schema_id), channel, record
            except Exception:  # noqa: BLE001 - stop at the torn end of a killed recording
                return

    def messages(self, topics: list[str] | None = None, start_ns: int | None = None,
                 end_ns: int | None = None) -> Iterator[BagMessage]:
        """The messages in log-time order (file order for a file without summary), optionally
        only ``topics`` and log times in [start_ns, end_ns)."""
        wanted = set(topics) if topics else None
        qos_cache: dict[int, list] = {}

        def qos_of(channel) -> list:
            if channel.id not in qos_cache:
                text = channel.metadata.get('offered_qos_profiles', '')
                qos_cache[channel.id] = (yaml.safe_load(text) or []) if text else []
            return qos_cache[channel.id]

        if self._summary is not None:
            source = self._reader.iter_messages(topics=topics, start_time=start_ns,
                                                end_time=end_ns, log_time_order=True)
        else:
            source = self._scan()
        for schema, channel, message in source:
            if wanted is not None and channel.topic not in wanted:
                continue
            if start_ns is not None and message.log_time < start_ns:
                continue
            if end_ns is not None and message.log_time >= end_ns:
                continue
            yield BagMessage(channel.topic, schema.name if schema else '', message.log_time,
                             message.publish_time, bytes(message.data), qos_of(channel))

    def summary(self) -> BagSummary:
        """Counts per topic, start/end (log time), size, QoS; from the file's statistics (or a
        scan of a file without summary)."""
        channels, schemas = self._channels_and_schemas()
        if self._summary is not None and self._summary.statistics is not None:
            st = self._summary.statistics
            counts = dict(st.channel_message_counts)
            total, start, end = st.message_count, st.message_start_time, st.message_end_time
            chunks = st.chunk_count
        else:
            counts, total, start, end = {}, 0, None, None
            for _, channel, message in self._scan():
                counts[channel.id] = counts.get(channel.id, 0) + 1
                total += 1
                start = message.log_time if start is None else min(start, message.log_time)
                end = message.log_time if end is None else max(end, message.log_time)
            start, end, chunks = start or 0, end or 0, -1
        topics = {}
        for cid, channel in sorted(channels.items()):
            text = channel.metadata.get('offered_qos_profiles', '')
            schema = schemas.get(channel.schema_id)
            topics[channel.topic] = TopicInfo(
                channel.topic, schema.name if schema else '', counts.get(cid, 0),
                (yaml.safe_load(text) or []) if text else [], text, channel.message_encoding,
                channel.metadata.get('topic_type_hash', ''))
        distro = ''
        if self.metadata:
            distro = self.metadata['rosbag2_bagfile_information'].get('ros_distro', '')
        elif self._summary is not None:
            try:
                for record in self._reader.iter_metadata():
                    if record.name == 'rosbag2':
                        distro = record.metadata.get('ROS_DISTRO', '')
            except Exception:  # noqa: BLE001
                pass
        size = (sum(p.stat().st_size for p in self.directory.iterdir() if p.is_file())
                if self.directory else self.path.stat().st_size)
        return BagSummary(self.path, self.directory, size, 'mcap', distro, total, start, end,
                          topics, chunks, self._summary is not None, self.metadata)


def open_bag(path: str | Path) -> Bag:
    """Open a bag directory (with metadata.yaml) or a bare .mcap file."""
    return Bag(path)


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
    """The summary laid out as ``ros2 bag info`` (Jazzy) prints it."""
    files = [summary.path.name]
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
                    f'{k}={v["sec"]}.{v["nsec"]:09d}s' if isinstance(v, dict) else f'{k}={v}'
                    for k, v in p.items()))
    if not summary.topics:
        lines.append(prefix)
    lines += ['Service:           0', 'Service information: ']
    if not summary.has_summary:
        lines.append('(no summary: the recording was cut short; run `timo bag repair`)')
    return '\n'.join(lines)
