"""ROS-free writer of rosbag2-compatible MCAP bags (ROS 2 Jazzy conventions).

A bag is a directory ``<bag>/`` holding ``<bag>_0.mcap`` and ``metadata.yaml``, which is what
``ros2 bag record -s mcap`` writes, so ``ros2 bag info`` and ``ros2 bag play`` of a Jazzy install
open either the directory or the bare ``.mcap`` file.

The MCAP file follows what rosbag2_storage_mcap (Jazzy) writes:

* profile ``ros2``; library string names this writer and the mcap library;
* one schema per type, name ``pkg/msg/Type``, encoding ``ros2msg``, data = the full message
  definition: the type's own ``.msg`` text, then every dependency (recursively, depth first,
  each once) after a line of 80 ``=`` and a line ``MSG: pkg/Type`` (the convention of
  rosbag2's LocalMessageDefinitionSource, read by mcap-ros2-support);
* one channel per topic, message encoding ``cdr``, metadata ``offered_qos_profiles`` (the YAML
  text rosbag2 writes: a list of dicts; metadata version 9, i.e. Jazzy, writes the policies as
  their names: ``keep_last``, ``reliable``, ``volatile``, ``system_default``) and
  ``topic_type_hash``;
* zstd-compressed chunks with message indexes, chunk indexes, statistics, summary offsets, and
  a metadata record ``rosbag2`` with ``ROS_DISTRO``.

Robustness: the file is written unbuffered and a chunk is closed when it holds ``chunk_size``
bytes or has been open for ``chunk_interval`` seconds of wall time, so a SIGKILL loses at most
the open chunk; :func:`timo_recorder.repair.repair` rewrites a complete file from the
readable chunks.

Time stamps: ``log_time`` is the message's own stamp where it has one (a first field
``std_msgs/Header`` or ``builtin_interfaces/Time``: simulation time in the twin), decoded
cheaply from the CDR bytes by :func:`cdr_stamp_ns`; ``publish_time`` is the receive wall time.
"""
from __future__ import annotations

import io
import os
import re
import struct
import time
from array import array
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml
from mcap import __version__ as MCAP_VERSION
from mcap.writer import CompressionType, IndexType, Writer

__all__ = [
    'BagWriter', 'GapCounter', 'MessageDefinitionError', 'cdr_stamp_ns', 'message_definition',
    'metadata_document', 'qos_dict', 'qos_yaml', 'stamp_is_first_field',
    'ROSBAG2_METADATA_VERSION', 'ROS_DISTRO',
]

ROSBAG2_METADATA_VERSION = 9
ROS_DISTRO = 'jazzy'
SEPARATOR = '=' * 80
WRITER_VERSION = '0.1.0'
LIBRARY = f'timo_recorder {WRITER_VERSION} (rosbag2 jazzy layout; mcap python {MCAP_VERSION})'

#: rmw's "infinite" duration (RMW_DURATION_INFINITE) as {sec, nsec}.
INFINITE_NS = 0x7FFF_FFFF_FFFF_FFFF

_PRIMITIVES = {
    'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16', 'uint16',
    'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring', 'time', 'duration',
}


class MessageDefinitionError(LookupError):
    """A ``.msg`` file of a type or of one of its dependencies is not installed."""


# --- message definitions -------------------------------------------------------------------------

def _default_msg_locator(package: str, name: str) -> Path:
    from ament_index_python.packages import get_package_share_directory  # pure Python, no rclpy
    return Path(get_package_share_directory(package)) / 'msg' / f'{name}.msg'


def _split_type(type_name: str) -> tuple[str, str]:
    """'pkg/msg/Type' or 'pkg/Type' → ('pkg', 'Type')."""
    parts = type_name.split('/')
    if len(parts) == 3 and parts[1] == 'msg':
        return parts[0], parts[2]
    if len(parts) == 2:
        return parts[0], parts[1]
    raise ValueError(f'not a message type name: {type_name!r}')


