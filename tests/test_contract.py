"""The contract (timo_msgs_py): names, QoS and converters that every process relies on."""
from __future__ import annotations

import ast
import math
from pathlib import Path

import pytest
from rclpy.qos import ReliabilityPolicy
from sensor_msgs.msg import JointState

from timo_msgs_py import convert, layout, topics

SRC = Path(__file__).resolve().parents[1] / 'src'


def test_every_topic_is_relative_and_typed() -> None:
    """Relative names let a namespace move a whole twin; every topic has a type and QoS."""
    for name, (type_name, qos) in topics.TOPICS.items():
        assert not name.startswith('/') and '/msg/' in type_name and qos.depth >= 1
    clock_type, clock_qos = topics.TOPICS[topics.CLOCK]
    assert clock_type == 'rosgraph_msgs/msg/Clock'
    assert clock_qos.reliability == ReliabilityPolicy.BEST_EFFORT and clock_qos.depth == 1
    assert topics.CONTROL_QOS.reliability == ReliabilityPolicy.RELIABLE


def test_measurement_round_trip_is_exact_and_labelled() -> None:
    values = [math.pi, -1e-300, 2.5, 1e300, -0.0, 3.0, 1 / 3, 7.0, 8.0, 9.0]
    msg = convert.measurement_to_msg(values, 1_234_567_890_123)
    assert list(msg.name) == list(layout.BOUNDARY_QUANTITIES)
    assert msg.position[0] == math.pi and msg.velocity[0] == -1e-300   # θ and θ̇
    back, stamp = convert.measurement_from_msg(msg)
    assert back == values and stamp == 1_234_567_890_123
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1234, 567_890_123)


@pytest.mark.parametrize('mutate', [
    lambda m: m.position.__setitem__(2, math.nan),
    lambda m: m.velocity.__setitem__(0, math.inf),
    lambda m: setattr(m, 'velocity', [0.0] * 4),
    lambda m: setattr(m, 'name', ['a', 'b', 'c', 'd', 'e']),
], ids=['nan', 'inf', 'short', 'names'])
def test_malformed_measurements_are_refused(mutate) -> None:
    msg = convert.measurement_to_msg([0.0] * 10, 0)
    msg.position = list(msg.position)
    msg.velocity = list(msg.velocity)
    mutate(msg)
    with pytest.raises(convert.MalformedMessage):
        convert.measurement_from_msg(msg)


def test_command_round_trip_and_refusals() -> None:
    msg = convert.command_to_msg([1.5, -2.5, 0.25], 500_000)
    assert list(msg.name) == list(layout.COMMAND_FIELDS) and list(msg.effort) == [1.5, -2.5,
                                                                                   0.25]
    assert convert.command_from_msg(msg) == ([1.5, -2.5, 0.25], 500_000)
    for bad in (JointState(name=convert.COMMAND_NAMES, effort=[1.0, math.nan, 0.0]),
                JointState(name=convert.COMMAND_NAMES, effort=[1.0, 0.0]),
                JointState(name=['u', 'g1', 'g2'], effort=[0.0, 0.0, 0.0])):
        with pytest.raises(convert.MalformedMessage):
            convert.command_from_msg(bad)


def test_sim_time_stamps_are_exact_integers() -> None:
    """Stamp of step k is k Δt in whole nanoseconds, with no drift over a long run."""
    assert convert.sim_time_nanoseconds(38000, 0.5e-3) == 19_000_000_000
    assert convert.sim_time_nanoseconds(12_345_678, 0.5e-3) == 6_172_839_000_000


def test_link_marker_follows_the_hub_angle() -> None:
    """A straight link at θ = π/2 points along y; a deflection moves the tip along −x."""
    marker = convert.link_marker([0.0, 0.5, 1.0], [0.0, 0.0, 0.1], math.pi / 2, 0)
    tip = marker.points[-1]
    assert tip.x == pytest.approx(-0.1) and tip.y == pytest.approx(1.0)


def test_no_node_repeats_a_topic_string() -> None:
    """Nodes, bringup and tools take topic and service names from timo_msgs_py.topics: no
    publisher, subscription, service or client is created with a string literal."""
    creators = {'create_publisher', 'create_subscription', 'create_service', 'create_client'}
    checked = 0
    for path in SRC.rglob('*.py'):
        for node in ast.walk(ast.parse(path.read_text())):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr in creators and len(node.args) >= 2):
                checked += 1
                assert not isinstance(node.args[1], ast.Constant), (
                    f'{path}:{node.lineno}: topic or service name written as a literal')
    assert checked >= 10
