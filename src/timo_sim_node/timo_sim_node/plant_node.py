"""Plant node ``timo_plant``: integrates the Timoshenko manipulator and publishes its boundary.

A thin shell around :mod:`timo_sim_node.core`: parameters in, :class:`~.core.Plant` stepped
once per control period, messages out through the contract (:mod:`timo_msgs_py`).

Topics (relative names, see :mod:`timo_msgs_py.topics`): publishes ``boundary_state`` (every
control period, stamped with simulation time), ``disturbance`` (the d1-d3 acting at that
instant), ``clock``, and every ``profile_decimation`` periods ``deflection_profile``,
``rotation_profile``, ``energy`` and ``link_marker``; ``diagnostics`` at 1 Hz wall time.
Subscribes to ``command``.  Services ``reset`` (std_srvs/Trigger) and ``pause``
(std_srvs/SetBool: true pauses, false resumes).

Realism options (:mod:`timo_sim_node.core.realism`; every one off by default, and then the
period does no extra work beyond a check): with a sensor model ``boundary_state`` carries the
noisy, biased, quantised, delayed measurement and ``boundary_state_true`` the exact one; with
actuator limits or lags the command reaches the plant saturated and lagged, and
``applied_command`` carries the input applied over each period (from its stamp on; in
``realtime`` mode it is published every period with or without actuator model: the answer,
a stale command or the zero fallback, as held); an event
(``events``) changes the plant's parameters at its control instant, before that instant's
measurement, is logged and published on ``events``.  The node calls the same objects as the
one-process loop, in the same order, so the graph stays bit for bit equal to it; the noise is
drawn from the seeded generator period by period as the offline loops draw it.

Modes (parameter ``mode``, read-only; ``shadow``, a twin that follows another arm, is in
:mod:`timo_sim_node.shadow_node`):

* ``lockstep`` (default): deterministic and as fast as the graph allows.  The node waits until
  a controller is matched on both topics, publishes the measurement of t_0 and integrates the
  next control period only when the command stamped with that instant arrives; commands with
  another stamp are counted as late and ignored.  If no answer comes within
  ``resend_interval`` the measurement is sent again, once per ``resend_interval`` of silence
  (a controller answers a re-send with its cached command, so re-sends never change the
  numbers; a reader that already has the stamp gets it twice, which the recorder and the live
  bridge keep once, counted); after ``controller_timeout`` of
  silence the node reports the controller as silent (log error, diagnostics ERROR) and keeps
  waiting, so that a restarted controller resumes the loop; after ``give_up_timeout`` (if > 0)
  it exits with status 3 and a clear message.
* ``realtime``: paced by the wall clock times ``real_time_factor``, once a controller is
  matched (as in lock-step, t = 0 waits for ``start_subscribers``).  Every period the latest
  command is held; a command that does not answer the latest measurement is counted as stale;
  after ``controller_timeout`` without any command the input falls back to zero with a warning.
  The periods run in the thread that spins the node (:func:`timo_msgs_py.runtime.spin` calls
  :meth:`PlantNode.on_deadline`), between its callbacks: no thread of its own, so a period
  never overlaps a callback, and in one process with the controller the answer is taken as
  soon as it is published.  How late each period started is kept (p50/p99/max in
  ``diagnostics`` and at the end of the run).

The run stops integrating after ``duration`` (the last measurement, at t = duration, is still
published and answered); ``duration`` 0 runs until the node is stopped.  The node keeps
serving until it is stopped, and ``reset`` starts the run again.

One plant, one controller: a second publisher on ``boundary_state`` or ``command`` (a second
twin started in the same namespace, a bag played into the twin) would mix two loops.  The
node checks the graph every 20 ms; when a topic has more than one publisher *and* stray
commands keep coming (commands for stamps it is not waiting for, or a second answer to the
same measurement beyond the answers to its re-sends: :data:`CONFLICT_EVIDENCE` since the
second publisher appeared), it stops with an error naming the publishing nodes and exits with
status 5.  A silent second endpoint
(a killed controller's, until its lease runs out) is not a conflict: a restarted controller
resumes the loop.

Divergence: the run ends when a value of the boundary measurement stops being finite or
exceeds ``divergence_bound`` in magnitude (SI units; default 1e6, the bound of the offline
loops, :data:`timo_offline.closed_loop.DIVERGENCE_BOUND`): the node
logs that the closed loop diverged, when and with which plant parameters, reports it in
``diagnostics`` (ERROR) and exits with status 4 (:data:`DIVERGED_EXIT_CODE`); what it
published before stays published (and recorded).

Parameter changes are validated as a whole (a refused change names the parameter and the
allowed range and leaves the running value; the callback never raises); plant, grid and run
settings take effect at the next ``reset``, ``real_time_factor`` and the time-outs at once.

Inputs announced: every ``diagnostics`` status says how the plant applies its inputs
(:data:`timo_msgs_py.topics.INPUT_HOLD_KEY`, e.g. ``held,lagged,held``: lagged where that
input's actuator time constant is > 0) beside the counts of real-time periods that did not
apply their answer (``stale_commands``, ``fallback_periods``); a recorder writes the latest
into the bag's metadata (:data:`timo_msgs_py.topics.INPUTS_METADATA_KEY`), so that a replay
(``timo calibrate``, ``timo shadow``) holds the inputs as this plant held them
(:mod:`timo_sim_node.core.input_hold`).

Wire format: the loop's messages are written as CDR bytes by :mod:`timo_msgs_py.cdr` (the
bytes rclpy would write, in one ``struct`` call) and published through
:class:`timo_msgs_py.intra.Publisher`, so in-process readers (the container's recorder) get
them without a DDS delivery; ``command`` is read raw and decoded the same way.
"""
from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass, fields
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from std_srvs.srv import SetBool, Trigger
from visualization_msgs.msg import Marker