def _field_types(text: str, package: str) -> list[str]:
    """The non-primitive field types of a .msg text as 'pkg/Type', in order (constants skipped)."""
    out: list[str] = []
    for raw in text.splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) < 2:
            continue
        if '=' in parts[1] or (len(parts) > 2 and parts[2].startswith('=')):
            continue                                  # a constant (always primitive)
        base = re.sub(r'\[.*\]$', '', parts[0])       # arrays and bounded arrays
        base = re.sub(r'<=\d+$', '', base)            # bounded strings
        if base in _PRIMITIVES:
            continue
        if '/' in base:
            pkg, name = _split_type(base)
        elif base == 'Header':
            pkg, name = 'std_msgs', 'Header'
        else:
            pkg, name = package, base
        out.append(f'{pkg}/{name}')
    return out


def message_definition(type_name: str,
                       locate: Callable[[str, str], Path] | None = None) -> str:
    """The full ``ros2msg`` definition text of ``type_name``, as rosbag2 stores it.

    :param type_name: 'pkg/msg/Type' (or 'pkg/Type').
    :param locate: (package, Type) → path of the .msg file; default: the ament index
        (``share/<pkg>/msg/<Type>.msg``).
    :raises MessageDefinitionError: a .msg file is missing.
    """
    locate = locate or _default_msg_locator
    seen: set[str] = set()

    def load(pkg: str, name: str) -> str:
        try:
            return Path(locate(pkg, name)).read_text()
        except (OSError, LookupError, ValueError) as error:
            raise MessageDefinitionError(f'no definition of {pkg}/msg/{name}: {error}') from error

    def append(pkg: str, name: str) -> str:
        text = load(pkg, name)
        result = text
        for dep in _field_types(text, pkg):
            if dep in seen:
                continue
            seen.add(dep)
            dep_pkg, dep_name = dep.split('/')
            result += f'\n{SEPARATOR}\nMSG: {dep}\n' + append(dep_pkg, dep_name)
        return result

    pkg, name = _split_type(type_name)
    return append(pkg, name)


def stamp_is_first_field(definition: str, type_name: str) -> bool:
    """True if the type's first field is a ``std_msgs/Header`` or a ``builtin_interfaces/Time``:
    then its CDR bytes start (after the 4-byte encapsulation) with int32 sec, uint32 nanosec."""
    own = definition.split(f'\n{SEPARATOR}\n', 1)[0]
    pkg, _ = _split_type(type_name)
    for raw in own.splitlines():
        line = raw.split('#', 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) >= 2 and ('=' in parts[1] or (len(parts) > 2 and parts[2].startswith('='))):
            continue
        first = parts[0]
        if '/' not in first:
            first = 'std_msgs/Header' if first == 'Header' else f'{pkg}/{first}'
        return first in ('std_msgs/Header', 'builtin_interfaces/Time', 'std_msgs/msg/Header',
                         'builtin_interfaces/msg/Time')
    return False


_LE = struct.Struct('<iI')
_BE = struct.Struct('>iI')


def cdr_stamp_ns(data: bytes) -> int | None:
    """The stamp (ns) of a CDR message whose first field is a Header or a Time, or None.

    The 4-byte encapsulation header's second byte says the byte order (1: little endian); the
    stamp follows at offset 4 (int32 sec, uint32 nanosec).
    """
    if len(data) < 12:
        return None
    sec, nanosec = (_LE if data[1] & 1 else _BE).unpack_from(data, 4)
    if sec < 0:
        return None
    return sec * 1_000_000_000 + nanosec


# --- QoS -----------------------------------------------------------------------------------------

_POLICY_FIELDS = ('history', 'reliability', 'durability', 'liveliness')
_DURATION_FIELDS = ('deadline', 'lifespan', 'liveliness_lease_duration')
_POLICY_NAMES = {
    # rmw enum values → rmw_qos_*_policy_to_str names (rmw/qos_string_conversions.c)
    'history': {0: 'system_default', 1: 'keep_last', 2: 'keep_all', 3: 'unknown'},
    'reliability': {0: 'system_default', 1: 'reliable', 2: 'best_effort', 3: 'unknown',
                    4: 'best_available'},
    'durability': {0: 'system_default', 1: 'transient_local', 2: 'volatile', 3: 'unknown',
                   4: 'best_available'},
    'liveliness': {0: 'system_default', 1: 'automatic', 3: 'manual_by_topic', 4: 'unknown',
                   5: 'best_available'},
}


