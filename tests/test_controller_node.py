"""The controller node over real DDS: answers equal the core bit for bit, refusals, idempotence.

Every test starts ``python -m timo_controller_node.controller_node`` as a subprocess on a
ROS domain of its own and talks to it from an rclpy node in this process (own Context, same
domain). The oracle is :func:`timo_controller_node.core.laws.update` run here on the same
inputs: float64 travels through CDR unchanged, so every comparison is ``==``.
"""
from __future__ import annotations

import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

# Before rclpy is imported: the ament index of our pip-installed ROS is the venv prefix.
os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import pytest  # noqa: E402
import rclpy  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus  # noqa: E402
from graph_support import call_until_answered, next_domain_id  # noqa: E402
from rcl_interfaces.msg import Parameter as ParameterMsg  # noqa: E402
from rcl_interfaces.msg import ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402
from rclpy.context import Context  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402

from timo_controller_node.core.gains import ControllerGains  # noqa: E402
from timo_controller_node.core.laws import initial_state, update  # noqa: E402
from timo_msgs_py import convert, layout, topics  # noqa: E402

pytestmark = pytest.mark.ros

REPO = Path(__file__).resolve().parents[1]
SCENARIO = REPO / 'src' / 'timo_bringup' / 'config' / 'paper_scenario.yaml'
TC_NS = 500_000  # the scenario's control period, 0.5 ms, in ns


def synthetic_measurement(k: int) -> list[float]:
    """A plant-free, deterministic measurement k: smooth signals of every quantity, the hub
    angle near θd + 0.1 so that e, ζ1-ζ3 and every estimate's rate are non-zero."""
    t = k * 1e-3
    m = [0.2 * math.sin(3.0 * t + 0.7 * i) + 0.01 * (i + 1)
         for i in range(layout.MEASUREMENT_SIZE)]
    m[layout.HUB_ANGLE] = math.pi / 3.0 + 0.1 * math.cos(2.0 * t)
    return m


def core_answers(measurements, gains, state=None):
    """(commands, pre-update states, errors, final state) of the core over a sequence."""
    state = initial_state(gains) if state is None else state
    commands, states, errors = [], [], []
    for m in measurements:
        command, new_state, diag = update(state, m, gains, gains.control_period)
        commands.append(list(command))
        states.append(list(state))
        errors.append(list(diag))
        state = new_state
    return commands, states, errors, state


