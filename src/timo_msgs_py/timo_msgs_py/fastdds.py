"""Fast DDS transport sizing of every twin process: how long a reader may stall without losses.

Fast DDS's shared-memory transport, with its built-in defaults, lets a stalled reader lose
samples after a fraction of a second at the twin's rates, on two limits (found with a
throw-away script: a best-effort clock at 2 kHz, its reader stopped with SIGSTOP for 0.6 s,
kept ~510 of 1,200 with either limit at its default and all 1,200 with both raised;
tests/test_recorder.py shows the same on the twin, with a negative control):

* the writer's segment (512 KiB) holds the buffers its readers have not taken yet: about
  500 of the twin's messages, i.e. 0.07 s of the plant's output (three messages per control
  period at ~2,300 periods/s);
* the reader's port queue (512 descriptors) holds what every writer sent it: about 0.05 s of
  the recorder's input (five messages per period).

* and, on a loaded machine, a third, in wall time: Fast DDS's shared-memory watchdog wakes
  once a second and declares a port dead when one of its listeners has not moved for
  ``healthy_check_timeout_ms`` (default 1000); the port's queued messages are then released
  and pushes to it fail until the reader regenerates it (``SharedMemGlobal.hpp``,
  ``Watchdog::run``).  Seen here: a recorder stopped while the loop ran 500 periods lost every
  clock of them, because on a busy machine (load 6) those 500 periods took 3.7 s; stopped for
  0.3 s it lost none.  A slow loop makes a long stall out of a few periods, so the twin raises
  it to :data:`SHM_HEALTHY_CHECK_TIMEOUT_MS`: the queue, not the watchdog, bounds what a
  stalled reader can miss.  (The price: a killed reader's queue holds its buffers of the
  writer's segment that much longer; its 16384 descriptors of the twin's few-hundred-byte
  messages are about 5 MB of the 8 MiB segment.)

A reliable topic gets what overflowed repaired later from the writer's history, a best-effort
one (``/clock``) loses it for good: the SCHED_IDLE recorder lost 406 clock messages in one of
six lock-step runs of bench/recorder.py with these defaults.  :func:`configure` gives every
twin process a segment of :data:`SHM_SEGMENT_BYTES` and a port queue of
:data:`SHM_PORT_QUEUE_CAPACITY` (about 1.5 s of either at full lock-step rate) and keeps the
rest of Fast DDS's defaults: shared memory and UDPv4 on every interface.  The price: each twin
process holds 9 MB of ``/dev/shm`` (tmpfs, i.e. RAM; Fast DDS writes the whole segment)
instead of 0.6 MB while it runs.

Files a killed process leaves behind.  Segments and ports are files in ``/dev/shm``
(``fastrtps_<16 hex>``, ``fastrtps_port<N>``), each with a lock file (``_el``/``_sl``) that
its owner holds locked while it lives.  A process that exits normally removes them; a killed
one leaves them: a segment of ours then keeps its 9 MB of RAM (tmpfs) until reboot, and a
stale port keeps the capacity it was made with when a later process opens port N again (seen
here: a recorder on a stale 512-deep port lost 590 clocks in the 0.4 s stop of the test).
:func:`zombie_files` finds them the way Fast DDS's own ``fastdds shm clean`` does (a lock file
nobody holds), :func:`remove_zombies` deletes them (``timo shm clean``; ``timo demo`` and the
test suite run it), and :func:`configure` mentions them in the node's start-up log.  Lock
files younger than :data:`ZOMBIE_MIN_AGE_S` are left alone: a process starting at the same
moment may have made its lock file and not locked it yet.

The profile is a default participant profile in an XML file handed to Fast DDS through
``FASTRTPS_DEFAULT_PROFILES_FILE`` (the name Fast DDS 2.x, ROS 2 Jazzy's, reads), before
``rclpy.init``.  A user's own Fast DDS configuration wins: nothing is changed when
``FASTRTPS_DEFAULT_PROFILES_FILE``, ``FASTDDS_DEFAULT_PROFILES_FILE`` or
``FASTDDS_BUILTIN_TRANSPORTS`` is set, when a ``DEFAULT_FASTRTPS_PROFILES.xml`` is in the working
directory, or when ``RMW_IMPLEMENTATION`` names another middleware.
"""
from __future__ import annotations

import fcntl
import hashlib
import os
import re
import tempfile
import time
from collections.abc import MutableMapping
from pathlib import Path

