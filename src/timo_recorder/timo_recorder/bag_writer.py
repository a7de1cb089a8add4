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

Robustness: a chunk is closed when it holds ``chunk_size`` bytes or has been open for
``chunk_interval`` seconds of wall time, so a SIGKILL loses at most the open chunk;
:func:`timo_recorder.repair.repair` rewrites a complete file from the readable chunks.

Time stamps: ``log_time`` is the message's own stamp where it has one (a first field
``std_msgs/Header`` or ``builtin_interfaces/Time``: simulation time in the twin), decoded
cheaply from the CDR bytes by :func:`cdr_stamp_ns`; ``publish_time`` equals ``log_time``
(foxglove-sdk's writer).

The file is written by foxglove-sdk's MCAP writer (:class:`BagWriter`);
:func:`timo_recorder.repair.repair` uses the ``mcap`` package's reader and writer.
"""
from __future__ import annotations

import errno
import os
import re
import struct
import time
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import yaml
from mcap import __version__ as MCAP_VERSION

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

class GapCounter:
    """The samples missing from one stamped stream, counted as it goes (bounded memory).

    The period is the smallest positive step between consecutive stamps; a step of k periods
    means k - 1 missing samples.  Repeated stamps (re-sends) are not gaps, and a step back (a
    reset of the plant to t = 0) starts the count again from there.  :attr:`segments` holds
    ``[first, last, unique stamps]`` of each stretch between two steps back (a run of the
    plant: what :mod:`timo_recorder.completeness` checks against the plant's span).
    """

    #: Segments kept: the oldest are merged away beyond this (a plant reset in a loop).
    MAX_SEGMENTS = 1000

    def __init__(self) -> None:
        self._last: int | None = None
        self._steps: dict[int, int] = {}
        self.segments: list[list[int]] = []

    def add(self, stamp: int) -> None:
        last = self._last
        if last is not None and stamp > last:
            step = stamp - last
            self._steps[step] = self._steps.get(step, 0) + 1
            segment = self.segments[-1]
            segment[1] = stamp
            segment[2] += 1
        elif last is None or stamp < last:
            self.segments.append([stamp, stamp, 1])
            if len(self.segments) > self.MAX_SEGMENTS:
                del self.segments[0]
        self._last = stamp

    def missing(self) -> int:
        if not self._steps:
            return 0
        period = min(self._steps)
        return sum((round(step / period) - 1) * count for step, count in self._steps.items())


# --- the writer ----------------------------------------------------------------------------------

@dataclass
class _Channel:
    topic: str
    type_name: str
    qos_profiles: list[dict]
    qos_text: str
    type_hash: str
    stamped: bool
    handle: Any = None
    count: int = 0


def bag_paths(bag: str | Path) -> tuple[Path, Path]:
    """(bag directory, its ``<name>_0.mcap``) for a bag directory path."""
    directory = Path(bag)
    return directory, directory / f'{directory.name}_0.mcap'


#: Disk space the recorder holds in a file beside the bag while it records, and frees when a
#: write fails, so that a full disk still leaves room for the bag's summary and metadata.yaml
#: (a summary takes ~100 bytes a chunk: 4 MiB cover ~40000 chunks, hours of a run).
RESERVE_BYTES = 4 << 20
RESERVE_NAME = '.timo_recorder_reserve'


def _make_reserve(path: Path) -> None:
    """Allocate :data:`RESERVE_BYTES` on the disk in ``path`` (blocks, not a sparse file).

    :raises OSError: naming the bag when the disk has not even that much free.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    try:
        try:
            os.posix_fallocate(fd, 0, RESERVE_BYTES)
        except OSError as error:
            if error.errno not in (errno.EOPNOTSUPP, errno.EINVAL):
                raise
            os.write(fd, bytes(RESERVE_BYTES))  # a file system without fallocate
    except OSError as error:
        os.close(fd)
        path.unlink(missing_ok=True)
        raise OSError(error.errno, f'cannot reserve {RESERVE_BYTES >> 20} MiB beside the bag '
                      f'for its summary ({error.strerror})', str(path.parent)) from None
    os.close(fd)


#: Bytes queued before :class:`BackgroundFile` wakes its I/O thread (else it looks every
#: 0.1 s): each wake-up costs the encoding thread GIL hand-overs.
IO_WAKE_BYTES = 1 << 20


class BackgroundFile:
    """A file-like object for foxglove-sdk's writer whose bytes reach the disk in a thread of
    its own: ``write`` only queues them, so a slow or stalled disk never blocks the caller.

    The queue is bounded by the caller: :attr:`pending_bytes` says how much is not on disk
    yet (the recorder stops encoding above its limit and lets its message caches fill, where
    losses are counted per topic).  A write error (a full disk) is kept in :attr:`error`;
    what was written before stays in the file.  ``write`` runs in the encoding thread and
    ``_drain`` in the I/O thread: each counts only its own bytes.

    The I/O thread wakes once :data:`IO_WAKE_BYTES` are queued (or every 0.1 s) and writes
    all that is queued at once.  Woken on every write (a chunk, ~10 kB), it traded the GIL
    with the composed loop: the in-process paper run took 143-151 µs a lock-step period with
    the recorder, 100-116 µs waking it per MiB, 68-78 µs without a recorder (2026-12-16).
    """

    def __init__(self, path: Path, overwrite: bool = False) -> None:
        import collections
        import threading
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        self._fd = os.open(path, flags, 0o644)
        self._queue: collections.deque = collections.deque()
        self._queued = 0                 # bytes queued (encoding thread)
        self._written = 0                # bytes on disk (I/O thread)
        self._position = 0
        self.error: OSError | None = None
        self._wake = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._drain, name='timo_bag_io', daemon=True)
        self._thread.start()

    @property
    def pending_bytes(self) -> int:
        """Bytes handed over and not yet written."""
        return self._queued - self._written

    def write(self, data) -> int:
        size = len(data)
        self._queue.append(bytes(data))
        self._queued += size
        self._position += size
        if self._queued - self._written >= IO_WAKE_BYTES:
            self._wake.set()
        return size

    def seek(self, offset: int, whence: int = 0) -> int:
        # foxglove-sdk with disable_seeking asks only where it is, or to stay there
        if (whence == os.SEEK_CUR and offset == 0) or (
                whence == os.SEEK_SET and offset == self._position):
            return self._position
        raise OSError(f'BackgroundFile cannot seek to {offset} ({whence})')

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass

    def _drain(self) -> None:
        while True:
            self._wake.wait(0.1)
            self._wake.clear()
            while self._queue:
                parts = [self._queue.popleft() for _ in range(len(self._queue))]
                data = parts[0] if len(parts) == 1 else b''.join(parts)
                if self.error is None:
                    try:
                        self._write_all(data)
                    except OSError as error:
                        self.error = error
                self._written += len(data)
            if self._closing and not self._queue:
                return

    def _write_all(self, data: bytes) -> None:
        """Put ``data`` on the disk (the I/O thread; ``os.write`` lets go of the GIL)."""
        view = memoryview(data)
        while view:
            view = view[os.write(self._fd, view):]

    def close(self) -> None:
        """Write what is queued, fsync, close; raise the write error if there was one."""
        if self._fd < 0:
            return
        self._closing = True
        self._wake.set()
        self._thread.join()
        try:
            if self.error is None:
                os.fsync(self._fd)
        except OSError as error:
            self.error = error
        finally:
            os.close(self._fd)
            self._fd = -1
        if self.error is not None:
            raise self.error


class BagWriter:
    """Write one bag directory: ``<dir>/<dir-name>_0.mcap`` and ``<dir>/metadata.yaml``.

    Usage::

        with BagWriter('bags/run1') as bag:
            ch = bag.add_topic('/boundary_state', 'sensor_msgs/msg/JointState', qos)
            bag.write(ch, cdr_bytes)                  # log_time: the message's stamp
        print(bag.counts())

    The MCAP file is written by foxglove-sdk's writer (Rust: about 1 µs a message from Python
    against 4 µs for the ``mcap`` package's pure-Python writer, measured here), which sets
    every message's ``publish_time`` to its ``log_time``; sequence numbers count per channel.

    :param chunk_size: uncompressed bytes after which a chunk is closed (and reaches the disk);
        also bounds how long one write can take (a chunk is compressed when it closes).
    :param chunk_interval: wall seconds after which an open chunk is closed (checked on write
        and by :meth:`tick`), so a killed recorder loses at most that much.
    :param compression: ``'zstd'`` or ``'none'``.
    :param custom_data: strings for ``metadata.yaml``'s ``custom_data``.
    :param background_io: the file's bytes go to the disk in a thread of its own
        (:class:`BackgroundFile`, :attr:`pending_bytes`), so a slow disk never blocks
        :meth:`write`; encoding (chunks, indexes, compression) stays in the caller's thread.
    """

    def __init__(self, bag: str | Path, chunk_size: int = 1 << 18, chunk_interval: float = 1.0,
                 compression: str = 'zstd', custom_data: Mapping[str, str] | None = None,
                 msg_locator: Callable[[str, str], Path] | None = None,
                 overwrite: bool = False, background_io: bool = False) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        if compression not in ('zstd', 'none'):
            raise ValueError(f"compression = {compression!r} is not known: 'zstd' or 'none'")
        self.directory, self.path = bag_paths(bag)
        if self.directory.exists() and not self.directory.is_dir():
            raise FileExistsError(f'{self.directory} exists and is not a bag directory')
        if self.directory.exists() and any(self.directory.iterdir()) and not overwrite:
            raise FileExistsError(f'bag directory {self.directory} exists and is not empty')
        self.directory.mkdir(parents=True, exist_ok=True)
        self._context = foxglove.Context()
        # compression_threads=0: zstd in the writing thread; with worker threads a chunk's
        # close waited up to 2.7 ms here, in the thread itself at most ~0.1 ms for 256 KiB.
        self._file = BackgroundFile(self.path, overwrite) if background_io else None
        self._reserve = self.directory / RESERVE_NAME if background_io else None
        self.saved_counts: dict[str, int] | None = None
        if self._reserve is not None:
            _make_reserve(self._reserve)
        self._writer = foxglove.open_mcap(
            self._file if background_io else str(self.path), allow_overwrite=overwrite,
            context=self._context,
            writer_options=MCAPWriteOptions(
                compression=MCAPCompression.Zstd if compression == 'zstd' else None,
                profile='ros2', chunk_size=chunk_size, compression_threads=0,
                disable_seeking=background_io))
        self._chunk_interval = chunk_interval
        self._chunk_opened = time.monotonic()
        self._schemas: dict[str, Any] = {}
        self._channels: list[_Channel] = []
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
        from foxglove import Channel, Schema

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
            self._schemas[type_name] = Schema(name=type_name, encoding='ros2msg',
                                              data=definition.encode())
        handle = Channel(topic, message_encoding='cdr', schema=self._schemas[type_name],
                         context=self._context,
                         metadata={'offered_qos_profiles': qos_text,
                                   'topic_type_hash': type_hash})
        self._channels.append(_Channel(topic, type_name, profiles, qos_text, type_hash,
                                       stamp_is_first_field(definition, type_name), handle))
        return len(self._channels) - 1

    def stamped(self, channel_id: int) -> bool:
        """True if the channel's messages carry a stamp at the start (log_time = the stamp)."""
        return self._channels[channel_id].stamped

    # -- the hot path
    def write(self, channel_id: int, data: bytes, log_time: int | None = None) -> int:
        """Append one serialized (CDR) message; returns its log time.

        :param log_time: ns; default: the message's stamp if the type has one first, else the
            wall clock now.
        """
        channel = self._channels[channel_id]
        if log_time is None:
            log_time = cdr_stamp_ns(data) if channel.stamped else None
            if log_time is None:
                log_time = time.time_ns()
        channel.handle.log(data, log_time=log_time)
        channel.count += 1
        self.message_count += 1
        if self.start_ns is None or log_time < self.start_ns:
            self.start_ns = log_time
        if self.end_ns is None or log_time > self.end_ns:
            self.end_ns = log_time
        return log_time

    def raw_log(self, channel_id: int) -> Callable[[bytes, int, None], None]:
        """The channel's bare log function ``f(data, log_time, None)`` for a writer loop that
        accounts for what it wrote with :meth:`account` (about 0.5 µs a message less)."""
        return self._channels[channel_id].handle.base.log

    def account(self, channel_id: int, count: int, first_ns: int, last_ns: int) -> None:
        """Count ``count`` messages written with :meth:`raw_log`, log times in
        [``first_ns``, ``last_ns``]."""
        if count:
            self._channels[channel_id].count += count
            self.message_count += count
            if self.start_ns is None or first_ns < self.start_ns:
                self.start_ns = first_ns
            if self.end_ns is None or last_ns > self.end_ns:
                self.end_ns = last_ns

    @property
    def pending_bytes(self) -> int:
        """Bytes written and not on the disk yet (background I/O; else 0)."""
        return self._file.pending_bytes if self._file is not None else 0

    @property
    def io_error(self) -> OSError | None:
        """The background I/O's write error (a full disk), if any."""
        return self._file.error if self._file is not None else None

    def tick(self) -> None:
        """Close the open chunk if it has been open for ``chunk_interval`` (call it often)."""
        if self._chunk_interval and time.monotonic() - self._chunk_opened > self._chunk_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk now (it reaches the disk; the file stays open)."""
        self._writer.flush()
        self._chunk_opened = time.monotonic()

    # -- the end
    def counts(self) -> dict[str, int]:
        """Messages written per topic (every registered topic, zeros included)."""
        return {c.topic: c.count for c in self._channels}

    def close(self) -> dict:
        """Finish the MCAP file (summary, indexes, statistics) and write metadata.yaml.

        :return: the metadata document (the parsed content of metadata.yaml).
        """
        if self.closed:
            return self.metadata
        self.closed = True
        self._writer.write_metadata('rosbag2', {'ROS_DISTRO': ROS_DISTRO})
        self._writer.close()
        if self._file is not None:
            try:
                self._file.close()            # raises the write error, if one happened
            except OSError as error:
                self._finish_after(error)
                raise
        self._release_reserve()
        self.metadata = write_metadata(self.directory, self.path, [
            (c.topic, c.type_name, c.qos_profiles, c.type_hash, c.count)
            for c in self._channels], self.start_ns, self.end_ns, self.custom_data)
        return self.metadata

    def _finish_after(self, error: OSError) -> None:
        """A write failed (a full disk): free the reserve, finish the MCAP file where it
        stops (:func:`timo_recorder.finish.finish_in_place`, a summary of the chunks that
        reached the disk) and write metadata.yaml with what the file holds; if the file cannot
        be finished, metadata.yaml says it needs ``timo bag repair``.  :attr:`saved_counts`
        is what the file holds per topic (None if it could not be finished)."""
        import json

        from timo_recorder.finish import FinishError, finish_in_place
        self._release_reserve()
        try:
            finished = finish_in_place(self.path, ROS_DISTRO)
        except (FinishError, OSError):
            try:
                self.write_metadata_only()
            except OSError:
                pass                          # nothing more can be written: the log says why
            return
        by_topic = {c.topic: n for cid, c in finished.channels.items()
                    for n in [finished.counts.get(cid, 0)]}
        self.saved_counts = {c.topic: by_topic.get(c.topic, 0) for c in self._channels}
        self._saved_span = (finished.start_ns, finished.end_ns)
        self.custom_data['timo_recorder.write_error'] = json.dumps({
            'error': str(error), 'encoded': self.counts(), 'saved': self.saved_counts},
            sort_keys=True)
        try:
            self.write_saved_metadata()
        except OSError:
            pass

    def write_saved_metadata(self) -> dict:
        """(Re)write metadata.yaml of a bag finished after a failed write (what its file
        holds, :attr:`custom_data` as it is now); returns the document."""
        assert self.saved_counts is not None
        self.metadata = write_metadata(self.directory, self.path, [
            (c.topic, c.type_name, c.qos_profiles, c.type_hash, self.saved_counts[c.topic])
            for c in self._channels], *self._saved_span, self.custom_data)
        return self.metadata

    def _release_reserve(self) -> None:
        if self._reserve is not None:
            self._reserve.unlink(missing_ok=True)

    def write_metadata_only(self) -> dict:
        """metadata.yaml for what was written, when the MCAP file could not be finished (a
        full disk): the file then needs ``timo bag repair``; returns the document."""
        self.custom_data['timo_recorder.incomplete'] = 'the MCAP file was not finished: run ' \
            'timo bag repair'
        self.metadata = write_metadata(self.directory, self.path, [
            (c.topic, c.type_name, c.qos_profiles, c.type_hash, c.count)
            for c in self._channels], self.start_ns, self.end_ns, self.custom_data)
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