def _policy_name(kind: str, value: Any) -> str:
    if isinstance(value, str):
        return value.lower()
    if hasattr(value, 'value') and not isinstance(value, int):  # an rclpy enum
        value = value.value
    return _POLICY_NAMES[kind][int(value)]


def _duration(value: Any) -> dict[str, int]:
    if isinstance(value, Mapping):
        return {'sec': int(value['sec']), 'nsec': int(value['nsec'])}
    if hasattr(value, 'nanoseconds'):                           # rclpy Duration / Infinite
        ns = int(value.nanoseconds)
    else:
        ns = int(value or 0)
    sec, nsec = divmod(ns, 1_000_000_000)
    return {'sec': sec, 'nsec': nsec}


def qos_dict(qos: Any) -> dict[str, Any]:
    """A QoS profile as rosbag2's dict (Jazzy: policies by name, durations {sec, nsec}).

    :param qos: an ``rclpy.qos.QoSProfile`` (duck-typed: no rclpy import here), or a mapping
        with the same keys (policy values as names or rmw integers).
    """
    get = (qos.get if isinstance(qos, Mapping) else lambda k, d=None: getattr(qos, k, d))
    return {
        'history': _policy_name('history', get('history', 1)),
        'depth': int(get('depth', 0) or 0),
        'reliability': _policy_name('reliability', get('reliability', 1)),
        'durability': _policy_name('durability', get('durability', 2)),
        'deadline': _duration(get('deadline', 0)),
        'lifespan': _duration(get('lifespan', 0)),
        'liveliness': _policy_name('liveliness', get('liveliness', 0)),
        'liveliness_lease_duration': _duration(get('liveliness_lease_duration', 0)),
        'avoid_ros_namespace_conventions': bool(get('avoid_ros_namespace_conventions', False)),
    }


def qos_yaml(profiles: Iterable[Mapping[str, Any]]) -> str:
    """The ``offered_qos_profiles`` text, laid out as yaml-cpp's ``YAML::Dump`` does it."""
    lines: list[str] = []
    for p in profiles:
        first = True
        for key in ('history', 'depth', 'reliability', 'durability', 'deadline', 'lifespan',
                    'liveliness', 'liveliness_lease_duration',
                    'avoid_ros_namespace_conventions'):
            lead = '- ' if first else '  '
            first = False
            value = p[key]
            if key in _DURATION_FIELDS:
                lines += [f'{lead}{key}:', f'    sec: {value["sec"]}',
                          f'    nsec: {value["nsec"]}']
            elif isinstance(value, bool):
                lines.append(f'{lead}{key}: {"true" if value else "false"}')
            else:
                lines.append(f'{lead}{key}: {value}')
    return '\n'.join(lines)


# --- drops in stamped streams --------------------------------------------------------------------

@dataclass
class GapCounter:
    """Stamps of one stream; at the end, the periods missing between consecutive stamps.

    The period is the smallest positive step seen; a step of k periods means k - 1 missing
    samples.  Repeated stamps (re-sends) are not gaps.
    """

    stamps: array = field(default_factory=lambda: array('q'))

    def add(self, stamp: int) -> None:
        self.stamps.append(stamp)

    def missing(self) -> int:
        unique = sorted(set(self.stamps))
        steps = [b - a for a, b in zip(unique, unique[1:], strict=False)]
        if not steps:
            return 0
        period = min(steps)
        return sum(round(step / period) - 1 for step in steps)


# --- the writer ----------------------------------------------------------------------------------

class _UnbufferedSink(io.RawIOBase):
    """The output stream: every write goes to the OS at once (a killed process loses nothing
    that the mcap writer has handed over); ``tell`` without a syscall."""

    def __init__(self, path: Path) -> None:
        self._fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._pos = 0

    def writable(self) -> bool:
        return True

    def write(self, data) -> int:  # type: ignore[override]
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
            self._pos += written
        return len(data)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def fsync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1
        super().close()


class _Stream:
    """Duck-typed stream for mcap's Writer (not a RawIOBase, so it is not wrapped in a buffer)."""

    def __init__(self, sink: _UnbufferedSink) -> None:
        self.write, self.tell, self.flush = sink.write, sink.tell, sink.flush


