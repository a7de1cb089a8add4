"""Bringup without ``ros2 launch``: plant and controller as separate processes, and a monitor.

:func:`start_twin` starts ``plant_node`` and ``controller_node`` (the installed executables:
``lib/<pkg>/<exe>`` of a colcon install, the venv's console scripts, or ``python -m`` as a last
resort) with ``--ros-args --params-file <scenario>`` and an optional namespace, in either
order.  :class:`LoopMonitor` is an ordinary rclpy node that listens to ``boundary_state`` and
``command`` and keeps both streams (values and stamps) for the outcome report and the tests.
``timo twin`` (:mod:`timo_cli.verbs.twin`) and ``launch/twin.launch.py`` start the same
two nodes with the same arguments.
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
TOOLS = {'recorder': ('timo_recorder', 'recorder')}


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
    proc = subprocess.Popen(cmd, stdout=out, stderr=subprocess.STDOUT, env=env,
                            stdin=subprocess.DEVNULL)
    return proc, log_path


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
    """A node that records ``boundary_state`` and ``command`` (values in arrival order).

    ``measurements`` and ``commands`` map a stamp (ns) to the values of the first message
    with that stamp; re-sent duplicates are counted in ``duplicates``.
    """

    def __init__(self, namespace: str | None = None, context=None) -> None:
        import rclpy
        from rclpy.qos import QoSProfile
        from sensor_msgs.msg import JointState

        from timo_msgs_py import convert, topics
        self._convert = convert
        self.node = rclpy.create_node('timo_monitor', namespace=namespace or '',
                                      context=context, start_parameter_services=False)
        self.measurements: dict[int, list[float]] = {}
        self.commands: dict[int, list[float]] = {}
        self.duplicates = 0
        self.malformed = 0
        # A deep reader history: DDS keeps receiving while Python is busy elsewhere, so the
        # monitor loses nothing even when it is spun slower than the loop runs.
        qos = QoSProfile(depth=200_000, reliability=topics.CONTROL_QOS.reliability,
                         durability=topics.CONTROL_QOS.durability)
        self.state_subscription = self.node.create_subscription(
            JointState, topics.BOUNDARY_STATE, self._on_state, qos)
        self.command_subscription = self.node.create_subscription(
            JointState, topics.COMMAND, self._on_command, qos)

    def _on_state(self, msg) -> None:
        try:
            values, stamp = self._convert.measurement_from_msg(msg)
        except self._convert.MalformedMessage:
            self.malformed += 1
            return
        if stamp in self.measurements:
            self.duplicates += 1
        else:
            self.measurements[stamp] = values

    def _on_command(self, msg) -> None:
        try:
            values, stamp = self._convert.command_from_msg(msg)
        except self._convert.MalformedMessage:
            self.malformed += 1
            return
        if stamp in self.commands:
            self.duplicates += 1
        else:
            self.commands[stamp] = values

    def latest_stamp(self) -> int:
        return max(self.commands, default=-1)

    def spin_until(self, condition, timeout: float, executor=None) -> bool:
        """Spin until ``condition()`` is true or ``timeout`` wall seconds pass."""
        import rclpy
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            if executor is not None:
                executor.spin_once(timeout_sec=0.05)
            else:
                rclpy.spin_once(self.node, timeout_sec=0.05)
        return condition()

    def arrays(self):
        """(t [s], measurement (K, 10), command (K, 3)) over the stamps seen on both."""
        import numpy as np
        stamps = sorted(set(self.measurements) & set(self.commands))
        t = np.array(stamps, dtype=np.int64) * 1e-9
        return (t, np.array([self.measurements[s] for s in stamps]).reshape(-1, 10),
                np.array([self.commands[s] for s in stamps]).reshape(-1, 3))

    def destroy(self) -> None:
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
