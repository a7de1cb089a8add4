"""The shadow twin over the ROS graph: a plant node in ``mode: shadow`` in one namespace,
remapped onto an arm (the one-process twin with sensor noise, bias, quantisation, actuator lag
and a payload event) in another.

Oracles: ``timo shadow`` (:func:`timo_analysis.shadow.shadow_bag`) on the bag the arm's
recorder wrote, which runs the same compiled rows on the same numbers offline: the node's
``residual`` and prediction must equal it bit for bit, and its alarms must be the payload's.
Real processes over DDS; nothing mocked.
"""
from __future__ import annotations

import json
import signal
from pathlib import Path

import numpy as np
import pytest
import yaml
from diagnostic_msgs.msg import DiagnosticStatus
from graph_support import Probe, graph_domain, wait_for_text
from rclpy.qos import QoSProfile
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from timo_analysis.shadow import shadow_bag
from timo_bringup.twin import executable, popen, start_container
from timo_msgs_py import convert, layout, topics
from timo_offline.scenario import CONFIG_DIR, load_scenario

pytestmark = pytest.mark.ros

ARM, SHADOW = '/arm', '/shadow'
DURATION, EVENT_T = 1.5, 1.0
TC_NS = 500_000


@pytest.fixture()
def domain(tmp_path: Path):
    yield from graph_domain(tmp_path, stop_timeout=10.0)


def _files(tmp_path: Path) -> tuple[Path, Path]:
    """The arm's scenario (config/shadow_arm.yaml, 1.5 s, tip_mass 2 → 3 kg at 1 s) and the
    shadow's model: the same parameters without the event, testing from 0.5 s."""
    arm = load_scenario(CONFIG_DIR / 'shadow_arm.yaml', (
        f'timo_plant.duration={DURATION}', f'timo_plant.events=t={EVENT_T} tip_mass=3.0'))
    document = arm.to_yaml_dict()
    arm_file = tmp_path / 'arm.yaml'
    arm_file.write_text(yaml.safe_dump(document))
    plant = document['/**/timo_plant']['ros__parameters']
    del plant['events']
    plant['shadow_settle_time'] = 0.5
    model_file = tmp_path / 'model.yaml'
    model_file.write_text(yaml.safe_dump(document))
    return arm_file, model_file