#: Bytes of each twin participant's shared-memory segment (Fast DDS default: 512 KiB).
SHM_SEGMENT_BYTES = 8 * 1024 * 1024
#: Descriptors in each twin participant's shared-memory port queue (Fast DDS default: 512).
SHM_PORT_QUEUE_CAPACITY = 16384
#: Time (ms) a port's listener may stand still before Fast DDS declares the port dead
#: (default 1000; see the module docstring).
SHM_HEALTHY_CHECK_TIMEOUT_MS = 10_000
#: Environment variables that mean the user configured Fast DDS: then it is left alone.
USER_SETTINGS = ('FASTRTPS_DEFAULT_PROFILES_FILE', 'FASTDDS_DEFAULT_PROFILES_FILE',
                 'FASTDDS_BUILTIN_TRANSPORTS')
#: The file Fast DDS loads from the working directory when no profiles file is named.
WORKING_DIRECTORY_PROFILES = 'DEFAULT_FASTRTPS_PROFILES.xml'
FASTRTPS_RMW = 'rmw_fastrtps_cpp'
#: Where Fast DDS keeps its shared-memory files on Linux.
SHM_DIRECTORY = Path('/dev/shm')
#: A lock file younger than this (s) may belong to a process still starting: never a zombie.
ZOMBIE_MIN_AGE_S = 10.0
_SEGMENT_LOCK = re.compile(r'^fastrtps_[0-9a-z]{16}_(el|sl)$')
_PORT_LOCK = re.compile(r'^fastrtps_port\d{1,5}_(el|sl)$')
_PORT = re.compile(r'^fastrtps_port\d{1,5}$')


def profiles_xml(segment_bytes: int = SHM_SEGMENT_BYTES,
                 port_queue_capacity: int = SHM_PORT_QUEUE_CAPACITY,
                 healthy_check_timeout_ms: int = SHM_HEALTHY_CHECK_TIMEOUT_MS) -> str:
    """The Fast DDS XML: a default participant profile with a shared-memory transport of
    ``segment_bytes``, ``port_queue_capacity`` and ``healthy_check_timeout_ms``, and a default
    UDPv4 transport."""
    if segment_bytes < 65536:
        raise ValueError(f'segment_bytes = {segment_bytes} must be at least 65536')
    if port_queue_capacity < 1:
        raise ValueError(f'port_queue_capacity = {port_queue_capacity} must be at least 1')
    if healthy_check_timeout_ms < 1:
        raise ValueError(f'healthy_check_timeout_ms = {healthy_check_timeout_ms} must be at '
                         'least 1')
    return f'''<?xml version="1.0" encoding="UTF-8"?>
<!-- Written by timo_msgs_py.fastdds: the twin's shared-memory sizing (see its docstring). -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>timo_shm</transport_id>
      <type>SHM</type>
      <segment_size>{segment_bytes}</segment_size>
      <port_queue_capacity>{port_queue_capacity}</port_queue_capacity>
      <healthy_check_timeout_ms>{healthy_check_timeout_ms}</healthy_check_timeout_ms>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>timo_udpv4</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="timo_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>timo_shm</transport_id>
        <transport_id>timo_udpv4</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
'''


def user_configuration(environ: MutableMapping[str, str] | None = None,
                       cwd: Path | None = None) -> str | None:
    """Why the twin's profile would not be applied (the user's own setting), or None.  A
    profiles file named by a parent twin process (``timo twin`` starting its nodes) is the
    twin's own, not the user's."""
    environ = os.environ if environ is None else environ
    if environ.get('FASTRTPS_DEFAULT_PROFILES_FILE') == str(profiles_path()):
        return None
    rmw = environ.get('RMW_IMPLEMENTATION', '')
    if rmw and rmw != FASTRTPS_RMW:
        return f'RMW_IMPLEMENTATION={rmw}'
    for name in USER_SETTINGS:
        if name in environ:
            return f'{name} is set'
    if ((cwd or Path.cwd()) / WORKING_DIRECTORY_PROFILES).exists():
        return f'{WORKING_DIRECTORY_PROFILES} in the working directory'
    return None


def profiles_path(directory: Path | None = None) -> Path:
    """Where :func:`profiles_file` keeps the XML: a name made from its content."""
    digest = hashlib.sha256(profiles_xml().encode()).hexdigest()[:12]
    return Path(directory or tempfile.gettempdir()) / f'timo_fastdds_{digest}.xml'


