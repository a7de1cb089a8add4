"""Support for the ROS graph tests: a domain per test, a probe node, parameter and service calls.

Everything here talks to real processes over DDS; nothing is mocked.
"""
from __future__ import annotations

import itertools
import os
import sys
import time
import zlib
from pathlib import Path

os.environ.setdefault('AMENT_PREFIX_PATH', sys.prefix)
os.environ.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

import rclpy  # noqa: E402
import rclpy.executors  # noqa: E402
from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue  # noqa: E402
from rcl_interfaces.srv import GetParameters, SetParameters  # noqa: E402

from timo_bringup.twin import LoopMonitor  # noqa: E402
from timo_msgs_py import runtime, topics  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: Domain ids of this test session: from $TIMO_TEST_DOMAIN_BASE if set (so that two suites run
#: side by side on one machine keep apart), else from the test run.  Under pytest-xdist each
#: worker (gw0, gw1, ...) draws from a range of its own, so two tests running at once never
#: share one.  The base is the run's, the same in every worker (xdist's test-run id): drawn
#: from each worker's own pid, two workers' ranges overlapped by up to 25 ids, and a twin of
#: one worker's test answered another's (test_graph's bringup saw a foreign final stamp and
#: stopped at 0.2 s; a controller test read a foreign controller's diagnostics).
_RUN = os.environ.get('PYTEST_XDIST_TESTRUNUID') or str(os.getpid())
_BASE = int(os.environ.get('TIMO_TEST_DOMAIN_BASE')
            or 10 + (zlib.crc32(_RUN.encode()) % 8) * 25)
_WORKER = os.environ.get('PYTEST_XDIST_WORKER', 'gw0')
_WORKERS = max(1, int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1')))
_SPAN = 230 // _WORKERS
_DOMAINS = itertools.count(0)


def next_domain_id() -> int:
    """A ROS_DOMAIN_ID of its own for each test (valid ids are 0..232)."""
    index = int(_WORKER[2:]) if _WORKER[2:].isdigit() else 0
    return (_BASE + index * _SPAN + next(_DOMAINS) % _SPAN) % 230 + 1


def graph_env(domain_id: int) -> dict[str, str]:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['AMENT_PREFIX_PATH'] = os.environ['AMENT_PREFIX_PATH']
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    return env



#: How long a test waits for a service's answer before it sends an idempotent request again,
#: s.  A client sees the service as ready once the service's request reader has matched it;
#: the service's response writer can match the client's reader later, and a response sent
#: before that is lost (reliable writers keep nothing for readers they do not know yet): on a
#: loaded machine the first call of a fresh process can then go unanswered for ever.
RESEND_S = 5.0


def idempotent_services() -> tuple[type, ...]:
    """Services a test may call twice with the effect of once: the parameter services and
    SetBool (pause on/off).  Not Trigger (/reset)."""
    from rcl_interfaces.srv import DescribeParameters, GetParameterTypes, ListParameters
    from std_srvs.srv import SetBool
    return (ListParameters, DescribeParameters, GetParameters, GetParameterTypes,
            SetParameters, SetBool)


def call_until_answered(client, request, spin_until, timeout: float, resend: bool):
    """The answer to ``request`` on ``client``, spinning with ``spin_until(condition, s)``;
    sent again every :data:`RESEND_S` without one when ``resend`` (a late answer to an earlier
    send is dropped: its pending request is removed)."""
    deadline = time.monotonic() + timeout
    while True:
        future = client.call_async(request)
        remaining = deadline - time.monotonic()
        wait = min(remaining, RESEND_S) if resend else remaining
        if spin_until(future.done, max(wait, 0.0)):
            return future.result()
        client.remove_pending_request(future)
        if time.monotonic() >= deadline:
            raise TimeoutError(f'service {client.srv_name} did not answer in {timeout:.0f} s'
                               + (f' (sent every {RESEND_S:.0f} s)' if resend else ''))

class Probe(LoopMonitor):
    """The test's own node: loop streams, diagnostics by node, parameter and service calls."""

    def __init__(self, namespace: str | None = None) -> None:
        super().__init__(namespace)
        self.namespace = namespace or ''
        self.diagnostics: dict[str, list] = {}
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diag,
                                      topics.DIAGNOSTICS_QOS)

    def _on_diag(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            values = {kv.key: kv.value for kv in status.values}
            self.diagnostics.setdefault(status.name, []).append(
                (status.level, status.message, values))

    def command_publishers(self) -> int:
        return self.command_subscription.get_publisher_count()

    def last_diagnostics(self, name: str):
        entries = self.diagnostics.get(name)
        return entries[-1] if entries else None

    def spin(self, seconds: float) -> None:
        self.spin_until(lambda: False, seconds)

    def call(self, srv_type, name: str, request, timeout: float = 10.0):
        """``request`` to service ``name``; an idempotent one (:data:`IDEMPOTENT`) is sent
        again every :data:`RESEND_S` without an answer, up to ``timeout``."""
        client = self.node.create_client(srv_type, name)
        try:
            if not self.spin_until(client.service_is_ready, timeout):
                raise TimeoutError(f'service {name} not available')
            return call_until_answered(client, request, self.spin_until, timeout,
                                       resend=srv_type in idempotent_services())
        finally:
            self.node.destroy_client(client)

    def set_parameter(self, node_name: str, name: str, value):
        request = SetParameters.Request(parameters=[Parameter(name=name,
                                                              value=_parameter_value(value))])
        return self.call(SetParameters, f'{self._prefix()}{node_name}/set_parameters',
                         request).results[0]

    def get_parameter(self, node_name: str, name: str):
        response = self.call(GetParameters, f'{self._prefix()}{node_name}/get_parameters',
                             GetParameters.Request(names=[name]))
        value = response.values[0]
        return {ParameterType.PARAMETER_DOUBLE: value.double_value,
                ParameterType.PARAMETER_INTEGER: value.integer_value,
                ParameterType.PARAMETER_STRING: value.string_value,
                ParameterType.PARAMETER_BOOL: value.bool_value}.get(value.type)

    def _prefix(self) -> str:
        return f'{self.namespace.rstrip("/")}/' if self.namespace else '/'


def _parameter_value(value) -> ParameterValue:
    if isinstance(value, bool):
        return ParameterValue(type=ParameterType.PARAMETER_BOOL, bool_value=value)
    if isinstance(value, int):
        return ParameterValue(type=ParameterType.PARAMETER_INTEGER, integer_value=value)
    if isinstance(value, float):
        return ParameterValue(type=ParameterType.PARAMETER_DOUBLE, double_value=value)
    return ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=str(value))


def wait_for_text(path: Path, text: str, timeout: float, proc=None) -> bool:
    """True once ``text`` is in the log file ``path``; False after ``timeout`` s or as soon
    as ``proc`` (if given) has ended without writing it."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and text in path.read_text(errors='replace'):
            return True
        if proc is not None and proc.poll() is not None:
            return False
        time.sleep(0.05)
    return False


def wait_for(condition, timeout: float, interval: float = 0.05) -> bool:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(interval)
    return condition()


def init_rclpy(domain_id: int) -> None:
    os.environ['ROS_DOMAIN_ID'] = str(domain_id)
    runtime.init()                  # as every twin process: with the Fast DDS sizing


def shutdown_rclpy() -> None:
    rclpy.try_shutdown()


def graph_domain(tmp_path: Path, stop_timeout: float):
    """The body of a test's ``domain`` fixture: a fresh DDS domain with rclpy initialised in
    it; yields (environment for processes, list to append started processes to, tmp_path),
    then stops every process in the list and shuts rclpy down."""
    from timo_bringup.twin import stop_process

    domain_id = next_domain_id()
    init_rclpy(domain_id)
    procs: list = []
    yield graph_env(domain_id), procs, tmp_path
    for proc in procs:
        stop_process(proc, timeout=stop_timeout)
    shutdown_rclpy()


def process_state(pid: int) -> str:
    """The state letter of a process (``/proc/PID/stat``): 'T' stopped, 'R' running, ..."""
    text = Path(f'/proc/{pid}/stat').read_text()
    return text[text.rindex(')') + 2]


def stop_proven(proc, timeout: float = 10.0) -> None:
    """SIGSTOP ``proc`` and return once the kernel shows it stopped: from then on it runs no
    instruction, whatever the machine's load, until :func:`resume`."""
    import signal
    proc.send_signal(signal.SIGSTOP)
    assert wait_for(lambda: process_state(proc.pid) == 'T', timeout, 0.005), \
        f'process {proc.pid} did not stop'


def resume(proc) -> None:
    import signal
    proc.send_signal(signal.SIGCONT)


class TimeProbe:
    """This test process's view of a running twin that takes no part in the loop: the latest
    ``clock`` stamp (best effort, so it never counts as a reader the plant waits for or
    repairs) and the plant's latest diagnostics values.  rclpy must be initialised."""

    #: The topics ``start_listeners`` counts on: the plant's telemetry publishers and the
    #: controller's controller_state.
    TELEMETRY = (topics.DISTURBANCE, topics.CLOCK, topics.DEFLECTION_PROFILE,
                 topics.ROTATION_PROFILE, topics.ENERGY, topics.LINK_MARKER,
                 topics.BOUNDARY_STATE_TRUE, topics.APPLIED_COMMAND, topics.EVENTS,
                 topics.CONTROLLER_STATE)

    def __init__(self, namespace: str | None = None, listens: bool = False) -> None:
        """``listens``: also a best-effort reader of every other topic of :data:`TELEMETRY`
        (bytes dropped), so that a plant and controller started with one more
        ``start_listeners`` wait for this probe before t = 0: the probe then sees the run's
        clock from its start however late discovery comes on a loaded machine (best effort:
        never repaired or waited for at shutdown)."""
        self.node = rclpy.create_node('timo_time_probe', namespace=namespace or '',
                                      start_parameter_services=False)
        self.latest = -1
        self.plant: dict[str, str] = {}
        from rosgraph_msgs.msg import Clock
        self.node.create_subscription(Clock, topics.CLOCK, self._on_clock, topics.CLOCK_QOS)
        if listens:
            from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy

            from timo_recorder.replay import message_class
            quiet = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                               reliability=ReliabilityPolicy.BEST_EFFORT)
            for name in self.TELEMETRY:
                if name == topics.CLOCK:
                    continue
                self.node.create_subscription(message_class(topics.TOPICS[name][0]), name,
                                              lambda _data: None, quiet, raw=True)
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_status,
                                      topics.DIAGNOSTICS_QOS)
        self._executor = rclpy.executors.SingleThreadedExecutor()
        self._executor.add_node(self.node)

    def _on_clock(self, msg) -> None:
        stamp = msg.clock.sec * 1_000_000_000 + msg.clock.nanosec
        self.latest = max(self.latest, stamp)

    def _on_status(self, msg) -> None:
        for status in msg.status:
            if status.name == topics.PLANT_NODE:
                self.plant = {kv.key: kv.value for kv in status.values}

    def spin_until(self, condition, timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            self._executor.spin_once(timeout_sec=0.01)
        return condition()

    def wait_for_stamp(self, stamp_ns: int, timeout: float) -> bool:
        """True once the clock reached ``stamp_ns``."""
        return self.spin_until(lambda: self.latest >= stamp_ns, timeout)

    def destroy(self) -> None:
        self._executor.shutdown()
        self.node.destroy_node()


class OutputLines:
    """The lines a process writes to its stdout pipe, read in a thread as they come, so a test
    can wait for one (a condition) while the process runs; :attr:`text` is all of it."""

    def __init__(self, proc) -> None:
        import threading
        self.lines: list[str] = []
        self._thread = threading.Thread(target=self._read, args=(proc.stdout,), daemon=True)
        self._thread.start()

    def _read(self, stream) -> None:
        for line in stream:
            self.lines.append(line)

    @property
    def text(self) -> str:
        return ''.join(self.lines)

    def wait_for(self, text: str, timeout: float) -> bool:
        return wait_for(lambda: text in self.text, timeout, 0.02)

    def finish(self, timeout: float = 60.0) -> str:
        """Everything, once the process closed its output."""
        self._thread.join(timeout)
        return self.text
