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
cheaply from the CDR bytes by :func:`cdr_stamp_ns` (a batch at once:
:meth:`BagWriter.write_stamped`);
``publish_time`` equals ``log_time``.

The file is framed by :mod:`timo_recorder.mcap_chunks` (:class:`BagWriter`: the twin's
fixed-layout messages appended as the bytes they are, a batch a call, in the layout of the
``mcap`` package's writer); :func:`timo_recorder.repair.repair` uses the ``mcap`` package's
reader and writer.
"""
from __future__ import annotations

import errno
import os
import re
import struct
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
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
WRITER_VERSION = '0.2.0'
#: The header's library string (the framing is the mcap package's layout, see mcap_chunks).
LIBRARY = (f'timo_recorder {WRITER_VERSION} (rosbag2 jazzy layout; mcap python {MCAP_VERSION} '
           'layout)')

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

    def add_many(self, stamps: np.ndarray,
                 steps: tuple[int | None, int, int] | None = None) -> None:
        """:meth:`add` of each stamp in order, in a few numpy calls (a batch of the writer).

        :param steps: (the stamp before the first, the smallest and the largest step from one
            stamp to the next, the first one from it), as the bag's writer found them
            (:attr:`StampedBatch.steps`): a run at one period after the last stamp added then
            needs no look at the stamps.
        """
        count = len(stamps)
        if (steps is not None and count and steps[0] is not None and steps[0] == self._last
                and steps[1] == steps[2] > 0):
            self._steps[steps[1]] = self._steps.get(steps[1], 0) + count
            segment = self.segments[-1]
            segment[1] = self._last = int(stamps[-1])
            segment[2] += count
            return
        if count <= 4:
            for stamp in np.asarray(stamps).tolist():
                self.add(stamp)
            return
        stamps = np.asarray(stamps, dtype=np.int64)
        last = self._last
        step = np.empty(count, dtype=np.int64)          # stamp - the stamp before it
        np.subtract(stamps[1:], stamps[:-1], out=step[1:])
        step[0] = -1 if last is None else int(stamps[0]) - last   # None: a segment begins
        low, high = int(step.min()), int(step.max())
        if low == high > 0:                             # a run at one period: the usual case
            self._steps[low] = self._steps.get(low, 0) + count
            segment = self.segments[-1]
            segment[1] = int(stamps[-1])
            segment[2] += count
            self._last = segment[1]
            return
        up = step > 0
        if up.any():
            values, counts = np.unique(step[up], return_counts=True)
            steps = self._steps
            for value, n in zip(values.tolist(), counts.tolist(), strict=True):
                steps[value] = steps.get(value, 0) + n
        rises = np.cumsum(up).tolist()                  # rises[i]: steps up in stamps[:i + 1]
        starts = np.flatnonzero(step < 0).tolist()      # where a segment begins
        ends = starts[1:] + [count] if starts else []
        if not starts or starts[0] > 0:                 # the current segment goes on
            end = starts[0] if starts else count
            segment = self.segments[-1]
            segment[1] = int(stamps[end - 1])
            segment[2] += rises[end - 1]
        for start, end in zip(starts, ends, strict=True):
            self.segments.append([int(stamps[start]), int(stamps[end - 1]),
                                  1 + rises[end - 1] - rises[start]])
        if len(self.segments) > self.MAX_SEGMENTS:
            del self.segments[:len(self.segments) - self.MAX_SEGMENTS]
        self._last = int(stamps[-1])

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
    definition: str = ''
    count: int = 0                     # messages written (the last sequence number)
    last_stamp: int | None = None      # the stamp of the last stamped message taken
    mcap_id: int = 0                   # its MCAP channel id, once it has a message (0: none)


@dataclass
class StampedBatch:
    """What :meth:`BagWriter.write_stamped` did with a batch of one channel."""

    written: int                       # messages written
    repeats: int                       # messages whose stamp repeated the one before (dropped)
    #: the stamps written (int64 ns, in order; messages without a readable stamp left out)
    stamps: np.ndarray
    #: the stamp of the batch's last message with one (None: none had one)
    last: int | None
    #: (the stamp before the batch's first on the channel or None, the smallest and largest
    #: step from a written stamp to the next, that one included): what lets
    #: :meth:`GapCounter.add_many` take a run at one period without a look at the stamps
    steps: tuple[int | None, int, int] | None = None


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
#: Where a background bag's chunks are sealed (CRC32, zstd, message indexes): in the I/O
#: thread (True), whose C calls let go of the GIL, or in the writer's thread (False).
SEAL_IN_IO_THREAD = True


def _open(path: Path, overwrite: bool) -> int:
    flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
    return os.open(path, flags, 0o644)


def _write_all(fd: int, data) -> None:
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view):]


class DirectFile:
    """The bag's file written in the caller's thread (a bag written by a tool or a test)."""

    pending_bytes = 0
    error = None

    def __init__(self, path: Path, overwrite: bool = False) -> None:
        self._fd = _open(path, overwrite)

    def write(self, data) -> None:
        _write_all(self._fd, data)

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


class BackgroundFile:
    """The bag's file whose bytes reach the disk in a thread of its own: :meth:`write` and
    :meth:`submit` only queue, so a slow or stalled disk never blocks the caller.

    What is queued: the file's bytes, or (with a :class:`~.mcap_chunks.Sealer`) closed chunks
    and the file's end, which the I/O thread seals into bytes (CRC32, zstd, message indexes)
    before it writes them: zlib and zstandard let go of the GIL while they work, so the chunk's
    compression costs the other core, not the caller's thread.

    The queue is bounded by the caller: :attr:`pending_bytes` says how much is not on disk
    yet (the recorder stops encoding above its limit and lets its message caches fill, where
    losses are counted per topic).  A write error (a full disk) is kept in :attr:`error`;
    what was written before stays in the file.  ``write``/``submit`` run in the caller's thread
    and ``_drain`` in the I/O thread: each counts only its own bytes.

    The I/O thread wakes once :data:`IO_WAKE_BYTES` are queued (or every 0.1 s) and writes
    all that is queued at once.  Woken on every write (a chunk, ~10 kB), it traded the GIL
    with the composed loop: the in-process paper run took 143-151 µs a lock-step period with
    the recorder, 100-116 µs waking it per MiB, 68-78 µs without a recorder (2026-12-16).
    """

    def __init__(self, path: Path, overwrite: bool = False, sealer=None) -> None:
        import collections
        import threading
        self._fd = _open(path, overwrite)
        self._sealer = sealer
        self._queue: collections.deque = collections.deque()
        self._queued = 0                 # bytes queued (caller's thread)
        self._done = 0                   # of them, written or dropped after an error (I/O)
        self._written = 0                # bytes on disk (I/O thread)
        self.error: OSError | None = None
        self._wake = threading.Event()
        self._closing = False
        self._thread = threading.Thread(target=self._drain, name='timo_bag_io', daemon=True)
        self._thread.start()

    @property
    def pending_bytes(self) -> int:
        """Bytes handed over and not yet written (a chunk counts its uncompressed bytes)."""
        return self._queued - self._done

    def write(self, data) -> int:
        """Queue the file's next bytes."""
        return self.submit(bytes(data))

    def submit(self, item) -> int:
        """Queue bytes, or (with a sealer) a chunk job or the file's end."""
        from timo_recorder.mcap_chunks import ChunkJob
        size = len(item.data) if isinstance(item, ChunkJob) else (
            len(item) if isinstance(item, (bytes, bytearray)) else 0)
        self._queue.append((item, size))
        self._queued += size
        if self._queued - self._done >= IO_WAKE_BYTES:
            self._wake.set()
        return size

    def _drain(self) -> None:
        emit = self._sealer.emit_all if self._sealer is not None else b''.join
        while True:
            self._wake.wait(0.1)
            self._wake.clear()
            while self._queue:
                items = [self._queue.popleft() for _ in range(len(self._queue))]
                size = sum(s for _, s in items)
                if self.error is None:
                    try:
                        data = emit([item for item, _ in items])
                        try:
                            self._write_all(data)
                        finally:
                            self._written += len(data)
                    except OSError as error:
                        self.error = error
                self._done += size
            if self._closing and not self._queue:
                return

    def _write_all(self, data: bytes) -> None:
        """Put ``data`` on the disk (the I/O thread; ``os.write`` lets go of the GIL)."""
        _write_all(self._fd, data)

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
            bag.write_stamped(ch, [cdr_bytes, ...])   # a batch: the recorder's way
        print(bag.counts())

    The MCAP file is framed by :mod:`timo_recorder.mcap_chunks` (the layout of the ``mcap``
    package's writer, byte for byte): :meth:`write_stamped` frames a batch of one topic's
    fixed-layout messages in a few numpy calls, :meth:`write` one message with one
    ``struct`` call.  ``publish_time`` = ``log_time``; sequence numbers count per channel
    from 1.

    :param chunk_size: uncompressed bytes after which a chunk is closed (after the message
        that crosses it; the chunk then reaches the disk).
    :param chunk_interval: wall seconds after which an open chunk is closed (checked on write
        and by :meth:`tick`), so a killed recorder loses at most that much.
    :param compression: ``'zstd'`` or ``'none'``.
    :param zstd_level: default :data:`timo_recorder.mcap_chunks.ZSTD_LEVEL` (rosbag2's).
    :param custom_data: strings for ``metadata.yaml``'s ``custom_data``.
    :param background_io: the file's bytes go to the disk in a thread of its own
        (:class:`BackgroundFile`, :attr:`pending_bytes`), so a slow disk never blocks a
        write, and the chunks are sealed (compressed, checksummed, indexed) there as well
        (:data:`SEAL_IN_IO_THREAD`); else all of it happens in the caller's thread.
    """

    def __init__(self, bag: str | Path, chunk_size: int = 1 << 18, chunk_interval: float = 1.0,
                 compression: str = 'zstd', custom_data: Mapping[str, str] | None = None,
                 msg_locator: Callable[[str, str], Path] | None = None,
                 overwrite: bool = False, background_io: bool = False,
                 seal_in_io_thread: bool | None = None, zstd_level: int | None = None) -> None:
        from timo_recorder.mcap_chunks import ZSTD_LEVEL, OpenChunk, Sealer, header_bytes

        if compression not in ('zstd', 'none'):
            raise ValueError(f"compression = {compression!r} is not known: 'zstd' or 'none'")
        if chunk_size < 1:
            raise ValueError(f'chunk_size = {chunk_size} is out of range: must be >= 1 byte')
        self.directory, self.path = bag_paths(bag)
        if self.directory.exists() and not self.directory.is_dir():
            raise FileExistsError(f'{self.directory} exists and is not a bag directory')
        if self.directory.exists() and any(self.directory.iterdir()) and not overwrite:
            raise FileExistsError(f'bag directory {self.directory} exists and is not empty')
        self.directory.mkdir(parents=True, exist_ok=True)
        self._sealer = Sealer('zstd' if compression == 'zstd' else '',
                              ZSTD_LEVEL if zstd_level is None else zstd_level)
        if seal_in_io_thread is None:
            seal_in_io_thread = SEAL_IN_IO_THREAD
        self._seal_here = not (background_io and seal_in_io_thread)
        self._reserve = self.directory / RESERVE_NAME if background_io else None
        self.saved_counts: dict[str, int] | None = None
        if self._reserve is not None:
            _make_reserve(self._reserve)
        self._background = background_io
        self._file = (BackgroundFile(self.path, overwrite,
                                     None if self._seal_here else self._sealer)
                      if background_io else DirectFile(self.path, overwrite))
        self._chunk = OpenChunk(min(chunk_size, 1 << 24) + 4096)
        from timo_recorder.mcap_chunks import frame_rows, warm_up
        warm_up()                                     # numba's load now, not in a write
        self._frame_rows = frame_rows
        self._chunk_size = chunk_size
        self._chunk_interval = chunk_interval
        self._chunk_opened = time.monotonic()
        self._schemas: dict[str, Any] = {}           # type name → its mcap Schema, once used
        self._channel_records: list[Any] = []        # the mcap Channel records, in id order
        self._channels: list[_Channel] = []
        self._written: dict[int, int] = {}           # mcap channel id → messages
        self._locator = msg_locator
        self.custom_data: dict[str, str] = dict(custom_data or {})
        self.start_ns: int | None = None
        self.end_ns: int | None = None
        self.message_count = 0
        self.closed = False
        self._submit(header_bytes('ros2', LIBRARY))

    def _submit(self, item) -> None:
        if self._seal_here:
            self._file.write(self._sealer.emit(item))
        else:
            self._file.submit(item)

    # -- set-up
    def add_topic(self, topic: str, type_name: str, qos: Any, type_hash: str = '',
                  definition: str | None = None) -> int:
        """Register a topic; returns the channel's index for :meth:`write`.  Its MCAP channel
        (and its type's schema, once) go into the file with its first message, as
        rosbag2_storage_mcap and foxglove-sdk write them: a topic without a message has none
        (metadata.yaml lists it, with a count of 0).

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
        self._channels.append(_Channel(topic, type_name, profiles, qos_text, type_hash,
                                       stamp_is_first_field(definition, type_name), definition))
        return len(self._channels) - 1

    def _define(self, channel: _Channel) -> int:
        """Put the channel's record (and its schema's, the first time) into the open chunk;
        returns its MCAP id (ids count 1, 2, ... in the order of the first messages)."""
        from mcap.records import Channel, Schema

        from timo_recorder.mcap_chunks import definition_bytes

        schema = self._schemas.get(channel.type_name)
        if schema is None:
            schema = self._schemas[channel.type_name] = Schema(
                id=len(self._schemas) + 1, name=channel.type_name, encoding='ros2msg',
                data=channel.definition.encode())
            self._add_definition(definition_bytes(schema))
        record = Channel(id=len(self._channel_records) + 1, topic=channel.topic,
                         message_encoding='cdr', schema_id=schema.id,
                         metadata={'offered_qos_profiles': channel.qos_text,
                                   'topic_type_hash': channel.type_hash})
        self._channel_records.append(record)
        self._add_definition(definition_bytes(record))
        channel.mcap_id = record.id
        return record.id

    def _add_definition(self, record: bytes) -> None:
        self._chunk.add_definition(record)
        if self._chunk.size > self._chunk_size:
            self._close_chunk()           # only a chunk with messages closes (it is kept)

    def stamped(self, channel_id: int) -> bool:
        """True if the channel's messages carry a stamp at the start (log_time = the stamp)."""
        return self._channels[channel_id].stamped

    # -- the hot path
    def write(self, channel_id: int, data: bytes, log_time: int | None = None) -> int:
        """Append one serialized (CDR) message; returns its log time.

        :param log_time: ns; default: the message's stamp if the type has one first, else the
            wall clock now.
        """
        from timo_recorder.mcap_chunks import message_record

        channel = self._channels[channel_id]
        if log_time is None:
            log_time = cdr_stamp_ns(data) if channel.stamped else None
            if log_time is None:
                log_time = time.time_ns()
        mcap_id = channel.mcap_id or self._define(channel)
        channel.count += 1
        self._chunk.add_message(mcap_id, log_time,
                                message_record(mcap_id, channel.count, log_time, data))
        self._account(mcap_id, 1, log_time, log_time)
        if self._chunk.size > self._chunk_size:
            self._close_chunk()
        return log_time

    def write_batch(self, channel_id: int, messages: Sequence[bytes], log_time: int) -> None:
        """Append messages that are all logged at ``log_time`` (ns)."""
        for data in messages:
            self.write(channel_id, data, log_time)

    def write_stamped(self, channel_id: int, messages: Sequence[bytes], log_time: int = 0,
                      first_of_stamp: bool = True) -> StampedBatch:
        """Append a batch of one stamped channel's messages (in the order taken), each logged
        at its stamp; with ``first_of_stamp``, a message whose stamp is the one of the message
        taken before it on this channel (a re-send) is counted in ``repeats`` and not written.

        Messages of one size, little-endian, with stamps (the twin's fixed layouts): one
        ``b''.join`` and one compiled call per chunk the batch reaches
        (:func:`timo_recorder.mcap_chunks.frame_rows`: stamps, repeats, records, index
        entries).  Any other batch goes message by message, the same way; a message without a
        readable stamp is logged at the stamp of the one before it in the batch (or
        ``log_time``) and is no repeat.
        """
        count = len(messages)
        size = len(messages[0]) if count else 0
        if size < 12 or (count > 1 and len(set(map(len, messages))) != 1):
            return self._write_each(channel_id, messages, log_time, first_of_stamp)
        frame_rows = self._frame_rows
        channel = self._channels[channel_id]
        source = np.frombuffer(b''.join(messages), dtype=np.uint8)
        mcap_id = channel.mcap_id or self._define(channel)
        record = size + 31                   # mcap_chunks.MESSAGE_OVERHEAD
        after = previous = channel.last_stamp
        has_previous = previous is not None
        previous = previous or 0
        stamps = []
        done = written = 0
        step_low = step_high = None
        while done < count:
            chunk = self._chunk
            # records until the chunk holds more than chunk_size bytes
            rows = min(count - done, max(0, self._chunk_size - chunk.size) // record + 1)
            buffer = chunk.reserve(rows * record)
            slot = chunk.entries(mcap_id, rows)
            first_entry, at = slot[1], chunk.size
            (done, framed, chunk.size, slot[1], previous, took, low, high, least, most,
             status) = frame_rows(source, size, done, mcap_id, channel.count, previous,
                                  has_previous, first_of_stamp, buffer, at,
                                  self._chunk_size, slot[0], first_entry)
            if status:                        # nothing framed: not the twin's layout
                return self._write_each(channel_id, messages, log_time, first_of_stamp)
            if framed:
                chunk.span(framed, low, high)
                channel.count += framed
                written += framed
                self._account(mcap_id, framed, low, high)
                stamps.append(slot[0][first_entry:slot[1], 0])
                if has_previous or framed > 1:        # steps were taken
                    step_low = least if step_low is None else min(step_low, least)
                    step_high = most if step_high is None else max(step_high, most)
            has_previous = took
            if chunk.size > self._chunk_size:
                self._close_chunk()
        channel.last_stamp = previous
        stamps = (stamps[0] if len(stamps) == 1 else np.concatenate(stamps) if stamps
                  else np.empty(0, dtype=np.uint64)).view(np.int64)
        return StampedBatch(written, count - written, stamps, previous,
                            None if step_low is None else (after, step_low, step_high))

    def _write_each(self, channel_id: int, messages: Sequence[bytes], log_time: int,
                    first_of_stamp: bool) -> StampedBatch:
        channel = self._channels[channel_id]
        kept: list[int] = []
        repeats = unstamped = 0
        last = None
        for data in messages:
            stamp = cdr_stamp_ns(data)
            if stamp is None:
                self.write(channel_id, data, last if last is not None else log_time)
                unstamped += 1
                continue
            last = stamp
            if first_of_stamp and stamp == channel.last_stamp:
                repeats += 1
                continue
            channel.last_stamp = stamp
            self.write(channel_id, data, stamp)
            kept.append(stamp)
        return StampedBatch(len(kept) + unstamped, repeats, np.array(kept, dtype=np.int64),
                            last)

    def _account(self, mcap_id: int, count: int, first_ns: int, last_ns: int) -> None:
        self._written[mcap_id] = self._written.get(mcap_id, 0) + count
        self.message_count += count
        if self.start_ns is None or first_ns < self.start_ns:
            self.start_ns = first_ns
        if self.end_ns is None or last_ns > self.end_ns:
            self.end_ns = last_ns

    def _close_chunk(self) -> None:
        job = self._chunk.take()
        if job is not None:
            self._submit(job)
        self._chunk_opened = time.monotonic()

    @property
    def pending_bytes(self) -> int:
        """Bytes written and not on the disk yet (background I/O; else 0)."""
        return self._file.pending_bytes

    @property
    def io_error(self) -> OSError | None:
        """The background I/O's write error (a full disk), if any."""
        return self._file.error

    def tick(self) -> None:
        """Close the open chunk if it has been open for ``chunk_interval`` (call it often)."""
        if self._chunk_interval and time.monotonic() - self._chunk_opened > self._chunk_interval:
            self.flush()

    def flush(self) -> None:
        """Close the open chunk now (it goes to the disk; the file stays open)."""
        self._close_chunk()

    # -- the end
    def counts(self) -> dict[str, int]:
        """Messages written per topic (every registered topic, zeros included)."""
        return {c.topic: c.count for c in self._channels}

    def close(self) -> dict:
        """Finish the MCAP file (summary, indexes, statistics) and write metadata.yaml.

        :return: the metadata document (the parsed content of metadata.yaml).
        """
        from timo_recorder.mcap_chunks import FinishJob

        if self.closed:
            return self.metadata
        self.closed = True
        self._close_chunk()
        self._submit(FinishJob(
            schemas=list(self._schemas.values()), channels=self._channel_records,
            channel_counts=dict(self._written), start=self.start_ns or 0,
            end=self.end_ns or 0, metadata=[('rosbag2', {'ROS_DISTRO': ROS_DISTRO})]))
        try:
            self._file.close()                # raises the write error, if one happened
        except OSError as error:
            if self._background:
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