def profiles_file(directory: Path | None = None) -> Path:
    """The XML of :func:`profiles_xml` in the file of :func:`profiles_path` (written once,
    atomically, so that processes starting together never read half a file)."""
    text = profiles_xml()
    path = profiles_path(directory)
    if not path.exists() or path.read_text() != text:
        partial = path.with_suffix(f'.{os.getpid()}.partial')
        partial.write_text(text)
        partial.replace(path)
    return path


def _held(lock_file: Path) -> bool:
    """Whether a live process holds ``lock_file`` locked (an exclusive try-lock fails)."""
    try:
        with open(lock_file, 'ab') as stream:
            fcntl.flock(stream, fcntl.LOCK_EX | fcntl.LOCK_NB)
            fcntl.flock(stream, fcntl.LOCK_UN)
    except OSError:
        return True
    return False


def file_bytes(path: Path) -> int:
    """Bytes of RAM (tmpfs blocks) ``path`` holds; 0 once it is gone."""
    try:
        return path.stat().st_blocks * 512
    except FileNotFoundError:
        return 0


def _age_s(path: Path, now: float) -> float:
    """Seconds since ``path`` was last modified (-1 once it is gone: never a zombie)."""
    try:
        return now - path.stat().st_mtime
    except FileNotFoundError:
        return -1.0


def zombie_files(directory: Path = SHM_DIRECTORY,
                 min_age_s: float = ZOMBIE_MIN_AGE_S) -> list[Path]:
    """Fast DDS shared-memory files in ``directory`` whose owner is gone: for each lock file
    older than ``min_age_s`` that nobody holds, the lock file, its segment or port file and
    (ports) the port's ``sem.<port>_mutex``; and a port file older than ``min_age_s`` with no
    lock file at all (no listener: a live one keeps its lock file; ``fastdds shm clean``
    leaves these, and they are what a later process reuses at the old capacity).  Only files
    that exist are listed."""
    try:
        names = sorted(os.listdir(directory))
    except FileNotFoundError:
        return []
    now = time.time()
    present = set(names)
    zombies: list[Path] = []
    for name in names:
        is_port, is_lock = _PORT.match(name), _PORT_LOCK.match(name) or _SEGMENT_LOCK.match(name)
        path = Path(directory) / name
        # young files first, before any lock probe: a process starting now may lock them
        if not (is_port or is_lock) or _age_s(path, now) < min_age_s:
            continue
        if is_port:
            if {f'{name}_el', f'{name}_sl'} & present:
                continue                             # its lock file decides
            port, owned = name, [path]
        else:
            if _held(path):
                continue
            port = name[:-3] if _PORT_LOCK.match(name) else None
            owned = [path, path.with_name(name[:-3])]
        if port is not None:
            owned.append(path.with_name(f'sem.{port}_mutex'))
        zombies += [owned_path for owned_path in owned if owned_path.exists()]
    return zombies


def remove_zombies(directory: Path = SHM_DIRECTORY,
                   min_age_s: float = ZOMBIE_MIN_AGE_S) -> tuple[int, int]:
    """Delete :func:`zombie_files`; returns (files removed, bytes they held)."""
    removed = held = 0
    for path in zombie_files(directory, min_age_s):
        size = file_bytes(path)
        try:
            path.unlink()
        except FileNotFoundError:
            continue
        removed += 1
        held += size
    return removed, held


def _zombie_note() -> str:
    zombies = zombie_files()
    if not zombies:
        return ''
    size = sum(file_bytes(path) for path in zombies)
    import shutil
    command = 'timo shm clean' if shutil.which('timo') else 'ros2 run timo_cli timo shm clean'
    return (f'; {len(zombies)} Fast DDS shared-memory files of killed processes in '
            f'{SHM_DIRECTORY} ({size / 1e6:.0f} MB): {command} removes them')


def configure(environ: MutableMapping[str, str] | None = None) -> str:
    """Point Fast DDS at the twin's profile unless the user configured it; call before
    ``rclpy.init``.  Returns what was done, for the node's log."""
    environ = os.environ if environ is None else environ
    reason = user_configuration(environ)
    if reason is not None:
        return f'Fast DDS profile left to the user ({reason})' + _zombie_note()
    environ['FASTRTPS_DEFAULT_PROFILES_FILE'] = str(profiles_file())
    return (f'Fast DDS shared memory: segment {SHM_SEGMENT_BYTES // 1024 // 1024} MiB, '
            f'port queue {SHM_PORT_QUEUE_CAPACITY}, health check '
            f'{SHM_HEALTHY_CHECK_TIMEOUT_MS / 1000:g} s' + _zombie_note())