def test_a_shadow_plant_follows_an_arm_and_flags_its_payload(domain) -> None:
    """The shadow (started first: STALE while no measurement came) follows the arm from its
    t = 0 to its last applied input; its residual, normalised innovation, NIS, CUSUM and its
    prediction on /shadow/boundary_state equal ``timo shadow`` on the arm's bag bit for bit;
    no channel leaves OK before the payload, the first alarm comes within 0.5 s after it,
    and the shadow's diagnostics end at ERROR with that first alarm's time."""
    env, procs, tmp_path = domain
    arm_file, model_file = _files(tmp_path)
    log = tmp_path / 'shadow.log'
    cmd = executable('plant') + [
        '--ros-args', '--params-file', str(model_file), '-r', f'__ns:={SHADOW}',
        '-p', 'mode:=shadow',
        '-r', f'{topics.SHADOW_MEASUREMENT}:={ARM}/{topics.BOUNDARY_STATE}',
        '-r', f'{topics.SHADOW_APPLIED_COMMAND}:={ARM}/{topics.APPLIED_COMMAND}',
        '-r', f'{topics.SHADOW_COMMAND}:={ARM}/{topics.COMMAND}']
    shadow = popen(cmd, open(log, 'w'), env)
    procs.append(shadow)
    assert wait_for_text(log, 'shadow plant: N = 20', 60.0, shadow), log.read_text()
    probe = Probe(SHADOW)                      # hears /shadow/boundary_state (the prediction)
    residual: dict[int, list[float]] = {}

    def on_residual(data: bytes) -> None:
        values, stamp = convert.residual_from_cdr(data)
        residual.setdefault(stamp, values)
    probe.node.create_subscription(JointState, topics.RESIDUAL, on_residual,
                                   QoSProfile(depth=100_000), raw=True)
    assert probe.spin_until(lambda: probe.last_diagnostics(topics.PLANT_NODE), 10.0)
    level, message, _ = probe.last_diagnostics(topics.PLANT_NODE)
    assert level == DiagnosticStatus.STALE and 'waiting for the arm' in message, message
    bag = tmp_path / 'arm_bag'
    arm, arm_log = start_container(
        ['plant', 'controller', 'recorder'], arm_file, ARM,
        {'timo_plant': {'start_subscribers': 2},          # its controller and the shadow
         'timo_controller': {'start_subscribers': 2},
         'timo_recorder': {'output': str(bag)}}, env, tmp_path / 'arm')
    procs.append(arm)
    last = round(DURATION * 1e9) - TC_NS                  # the final row has no applied input
    assert probe.spin_until(lambda: last in residual, 120.0), (
        log.read_text()[-2000:] + arm_log.read_text()[-2000:])
    rows = last // TC_NS + 1
    assert probe.spin_until(lambda: probe.last_diagnostics(topics.PLANT_NODE)[2].get(
        'rows_run') == str(rows), 5.0)                   # the 1 Hz status after the last row
    arm.send_signal(signal.SIGINT)
    assert arm.wait(timeout=60) == 0, arm_log.read_text()[-3000:]
    report = shadow_bag(bag, model_file, tmp_path / 'offline', plots=False)
    offline = report.run
    stamps = sorted(residual)
    assert stamps == list(range(0, last + 1, TC_NS))
    node = np.array([residual[s] for s in stamps])
    size = layout.MEASUREMENT_SIZE
    out = offline.outputs
    assert np.array_equal(node[:, :size], out.residual[:rows])
    assert np.array_equal(node[:, size:2 * size], out.normalised[:rows])
    assert np.array_equal(node[:, 2 * size], out.nis[:rows])
    assert np.array_equal(node[:, 2 * size + 1:], out.cusum[:rows])
    predicted = probe.measurements                        # /shadow/boundary_state by stamp
    assert sorted(predicted) == stamps
    assert np.array_equal(np.array([predicted[s] for s in stamps]), out.predicted[:rows])
    warn = offline.model.settings.warn_threshold
    before = np.array(stamps) < EVENT_T * 1e9
    assert np.all(node[before, 2 * size + 1:] < warn)
    first = offline.first_alarm_t
    assert first is not None and EVENT_T < first <= EVENT_T + 0.5, offline.alarms[:3]
    level, message, values = probe.last_diagnostics(topics.PLANT_NODE)
    assert level == DiagnosticStatus.ERROR and 'out of their band' in message, message
    assert float(values['first_alarm_t']) == pytest.approx(first, abs=1e-6)
    assert int(values['rows_run']) == rows and values['input_source'] == 'applied_command'
    assert values['restarts'] == '0'
    # a refused change names the parameter and keeps the running value; reset: the model
    # rebuilt with the accepted ones, waiting for the arm's next measurement (STALE again)
    refused = probe.set_parameter(topics.PLANT_NODE, 'shadow_warn_threshold', 500.0)
    assert not refused.successful and 'shadow_error_threshold' in refused.reason
    assert probe.set_parameter(topics.PLANT_NODE, 'shadow_settle_time', 1.0).successful
    assert probe.call(Trigger, f'{SHADOW}/{topics.RESET_SERVICE}', Trigger.Request()).success
    entries = probe.diagnostics[topics.PLANT_NODE]
    seen = len(entries)
    assert probe.spin_until(lambda: len(entries) > seen, 5.0)
    level, message, values = entries[-1]
    assert level == DiagnosticStatus.STALE and values['rows_run'] == '0', message
    shadow.send_signal(signal.SIGINT)
    assert shadow.wait(timeout=30) == 0
    text = log.read_text()
    assert 'Traceback' not in text and 'FATAL' not in text
    assert f'shadow: {offline.alarms[0].channel} {offline.alarms[0].level} at t = ' in text
    assert "shadow mode: the model's actuator limits and lags are not used" in text


def test_a_shadow_plant_refuses_a_model_without_sensor_noise(domain) -> None:
    """mode shadow on the paper's scenario (no sensor noise, no calibration.json): the node
    exits with status 2 and one line naming the parameter, before it follows anything; with
    ``shadow_calibration:=DIR`` (a calibration directory: its noise read, so that check
    passes) whose fitted tip mass the node's parameters do not have, status 2 naming it."""
    env, procs, tmp_path = domain
    calibration = tmp_path / 'calibration'
    calibration.mkdir()
    (calibration / 'calibration.json').write_text(json.dumps({
        'parameters': {'timo_plant.tip_mass': {'estimate': 1.9}},
        'noise_sigma': {name: 1e-3 for name in layout.MEASUREMENT_FIELDS}}))
    for extra, text in (
            ([], 'invalid parameters: noise_hub_angle = 0.0: the shadow twin needs a noise '
                 'level'),
            (['-p', f'shadow_calibration:={calibration}'],
             "the model is not this calibration's: tip_mass = 2.0 (calibration: 1.9)")):
        log = tmp_path / 'shadow.log'
        proc = popen(executable('plant') + ['--ros-args', '--params-file',
                                            str(CONFIG_DIR / 'paper_scenario.yaml'),
                                            '-p', 'mode:=shadow', *extra], open(log, 'w'), env)
        procs.append(proc)
        assert proc.wait(timeout=60) == 2
        logged = log.read_text()
        assert text in logged, logged
        assert 'Traceback' not in logged