from timo_msgs_py import convert, intra, realtime, runtime, topics
from timo_sim_node.core import Plant, PlantParameters, realism, shadow
from timo_sim_node.core.realism import Actuators, Realism, Sensor
from timo_sim_node.core.run import RunSettings
from timo_sim_node.pacing import LatenessHistogram, Schedule

MODES = ('lockstep', 'realtime', 'shadow')
GIVE_UP_EXIT_CODE = 3
#: Exit status of a plant whose closed loop diverged (state not finite or beyond the bound).
DIVERGED_EXIT_CODE = 4
#: Exit status when a second plant or controller publishes on the loop's topics.
CONFLICT_EXIT_CODE = 5
#: Stray commands, after a second publisher appeared, that make it a conflict.
CONFLICT_EVIDENCE = 5
#: Largest grid the node accepts: every check before a reset is O(N), a reset builds O(N)
#: arrays, and the profiles carry N + 1 entries every profile_decimation periods.
MAX_SEGMENTS = 10_000


def _float_range(low: float, high: float) -> list[FloatingPointRange]:
    return [FloatingPointRange(from_value=low, to_value=high, step=0.0)]


def _descriptor_range(declared: tuple[type, Any, Any] | None) -> list | None:
    """A descriptor range of a declared (int or float, low, high), or None."""
    if declared is None:
        return None
    if declared[0] is int:
        return [IntegerRange(from_value=declared[1], to_value=declared[2], step=1)]
    return _float_range(declared[1], declared[2])


def _realism_parameters() -> dict[str, tuple[Any, str, list | None]]:
    """The realism keys of :data:`timo_sim_node.core.realism.KEYS` with their ranges."""
    out: dict[str, tuple[Any, str, list | None]] = {}
    for name, (default, description) in realism.KEYS.items():
        out[name] = (default, description, _descriptor_range(realism.declared_range(name)))
    return out


def _shadow_parameters() -> dict[str, tuple[Any, str, list | None]]:
    """The shadow keys of :data:`timo_sim_node.core.shadow.KEYS` (``mode: shadow``)."""
    return {name: (default, description, _descriptor_range(declared))
            for name, (default, description, declared) in shadow.KEYS.items()}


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
    'segments': (20, f'N, finite-difference segments (2 to {MAX_SEGMENTS})',
                 [IntegerRange(from_value=2, to_value=MAX_SEGMENTS, step=1)]),
    'time_step': (0.5e-3, 'Δt, plant step, s (0 < Δt < 2/ω_max of the grid)',
                  _float_range(0.0, 1.0)),
    'hub_clamped': (False, 'hold θ fixed instead of integrating eq. (7)', None),
    'duration': (19.0, 'simulated time of a run, s (a whole number of control periods; 0: '
                 'until the node is stopped)', _float_range(0.0, 1e7)),
    'control_period': (0.5e-3, 'Tc, s: measurement published and command applied every Tc '
                       '(a whole multiple of time_step)', _float_range(0.0, 10.0)),
    'initial_shape': ('paper', "'paper' (ω = φ = z/(2l)) or 'rest'", None),
    'initial_hub_angle': (math.pi / 3 + 0.1, 'θ(0), rad', _float_range(-1e3, 1e3)),
    'disturbance': ('paper', "'paper' (eqs. 61-62) or 'zero'", None),
    'disturbance_scale': (1.0, 'factor on d1-d3 of the disturbance (>= 0; 1: as named)',
                          _float_range(0.0, 1e6)),
    'profile_decimation': (20, 'profiles, energy and marker every this many control periods',
                           [IntegerRange(from_value=1, to_value=1000000, step=1)]),
    'mode': ('lockstep', "'lockstep' (deterministic, waits for each command), 'realtime' or "
             "'shadow' (follows another arm: timo_sim_node.shadow_node)", None),
    'real_time_factor': (1.0, 'realtime mode: simulated seconds per wall second',
                         _float_range(0.001, 1000.0)),
    'busy_wait': (True, 'realtime mode: poll for the next period instead of sleeping (one '
                  'core busy; a sleeping thread here woke 50-100 µs late and ran its period '
                  'about twice as slowly from cold caches)', None),
    'answer_grace': (0.25, 'realtime mode: a period due while the answer to the previous '
                     'measurement has been on its way for less than this fraction of a control '
                     'period waits for it (the plant\'s own lateness is not charged to the '
                     'controller)', _float_range(0.0, 1.0)),
    'realtime_priority': (0, 'realtime mode: SCHED_FIFO priority (1-99) of the thread that '
                          'runs the periods, opt-in (0: normal scheduling); then the periods '
                          'are waited for by sleeping, not polling (Linux throttles a FIFO '
                          'thread to 95 % of a CPU); a warning and normal priority where it is '
                          'not permitted', [IntegerRange(from_value=0, to_value=99, step=1)]),
    'realtime_cpu': (-1, 'realtime mode: the CPU of the thread that runs the periods, every '
                     'other thread of the process (DDS) on the others (-1: off)',
                     [IntegerRange(from_value=-1, to_value=1023, step=1)]),
    'lock_memory': (False, 'realtime mode: mlockall the process for the run (a warning where '
                    'it is not permitted)', None),
    'freeze_gc': (True, 'realtime mode: gc.freeze() at the start of the run and no cyclic '
                  'garbage collection during it (its pauses outlast a period)', None),
    'controller_timeout': (2.0, 'wall s without a command before the controller is reported '
                           'silent (lockstep) or the input falls back to zero (realtime)',
                           _float_range(0.001, 3600.0)),
    'resend_interval': (0.5, 'lockstep: wall s before an unanswered measurement is re-sent',
                        _float_range(0.001, 60.0)),
    'give_up_timeout': (0.0, 'lockstep: wall s of silence after which the node exits with '
                        'status 3 (0: wait for ever)', _float_range(0.0, 1e7)),
    'frame_id': ('hub', 'frame of the link marker (the hub, rotating with θ = 0 along x)', None),
    'divergence_bound': (1e6, 'the run ends as diverged when a value of the boundary '
                         'measurement exceeds this in magnitude (SI units) or is not finite',
                         _float_range(1.0, 1e300)),
    'start_subscribers': (1, 'matched boundary_state subscribers (the controller, plus '
                          'recorders or monitors) to wait for before t = 0',
                          [IntegerRange(from_value=1, to_value=1000, step=1)]),
    'start_listeners': (0, 'matched subscribers to wait for on every telemetry topic '
                        '(disturbance, clock, profiles, energy, marker) before t = 0: 1 with '
                        'a recorder', [IntegerRange(from_value=0, to_value=1000, step=1)]),
    runtime.CPU_AFFINITY: ('', runtime.CPU_AFFINITY_DESCRIPTION, None),
    # realism (timo_sim_node.core.realism): actuator limits and lags, the sensor model, events
    **_realism_parameters(),
    # shadow mode (timo_sim_node.core.shadow): process noise, the CUSUM, inputs, calibration
    **_shadow_parameters(),
}
READ_ONLY = ('mode', 'busy_wait', runtime.CPU_AFFINITY, 'realtime_priority', 'realtime_cpu',
             'lock_memory', 'freeze_gc')