class Twin:
    """The controller subprocess and a test node that plays the plant."""

    def __init__(self, tmp_path: Path, domain_id: int, extra_params: list[Path] = ()) -> None:
        env = dict(os.environ, ROS_DOMAIN_ID=str(domain_id), AMENT_PREFIX_PATH=sys.prefix,
                   ROS_AUTOMATIC_DISCOVERY_RANGE='LOCALHOST')
        cmd = [sys.executable, '-m', 'timo_controller_node.controller_node', '--ros-args',
               '--params-file', str(SCENARIO)]
        for p in extra_params:
            cmd += ['--params-file', str(p)]
        self.log = tmp_path / 'controller.log'
        self._log_file = self.log.open('w')
        self.proc = subprocess.Popen(cmd, env=env, stdout=self._log_file,
                                     stderr=subprocess.STDOUT)
        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        self.node = rclpy.create_node('test_plant', context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.commands: list[tuple[list[float], int]] = []
        self.states: list[tuple[list[float], int]] = []
        self.diagnostics: list[DiagnosticStatus] = []
        self.pub = self.node.create_publisher(JointState, topics.BOUNDARY_STATE,
                                              topics.CONTROL_QOS)
        self.subs = [
            self.node.create_subscription(
                JointState, topics.COMMAND,
                lambda msg: self.commands.append(convert.command_from_msg(msg)),
                topics.CONTROL_QOS),
            self.node.create_subscription(
                JointState, topics.CONTROLLER_STATE,
                lambda msg: self.states.append(convert.named_values_from_msg(
                    msg, convert.CONTROLLER_STATE_NAMES)), topics.CONTROL_QOS),
            self.node.create_subscription(
                DiagnosticArray, topics.DIAGNOSTICS,
                lambda msg: self.diagnostics.extend(msg.status), topics.DIAGNOSTICS_QOS),
        ]
        name = '/' + topics.CONTROLLER_NODE
        self.set_client = self.node.create_client(SetParameters, name + '/set_parameters')
        self.get_client = self.node.create_client(GetParameters, name + '/get_parameters')

    def spin_until(self, condition, timeout: float, what: str) -> None:
        deadline = time.monotonic() + timeout
        while not condition():
            if self.proc.poll() is not None:
                pytest.fail(f'controller exited with {self.proc.returncode}:\n'
                            + self.log.read_text())
            if time.monotonic() > deadline:
                pytest.fail(f'timed out after {timeout} s waiting for {what}')
            self.executor.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds: float) -> None:
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.executor.spin_once(timeout_sec=0.02)

    def wait_connected(self) -> None:
        self.spin_until(lambda: self.pub.get_subscription_count() >= 1
                        and all(s.get_publisher_count() >= 1 for s in self.subs)
                        and self.set_client.service_is_ready()
                        and self.get_client.service_is_ready(),
                        15.0, 'the controller to match our topics and services')

    def send(self, measurement, stamp_ns: int) -> None:
        self.pub.publish(convert.measurement_to_msg(measurement, stamp_ns))

    def ask(self, measurement, stamp_ns: int) -> tuple[list[float], list[float]]:
        """Send a measurement, wait for its command and controller_state; re-send (same stamp,
        as the plant does) if nothing came within 1 s, e.g. while discovery settles."""
        n_cmd, n_state = len(self.commands), len(self.states)

        def answered() -> bool:
            return (any(s == stamp_ns for _, s in self.commands[n_cmd:])
                    and any(s == stamp_ns for _, s in self.states[n_state:]))
        for _ in range(5):
            self.send(measurement, stamp_ns)
            try:
                self.spin_until(answered, 1.0, f'the answer to stamp {stamp_ns}')
                break
            except pytest.fail.Exception:
                if self.proc.poll() is not None:
                    raise
        else:
            pytest.fail(f'no answer to stamp {stamp_ns} after 5 sends')
        command = next(c for c, s in self.commands[n_cmd:] if s == stamp_ns)
        state = next(v for v, s in self.states[n_state:] if s == stamp_ns)
        return command, state

    def call(self, client, request):
        """A parameter service's answer (idempotent: sent again every 5 s without one)."""
        def spin_until(condition, timeout):
            deadline = time.monotonic() + timeout
            while not condition() and time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    pytest.fail(f'controller exited with {self.proc.returncode}:\n'
                                + self.log.read_text())
                self.executor.spin_once(timeout_sec=0.02)
            return condition()
        return call_until_answered(client, request, spin_until, 60.0, resend=True)

    def set_double(self, name: str, value: float):
        request = SetParameters.Request(parameters=[ParameterMsg(
            name=name, value=ParameterValue(type=ParameterType.PARAMETER_DOUBLE,
                                            double_value=value))])
        return self.call(self.set_client, request).results[0]

    def get_double(self, name: str) -> float:
        return self.call(self.get_client, GetParameters.Request(names=[name])).values[0] \
            .double_value

    def diagnostic_values(self, condition, timeout: float = 3.5, since: int | None = None
                          ) -> dict[str, str]:
        """Values of the first diagnostics report (after now, or after the ``since``-th one)
        for which ``condition`` holds."""
        start = len(self.diagnostics) if since is None else since

        def found():
            return next((s for s in self.diagnostics[start:]
                         if condition({kv.key: kv.value for kv in s.values})), None)
        self.spin_until(lambda: found() is not None, timeout, 'a diagnostics report')
        status = found()
        self.last_status = status
        return {kv.key: kv.value for kv in status.values}

    def close(self) -> None:
        try:
            self.node.destroy_node()
            rclpy.try_shutdown(context=self.context)
        finally:
            if self.proc.poll() is None:
                self.proc.send_signal(signal.SIGINT)
                try:
                    self.proc.wait(timeout=5.0)
                except subprocess.TimeoutExpired:
                    self.proc.kill()
                    self.proc.wait()
            self._log_file.close()


