"""The realism options over the ROS graph: the one-process twin (``twin_container``) with every
option on equals the one-process loop bit for bit, and with every option off (keys given as
zero) it equals the paper's loop.

Oracle: :func:`timo_offline.closed_loop.run_scenario` of the same scenario file.  A DDS probe in
another process hears every topic the plant publishes (the plant waits for it on each,
``start_listeners``), and the recorder in the container writes the bag that
``timo_analysis.load_bag`` reads back.  Real processes over DDS; nothing mocked.
"""
from __future__ import annotations

import signal
from pathlib import Path

import numpy as np
import pytest
import yaml
from graph_support import Probe, graph_domain

from timo_analysis.analysis import load_bag
from timo_bringup.twin import start_container
from timo_msgs_py import convert, layout, topics
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import PAPER_SCENARIO, load_scenario, set_value
from timo_recorder.record_node import read_report

pytestmark = pytest.mark.ros

DURATION = 0.5
#: Every option on: bounds that bite (the paper's u_m, γ1m, γ2m), a lag on γ1, noise on four
#: channels, a bias, a quantised hub angle, a delay of 3 periods, and three events at
#: irregular instants (the recorder must not count gaps between them).
ALL_ON = {
    'tip_force_limit': 20.0, 'hub_torque_limit': 1.0, 'tip_torque_limit': 1.0,
    'hub_torque_time_constant': 0.004,
    'noise_hub_angle': 1.0e-4, 'noise_tip_deflection': 1.0e-4, 'noise_tip_slope_rate': 0.05,
    'noise_tip_rotation_rate': 0.01, 'bias_tip_rotation': 0.002,
    'quantisation_hub_angle': 1.0e-4, 'sensor_delay': 3, 'noise_seed': 42,
    # a list of events (the node takes a string or a list of strings)
    'events': ['t=0.2 tip_mass=3.0 tip_inertia=0.15', 't=0.3 disturbance_scale=2.0',
               't=0.45 tip_mass=2.5'],
}
#: The plant's topics (the probe's loop monitor reads boundary_state too).
PLANT_TOPICS = [name for name, roles in topics.PUBLISHED_BY.items() if roles == ('plant',)]


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


def _scenario_file(tmp_path: Path, values: dict) -> Path:
    document = yaml.safe_load(PAPER_SCENARIO.read_text())
    for name, value in {'duration': DURATION, **values}.items():
        set_value(document, 'timo_plant', name, value)
    path = tmp_path / 'scenario.yaml'
    path.write_text(yaml.safe_dump(document))
    return path


def _run_container(env, procs, tmp_path: Path, path: Path):
    """The container (plant, controller, recorder) on ``path``, run to its end; a probe
    hearing every plant topic from t = 0.  Returns (probe, raw bytes by topic, bag directory,
    the container's process and log)."""
    from sensor_msgs.msg import JointState
    probe = Probe()
    raw: dict[str, list[bytes]] = {name: [] for name in PLANT_TOPICS}
    from rclpy.qos import QoSProfile
    for name in PLANT_TOPICS:
        type_name, qos = topics.TOPICS[name]
        msg_type = JointState
        if name in (topics.CLOCK, topics.LINK_MARKER):
            from rosgraph_msgs.msg import Clock
            from visualization_msgs.msg import Marker
            msg_type = Clock if name == topics.CLOCK else Marker
        deep = QoSProfile(depth=100_000, reliability=qos.reliability,
                          durability=qos.durability)
        probe.node.create_subscription(msg_type, name, lambda data, n=name: raw[n].append(data),
                                       deep, raw=True)
    bag = tmp_path / 'bag'
    proc, log = start_container(
        ['plant', 'controller', 'recorder'], path, None,
        {'timo_plant': {'start_subscribers': 2, 'start_listeners': 1},
         'timo_controller': {'start_subscribers': 2},
         'timo_recorder': {'output': str(bag)}}, env, tmp_path)
    procs.append(proc)
    _to_the_end(probe, log)
    return probe, raw, bag, proc, log


def _to_the_end(probe: Probe, log: Path) -> None:
    final = round(DURATION * 1e9)
    assert probe.spin_until(lambda: final in probe.commands and final in probe.measurements,
                            120.0), log.read_text()[-3000:]
    probe.spin(0.5)                         # the last telemetry after the final measurement


def _stop(proc, log: Path) -> str:
    proc.send_signal(signal.SIGINT)
    assert proc.wait(timeout=60) == 0, log.read_text()[-3000:]
    text = log.read_text()
    assert 'Traceback' not in text and 'FATAL' not in text
    return text


def _stamped(data: list[bytes], decode) -> dict[int, list[float]]:
    out: dict[int, list[float]] = {}
    for item in data:
        values, stamp = decode(item)
        out.setdefault(stamp, values)
    return out


