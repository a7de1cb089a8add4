"""Plant node ``timo_plant``: integrates the Timoshenko manipulator and publishes its boundary.

A thin shell around :mod:`timo_sim_node.core`: parameters in, :class:`~.core.Plant` stepped
once per control period, messages out through the contract (:mod:`timo_msgs_py`).

Topics (relative names, see :mod:`timo_msgs_py.topics`): publishes ``boundary_state`` (every
control period, stamped with simulation time), ``disturbance`` (the d1-d3 acting at that
instant), ``clock``, and every ``profile_decimation`` periods ``deflection_profile``,
``rotation_profile``, ``energy`` and ``link_marker``; ``diagnostics`` at 1 Hz wall time.
Subscribes to ``command``.  Services ``reset`` (std_srvs/Trigger) and ``pause``
(std_srvs/SetBool: true pauses, false resumes).

Modes (parameter ``mode``, read-only):

* ``lockstep`` (default): deterministic and as fast as the graph allows.  The node waits until
  a controller is matched on both topics, publishes the measurement of t_0 and integrates the
  next control period only when the command stamped with that instant arrives; commands with
  another stamp are counted as late and ignored.  If no answer comes within
  ``resend_interval`` the measurement is sent again (a controller answers a re-send with its
  cached command, so re-sends never change the numbers); after ``controller_timeout`` of
  silence the node reports the controller as silent (log error, diagnostics ERROR) and keeps
  waiting, so that a restarted controller resumes the loop; after ``give_up_timeout`` (if > 0)
  it exits with status 3 and a clear message.
* ``realtime``: paced by the wall clock times ``real_time_factor``, once a controller is
  matched (as in lock-step, t = 0 waits for ``start_subscribers``).  Every period the latest
  command is held; a command that does not answer the latest measurement is counted as stale;
  after ``controller_timeout`` without any command the input falls back to zero with a warning.

The run stops integrating after ``duration`` (the last measurement, at t = duration, is still
published and answered); the node keeps serving until it is stopped, and ``reset`` starts the
run again.  Parameter changes are validated as a whole (a refused change names the parameter
and the allowed range and leaves the running value); plant, grid and run settings take effect
at the next ``reset``, ``real_time_factor`` and the time-outs at once.
"""
from __future__ import annotations

import math
import sys
import threading
import time
from dataclasses import dataclass, fields
from typing import Any

import rclpy
from diagnostic_msgs.msg import DiagnosticStatus
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker

from timo_msgs_py import convert, runtime, topics
from timo_sim_node.core import Plant, PlantParameters
from timo_sim_node.core.run import RunSettings

MODES = ('lockstep', 'realtime')
GIVE_UP_EXIT_CODE = 3
REALTIME_ERROR_EXIT_CODE = 4


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=low, to_value=high, step=0.0)]