#: Parameters that take a string or a list of strings (a CPU list may also be an integer).
DYNAMIC_TYPING = (runtime.CPU_AFFINITY, realism.EVENTS)
PLANT_FIELDS = tuple(f.name for f in fields(PlantParameters))
RUN_FIELDS = tuple(f.name for f in fields(RunSettings) if f.name != 'time_step')


@dataclass(frozen=True)
class NodeSettings:
    """Settings of the node itself, validated like the cores' parameters."""

    mode: str = 'lockstep'
    real_time_factor: float = 1.0
    busy_wait: bool = True
    answer_grace: float = 0.25
    controller_timeout: float = 2.0
    resend_interval: float = 0.5
    give_up_timeout: float = 0.0
    frame_id: str = 'hub'
    divergence_bound: float = 1e6
    start_subscribers: int = 1
    start_listeners: int = 0
    cpu_affinity: str = ''
    realtime_priority: int = 0
    realtime_cpu: int = -1
    lock_memory: bool = False
    freeze_gc: bool = True

    def __post_init__(self) -> None:
        object.__setattr__(self, 'cpu_affinity', runtime.cpu_list_text(self.cpu_affinity))
        runtime.parse_cpu_list(self.cpu_affinity)
        self.levers()                           # ValueError naming a lever out of range
        if self.mode not in MODES:
            raise ValueError(f'mode = {self.mode!r} is not known: must be one of {list(MODES)}')
        for name in ('real_time_factor', 'controller_timeout', 'resend_interval'):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f'{name} = {value!r} is out of range: must be > 0')
        if not (math.isfinite(self.answer_grace) and 0.0 <= self.answer_grace <= 1.0):
            raise ValueError(f'answer_grace = {self.answer_grace!r} is out of range: must be '
                             'in [0, 1] (a fraction of the control period)')
        if not (math.isfinite(self.divergence_bound) and self.divergence_bound >= 1.0):
            raise ValueError(f'divergence_bound = {self.divergence_bound!r} is out of range: '
                             'must be >= 1')
        if not (math.isfinite(self.give_up_timeout) and self.give_up_timeout >= 0):
            raise ValueError(f'give_up_timeout = {self.give_up_timeout!r} is out of range: '
                             'must be >= 0 (0: never)')


    def levers(self) -> realtime.Levers:
        """The real-time levers of :mod:`timo_msgs_py.realtime` these settings ask for."""
        return realtime.Levers(priority=self.realtime_priority, cpu=self.realtime_cpu,
                               lock_memory=self.lock_memory, freeze_gc=self.freeze_gc)


def build_configuration(values: dict[str, Any]
                        ) -> tuple[PlantParameters, RunSettings, NodeSettings, Realism]:
    """Validate a complete set of parameter values (raises ValueError naming the culprit);
    the events are checked against the plant and the run.

    Cheap for any accepted value: the grid is checked against :data:`MAX_SEGMENTS` first, and
    the stability bound is O(N) beyond small grids.
    """
    segments = values['segments']
    if isinstance(segments, int) and not isinstance(segments, bool) and segments > MAX_SEGMENTS:
        raise ValueError(f'segments = {segments!r} is out of range: must be 2 to {MAX_SEGMENTS}')
    plant = PlantParameters(**{k: values[k] for k in PLANT_FIELDS})
    run = RunSettings(time_step=plant.time_step, **{k: values[k] for k in RUN_FIELDS})
    node = NodeSettings(**{k: values[k] for k in fields_of(NodeSettings)})
    options = Realism.from_values({k: values[k] for k in realism.KEYS})
    options.schedule(plant, run.disturbance_scale, run.control_period, run.duration)
    shadow_settings = shadow.ShadowSettings.from_values(values)
    if values['mode'] == 'shadow':
        # its calibration read (a misfit refused unless accepted): a refusal keeps the value
        shadow.check_calibration(shadow_settings)
    return plant, run, node, options


