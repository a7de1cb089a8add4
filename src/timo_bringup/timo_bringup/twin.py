"""Bringup without ``ros2 launch``: the twin's nodes as processes, and a monitor of the loop.

Two layouts (``timo twin --layout``, ``timo demo --layout``, ``twin.launch.py layout:=``):

* ``composed`` (default): plant, controller (and recorder) in one process, the container of
  :mod:`timo_bringup.container` (``twin_container``), either started here as a process
  (:func:`start_container`) or run in the caller's own process (``timo twin``);
* ``processes``: each node its own process (:func:`start_node`, :func:`start_twin`): how a
  user runs a real controller against the twin.

Executables are the installed ones (``lib/<pkg>/<exe>`` of a colcon install, the venv's
console scripts, or ``python -m`` as a last resort), started with ``--ros-args --params-file
<scenario>`` and per-node overrides in a second params file (:func:`overrides_file`: the way
``ros2 launch`` passes node parameters, which also works for several nodes in one process).
Children get SIGTERM when the process that started them dies (Linux ``PR_SET_PDEATHSIG``), so
a killed ``timo twin`` leaves no node behind.

:class:`LoopMonitor` keeps the ``boundary_state`` and ``command`` streams (values and stamps)
for the outcome report and the tests: over DDS (an ordinary node), or in the container's own
process through the intra-process hand-off (``in_process=True``: no DDS delivery).
"""
from __future__ import annotations

import math
import os
import shutil
import signal
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

EXECUTABLES = {'plant': ('timo_sim_node', 'plant_node'),
               'controller': ('timo_controller_node', 'controller_node')}
#: Tools started beside the nodes (not by ``start_twin``).
TOOLS = {'recorder': ('timo_recorder', 'recorder'),
         'container': ('timo_bringup', 'twin_container'),
         'live': ('timo_live', 'live_bridge')}
LAYOUTS = ('composed', 'processes')
#: Node name of each role: the params-file section of its overrides.
NODE_NAMES = {'plant': 'timo_plant', 'controller': 'timo_controller',
              'recorder': 'timo_recorder', 'live': 'timo_live'}


def executable(role: str) -> list[str]:
    """Command line that starts the ``role`` node ('plant' or 'controller')."""
    package, name = EXECUTABLES.get(role) or TOOLS[role]
    for prefix in os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep):
        candidate = Path(prefix) / 'lib' / package / name
        if prefix and candidate.is_file() and os.access(candidate, os.X_OK):
            return [str(candidate)]
    found = shutil.which(name) or (Path(sys.executable).parent / name)
    if Path(found).is_file():
        return [str(found)]
    return [sys.executable, '-m', f'{package}.{name}']


def overrides_file(parameters: dict[str, dict[str, object]], directory: Path | None = None
                   ) -> Path:
    """A params file with ``{node name: {parameter: value}}`` in ``/**/<node>`` sections (any
    namespace), given after the scenario so that its values win; as ``ros2 launch`` does it."""
    import tempfile

    import yaml
    document = {f'/**/{node}': {'ros__parameters': dict(values)}
                for node, values in parameters.items() if values}
    handle = tempfile.NamedTemporaryFile('w', suffix='.yaml', prefix='timo_overrides_',
                                         dir=directory, delete=False)
    with handle:
        yaml.safe_dump(document, handle)
    return Path(handle.name)


#: Node exit statuses that say what ended a run, in the order one is reported when several
#: nodes stopped: diverged, a conflicting publisher, a silent controller, refused parameters.
MEANINGFUL_STATUSES = (4, 5, 3, 2)


def run_status(codes: dict[str, int]) -> int:
    """The status a command that ran the twin exits with, from its nodes' exit codes: the
    first of :data:`MEANINGFUL_STATUSES` any node returned, else 1 if any failed, else 0."""
    values = [code for code in codes.values() if code]
    for status in MEANINGFUL_STATUSES:
        if status in values:
            return status
    return 1 if values else 0