@dataclass
class _Channel:
    topic: str
    type_name: str
    qos_profiles: list[dict]
    qos_text: str
    type_hash: str
    stamped: bool
    count: int = 0


def bag_paths(bag: str | Path) -> tuple[Path, Path]:
    """(bag directory, its ``<name>_0.mcap``) for a bag directory path."""
    directory = Path(bag)
    return directory, directory / f'{directory.name}_0.mcap'


class BagWriter:
    """Write one bag directory: ``<dir>/<dir-name>_0.mcap`` and ``<dir>/metadata.yaml``.

    Usage::

        with BagWriter('bags/run1') as bag:
            ch = bag.add_topic('/boundary_state', 'sensor_msgs/msg/JointState', qos)
            bag.write(ch, cdr_bytes, publish_time=time.time_ns())   # log_time: the stamp
        print(bag.counts())

    :param chunk_size: uncompressed bytes after which a chunk is closed (and reaches the disk).
    :param chunk_interval: wall seconds after which an open chunk is closed, checked on write.
    :param custom_data: strings for ``metadata.yaml``'s ``custom_data``.
    """

    def __init__(self, bag: str | Path, chunk_size: int = 1 << 20, chunk_interval: float = 1.0,
                 compression: str = 'zstd', custom_data: Mapping[str, str] | None = None,
                 msg_locator: Callable[[str, str], Path] | None = None,
                 overwrite: bool = False) -> None:
        self.directory, self.path = bag_paths(bag)
        if self.directory.exists() and any(self.directory.iterdir()) and not overwrite:
            raise FileExistsError(f'bag directory {self.directory} exists and is not empty')
        self.directory.mkdir(parents=True, exist_ok=True)
        self._sink = _UnbufferedSink(self.path)
        self._writer = Writer(
            _Stream(self._sink), chunk_size=chunk_size,
            compression=CompressionType.ZSTD if compression == 'zstd' else CompressionType.NONE,
            index_types=IndexType.ALL, use_chunking=True, use_statistics=True,
            use_summary_offsets=True, enable_crcs=True)
        self._writer.start(profile='ros2', library=LIBRARY)
        self._chunk_interval = chunk_interval
        self._chunk_opened = time.monotonic()
        self._chunk_bytes = 0
        self._chunk_size = chunk_size
        self._schemas: dict[str, int] = {}
        self._channels: dict[int, _Channel] = {}
        self._locator = msg_locator
        self.custom_data: dict[str, str] = dict(custom_data or {})
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.message_count = 0
        self.closed = False

    # -- set-up
    def add_topic(self, topic: str, type_name: str, qos: Any, type_hash: str = '',
                  definition: str | None = None) -> int:
        """Register a topic (a channel, and its type's schema once); returns the channel id.

        :param qos: one offered profile (rclpy QoSProfile or mapping, see :func:`qos_dict`), a
            list of them, or the ready ``offered_qos_profiles`` YAML text.
        :param definition: the full ros2msg text; default: built from the installed .msg files.
        """
        if isinstance(qos, str):
            qos_text = qos
            profiles = yaml.safe_load(qos) or []
        else:
            items = qos if isinstance(qos, (list, tuple)) else [qos]
            profiles = [qos_dict(q) for q in items]
            qos_text = qos_yaml(profiles)
        if definition is None:
            definition = message_definition(type_name, self._locator)
        if type_name not in self._schemas:
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding='ros2msg', data=definition.encode())
        channel_id = self._writer.register_channel(
            topic=topic, message_encoding='cdr', schema_id=self._schemas[type_name],
            metadata={'offered_qos_profiles': qos_text, 'topic_type_hash': type_hash})
        self._channels[channel_id] = _Channel(topic, type_name, profiles, qos_text, type_hash,
                                              stamp_is_first_field(definition, type_name))
        return channel_id

    def stamped(self, channel_id: int) -> bool:
        """True if the channel's messages carry a stamp at the start (log_time = the stamp)."""
        return self._channels[channel_id].stamped

    # -- the hot path
    def write(self, channel_id: int, data: bytes, log_time: int | None = None,
              publish_time: int | None = None) -> int:
        """Append one serialized (CDR) message; returns its log time.

        :param log_time: ns; default: the message's stamp if the type has one first, else
            ``publish_time``.
        :param publish_time: ns; default: now (wall clock).
        """
        channel = self._channels[channel_id]
        if publish_time is None:
            publish_time = time.time_ns()
        if log_time is None:
            log_time = cdr_stamp_ns(data) if channel.stamped else None
            if log_time is None:
                log_time = publish_time
        self._writer.add_message(channel_id, log_time, data, publish_time)
        channel.count += 1
        self.message_count += 1
        if self.start_ns is None or log_time < self.start_ns:
            self.start_ns = log_time
        if self.end_ns is None or log_time > self.end_ns:
            self.end_ns = log_time
        self._chunk_bytes += len(data) + 31
        if self._chunk_bytes > self._chunk_size:          # mcap closed it (approximately)
            self._chunk_bytes = 0
            self._chunk_opened = time.monotonic()
        elif self._chunk_interval and time.monotonic() - self._chunk_opened > self._chunk_interval:
            self.flush()
        return log_time

    def flush(self) -> None:
        """Close the open chunk now (it reaches the disk; the file stays open)."""
        self._writer.flush()
        self._chunk_bytes = 0
        self._chunk_opened = time.monotonic()

    # -- the end
    def counts(self) -> dict[str, int]:
        """Messages written per topic (every registered topic, zeros included)."""
        return {c.topic: c.count for c in self._channels.values()}

    def close(self) -> dict:
        """Finish the MCAP file (summary, indexes, statistics) and write metadata.yaml.

        :return: the metadata document (the parsed content of metadata.yaml).
        """
        if self.closed:
            return self.metadata
        self._writer.add_metadata('rosbag2', {'ROS_DISTRO': ROS_DISTRO})
        self._writer.finish()
        self._sink.fsync()
        self._sink.close()
        self.closed = True
        self.metadata = write_metadata(self.directory, self.path, [
            (c.topic, c.type_name, c.qos_profiles, c.type_hash, c.count)
            for c in self._channels.values()], self.start_ns, self.end_ns, self.custom_data)
        return self.metadata

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# --- metadata.yaml -------------------------------------------------------------------------------