#: name → (default, description, range); one block, in the order of the scenario YAML.
PARAMETERS: dict[str, tuple[Any, str, list | None]] = {
    'mass_per_length': (0.1, 'ρ, mass per unit length of the link, kg/m (> 0; eq. 2)',
                        _float_range(0.0, 1e6)),
    'tip_mass': (2.0, 'M, tip payload mass, kg (>= 0; eq. 5)', _float_range(0.0, 1e6)),
    'length': (1.0, 'l, link length, m (> 0)', _float_range(0.0, 1e3)),
    'bending_stiffness': (10.0, 'EI, N m² (> 0; eqs. 3, 6)', _float_range(0.0, 1e9)),
    'rotary_inertia': (1.0, 'Iρ, distributed rotary inertia, kg m (> 0; eq. 3)',
                       _float_range(0.0, 1e6)),
    'tip_inertia': (0.1, 'J, payload inertia, kg m² (>= 0; eq. 6)', _float_range(0.0, 1e6)),
    'hub_inertia': (1.0, 'Ih, hub inertia, kg m² (> 0; eq. 7)', _float_range(0.0, 1e6)),
    'shear_stiffness': (2.0, 'K = kGA, N (> 0; eqs. 2, 3, 5, 7)', _float_range(0.0, 1e9)),
    'segments': (20, 'N, finite-difference segments (>= 2)',
                 [IntegerRange(from_value=2, to_value=100000, step=1)]),
    'time_step': (0.5e-3, 'Δt, plant step, s (0 < Δt < 2/ω_max of the grid)',
                  _float_range(0.0, 1.0)),
    'hub_clamped': (False, 'hold θ fixed instead of integrating eq. (7)', None),
    'duration': (19.0, 'simulated time of a run, s (a whole number of control periods)',
                 _float_range(0.0, 1e7)),
    'control_period': (0.5e-3, 'Tc, s: measurement published and command applied every Tc '
                       '(a whole multiple of time_step)', _float_range(0.0, 10.0)),
    'initial_shape': ('paper', "'paper' (ω = φ = z/(2l)) or 'rest'", None),
    'initial_hub_angle': (math.pi / 3 + 0.1, 'θ(0), rad', _float_range(-1e3, 1e3)),
    'disturbance': ('paper', "'paper' (eqs. 61-62) or 'zero'", None),
    'disturbance_scale': (1.0, 'factor on d1-d3 of the disturbance (>= 0; 1: as named)',
                          _float_range(0.0, 1e6)),
    'profile_decimation': (20, 'profiles, energy and marker every this many control periods',
                           [IntegerRange(from_value=1, to_value=1000000, step=1)]),
    'mode': ('lockstep', "'lockstep' (deterministic, waits for each command) or 'realtime'",
             None),
    'real_time_factor': (1.0, 'realtime mode: simulated seconds per wall second',
                         _float_range(0.001, 1000.0)),
    'controller_timeout': (2.0, 'wall s without a command before the controller is reported '
                           'silent (lockstep) or the input falls back to zero (realtime)',
                           _float_range(0.001, 3600.0)),
    'resend_interval': (0.5, 'lockstep: wall s before an unanswered measurement is re-sent',
                        _float_range(0.001, 60.0)),
    'give_up_timeout': (0.0, 'lockstep: wall s of silence after which the node exits with '
                        'status 3 (0: wait for ever)', _float_range(0.0, 1e7)),
    'frame_id': ('hub', 'frame of the link marker (the hub, rotating with θ = 0 along x)', None),
    'start_subscribers': (1, 'matched boundary_state subscribers (the controller, plus '
                          'recorders or monitors) to wait for before t = 0',
                          [IntegerRange(from_value=1, to_value=1000, step=1)]),
    'start_listeners': (0, 'matched subscribers to wait for on every telemetry topic '
                        '(disturbance, clock, profiles, energy, marker) before t = 0: 1 with '
                        'a recorder', [IntegerRange(from_value=0, to_value=1000, step=1)]),
    runtime.CPU_AFFINITY: ('', runtime.CPU_AFFINITY_DESCRIPTION, None),
}
READ_ONLY = ('mode', runtime.CPU_AFFINITY)
PLANT_FIELDS = tuple(f.name for f in fields(PlantParameters))
RUN_FIELDS = tuple(f.name for f in fields(RunSettings) if f.name != 'time_step')


@dataclass(frozen=True)
class NodeSettings:
    """Settings of the node itself, validated like the cores' parameters."""

    mode: str = 'lockstep'
    real_time_factor: float = 1.0
    controller_timeout: float = 2.0
    resend_interval: float = 0.5
    give_up_timeout: float = 0.0
    frame_id: str = 'hub'
    start_subscribers: int = 1
    start_listeners: int = 0
    cpu_affinity: str = ''

    def __post_init__(self) -> None:
        object.__setattr__(self, 'cpu_affinity', runtime.cpu_list_text(self.cpu_affinity))
        runtime.parse_cpu_list(self.cpu_affinity)
        if self.mode not in MODES:
            raise ValueError(f'mode = {self.mode!r} is not known: must be one of {list(MODES)}')
        for name in ('real_time_factor', 'controller_timeout', 'resend_interval'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name} = {value!r} is out of range: must be > 0')
        if not (math.isfinite(self.give_up_timeout) and self.give_up_timeout >= 0):
            raise ValueError(f'give_up_timeout = {self.give_up_timeout!r} is out of range: '
                             'must be >= 0 (0: never)')