def _die_with_parent() -> None:
    """preexec_fn: SIGTERM this child when the process that started it dies (Linux)."""
    import ctypes
    try:
        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM)      # PR_SET_PDEATHSIG
    except (OSError, AttributeError):
        pass


def popen(cmd: list[str], out, env: dict[str, str] | None = None) -> subprocess.Popen:
    """A child process of the twin: output to ``out``, no stdin, dies with its parent."""
    return subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent if sys.platform.startswith('linux')
                            else None)


def container_command(roles: list[str] | tuple[str, ...], scenario: str | Path,
                      namespace: str | None = None,
                      parameters: dict[str, dict[str, object]] | None = None,
                      directory: Path | None = None) -> list[str]:
    """``twin_container <roles> --ros-args --params-file <scenario> [--params-file <overrides>]
    [-r __ns:=<ns>]`` with ``parameters`` = {node name: {parameter: value}}."""
    cmd = executable('container') + list(roles) + ['--ros-args', '--params-file', str(scenario)]
    if parameters and any(parameters.values()):
        cmd += ['--params-file', str(overrides_file(parameters, directory))]
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    return cmd


def start_container(roles: list[str] | tuple[str, ...], scenario: str | Path,
                    namespace: str | None = None,
                    parameters: dict[str, dict[str, object]] | None = None,
                    env: dict[str, str] | None = None, log_dir: Path | None = None
                    ) -> tuple[subprocess.Popen, Path | None]:
    """Start the one-process twin; its output goes to ``log_dir/container.log`` if given."""
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
    cmd = container_command(roles, scenario, namespace, parameters, log_dir)
    log_path = None
    if log_dir is not None:
        log_path = log_dir / 'container.log'
        out = open(log_path, 'w')
    else:
        out = subprocess.DEVNULL
    return popen(cmd, out, env), log_path


def node_command(role: str, scenario: str | Path, namespace: str | None = None,
                 parameters: dict[str, object] | None = None) -> list[str]:
    """``<exe> --ros-args --params-file <scenario> [-r __ns:=<ns>] [-p k:=v ...]``."""
    cmd = executable(role) + ['--ros-args', '--params-file', str(scenario)]
    if namespace:
        cmd += ['-r', f'__ns:={namespace}']
    for key, value in (parameters or {}).items():
        text = str(value).lower() if isinstance(value, bool) else str(value)
        cmd += ['-p', f'{key}:={text}']
    return cmd


@dataclass
class TwinProcesses:
    """The running plant and controller processes."""

    plant: subprocess.Popen
    controller: subprocess.Popen
    logs: dict[str, Path] = field(default_factory=dict)

    def alive(self) -> bool:
        return self.plant.poll() is None and self.controller.poll() is None

    def stop(self, timeout: float = 10.0) -> dict[str, int]:
        """SIGINT both (the nodes' clean shutdown), then SIGKILL what is left."""
        return {role: stop_process(proc, timeout)
                for role, proc in (('controller', self.controller), ('plant', self.plant))}


def stop_process(proc: subprocess.Popen, timeout: float = 10.0) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def start_node(role: str, scenario: str | Path, namespace: str | None = None,
               parameters: dict[str, object] | None = None, env: dict[str, str] | None = None,
               log_dir: Path | None = None, prefix: list[str] | None = None
               ) -> tuple[subprocess.Popen, Path | None]:
    """Start one node; its stdout and stderr go to ``log_dir/<role>.log`` if given."""
    cmd = (prefix or []) + node_command(role, scenario, namespace, parameters)
    log_path = None
    if log_dir is not None:
        log_dir.mkdir(parents=True, exist_ok=True)
        log_path = log_dir / f'{role}.log'
        out = open(log_path, 'w')
    else:
        out = subprocess.DEVNULL
    return popen(cmd, out, env), log_path