def metadata_document(mcap_name: str, topics: Iterable[tuple[str, str, list, str, int]],
                      start_ns: int | None, end_ns: int | None,
                      custom_data: Mapping[str, str] | None = None) -> dict:
    """rosbag2's ``metadata.yaml`` content (version 9, Jazzy) as a dict.

    :param topics: (name, type, offered QoS profiles as dicts, type hash, message count).
    """
    topics = list(topics)
    count = sum(t[4] for t in topics)
    start = start_ns or 0
    duration = (end_ns - start_ns) if (start_ns is not None and end_ns is not None) else 0
    return {'rosbag2_bagfile_information': {
        'version': ROSBAG2_METADATA_VERSION,
        'storage_identifier': 'mcap',
        'duration': {'nanoseconds': duration},
        'starting_time': {'nanoseconds_since_epoch': start},
        'message_count': count,
        'topics_with_message_count': [
            {'topic_metadata': {'name': name, 'type': type_name, 'serialization_format': 'cdr',
                                'offered_qos_profiles': list(qos),
                                'type_description_hash': type_hash},
             'message_count': n}
            for name, type_name, qos, type_hash, n in topics],
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [mcap_name],
        'files': [{'path': mcap_name, 'starting_time': {'nanoseconds_since_epoch': start},
                   'duration': {'nanoseconds': duration}, 'message_count': count}],
        'custom_data': dict(custom_data) if custom_data else None,
        'ros_distro': ROS_DISTRO,
    }}


def write_metadata(directory: Path, mcap_path: Path, topics, start_ns, end_ns,
                   custom_data=None) -> dict:
    """Write ``metadata.yaml`` (atomically: temp file, then rename); returns the document."""
    document = metadata_document(mcap_path.name, topics, start_ns, end_ns, custom_data)
    target = Path(directory) / 'metadata.yaml'
    temp = target.with_suffix('.yaml.tmp')
    temp.write_text(yaml.safe_dump(document, sort_keys=False, default_flow_style=False))
    os.replace(temp, target)
    return document
