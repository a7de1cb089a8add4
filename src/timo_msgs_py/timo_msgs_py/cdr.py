"""Fixed-layout CDR codecs for the loop's own messages (no ROS import; ``struct`` only).

Every control period the plant and the controller publish five messages whose layout never
changes during a run: a ``sensor_msgs/JointState`` with fixed names and fixed array lengths,
or a ``rosgraph_msgs/Clock``.  rclpy converts a Python message object field by field to C and
serializes it in rmw (about 5 µs a message here), and a subscription deserializes into a new
Python object (about 10 µs more).  For a fixed layout the CDR bytes are a constant template
with the stamp and the doubles in fixed places, so one ``struct`` call writes or reads them
(about 1 µs), and the node publishes the bytes with ``publisher.publish(data)``.

The bytes are those of rclpy's ``serialize_message`` for the same message (XCDR1, little endian,
encapsulation ``00 01 00 00``; tests/test_cdr.py compares them for random values, names and
lengths), so every ROS tool reads them as usual, with one difference: the alignment padding is
zero here, where rclpy's serializer leaves whatever its buffer held (seen: pieces of
``fastrtps_`` and pointers), so a run's bags are now the same bytes from run to run.

Layout of a JointState in CDR (offsets after the 4-byte encapsulation header; every primitive
aligned to its own size)::

    int32 sec, uint32 nanosec                      header.stamp
    uint32 len, char[len] (NUL-terminated)         header.frame_id
    uint32 count, then per name: uint32 len, chars name[]
    uint32 count, (pad to 8), float64[count]       position
    uint32 count, (pad to 8), float64[count]       velocity
    uint32 count, (pad to 8), float64[count]       effort

The padding before an empty sequence's elements is not written (Fast CDR aligns only when
there is an element to write).
"""
from __future__ import annotations

import math
import struct
from collections.abc import Sequence

#: Encapsulation header of XCDR1 little-endian data (CDR_LE), as rmw_fastrtps writes it.
ENCAPSULATION_LE = b'\x00\x01\x00\x00'

_STAMP = struct.Struct('<iI')


class LayoutMismatch(ValueError):
    """The bytes are not of this layout (other names, lengths, byte order, or truncated)."""


def _pad(offset: int, alignment: int) -> int:
    return (-offset) % alignment


class _Builder:
    """Builds a struct format from CDR pieces at payload offsets: fixed bytes ('s'), alignment
    padding ('x': written as zeros, skipped when read) and double arrays ('d')."""

    def __init__(self, offset: int) -> None:
        self.offset = offset
        self.fmt: list[str] = []
        self.fixed: list[bytes] = []          # the fixed pieces since the last double array
        self.padding: list[int] = []

    def raw(self, data: bytes) -> None:
        if data:
            self.fmt.append(f'{len(data)}s')
            self.fixed.append(data)
            self.offset += len(data)

    def align(self, alignment: int) -> None:
        pad = _pad(self.offset, alignment)
        if pad:
            self.fmt.append(f'{pad}x')
            self.padding += range(self.offset, self.offset + pad)
            self.offset += pad

    def uint32(self, value: int) -> None:
        self.align(4)
        self.raw(struct.pack('<I', value))

    def string(self, text: str) -> None:
        raw = text.encode() + b'\x00'
        self.uint32(len(raw))
        self.raw(raw)

    def doubles(self, count: int) -> tuple[bytes, ...]:
        """Append ``count`` doubles; return the fixed pieces that came before them."""
        before, self.fixed = tuple(self.fixed), []
        if count:
            self.fmt.append(f'{count}d')
            self.offset += 8 * count
        return before


def stamp_parts(stamp_ns: int) -> tuple[int, int]:
    """(sec, nanosec) of builtin_interfaces/Time for integer nanoseconds."""
    return divmod(int(stamp_ns), 1_000_000_000)