def start_twin(scenario: str | Path, namespace: str | None = None, mode: str | None = None,
               controller_first: bool = False, env: dict[str, str] | None = None,
               log_dir: Path | None = None, plant_parameters: dict[str, object] | None = None
               ) -> TwinProcesses:
    """Start plant and controller as two processes (either order works: the lock-step plant
    waits for a controller, a controller waits for measurements)."""
    params = dict(plant_parameters or {})
    if mode is not None:
        params['mode'] = mode
    order = ['controller', 'plant'] if controller_first else ['plant', 'controller']
    procs: dict[str, subprocess.Popen] = {}
    logs: dict[str, Path] = {}
    for role in order:
        proc, log = start_node(role, scenario, namespace, params if role == 'plant' else None,
                               env, log_dir)
        procs[role] = proc
        if log is not None:
            logs[role] = log
    return TwinProcesses(procs['plant'], procs['controller'], logs)


class LoopMonitor:
    """The ``boundary_state`` and ``command`` streams of a twin, by stamp.

    ``measurements`` and ``commands`` map a stamp (ns) to the values of the first message
    with that stamp; re-sent duplicates are counted in ``duplicates``.  Over DDS it is a node
    of its own (``timo_monitor``) with raw, deep readers; with ``in_process=True`` it takes the
    bytes that this process's plant and controller publish (:mod:`timo_msgs_py.intra`) and
    decodes them only when asked.  ``plant_diagnostics`` holds the values of the plant's
    latest diagnostics (lateness, stale commands, ...), over DDS only.  ``exact`` maps stamps to
    the plant's exact measurement (``boundary_state_true``, published only with a sensor model:
    empty otherwise), so an outcome reports the arm's motion, not the sensor's.
    """

    def __init__(self, namespace: str | None = None, context=None,
                 in_process: bool = False) -> None:
        import collections

        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import JointState

        from timo_msgs_py import convert, intra, topics
        self._convert = convert
        self._measurements: dict[int, list[float]] = {}
        self._commands: dict[int, list[float]] = {}
        self._exact: dict[int, list[float]] = {}
        self._duplicates = 0
        self._malformed = 0
        self.plant_diagnostics: dict[str, str] = {}
        #: The controller's ERROR message (a plug-in that failed), over DDS only.
        self.controller_error: str | None = None
        self._raw = {topics.BOUNDARY_STATE: collections.deque(),
                     topics.COMMAND: collections.deque(),
                     topics.BOUNDARY_STATE_TRUE: collections.deque()}
        self._handles = []
        self._executor = None
        self.node = None
        if in_process:
            prefix = (namespace or '').rstrip('/')
            for name, items in self._raw.items():
                self._handles.append(intra.subscribe(f'{prefix}/{name}', items.append, context))
            return
        self.node = rclpy.create_node('timo_monitor', namespace=namespace or '',
                                      context=context, start_parameter_services=False)
        # A deep reader history: DDS keeps receiving while Python is busy elsewhere, so the
        # monitor loses nothing even when it is spun slower than the loop runs.
        qos = QoSProfile(depth=200_000, reliability=topics.CONTROL_QOS.reliability,
                         durability=topics.CONTROL_QOS.durability)
        # (a lambda: rclpy inspects the callback's signature, which a builtin method lacks)
        states, commands = self._raw[topics.BOUNDARY_STATE], self._raw[topics.COMMAND]
        self.state_subscription = self.node.create_subscription(
            JointState, topics.BOUNDARY_STATE, lambda data: states.append(data), qos, raw=True)
        self.command_subscription = self.node.create_subscription(
            JointState, topics.COMMAND, lambda data: commands.append(data), qos, raw=True)
        exact = self._raw[topics.BOUNDARY_STATE_TRUE]
        self.node.create_subscription(JointState, topics.BOUNDARY_STATE_TRUE,
                                      lambda data: exact.append(data), qos, raw=True)
        self.node.create_subscription(DiagnosticArray, topics.DIAGNOSTICS, self._on_diagnostics,
                                      topics.DIAGNOSTICS_QOS)

    def _on_diagnostics(self, msg) -> None:
        from timo_msgs_py import topics
        for status in msg.status:
            if status.name == topics.PLANT_NODE:
                self.plant_diagnostics = {kv.key: kv.value for kv in status.values}
            elif status.name == topics.CONTROLLER_NODE and status.level == status.ERROR:
                self.controller_error = status.message

    def _decode(self) -> None:
        """Decode what arrived since the last call into ``measurements`` / ``commands``."""
        from timo_msgs_py import topics
        convert = self._convert
        for name, into, decode in (
                (topics.BOUNDARY_STATE, self._measurements, convert.measurement_from_cdr),
                (topics.COMMAND, self._commands, convert.command_from_cdr),
                (topics.BOUNDARY_STATE_TRUE, self._exact, convert.measurement_from_cdr)):
            items = self._raw[name]
            while items:
                try:
                    values, stamp = decode(items.popleft())
                except convert.MalformedMessage:
                    self._malformed += 1
                    continue
                if stamp not in into:
                    into[stamp] = values
                elif name != topics.BOUNDARY_STATE_TRUE:      # a re-send (never of the exact)
                    self._duplicates += 1

    @property
    def duplicates(self) -> int:
        """Messages whose stamp was already seen (re-sends, a reset plant's repeats)."""
        self._decode()
        return self._duplicates

    @property
    def malformed(self) -> int:
        self._decode()
        return self._malformed

    @property
    def measurements(self) -> dict[int, list[float]]:
        self._decode()
        return self._measurements

    @property
    def commands(self) -> dict[int, list[float]]:
        self._decode()
        return self._commands

    @property
    def exact(self) -> dict[int, list[float]]:
        self._decode()
        return self._exact

    def latest_stamp(self) -> int:
        """The stamp of the latest command (-1 before the first): cheap, decodes one message."""
        items = self._raw[self._topic_command]
        if items:
            try:
                return self._convert.command_from_cdr(items[-1])[1]
            except self._convert.MalformedMessage:
                pass
        return max(self._commands, default=-1)

    @property
    def _topic_command(self) -> str:
        from timo_msgs_py import topics
        return topics.COMMAND

    def spin_until(self, condition, timeout: float, executor=None) -> bool:
        """Spin until ``condition()`` is true or ``timeout`` wall seconds pass (on the twin's
        executor, the EventsExecutor: the composed loop publishes 20,000 messages a second,
        and a reader slower than that loses what the writers' histories no longer hold)."""
        if executor is None:
            if self._executor is None:
                from timo_msgs_py import runtime
                self._executor = runtime.make_executor(context=self.node.context)
                self._executor.add_node(self.node)
            executor = self._executor
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            executor.spin_once(timeout_sec=0.05)
        return condition()

    def arrays(self, exact: bool = False):
        """(t [s], measurement (K, 10), command (K, 3)) over the stamps seen on both.

        :param exact: the measurement from ``boundary_state_true`` where the plant published it
            (a sensor model), else the one given to the controller.
        """
        import numpy as np
        measurements, commands = self.measurements, self.commands
        if exact and self.exact:
            measurements = {s: self._exact.get(s, v) for s, v in measurements.items()}
        stamps = sorted(set(measurements) & set(commands))
        t = np.array(stamps, dtype=np.int64) * 1e-9
        return (t, np.array([measurements[s] for s in stamps]).reshape(-1, 10),
                np.array([commands[s] for s in stamps]).reshape(-1, 3))

    def destroy(self) -> None:
        for handle in self._handles:
            handle.cancel()
        if self._executor is not None:
            self._executor.shutdown()
        if self.node is not None:
            self.node.destroy_node()


def outcome(t, measurement, theta_desired: float) -> dict[str, float]:
    """Summary of a loop from its topics: final e, tip RMS over the second half."""
    from timo_msgs_py import layout
    if len(t) == 0:
        return {'samples': 0}
    late = t >= 0.5 * t[-1]
    w = measurement[late, layout.TIP_DEFLECTION]
    return {
        'samples': int(len(t)),
        'final_time_s': float(t[-1]),
        'final_angle_error_rad': float(measurement[-1, layout.HUB_ANGLE] - theta_desired),
        'tip_rms_second_half_m': float(math.sqrt(float((w ** 2).mean()))) if w.size else 0.0,
    }
