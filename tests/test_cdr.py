"""The fixed-layout CDR codecs (timo_msgs_py.cdr) against rclpy's own serializer.

Truth: rclpy's own serializer (rmw_fastrtps's typesupport): the bytes ``publisher.publish(msg)``
puts on the wire, and ``rclpy.serialization.serialize_message`` of the same message (which
returns the same bytes followed by a few bytes of whatever its buffer held).  The codecs must give
those bytes for any values, names and array lengths (rclpy leaves garbage in the alignment
padding too: ours is zeros), decode what rclpy wrote, and refuse bytes of another layout.
"""
from __future__ import annotations

import math
import struct

import pytest
from graph_support import next_domain_id
from hypothesis import given, settings
from hypothesis import strategies as st
from rclpy.serialization import deserialize_message, serialize_message
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState

from timo_msgs_py import cdr, convert

names = st.lists(st.text(alphabet=st.characters(min_codepoint=33, max_codepoint=126),
                         max_size=12), max_size=6)
doubles = st.floats(allow_nan=True, allow_infinity=True, width=64)
stamps = st.integers(min_value=0, max_value=2**31 * 1_000_000_000 - 1)


def joint_state(stamp_ns, names_, position, velocity, effort, frame_id=''):
    msg = JointState()
    convert.stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    msg.header.frame_id = frame_id
    msg.name = list(names_)
    msg.position = list(position)
    msg.velocity = list(velocity)
    msg.effort = list(effort)
    return msg


def without(data: bytes, padding: tuple[int, ...]) -> bytes:
    """``data`` with the bytes at ``padding`` removed."""
    skip = set(padding)
    return bytes(b for k, b in enumerate(data) if k not in skip)


def test_padding_is_where_rclpy_leaves_garbage() -> None:
    """The padding offsets are right: outside them rclpy's bytes are deterministic, and an
    empty JointState has padding only where sequences of doubles would align."""
    layout = cdr.JointStateLayout(['ab'], 1, 0, 0)
    # frame_id '' ends at 17, names count at 20, 'ab' ends at 31, the position count at 32
    assert layout.padding == (17, 18, 19, 31)
    assert len(set(layout.padding)) == len(layout.padding)


@settings(max_examples=300, deadline=None)
@given(stamp=stamps, names_=names,
       frame_id=st.text(st.characters(min_codepoint=1), max_size=5),  # C strings: no NUL
       data=st.data(), counts=st.tuples(*[st.integers(0, 7)] * 3))
def test_joint_state_bytes_equal_rclpy(stamp, names_, frame_id, data, counts) -> None:
    """encode() == serialize_message() for any stamp, names, frame id and array lengths."""
    arrays = [data.draw(st.lists(doubles, min_size=n, max_size=n)) for n in counts]
    layout = cdr.JointStateLayout(names_, *counts, frame_id=frame_id)
    ours = layout.encode(stamp, *arrays)
    theirs = serialize_message(joint_state(stamp, names_, *arrays, frame_id=frame_id))
    assert len(ours) == layout.size
    assert len(theirs) >= len(ours)                   # serialize_message adds a tail
    theirs = theirs[:len(ours)]
    # rclpy leaves its buffer's old bytes in the alignment padding; ours are zeros
    assert all(ours[k] == 0 for k in layout.padding)
    assert without(ours, layout.padding) == without(theirs, layout.padding)
    got_stamp, *got = layout.decode(theirs)
    assert got_stamp == stamp
    for mine, want in zip(got, arrays, strict=True):
        assert [struct.pack('<d', v) for v in mine] == [struct.pack('<d', v) for v in want]


@settings(max_examples=100, deadline=None)
@given(stamp=stamps)
def test_clock_bytes_equal_rclpy(stamp) -> None:
    msg = Clock()
    convert.stamp_from_nanoseconds(stamp, msg.clock)
    theirs = serialize_message(msg)
    assert cdr.ClockLayout().encode(stamp) == theirs             # no padding, no tail
    assert cdr.ClockLayout().decode(theirs) == stamp