def test_every_option_on_over_the_graph_equals_the_in_process_loop(domain) -> None:
    """With saturation, lag, noise, bias, quantisation, delay and three events: what the
    probe hears on boundary_state, command, boundary_state_true, applied_command and events,
    and the container's bag, equal the one-process loop of the same file bit for bit; after
    a reset the run repeats to the byte (the noise starts again from its seed); a bad event
    or bound set at run time is refused with its reason."""
    from std_srvs.srv import Trigger
    env, procs, tmp_path = domain
    path = _scenario_file(tmp_path, ALL_ON)
    probe, raw, bag, proc, log_path = _run_container(env, procs, tmp_path, path)
    reference = run_scenario(load_scenario(path))
    count = reference['t'].size
    _, measurement, command = probe.arrays()
    assert measurement.shape == (count, 10)
    assert not np.array_equal(reference['measurement'], reference['measurement_true'])
    assert np.array_equal(measurement, reference['measurement'])
    assert np.array_equal(command, np.column_stack(
        [reference['u'], reference['gamma1'], reference['gamma2']]))
    truth = _stamped(raw[topics.BOUNDARY_STATE_TRUE], convert.measurement_from_cdr)
    assert np.array_equal(np.array([truth[s] for s in sorted(truth)]),
                          reference['measurement_true'])
    applied = _stamped(raw[topics.APPLIED_COMMAND], convert.command_from_cdr)
    expected = np.column_stack([reference['u_applied'], reference['gamma1_applied'],
                                reference['gamma2_applied']])
    # one applied input per integrated period: the last measurement's command is not applied
    assert sorted(applied) == [round(t * 1e9) for t in reference['t'][:-1]]
    assert np.array_equal(np.array([applied[s] for s in sorted(applied)]), expected[:-1])
    assert not np.array_equal(expected, command)
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState
    events = [deserialize_message(data, JointState) for data in raw[topics.EVENTS]]
    assert [convert.nanoseconds_from_stamp(m.header.stamp) for m in events] == [
        200_000_000, 300_000_000, 450_000_000]
    assert list(events[0].name) == convert.EVENT_NAMES
    assert np.array_equal(np.array([list(m.position) for m in events]), np.hstack(
        [reference['event_values'], reference['event_values_before']]))
    diagnostics = probe.last_diagnostics(topics.PLANT_NODE)
    assert diagnostics is not None and int(diagnostics[2]['saturated_periods']) > 0
    assert int(diagnostics[2]['events_applied']) == 3
    # reset: the same run again, byte for byte
    first = {name: list(data) for name, data in raw.items()}
    for data in raw.values():
        data.clear()
    probe.measurements.clear()
    probe.commands.clear()
    assert probe.call(Trigger, '/' + topics.RESET_SERVICE, Trigger.Request()).success
    _to_the_end(probe, log_path)
    for name in (topics.BOUNDARY_STATE, topics.BOUNDARY_STATE_TRUE, topics.APPLIED_COMMAND,
                 topics.EVENTS, topics.DISTURBANCE, topics.ENERGY):
        assert raw[name] == first[name], name
    refused = probe.set_parameter(topics.PLANT_NODE, 'events', 't=0.3333 tip_mass=3.0')
    assert not refused.successful and 'whole number' in refused.reason
    refused = probe.set_parameter(topics.PLANT_NODE, 'hub_torque_limit', -1.0)
    assert not refused.successful and 'hub_torque_limit' in refused.reason
    assert probe.set_parameter(topics.PLANT_NODE, 'noise_seed', 43).successful
    log = _stop(proc, log_path)
    assert 'event at t = 0.2 s: tip_mass 2.0 -> 3.0, tip_inertia 0.1 -> 0.15' in log
    # the container's bag (hand-off for the control-rate topics, DDS for the events): nothing
    # lost, and no stamp gaps counted between the irregular events
    report = read_report(bag)
    assert report['drops'] == 0 and set(report['stamp_gaps'].values()) == {0}, report
    arrays = load_bag(bag).arrays()
    for name in ('measurement', 'measurement_true', 'u', 'gamma1', 'gamma2', 'K_hat', 'J_hat',
                 'D_hat', 'disturbance', 'w_profile', 'event_t', 'event_values',
                 'event_values_before'):
        assert np.array_equal(arrays[name], reference[name]), name
    for name in ('u_applied', 'gamma1_applied', 'gamma2_applied'):
        assert np.array_equal(arrays[name][:-1], reference[name][:-1]), name
        assert np.isnan(arrays[name][-1])


def test_options_given_as_zero_over_the_graph_equal_the_paper_loop(domain) -> None:
    """Every realism key present with its 'off' value: the graph publishes no realism topic
    and equals the paper's in-process loop (no option given) bit for bit."""
    env, procs, tmp_path = domain
    off = {name: (0 if name in ('sensor_delay', 'noise_seed') else '' if name == 'events'
                  else 0.0) for name in ALL_ON}
    off['noise_seed'] = 7                          # a seed alone draws nothing
    path = _scenario_file(tmp_path, off)
    probe, raw, _, proc, log = _run_container(env, procs, tmp_path, path)
    _stop(proc, log)
    reference = run_scenario(load_scenario(overrides=(f'timo_plant.duration={DURATION}',)))
    _, measurement, command = probe.arrays()
    assert np.array_equal(measurement, reference['measurement'])
    assert np.array_equal(command[:, layout.TIP_FORCE], reference['u'])
    for name in (topics.BOUNDARY_STATE_TRUE, topics.APPLIED_COMMAND, topics.EVENTS):
        assert raw[name] == [], name
    assert len(raw[topics.DISTURBANCE]) == reference['t'].size