def fields_of(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in fields(cls))


class PlantNode(Node):
    """ROS shell of the plant core (see the module docstring)."""

    def __init__(self, **kwargs) -> None:
        super().__init__(topics.PLANT_NODE, **kwargs)
        for name, (default, description, value_range) in PARAMETERS.items():
            descriptor = ParameterDescriptor(description=description,
                                             read_only=name in READ_ONLY,
                                             dynamic_typing=name in DYNAMIC_TYPING)
            if value_range and isinstance(value_range[0], FloatingPointRange):
                descriptor.floating_point_range = value_range
            elif value_range:
                descriptor.integer_range = value_range
            self.declare_parameter(name, default, descriptor)
        runtime.warn_undeclared(self)
        values = {name: self.get_parameter(name).value for name in PARAMETERS}
        self.params, self.run, self.settings, self.realism = build_configuration(values)
        self._pending_values: dict[str, Any] = values
        self.add_on_set_parameters_callback(self._on_set_parameters)
        #: Exit status for runtime.run_nodes: 3 gave up on a silent controller, 4 diverged.
        self.exit_code = 0
        self._schedule = Schedule()
        if self.settings.mode == 'shadow':
            # a twin of another arm: its own endpoints and state (timo_sim_node.shadow_node)
            from timo_sim_node.shadow_node import ShadowMode
            self.busy_wait = False
            self.shadow = ShadowMode(self, values)
            return

        self.plant = Plant(self.params, self.run.initial_state(self.params),
                           self.run.disturbance_function())
        self._new_realism()
        # Load the compiled kernel before t = 0: otherwise the first period pays for it.
        self.plant.warm_up()
        self.diverged: str | None = None
        self._period_index = 0
        self._run_index = 0               # runs since start-up: each reset begins the next
        self._progress_every = self._progress_interval()
        self._pending_stamp = -1          # stamp (ns) of the measurement awaiting its answer
        self._started = False
        self._finished = False
        self._paused = False
        self._stopped = False             # on_stop: the node is going away
        self._counts = dict(answered=0, refused_commands=0, late_commands=0, stale_commands=0,
                            duplicate_commands=0, stray_commands=0, resends=0,
                            fallback_periods=0, controller_silences=0)
        self._conflict_mark: int | None = None
        #: stamp → answers still expected to re-sends of it (lock-step)
        self._resent: dict[int, int] = {}
        self._resent_at = 0.0              # monotonic time of the latest re-send
        self._last_command_wall = time.monotonic()
        self._silent_reported = False
        self._fallback_warned = False
        self._latest_command: tuple[list[float], int] | None = None
        self._rate_mark = (time.monotonic(), 0)
        self._measured_rtf = 0.0
        self._published_at = 0.0
        self._grace_from: float | None = None
        #: runtime.spin polls for this node's periods instead of sleeping (see busy_wait;
        #: never at SCHED_FIFO, which Linux would throttle)
        self.busy_wait = self.settings.busy_wait and not self.settings.levers().sleeps
        self._levers: realtime.Levers | None = None   # pulled for the real-time run under way
        self.lateness = LatenessHistogram()
        self._last_state_cdr = b''

        self._profile_layouts = self._layouts()
        self._msg_marker = Marker()
        self._pub_state = intra.Publisher(self, JointState, topics.BOUNDARY_STATE,
                                          topics.CONTROL_QOS)
        self._pub_disturbance = intra.Publisher(self, JointState, topics.DISTURBANCE,
                                                topics.CONTROL_QOS)
        self._pub_clock = intra.Publisher(self, Clock, topics.CLOCK, topics.CLOCK_QOS)
        self._pub_deflection = intra.Publisher(self, JointState, topics.DEFLECTION_PROFILE,
                                               topics.TELEMETRY_QOS)
        self._pub_rotation = intra.Publisher(self, JointState, topics.ROTATION_PROFILE,
                                             topics.TELEMETRY_QOS)
        self._pub_energy = intra.Publisher(self, JointState, topics.ENERGY, topics.TELEMETRY_QOS)
        # messages rclpy serializes (rare): plain publishers, in-process readers use DDS
        self._pub_marker = self.create_publisher(Marker, topics.LINK_MARKER,
                                                 topics.TELEMETRY_QOS)
        self._pub_diagnostics = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                      topics.DIAGNOSTICS_QOS)
        self._sub_command = self.create_subscription(JointState, topics.COMMAND,
                                                     self._on_command, topics.CONTROL_QOS,
                                                     raw=True)
        # realism: published only while those options are on (created after the loop's own
        # endpoints, so that a tool discovering the plant sees those first, as before)
        self._pub_true = intra.Publisher(self, JointState, topics.BOUNDARY_STATE_TRUE,
                                         topics.CONTROL_QOS)
        self._pub_applied = intra.Publisher(self, JointState, topics.APPLIED_COMMAND,
                                            topics.CONTROL_QOS)
        self._pub_events = self.create_publisher(JointState, topics.EVENTS,
                                                 topics.TELEMETRY_QOS)
        self.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        self.create_service(SetBool, topics.PAUSE_SERVICE, self._on_pause)
        self.create_timer(1.0, self._publish_diagnostics)
        self.create_timer(0.02, self._watchdog)
        cpus = runtime.apply_cpu_affinity(self.settings.cpu_affinity)
        if runtime.middleware_setup:
            self.get_logger().info(runtime.middleware_setup)
        self.get_logger().info(
            ('' if not cpus else f'on CPU {self.settings.cpu_affinity}: ')
            + f'{self.settings.mode} plant: N = {self.params.segments}, Δt = '
            f'{self.params.time_step} s, Tc = {self.run.control_period} s, '
            + (f'{self.run.periods} periods ({self.run.duration} s)' if self.run.periods
               else 'until stopped (duration 0)')
            + f', disturbance {self.run.disturbance!r}'
            + (f'; realism: {self._realism_summary()}' if self.realism.enabled else '')
            + '; waiting for a controller')

    # --- parameters ------------------------------------------------------------------------

    def _on_set_parameters(self, parameters: list) -> SetParametersResult:
        """Validate the change as a whole; never raises (a refusal carries the reason)."""
        try:
            candidate = dict(self._pending_values)
            for p in parameters:
                if p.name in PARAMETERS:
                    candidate[p.name] = p.value
            _, _, settings, _ = build_configuration(candidate)
        except Exception as error:  # noqa: BLE001 - a bad value must never take the node down
            return SetParametersResult(successful=False, reason=str(error))
        self._pending_values = candidate
        self.settings = settings                 # pacing and time-outs apply at once
        changed = [p.name for p in parameters
                   if p.name in PLANT_FIELDS + RUN_FIELDS or p.name in realism.KEYS]
        if changed:
            self.get_logger().info(f'{", ".join(changed)} accepted: takes effect at reset')
        return SetParametersResult(successful=True)

    # --- one control period ----------------------------------------------------------------

    def _new_realism(self) -> None:
        """The run's sensor, actuators and events (None / empty when off), from t = 0."""
        options = self.realism
        self._sensor = Sensor(options.sensor) if options.sensor.enabled else None
        self._actuators = (Actuators(options.actuator, self.params.time_step)
                           if options.actuator.enabled else None)
        self._events: dict[int, list] = {}
        for scheduled in options.schedule(self.params, self.run.disturbance_scale,
                                          self.run.control_period, self.run.duration):
            self._events.setdefault(scheduled.period, []).append(scheduled)
        self._next_event = min(self._events, default=-1)
        self._events_applied = 0

    def _realism_summary(self) -> str:
        a, s = self.realism.actuator, self.realism.sensor
        parts = []
        if any(a.limits):
            parts.append('limits (u, γ1, γ2) = ' + ', '.join(f'{b:g}' for b in a.limits))
        if any(a.time_constants):
            parts.append('lags τ = ' + ', '.join(f'{t:g}' for t in a.time_constants) + ' s')
        if s.enabled:
            parts.append(f'sensor model (noise seed {s.seed}, delay {s.delay} periods)')
        if self.realism.events:
            parts.append(f'{len(self.realism.events)} events')
        return ', '.join(parts)

    def _apply_events(self) -> None:
        """Apply the events of this control instant (before its measurement), log them and
        publish them on ``events`` (the parameters after, then before)."""
        due = self._events.pop(self._period_index)
        self._next_event = min(self._events, default=-1)
        for scheduled in due:
            realism.apply_event(self.plant, scheduled, self.run.disturbance)
        self.params = self.plant.params
        self._events_applied += len(due)
        stamp = self._stamp()
        self._pub_events.publish(convert.events_to_msg(due[-1].values(),
                                                       due[0].values_before(), stamp))
        self.get_logger().info(f'event at t = {self.plant.time:.6g} s: '
                               + '; '.join(s.description() for s in due))

    def _layouts(self) -> tuple:
        """The CDR layouts of the two profiles on this grid (names w_z…, phi_z…)."""
        return (convert.profile_layout(convert.node_names('w', self.plant.z)),
                convert.profile_layout(convert.node_names('phi', self.plant.z)))

    def _progress_interval(self) -> int:
        """A progress line per 10 % of the run (every 2000 periods when it has no end)."""
        return max(1, self.run.periods // 10) if self.run.periods else 2000

    def _stamp(self) -> int:
        return convert.sim_time_nanoseconds(self.plant.step_index, self.params.time_step)

    def _publish_sample(self) -> None:
        """Publish the measurement of the current instant (and the telemetry due now), or end
        the run as diverged if the measurement is not finite or beyond the bound."""
        plant = self.plant
        stamp = self._stamp()
        measurement = plant.measurement().tolist()
        magnitude = max(map(abs, measurement))
        if not magnitude <= self.settings.divergence_bound:       # NaN compares false
            self._diverge(magnitude)
            return
        self._pending_stamp = stamp
        sensor = self._sensor
        if sensor is not None:
            self._pub_true.publish_bytes(convert.measurement_to_cdr(measurement, stamp))
            measurement = sensor.measure(measurement)
        self._last_state_cdr = data = convert.measurement_to_cdr(measurement, stamp)
        self._published_at = time.monotonic()
        self._pub_state.publish_bytes(data)
        self._pub_disturbance.publish_bytes(
            convert.disturbance_to_cdr(plant.last_disturbance.tolist(), stamp))
        self._pub_clock.publish_bytes(convert.clock_to_cdr(stamp))
        if self._period_index % self.run.profile_decimation == 0:
            self._publish_profiles(stamp)

    def _publish_profiles(self, stamp: int) -> None:
        plant = self.plant
        w_layout, phi_layout = self._profile_layouts
        self._pub_deflection.publish_bytes(w_layout.encode(
            stamp, plant.w.tolist(), plant.deflection_rate().tolist()))
        self._pub_rotation.publish_bytes(phi_layout.encode(
            stamp, plant.phi.tolist(), plant.phid.tolist()))
        parts = plant.energy()
        self._pub_energy.publish_bytes(convert.energy_to_cdr(parts.total, parts.beam,
                                                             list(parts), stamp))
        self._pub_marker.publish(convert.link_marker(
            plant.z.tolist(), plant.w.tolist(), float(plant.hub[0]), stamp,
            self.settings.frame_id, self._msg_marker))

    def _diverge(self, magnitude: float) -> None:
        """End the run: the closed loop diverged (see the module docstring)."""
        p = self.params
        self.diverged = (
            f'closed loop diverged at t = {self.plant.time:.6g} s (period {self._period_index}):'
            f' the boundary measurement reached {magnitude:.3g} (divergence_bound = '
            f'{self.settings.divergence_bound:g}); plant: '
            + ', '.join(f'{name} = {getattr(p, name)!r}' for name in PLANT_FIELDS))
        self._finished = True
        self._schedule.stop()
        self._release_levers()
        self.exit_code = DIVERGED_EXIT_CODE
        self.get_logger().error(self.diverged)
        self._publish_diagnostics()
        runtime.stop_requested.set()

    def _integrate(self, command: list[float]) -> None:
        """Apply ``command`` over one control period and publish the next sample."""
        actuators = self._actuators
        if actuators is None:
            if self.settings.mode == 'realtime':
                # what was held: the answer, a stale command or the zero fallback
                self._pub_applied.publish_bytes(
                    convert.applied_command_to_cdr(command, self._stamp()))
            self.plant.advance(self.run.steps_per_period, command)
        else:
            stamp = self._stamp()
            applied = actuators.advance(self.plant, self.run.steps_per_period, command)
            self._pub_applied.publish_bytes(convert.applied_command_to_cdr(applied, stamp))
        self._period_index += 1
        if self._period_index == self._next_event:
            self._apply_events()
        if self.run.periods and self._period_index >= self.run.periods:
            self._finished = True
        elif self._period_index % self._progress_every == 0:
            self.get_logger().info(f'progress: t = {self.plant.time:.6g} s ({self._period_index}'
                                   + (f'/{self.run.periods}' if self.run.periods else '')
                                   + ' periods)')
        self._publish_sample()
        if self._finished and self.diverged is None:
            self._schedule.stop()
            self._release_levers()
            self.get_logger().info(self._end_of_run_summary())
            self._publish_diagnostics()

    def _end_of_run_summary(self) -> str:
        text = f'run finished at t = {self.plant.time:.6g} s ({self._period_index} periods)'
        if self.settings.mode == 'realtime':
            c = self._counts
            late = self.lateness.summary_us()
            text += (f': {c["stale_commands"]} stale commands ('
                     f'{100 * c["stale_commands"] / max(self._period_index, 1):.3f} % of the '
                     f'periods), {c["fallback_periods"]} periods on zero-input fallback; '
                     f'period start lateness p50 {late["p50"]:.0f} µs, p99 {late["p99"]:.0f} µs,'
                     f' max {late["max"]:.0f} µs')
            if self._schedule.restarts:
                text += (f'; the schedule restarted {self._schedule.restarts} times after a '
                         f'stall, {self._schedule.skipped_s:.3f} s of wall time given up')
        return text

    def _start_run(self) -> None:
        self._started = True
        self._last_command_wall = time.monotonic()
        self.get_logger().info('controller matched: starting the run')
        if self.settings.mode == 'realtime':
            self._pull_levers()                # before t = 0 (mlockall takes a while)
        self._publish_sample()
        self._publish_diagnostics()            # the run's span, from its first sample
        if self.settings.mode == 'realtime' and not self._finished:
            self._schedule.start(time.monotonic(), self._interval())

    def _pull_levers(self) -> None:
        """The real-time levers for the thread that runs the periods (this one: the periods
        run between this thread's callbacks), once per run."""
        if self._levers is not None:
            return
        self._levers = self.settings.levers()
        applied, warnings = realtime.apply(self._levers)
        for warning in warnings:
            self.get_logger().warning(warning)
        if applied:
            self.get_logger().info('real time: ' + '; '.join(applied))

    def _release_levers(self) -> None:
        if self._levers is not None:
            realtime.release(self._levers)
            self._levers = None

    def published_counts(self) -> dict[str, int]:
        """Samples of this run on each periodic plant topic (:data:`topics.CADENCE`), derived
        from the period index: the measurement of every instant from t = 0 to the latest
        (not one that diverged), the profiles of every ``profile_decimation``-th of them, an
        applied input per integrated period (actuators), an exact measurement per measurement
        (sensor model).  What a recorder checks its bag against (:func:`topics.published_key`
        in ``diagnostics``)."""
        done = self._period_index
        samples = 0 if not self._started else done + (0 if self.diverged else 1)
        profiles = 0 if not samples else (samples - 1) // self.run.profile_decimation + 1
        counts = {topics.BOUNDARY_STATE: samples, topics.DISTURBANCE: samples,
                  topics.CLOCK: samples}
        counts.update(dict.fromkeys((topics.DEFLECTION_PROFILE, topics.ROTATION_PROFILE,
                                     topics.ENERGY, topics.LINK_MARKER), profiles))
        if self._sensor is not None:
            counts[topics.BOUNDARY_STATE_TRUE] = samples
        if self._actuators is not None or self.settings.mode == 'realtime':
            counts[topics.APPLIED_COMMAND] = done
        return counts

    def _interval(self) -> float:
        return self.run.control_period / self.settings.real_time_factor

    # --- commands ------------------------------------------------------------------------------

    def _on_command(self, data: bytes) -> None:
        try:
            command, stamp = convert.command_from_cdr(data)
        except convert.MalformedMessage as error:
            self._counts['refused_commands'] += 1
            self.get_logger().warn(f'refused command: {error}', throttle_duration_sec=1.0)
            return
        self._last_command_wall = time.monotonic()
        if self._silent_reported:
            self._silent_reported = False
            self.get_logger().info('controller answering again: loop resumed')
        if self.settings.mode == 'realtime':
            latest = self._latest_command
            if latest is not None and latest[1] == stamp:
                self._counts['duplicate_commands'] += 1      # no re-sends in real time
                self._counts['stray_commands'] += 1
            self._latest_command = (command, stamp)
            return
        if stamp != self._pending_stamp or self._finished or not self._started:
            if stamp != self._pending_stamp:
                self._counts['late_commands'] += 1
                # an answer to a re-send of a measurement already integrated is expected;
                # any other is stray (a second controller's)
                left = self._resent.get(stamp, 0)
                if left:
                    self._resent[stamp] = left - 1
                else:
                    self._counts['stray_commands'] += 1
            return
        self._counts['answered'] += 1
        if self._paused:
            self._latest_command = (command, stamp)
            return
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
                self._pub_rotation, self._pub_energy, self._pub_marker, self._pub_true,
                self._pub_applied, self._pub_events)

    def _second_publisher(self) -> str | None:
        """The error text if another node publishes on boundary_state or command and stray
        commands show it is live (module docstring), else None."""
        for topic in (self._pub_state.topic, self._sub_command.topic_name):
            if self.count_publishers(topic) > 1:
                break
        else:
            self._conflict_mark = None
            return None
        stray = self._counts['stray_commands']
        if self._conflict_mark is None:
            self._conflict_mark = stray
            return None
        if stray - self._conflict_mark < CONFLICT_EVIDENCE:
            return None
        nodes = sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                       for i in self.get_publishers_info_by_topic(topic))
        return (f'{len(nodes)} publishers on {topic} ({", ".join(nodes)}) and '
                f'{stray - self._conflict_mark} stray commands: a second plant or controller '
                '(another twin in this namespace, or a bag played into it) would mix two '
                'loops; stopping')

    def _watchdog(self) -> None:
        """Every 20 ms: refuse a second plant or controller; start the run once a controller
        is matched; lock-step: re-send an unanswered measurement, report a silent controller,
        give up; real time: warn when the input falls back to zero."""
        now = time.monotonic()
        if not self.exit_code:
            conflict = self._second_publisher()
            if conflict is not None:
                self.exit_code = CONFLICT_EXIT_CODE
                self._finished = True
                self._schedule.stop()
                self.get_logger().error(conflict)
                runtime.stop_requested.set()
                return
        if not self._started:
            if self._controller_present(self.settings.start_subscribers,
                                        self.settings.start_listeners):
                self._start_run()
            return
        if self._finished or self._paused:
            self._last_command_wall = now
            return
        silent = now - self._last_command_wall
        if self.settings.mode == 'realtime':
            return
        interval = self.settings.resend_interval
        if (silent > interval and now - self._resent_at > interval
                and self._controller_present()):
            # re-send (same stamp), once per interval of silence: the controller answers a
            # re-send with its cached command
            self._resent_at = now
            self._counts['resends'] += 1
            self._resent[self._pending_stamp] = self._resent.get(self._pending_stamp, 0) + 1
            if len(self._resent) > 64:                     # only the recent ones matter
                self._resent.pop(next(iter(self._resent)))
            self._pub_state.publish_bytes(self._last_state_cdr)
        if silent > self.settings.controller_timeout and not self._silent_reported:
            self._silent_reported = True
            self._counts['controller_silences'] += 1
            self.get_logger().error(
                f'controller silent for {silent:.1f} s: lock-step waits at t = '
                f'{self.plant.time:.6g} s for the answer to that measurement'
                + (f' (giving up after {self.settings.give_up_timeout:g} s)'
                   if self.settings.give_up_timeout > 0 else ''))
            self._publish_diagnostics()
        if 0 < self.settings.give_up_timeout < silent and not self.exit_code:
            self.exit_code = GIVE_UP_EXIT_CODE
            self.get_logger().error(
                f'giving up: no command for {silent:.1f} s (give_up_timeout = '
                f'{self.settings.give_up_timeout:g} s) at t = {self.plant.time:.6g} s')
            runtime.stop_requested.set()

    # --- real time (runtime.Paced) -----------------------------------------------------------

    def next_deadline(self) -> float | None:
        """When the next real-time period is due (monotonic s); None in lock-step, before the
        start, while paused and after the end.  A period whose predecessor's measurement went
        out late (the plant fell behind its schedule) waits up to ``answer_grace`` periods
        after that publication for the controller's answer."""
        due = self._schedule.due
        if due is None:
            return None
        latest = self._latest_command
        if latest is None or latest[1] != self._pending_stamp:
            # the answer may already be queued behind the events of a stall (the process was
            # preempted, the machine stalled): give the executor answer_grace of a period from
            # when the period was found due, or from the measurement's publication
            now = time.monotonic()
            if due <= now and self._grace_from is None:
                self._grace_from = now
            start = max(self._published_at, self._grace_from or 0.0)
            grace_end = start + self.settings.answer_grace * self._interval()
            return due if due >= grace_end else grace_end
        return due

    def on_deadline(self, now: float) -> None:
        """Run the real-time period that is due: the latest command held (stale if it does not
        answer the latest measurement; zero after ``controller_timeout`` of silence)."""
        self.lateness.add(self._schedule.advance(now, self._interval()))
        self._grace_from = None
        latest = self._latest_command
        silent = now - self._last_command_wall
        if latest is None or silent > self.settings.controller_timeout:
            command = [0.0, 0.0, 0.0]
            self._counts['fallback_periods'] += 1
            if not self._fallback_warned and latest is not None:
                self._fallback_warned = True
                self._counts['controller_silences'] += 1
                self.get_logger().warn(f'no command for {silent:.2f} s: input falls back to '
                                       'zero until commands return')
        else:
            command, stamp = latest
            self._fallback_warned = False
            if stamp == self._pending_stamp:
                self._counts['answered'] += 1
            else:
                self._counts['stale_commands'] += 1
        self._integrate(command)

    # --- services and diagnostics ----------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        try:
            params, run, settings, options = build_configuration(self._pending_values)
            plant = Plant(params, run.initial_state(params), run.disturbance_function())
        except Exception as error:  # noqa: BLE001 - validated on set; kept for safety
            response.success, response.message = False, str(error)
            return response
        if self._started:
            self._publish_diagnostics()        # the span of the run that ends here
            self._run_index += 1
        self.params, self.run, self.settings, self.realism = params, run, settings, options
        self.plant = plant
        self._new_realism()
        self._profile_layouts = self._layouts()
        self._period_index = 0
        self._progress_every = self._progress_interval()
        self._finished = False
        self.diverged = None
        self._latest_command = None
        self._last_command_wall = time.monotonic()
        self._schedule.stop()
        self._schedule.restarts, self._schedule.skipped_s = 0, 0.0
        if self._started:
            self._publish_sample()
            self._publish_diagnostics()        # the span of the new run
            if self.settings.mode == 'realtime' and not self._paused:
                self._pull_levers()
                self._schedule.start(time.monotonic(), self._interval())
        response.success = True
        response.message = (f'reset to t = 0 ({self.run.periods} periods)' if self.run.periods
                            else 'reset to t = 0 (until stopped)')
        self.get_logger().info(response.message)
        return response

    def _on_pause(self, request: SetBool.Request, response: SetBool.Response
                  ) -> SetBool.Response:
        if request.data:
            self._paused = True
            self._schedule.stop()
            response.message = f'paused at t = {self.plant.time:.6g} s'
        else:
            self._paused = False
            self._last_command_wall = time.monotonic()
            latest = self._latest_command
            if self.settings.mode == 'realtime':
                if self._started and not self._finished:
                    self._schedule.start(time.monotonic(), self._interval())
            elif (latest is not None and latest[1] == self._pending_stamp
                  and not self._finished):
                self._integrate(latest[0])
            response.message = f'resumed at t = {self.plant.time:.6g} s'
        response.success = True
        self.get_logger().info(response.message)
        return response

    def on_stop(self) -> None:
        """The node is being stopped (:func:`timo_msgs_py.runtime.stopping`): a final status
        with ``stopped`` true, so that a recorder knows the span of a run that had not finished
        is final.  (A shadow twin runs no run of its own: nothing to announce.)"""
        if self.settings.mode == 'shadow':
            return
        self._release_levers()
        self._stopped = True
        self._publish_diagnostics()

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
            'stopped': self._stopped,
            'diverged': self.diverged or '',
            'controller_silent_s': f'{now - self._last_command_wall:.2f}',
        }
        values.update(self._counts)         # stale_commands, fallback_periods among them
        values[topics.INPUT_HOLD_KEY] = topics.input_hold_text(
            tau > 0.0 for tau in self.realism.actuator.time_constants)
        values[topics.RUN_INDEX_KEY] = self._run_index
        values[topics.CONTROL_PERIOD_KEY] = round(self.run.control_period * 1e9)
        values[topics.PROFILE_DECIMATION_KEY] = self.run.profile_decimation
        for topic, count in self.published_counts().items():
            values[topics.published_key(topic)] = count
        actuators = self._actuators
        if actuators is not None:
            values['saturated_periods'] = actuators.saturated_periods
            for name, count in zip(convert.COMMAND_NAMES, actuators.saturated, strict=True):
                values[f'saturated_periods_{name}'] = count
        if self.realism.events:
            values['events_applied'] = self._events_applied
        if self.settings.mode == 'realtime':
            late = self.lateness.summary_us()
            stale = self._counts['stale_commands'] / max(self._period_index, 1)
            values.update(lateness_p50_us=late['p50'], lateness_p99_us=late['p99'],
                          lateness_max_us=late['max'], stale_fraction=f'{stale:.6f}',
                          schedule_restarts=self._schedule.restarts,
                          schedule_skipped_s=f'{self._schedule.skipped_s:.6f}')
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
        if self.diverged:
            level, message = DiagnosticStatus.ERROR, 'diverged'
        self._pub_diagnostics.publish(convert.diagnostics_to_msg(
            name=topics.PLANT_NODE, hardware_id=self.get_fully_qualified_name(), level=level,
            message=message, values=values, stamp_ns=self._stamp()))


def main(args: list[str] | None = None) -> int:
    """``plant_node [--ros-args ...]``: 0 after SIGINT/SIGTERM, 2 for refused parameters, 3
    after ``give_up_timeout``, 4 when the closed loop diverged."""
    return runtime.run_nodes(lambda: [PlantNode()], args, name=topics.PLANT_NODE)


if __name__ == '__main__':
    sys.exit(main())