def test_loop_layouts_round_trip_through_rclpy() -> None:
    """The twin's own layouts: what rclpy deserializes from our bytes is what we encoded."""
    measurement = [0.1 * k - 0.3 for k in range(10)]
    data = convert.MEASUREMENT.encode(123_456_789_000, measurement[0::2], measurement[1::2])
    msg = deserialize_message(data, JointState)
    assert convert.measurement_from_msg(msg) == (measurement, 123_456_789_000)
    command = [1.5, -2.25, 1e-300]
    msg = deserialize_message(convert.COMMAND.encode(5_000_000, (), (), command), JointState)
    assert convert.command_from_msg(msg) == (command, 5_000_000)


@pytest.mark.parametrize('change', ['names', 'count', 'short', 'long', 'big_endian'])
def test_other_layouts_are_refused(change) -> None:
    """Bytes of another layout raise LayoutMismatch (the caller then deserializes fully)."""
    layout = cdr.JointStateLayout(['a', 'b'], 2, 2)
    good = layout.encode(7, (1.0, 2.0), (3.0, 4.0))
    if change == 'names':
        bad = serialize_message(joint_state(7, ['a', 'c'], (1.0, 2.0), (3.0, 4.0), ()))
    elif change == 'count':
        bad = serialize_message(joint_state(7, ['a', 'b'], (1.0, 2.0), (3.0,), (0.0,)))
    elif change == 'short':
        bad = good[:-1]
    elif change == 'long':
        bad = good + b'\x00'
    else:
        bad = b'\x00\x00' + good[2:]
    assert len(bad) != len(good) or bad != good
    with pytest.raises(cdr.LayoutMismatch):
        layout.decode(bad)


def test_all_finite() -> None:
    assert cdr.all_finite((0.0, -1e308, 5e-324))
    for bad in (math.nan, math.inf, -math.inf):
        assert not cdr.all_finite((0.0, bad))


def test_loop_layouts_equal_what_rclpy_puts_on_the_wire() -> None:
    """The five loop messages: our bytes == the raw bytes a subscriber gets when the same
    message is published with ``publish(msg)`` (padding aside), and deserialize back."""
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSProfile

    context = Context()
    rclpy.init(context=context, domain_id=next_domain_id())
    try:
        node = rclpy.create_node('cdr_wire', context=context)
        executor = SingleThreadedExecutor(context=context)
        executor.add_node(node)
        cases = {
            'm': (JointState, convert.measurement_to_msg([0.5 - k for k in range(10)], 9),
                  convert.measurement_to_cdr([0.5 - k for k in range(10)], 9),
                  convert.MEASUREMENT),
            'c': (JointState, convert.command_to_msg([1.0, -2.0, 3.5], 11),
                  convert.command_to_cdr([1.0, -2.0, 3.5], 11), convert.COMMAND),
            's': (JointState, convert.controller_state_to_msg(range(8), range(4), 13),
                  convert.controller_state_to_cdr([float(k) for k in range(8)],
                                                  [float(k) for k in range(4)], 13),
                  convert.CONTROLLER_STATE),
            'd': (JointState, convert.disturbance_to_msg([0.1, 0.2, 0.3], 15),
                  convert.disturbance_to_cdr([0.1, 0.2, 0.3], 15), convert.DISTURBANCE),
            'k': (Clock, convert.clock_to_msg(17), convert.clock_to_cdr(17), None),
        }
        got: dict[str, bytes] = {}
        pubs = {}
        for name, (kind, *_rest) in cases.items():
            pubs[name] = node.create_publisher(kind, name, QoSProfile(depth=10))
            node.create_subscription(kind, name, lambda d, n=name: got.__setitem__(n, d),
                                     QoSProfile(depth=10), raw=True)
        deadline = time.monotonic() + 10.0
        while len(got) < len(cases) and time.monotonic() < deadline:
            for name, (_, msg, *_rest) in cases.items():
                if name not in got:
                    pubs[name].publish(msg)
            executor.spin_once(timeout_sec=0.05)
        for name, (kind, msg, ours, layout) in cases.items():
            wire = got[name]
            padding = layout.padding if layout is not None else ()
            assert len(wire) == len(ours), name
            assert without(wire, padding) == without(ours, padding), name
            assert deserialize_message(ours, kind) == msg, name
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)