@pytest.fixture
def domain_id() -> int:
    """A ROS domain per test (graph_support's picker, shared by every graph test)."""
    return next_domain_id()


@pytest.fixture
def twin(tmp_path, domain_id, request):
    """The running pair; parametrize indirectly with a dict to add a params file that
    overrides those entries of the scenario's timo_controller section."""
    overrides = getattr(request, 'param', None)
    extra = []
    if overrides:
        path = tmp_path / 'override.yaml'
        lines = [f'    {k}: {v!r}' for k, v in overrides.items()]
        path.write_text('timo_controller:\n  ros__parameters:\n' + '\n'.join(lines) + '\n')
        extra.append(path)
    t = Twin(tmp_path, domain_id, extra)
    try:
        t.wait_connected()
        yield t
    finally:
        t.close()
    # SIGINT is the ordinary way to stop the node: it must exit cleanly.
    assert t.proc.returncode == 0, t.log.read_text()


def test_answers_equal_core(twin):
    """50 measurements one at a time: each command == core ``update`` (bit for bit), stamped
    with its measurement's stamp; controller_state == the pre-update estimates, then e, ζ."""
    gains = ControllerGains()
    measurements = [synthetic_measurement(k) for k in range(50)]
    commands, states, errors, _ = core_answers(measurements, gains)
    for k, m in enumerate(measurements):
        command, state = twin.ask(m, k * TC_NS)
        assert command == commands[k], k
        assert state == states[k] + errors[k], k
    # The estimates did move, so the pre-update check above is not vacuous.
    assert states[-1] != states[0]


def test_malformed_measurements_refused(twin):
    """NaN, a missing velocity and wrong names are refused: no answer within 0.5 s, the
    diagnostics count 3 refusals at level WARN, and the estimates are untouched."""
    good = synthetic_measurement(0)
    nan = convert.measurement_to_msg(good, 0)
    nan.position[1] = math.nan
    short = convert.measurement_to_msg(good, 0)
    short.velocity = list(short.velocity)[:-1]
    renamed = convert.measurement_to_msg(good, 0)
    renamed.name = list(reversed(renamed.name))
    # the report that says WARN is the first one after the refusals: it may come during the
    # 0.5 s below, so it is searched for from before them (the next one is OK again)
    before = len(twin.diagnostics)
    for msg in (nan, short, renamed):
        twin.pub.publish(msg)
    twin.spin_for(0.5)
    assert twin.commands == [] and twin.states == []
    values = twin.diagnostic_values(lambda v: v['refused_measurements'] == '3', since=before)
    assert twin.last_status.level == DiagnosticStatus.WARN
    assert twin.last_status.name == topics.CONTROLLER_NODE
    assert twin.last_status.hardware_id == '/' + topics.CONTROLLER_NODE
    assert values['answered'] == '0'
    # A fresh state answers the next good measurement.
    commands, states, errors, _ = core_answers([good], ControllerGains())
    command, state = twin.ask(good, 0)
    assert command == commands[0]
    assert state == states[0] + errors[0]
    values = twin.diagnostic_values(lambda v: v['answered'] == '1')
    assert twin.last_status.level == DiagnosticStatus.OK
    assert values['refused_measurements'] == '3'


def test_resend_is_idempotent(twin):
    """The same stamp twice: the same command twice, and the estimates advance once only, so
    the following answers equal the core's run over the sequence without the repeat."""
    gains = ControllerGains()
    measurements = [synthetic_measurement(k) for k in range(4)]
    commands, states, errors, _ = core_answers(measurements, gains)
    first, first_state = twin.ask(measurements[0], 0)
    second, second_state = twin.ask(measurements[1], TC_NS)
    again, again_state = twin.ask(measurements[1], TC_NS)
    # A re-send of a changed measurement with the same stamp is still a re-send.
    changed, _ = twin.ask(measurements[2], TC_NS)
    assert [first, second] == commands[:2]
    assert again == second == changed and again_state == second_state
    for k in (2, 3):
        command, state = twin.ask(measurements[k], k * TC_NS)
        assert command == commands[k] and state == states[k] + errors[k], k
    values = twin.diagnostic_values(lambda v: v['answered'] == '4')
    assert int(values['resends_answered']) >= 2
    assert values['resets'] == '0'