class JointStateLayout:
    """The CDR bytes of a ``sensor_msgs/JointState`` with fixed names and array lengths.

    :param names: the ``name`` entries, in order.
    :param position: number of ``position`` values (0 for none).
    :param velocity: number of ``velocity`` values.
    :param effort: number of ``effort`` values.
    :param frame_id: ``header.frame_id``.
    """

    def __init__(self, names: Sequence[str], position: int = 0, velocity: int = 0,
                 effort: int = 0, frame_id: str = '') -> None:
        self.names = tuple(names)
        self.counts = (int(position), int(velocity), int(effort))
        # The format: 4s encapsulation, iI stamp, then the pieces of _Builder; offsets count
        # payload bytes (after the encapsulation).
        build = _Builder(_STAMP.size)
        build.string(frame_id)
        build.uint32(len(self.names))
        for name in self.names:
            build.string(name)
        self._fixed: list[tuple[bytes, ...]] = []
        for count in self.counts:
            build.uint32(count)
            if count:
                build.align(8)
            self._fixed.append(build.doubles(count))
        self._struct = struct.Struct('<4siI' + ''.join(build.fmt))
        self.size = self._struct.size
        #: Byte offsets (in the message, encapsulation included) of alignment padding: rclpy's
        #: serializer leaves whatever was in its buffer there, this codec writes zeros and
        #: ignores them when reading.
        self.padding: tuple[int, ...] = tuple(4 + k for k in build.padding)
        # the tuple of unpack_from: encapsulation, sec, nanosec, then per array its fixed
        # pieces and its values
        self._slices: list[tuple[slice, slice]] = []
        index = 3
        for fixed, count in zip(self._fixed, self.counts, strict=True):
            pieces = slice(index, index + len(fixed))
            index += len(fixed)
            self._slices.append((pieces, slice(index, index + count)))
            index += count

    def encode(self, stamp_ns: int, position: Sequence[float] = (),
               velocity: Sequence[float] = (), effort: Sequence[float] = ()) -> bytes:
        """The CDR bytes of the message (lengths must be those of the layout)."""
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        f0, f1, f2 = self._fixed
        return self._struct.pack(ENCAPSULATION_LE, sec, nanosec, *f0, *position, *f1,
                                 *velocity, *f2, *effort)

    def decode(self, data: bytes) -> tuple[int, tuple[float, ...], tuple[float, ...],
                                           tuple[float, ...]]:
        """(stamp in ns, position, velocity, effort) of bytes in this layout (padding bytes
        are not read).

        :raises LayoutMismatch: the bytes are of another layout (names, lengths, byte order,
            size); the caller falls back to a full deserialization for a precise message.
        """
        if len(data) != self.size:
            raise LayoutMismatch(f'{len(data)} bytes, this layout has {self.size}')
        values = self._struct.unpack_from(data)
        (p_fixed, p), (v_fixed, v), (e_fixed, e) = self._slices
        f0, f1, f2 = self._fixed
        if (values[0] != ENCAPSULATION_LE or values[p_fixed] != f0 or values[v_fixed] != f1
                or values[e_fixed] != f2):
            raise LayoutMismatch('names, counts or byte order differ from this layout')
        if values[1] < 0:
            raise LayoutMismatch(f'negative stamp seconds {values[1]}')
        return (values[1] * 1_000_000_000 + values[2], values[p], values[v], values[e])


class ClockLayout:
    """The CDR bytes of a ``rosgraph_msgs/Clock`` (encapsulation, int32 sec, uint32 nanosec)."""

    _struct = struct.Struct('<4siI')
    size = _struct.size

    def encode(self, stamp_ns: int) -> bytes:
        sec, nanosec = divmod(stamp_ns, 1_000_000_000)
        return self._struct.pack(ENCAPSULATION_LE, sec, nanosec)

    def decode(self, data: bytes) -> int:
        if len(data) != self.size:
            raise LayoutMismatch(f'{len(data)} bytes, a Clock has {self.size}')
        encapsulation, sec, nanosec = self._struct.unpack_from(data)
        if encapsulation != ENCAPSULATION_LE or sec < 0:
            raise LayoutMismatch('byte order or stamp differ from this layout')
        return sec * 1_000_000_000 + nanosec


def all_finite(values: Sequence[float]) -> bool:
    """True if no value is NaN or infinite."""
    isfinite = math.isfinite
    return all(isfinite(v) for v in values)