def build_configuration(values: dict[str, Any]
                        ) -> tuple[PlantParameters, RunSettings, NodeSettings]:
    """Validate a complete set of parameter values (raises ValueError naming the culprit)."""
    plant = PlantParameters(**{k: values[k] for k in PLANT_FIELDS})
    run = RunSettings(time_step=plant.time_step, **{k: values[k] for k in RUN_FIELDS})
    node = NodeSettings(**{k: values[k] for k in fields_of(NodeSettings)})
    return plant, run, node


def fields_of(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


class GiveUp(RuntimeError):
    """The controller stayed silent longer than ``give_up_timeout``."""


class PlantNode(Node):
    """ROS shell of the plant core (see the module docstring)."""

    def __init__(self) -> None:
        super().__init__(topics.PLANT_NODE)
        for name, (default, description, value_range) in PARAMETERS.items():
            descriptor = ParameterDescriptor(description=description,
                                             read_only=name in READ_ONLY,
                                             dynamic_typing=name == runtime.CPU_AFFINITY)
            if value_range and isinstance(value_range[0], FloatingPointRange):
                descriptor.floating_point_range = value_range
            elif value_range:
                descriptor.integer_range = value_range
            self.declare_parameter(name, default, descriptor)
        values = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.params, self.run, self.settings = build_configuration(values)
        self._pending_values: dict[str, Any] = values
        self.add_on_set_parameters_callback(self._on_set_parameters)

        self._lock = threading.Lock()
        self.plant = Plant(self.params, self.run.initial_state(self.params),
                           self.run.disturbance)
        # Load the compiled kernel before t = 0: otherwise the first period pays for it.
        self.plant.warm_up()
        self._period_index = 0
        self._progress_every = max(1, self.run.periods // 10)   # a log line per 10 % of the run
        self._pending_stamp = -1          # stamp (ns) of the measurement awaiting its answer
        self._started = False
        self._finished = False
        self._paused = False
        self._counts = dict(answered=0, refused_commands=0, late_commands=0, stale_commands=0,
                            resends=0, fallback_periods=0, controller_silences=0)
        self._last_command_wall = time.monotonic()
        self._silent_reported = False
        self._latest_command: tuple[list[float], int] | None = None
        self._rate_mark = (time.monotonic(), 0)
        self._measured_rtf = 0.0
        self._give_up: GiveUp | None = None
        self.realtime_error: Exception | None = None

        self._msg_state = JointState()
        self._msg_disturbance = JointState()
        self._msg_clock = Clock()
        self._msg_marker = Marker()
        self._profile_names = (convert.node_names('w', self.plant.z),
                               convert.node_names('phi', self.plant.z))
        self._pub_state = self.create_publisher(JointState, topics.BOUNDARY_STATE,
                                                topics.CONTROL_QOS)
        self._pub_disturbance = self.create_publisher(JointState, topics.DISTURBANCE,
                                                      topics.CONTROL_QOS)
        self._pub_clock = self.create_publisher(Clock, topics.CLOCK, topics.CLOCK_QOS)
        self._pub_deflection = self.create_publisher(JointState, topics.DEFLECTION_PROFILE,
                                                     topics.TELEMETRY_QOS)
        self._pub_rotation = self.create_publisher(JointState, topics.ROTATION_PROFILE,
                                                   topics.TELEMETRY_QOS)
        self._pub_energy = self.create_publisher(JointState, topics.ENERGY, topics.TELEMETRY_QOS)
        self._pub_marker = self.create_publisher(Marker, topics.LINK_MARKER,
                                                 topics.TELEMETRY_QOS)
        from diagnostic_msgs.msg import DiagnosticArray
        self._pub_diagnostics = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                      topics.DIAGNOSTICS_QOS)
        self._sub_command = self.create_subscription(JointState, topics.COMMAND,
                                                     self._on_command, topics.CONTROL_QOS)
        self.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        self.create_service(SetBool, topics.PAUSE_SERVICE, self._on_pause)
        self.create_timer(1.0, self._publish_diagnostics)
        self._realtime_thread: threading.Thread | None = None
        self._stop = threading.Event()
        if self.settings.mode == 'lockstep':
            self.create_timer(0.02, self._lockstep_watchdog)
        else:
            self._realtime_thread = threading.Thread(target=self._realtime_loop, daemon=True)
            self._realtime_thread.start()
        cpus = runtime.apply_cpu_affinity(self.settings.cpu_affinity)
        if runtime.middleware_setup:
            self.get_logger().info(runtime.middleware_setup)
        self.get_logger().info(
            ('' if not cpus else f'on CPU {self.settings.cpu_affinity}: ')
            + f'{self.settings.mode} plant: N = {self.params.segments}, Δt = '
            f'{self.params.time_step} s, Tc = {self.run.control_period} s, '
            f'{self.run.periods} periods ({self.run.duration} s), disturbance '
            f'{self.run.disturbance!r}; waiting for a controller')

    # --- parameters ------------------------------------------------------------------------

    def _on_set_parameters(self, parameters: list) -> SetParametersResult:
        candidate = dict(self._pending_values)
        for p in parameters:
            if p.name not in PARAMETERS:
                continue
            candidate[p.name] = p.value
        try:
            _, _, settings = build_configuration(candidate)
        except (ValueError, TypeError) as error:
            return SetParametersResult(successful=False, reason=str(error))
        self._pending_values = candidate
        self.settings = settings                 # pacing and time-outs apply at once
        changed = [p.name for p in parameters if p.name in PLANT_FIELDS + RUN_FIELDS]
        if changed:
            self.get_logger().info(f'{", ".join(changed)} accepted: takes effect at reset')
        return SetParametersResult(successful=True)

    # --- one control period ----------------------------------------------------------------

    def _stamp(self) -> int:
        return convert.sim_time_nanoseconds(self.plant.step_index, self.params.time_step)

    def _publish_sample(self) -> None:
        """Publish the measurement of the current instant (and the telemetry due now)."""
        plant = self.plant
        stamp = self._stamp()
        convert.measurement_to_msg(plant.measurement().tolist(), stamp, self._msg_state)
        self._pending_stamp = stamp
        self._pub_state.publish(self._msg_state)
        convert.disturbance_to_msg(plant.last_disturbance.tolist(), stamp,
                                   self._msg_disturbance)
        self._pub_disturbance.publish(self._msg_disturbance)
        self._pub_clock.publish(convert.clock_to_msg(stamp, self._msg_clock))
        if self._period_index % self.run.profile_decimation == 0:
            self._publish_profiles(stamp)

    def _publish_profiles(self, stamp: int) -> None:
        plant = self.plant
        w_names, phi_names = self._profile_names
        self._pub_deflection.publish(convert.profile_to_msg(
            w_names, plant.w.tolist(), plant.deflection_rate().tolist(), stamp))
        self._pub_rotation.publish(convert.profile_to_msg(
            phi_names, plant.phi.tolist(), plant.phid.tolist(), stamp))
        parts = plant.energy()
        self._pub_energy.publish(convert.energy_to_msg(parts.total, parts.beam, list(parts),
                                                       stamp))
        self._pub_marker.publish(convert.link_marker(
            plant.z.tolist(), plant.w.tolist(), float(plant.hub[0]), stamp,
            self.settings.frame_id, self._msg_marker))

    def _integrate(self, command: list[float]) -> None:
        """Apply ``command`` over one control period and publish the next sample."""
        self.plant.advance(self.run.steps_per_period, command)
        self._period_index += 1
        if self._period_index >= self.run.periods:
            self._finished = True
        elif self._period_index % self._progress_every == 0:
            self.get_logger().info(f'progress: t = {self.plant.time:.6g} s ({self._period_index}'
                                   f'/{self.run.periods} periods)')
        self._publish_sample()
        if self._finished:
            self.get_logger().info(f'run finished at t = {self.plant.time:.6g} s '
                                   f'({self._period_index} periods)')

    # --- lock-step ---------------------------------------------------------------------------

    def _on_command(self, msg: JointState) -> None:
        try:
            command, stamp = convert.command_from_msg(msg)
        except convert.MalformedMessage as error:
            self._counts['refused_commands'] += 1
            self.get_logger().warn(f'refused command: {error}', throttle_duration_sec=1.0)
            return
        now = time.monotonic()
        self._last_command_wall = now
        if self._silent_reported:
            self._silent_reported = False
            self.get_logger().info('controller answering again: loop resumed')
        if self.settings.mode == 'realtime':
            self._latest_command = (command, stamp)
            return
        if stamp != self._pending_stamp or self._finished or not self._started:
            if stamp != self._pending_stamp:
                self._counts['late_commands'] += 1
            return
        self._counts['answered'] += 1
        if self._paused:
            self._latest_command = (command, stamp)
            return
        with self._lock:
            self._integrate(command)

    def _controller_present(self, subscribers: int = 1, listeners: int = 0) -> bool:
        """A controller is matched, ``subscribers`` readers on boundary_state and
        ``listeners`` on every telemetry topic (a recorder that must see everything)."""
        if (self._pub_state.get_subscription_count() < subscribers
                or self._sub_command.get_publisher_count() == 0):
            return False
        return all(pub.get_subscription_count() >= listeners
                   for pub in self._telemetry_publishers())

    def _telemetry_publishers(self) -> tuple:
        return (self._pub_disturbance, self._pub_clock, self._pub_deflection,
                self._pub_rotation, self._pub_energy, self._pub_marker)

    def _lockstep_watchdog(self) -> None:
        now = time.monotonic()
        if not self._started:
            if self._controller_present(self.settings.start_subscribers,
                                        self.settings.start_listeners):
                self._started = True
                self._last_command_wall = now
                self.get_logger().info('controller matched: starting the run')
                with self._lock:
                    self._publish_sample()
            return
        if self._finished or self._paused:
            self._last_command_wall = now
            return
        silent = now - self._last_command_wall
        if silent > self.settings.resend_interval and self._controller_present():
            # re-send (same stamp): the controller answers a re-send with its cached command
            self._counts['resends'] += 1
            self._pub_state.publish(self._msg_state)
        if silent > self.settings.controller_timeout and not self._silent_reported:
            self._silent_reported = True
            self._counts['controller_silences'] += 1
            self.get_logger().error(
                f'controller silent for {silent:.1f} s: lock-step waits at t = '
                f'{self.plant.time:.6g} s for the answer to that measurement'
                + (f' (giving up after {self.settings.give_up_timeout:g} s)'
                   if self.settings.give_up_timeout > 0 else ''))
            self._publish_diagnostics()
        if 0 < self.settings.give_up_timeout < silent:
            self._give_up = GiveUp(
                f'no command for {silent:.1f} s (give_up_timeout = '
                f'{self.settings.give_up_timeout:g} s) at t = {self.plant.time:.6g} s')
            raise self._give_up

    # --- real time -----------------------------------------------------------------------------

    def _realtime_loop(self) -> None:
        """The real-time thread: on an error (e.g. a diverged state overflowing) it logs it,
        keeps it for :func:`main` (exit status 4) and shuts the node's context down, instead
        of dying silently while the node goes on reporting a silent controller."""
        try:
            self._realtime_periods()
        except Exception as error:  # noqa: BLE001 - reported, then the process ends
            self.realtime_error = error
            self.get_logger().fatal(f'real-time loop stopped at t = {self.plant.time:.6g} s: '
                                    f'{type(error).__name__}: {error}')
            self.context.try_shutdown()

    def _realtime_periods(self) -> None:
        """Pace the periods at Tc / real_time_factor of wall time."""
        while not self._stop.is_set() and not self._controller_present(
                self.settings.start_subscribers, self.settings.start_listeners):
            time.sleep(0.02)
        self._started = True
        self.get_logger().info('controller matched: starting the run')
        self._last_command_wall = time.monotonic()
        with self._lock:
            self._publish_sample()
        deadline = time.monotonic()
        fallback_warned = False
        while not self._stop.is_set():
            deadline += self.run.control_period / self.settings.real_time_factor
            delay = deadline - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                deadline = time.monotonic()      # far behind: do not try to catch up
            if self._paused or self._finished:
                continue
            latest = self._latest_command
            silent = time.monotonic() - self._last_command_wall
            if latest is None or silent > self.settings.controller_timeout:
                command = [0.0, 0.0, 0.0]
                self._counts['fallback_periods'] += 1
                if not fallback_warned and latest is not None:
                    fallback_warned = True
                    self._counts['controller_silences'] += 1
                    self.get_logger().warn(f'no command for {silent:.2f} s: input falls back '
                                           'to zero until commands return')
            else:
                command, stamp = latest
                fallback_warned = False
                if stamp == self._pending_stamp:
                    self._counts['answered'] += 1
                else:
                    self._counts['stale_commands'] += 1
            with self._lock:
                self._integrate(command)

    # --- services and diagnostics ----------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        with self._lock:
            try:
                self.params, self.run, self.settings = build_configuration(self._pending_values)
                self.plant = Plant(self.params, self.run.initial_state(self.params),
                                   self.run.disturbance)
            except ValueError as error:        # validated on set; kept for safety
                response.success, response.message = False, str(error)
                return response
            self._profile_names = (convert.node_names('w', self.plant.z),
                                   convert.node_names('phi', self.plant.z))
            self._period_index = 0
            self._progress_every = max(1, self.run.periods // 10)
            self._finished = False
            self._latest_command = None
            self._last_command_wall = time.monotonic()
            if self._started:
                self._publish_sample()
        response.success = True
        response.message = f'reset to t = 0 ({self.run.periods} periods)'
        self.get_logger().info(response.message)
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response
                  ) -> SetBool.Response:
        if request.data:
            self._paused = True
            response.message = f'paused at t = {self.plant.time:.6g} s'
        else:
            self._paused = False
            self._last_command_wall = time.monotonic()
            latest = self._latest_command
            if (self.settings.mode == 'lockstep' and latest is not None
                    and latest[1] == self._pending_stamp and not self._finished):
                with self._lock:
                    self._integrate(latest[0])
            response.message = f'resumed at t = {self.plant.time:.6g} s'
        response.success = True
        self.get_logger().info(response.message)
        return response

    def diagnostics_values(self) -> dict[str, Any]:
        now = time.monotonic()
        mark_time, mark_steps = self._rate_mark
        steps = self.plant.step_index
        elapsed = max(now - mark_time, 1e-9)
        step_rate = (steps - mark_steps) / elapsed if steps >= mark_steps else 0.0
        self._rate_mark = (now, steps)
        self._measured_rtf = step_rate * self.params.time_step
        values: dict[str, Any] = {
            'mode': self.settings.mode,
            'sim_time_s': f'{self.plant.time:.6f}',
            'periods_done': self._period_index,
            'periods_total': self.run.periods,
            'step_rate_per_s': f'{step_rate:.1f}',
            'real_time_factor': f'{self._measured_rtf:.3f}',
            'started': self._started,
            'finished': self._finished,
            'paused': self._paused,
            'controller_silent_s': f'{now - self._last_command_wall:.2f}',
        }
        values.update(self._counts)
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        level, message = DiagnosticStatus.OK, 'running'
        if self._finished:
            message = 'finished'
        elif not self._started:
            level, message = DiagnosticStatus.WARN, 'waiting for a controller'
        elif self._paused:
            message = 'paused'
        if self._counts['refused_commands'] or self._counts['stale_commands']:
            level = DiagnosticStatus.WARN
            message += '; refused or stale commands'
        if self._silent_reported or (self.settings.mode == 'realtime' and float(
                values['controller_silent_s']) > self.settings.controller_timeout
                and not self._finished):
            level, message = DiagnosticStatus.ERROR, 'controller silent'
        self._pub_diagnostics.publish(convert.diagnostics_to_msg(
            name=topics.PLANT_NODE, hardware_id=self.get_fully_qualified_name(), level=level,
            message=message, values=values, stamp_ns=self._stamp()))

    def destroy_node(self) -> None:
        self._stop.set()
        if self._realtime_thread is not None:
            self._realtime_thread.join(timeout=1.0)
        super().destroy_node()


def main(args: list[str] | None = None) -> int:
    runtime.init(args)
    node = None
    code = 0
    try:
        node = PlantNode()
        runtime.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except GiveUp as error:
        if node is not None:
            node.get_logger().fatal(f'giving up: {error}')
        code = GIVE_UP_EXIT_CODE
    except ValueError as error:                      # bad parameter file
        print(f'plant_node: {error}', file=sys.stderr)
        code = 2
    finally:
        if node is not None:
            if node.realtime_error is not None:
                code = REALTIME_ERROR_EXIT_CODE
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == '__main__':
    sys.exit(main())