@pytest.mark.parametrize('twin', [{'k1': 75.0}], indirect=True)
def test_parameters(twin):
    """k1 from a second params file acts on the first command; θd set at run time acts on the
    next command; k5 = -1 (ROS range) and k5 = 0 (ControllerGains) are refused with a reason
    naming k5 and the range, and k5 stays 1.0 with unchanged commands."""
    gains = ControllerGains(k1=75.0)
    m = [synthetic_measurement(k) for k in range(4)]
    commands, _, _, state = core_answers(m[:1], gains)
    assert commands[0] != core_answers(m[:1], ControllerGains())[0][0]
    assert twin.ask(m[0], 0)[0] == commands[0]

    result = twin.set_double('theta_desired', 1.2)
    assert result.successful, result.reason
    gains = gains.with_theta_desired(1.2)
    commands, _, _, state = core_answers(m[1:2], gains, state)
    assert twin.ask(m[1], TC_NS)[0] == commands[0]
    assert twin.get_double('theta_desired') == 1.2

    for bad in (-1.0, 0.0):
        result = twin.set_double('k5', bad)
        assert not result.successful
        assert 'k5' in result.reason and ('> 0' in result.reason or 'Min: 0.0' in result.reason)
        assert twin.get_double('k5') == 1.0
    commands, _, _, state = core_answers(m[2:3], gains, state)
    assert twin.ask(m[2], 2 * TC_NS)[0] == commands[0]
    result = twin.set_double('link_length', 2.0)
    assert not result.successful and 'read-only' in result.reason
    values = twin.diagnostic_values(lambda v: v['answered'] == '3')
    assert float(values['theta_desired']) == 1.2


def test_time_backwards_resets_estimates(twin):
    """A stamp older than the last answered one (the plant was reset) puts the estimates back
    to initial_state(gains): the answer equals a fresh core's, and the diagnostics count it."""
    gains = ControllerGains()
    m = [synthetic_measurement(k) for k in range(6)]
    for k in range(5):
        twin.ask(m[k], k * TC_NS)
    commands, states, errors, _ = core_answers([m[5]], gains)
    command, state = twin.ask(m[5], 0)
    assert command == commands[0]
    assert state == states[0] + errors[0] == list(initial_state(gains)) + errors[0]
    values = twin.diagnostic_values(lambda v: v['resets'] == '1')
    assert values['last_stamp_s'] == '0.0'


def test_stray_stamps_are_refused_and_leave_the_estimates(twin):
    """Only the plant's own sequence is answered (issue: a single boundary_state with a future
    stamp used to wipe the estimates): a stamp far ahead (> max_stamp_jump, 1 s) and an older
    stamp other than 0 are refused and counted, not answered; the plant's next measurement is
    then answered exactly as if the strays had never come (the core's run without them)."""
    gains = ControllerGains()
    m = [synthetic_measurement(k) for k in range(4)]
    commands, states, errors, _ = core_answers(m, gains)
    for k in range(3):
        assert twin.ask(m[k], k * TC_NS)[0] == commands[k]
    n_cmd = len(twin.commands)
    twin.send(synthetic_measurement(7), 5_000_000_000)            # 5 s ahead: a stray
    twin.send(synthetic_measurement(8), TC_NS)                    # back, but not to t = 0
    twin.spin_for(0.5)
    assert len(twin.commands) == n_cmd                             # neither answered
    command, state = twin.ask(m[3], 3 * TC_NS)
    assert command == commands[3] and state == states[3] + errors[3]
    values = twin.diagnostic_values(lambda v: v['out_of_order_measurements'] == '2')
    assert values['resets'] == '0' and values['answered'] == '4'
