"""ROS 2 shell of the boundary robust adaptive controller (eqs. 8-27): node ``timo_controller``.

The mathematics lives in :mod:`timo_controller_node.core` (no ROS there); this module only owns
parameters, topics and the bookkeeping that makes the ROS loop equal the in-process loop bit
for bit. Topic names, QoS profiles and field orders come from :mod:`timo_msgs_py` (all names
relative, so ``-r __ns:=/arm2`` moves the node with its twin).

Topics
    * subscribes ``boundary_state`` (sensor_msgs/JointState, MEASUREMENT_READER_QOS): the
      measurement θ, θ̇, ω(l), ω̇(l), ω'(l), ω̇'(l), φ(l), φ̇(l), φ'(l), φ̇'(l), stamped in
      simulation time;
    * publishes ``command`` (sensor_msgs/JointState, CONTROL_QOS): (u, γ1, γ2) as effort, one per
      answered measurement and stamped with that measurement's stamp;
    * publishes ``controller_state`` (sensor_msgs/JointState, CONTROL_QOS): the estimates used
      for that command, i.e. *before* the sample's adaptive step (K̂, M̂, EÎ, Ĵ, Îh, D̂1-3), then
      e, ζ1, ζ2, ζ3; same stamp as the command;
    * publishes ``diagnostics`` (diagnostic_msgs/DiagnosticArray, DIAGNOSTICS_QOS) once a second
      of wall time (steady clock, also under ``use_sim_time``): counters, the last answered stamp
      and θd; level WARN if a measurement was refused since the previous report.

Parameters (section ``timo_controller: ros__parameters:`` of ``paper_scenario.yaml``)
    Exactly the fields of :class:`~timo_controller_node.core.gains.ControllerGains`, defaults
    from its defaults: gains ``k1``-``k5``; adaptation gains ``adaptation_gain1/2`` (diagonals
    of Γ1, Γ2, double arrays of 2); leakages ``chi1``-``chi3``, ``iota1``-``iota3``;
    ``theta_desired``; initial estimates ``k_hat0`` … ``d3_hat0``; ``control_period`` and
    ``link_length`` (read only); ``project_inertia_estimates``. Every change is validated by
    building a candidate ``ControllerGains`` in the on-set callback; a refused change keeps the
    running gains and returns the ``ValueError`` text (parameter, value, allowed range) as the
    reason. Accepted changes are swapped in by the *post*-set callback, which rclpy calls only
    after every on-set callback accepted and the values were stored, so the running gains never
    differ from what ``get_parameters`` reports. Gains and θd act from the next measurement on;
    initial estimates act at the next reset of the estimates.

Start (``start_subscribers``, read only, default 1)
    The first measurement is answered only once ``command`` has that many matched
    subscribers, so that a recorder or monitor started with the loop hears every command.
    Until then the latest measurement is held, and answered as soon as they are matched
    (checked on every measurement and every 20 ms): the plant does not have to re-send it,
    so a recorder started first sees each stamp once.

Open loop (``open_loop``, read only, default false)
    Every measurement is answered with u = γ1 = γ2 = 0 and the estimates stay at their initial
    values, as in the one-process open-loop run; e and ζ are still published.

Idempotence and order (a lock-step plant re-sends a measurement whose answer did not arrive)
    * stamp == last answered stamp: a re-send; the cached command and controller_state are
      published again unchanged and the adaptive laws are *not* advanced again;
    * stamp == 0 < last answered stamp: the plant was reset (it starts again at t = 0); the
      estimates go back to ``initial_state(gains)`` (logged, counted), then it is answered;
    * any other stamp < last, or a stamp more than ``max_stamp_jump`` seconds ahead of the last
      one: not the plant's next measurement (a stray or foreign publisher, a bag replayed into
      the twin); refused, counted and warned about, the estimates untouched;
    * a malformed measurement (wrong names or lengths, NaN, infinity) is refused: counted,
      warned about (throttled), not answered, and the estimates are left untouched.

One plant, one controller: a second publisher on ``boundary_state`` or ``command`` (a second
twin in the same namespace, ``timo play`` into a live twin) would mix two loops.  The node
checks the graph every 20 ms; when a topic has more than one publisher *and* stray
measurements keep coming (:data:`CONFLICT_EVIDENCE` refused since the second publisher
appeared), it stops answering, logs an error naming the publishing nodes and exits with
status 5 (:data:`CONFLICT_EXIT_CODE`).  A silent second endpoint (what a killed process
leaves in the graph until its lease runs out) is not a conflict, so a restarted controller
or plant resumes the loop.

A command that comes out non-finite (the estimates overflowed) is not published: the error
says the closed loop diverged and the node exits with status 4.

Controller plug-ins (``controller``, read only, default ``paper``)
    The spec of :mod:`timo_controller_node.plugins` (a short name of the ``timo.controllers``
    entry points, ``package.module:Class`` or ``path/to/file.py:Class``), loaded before
    anything else: a spec that does not load stops the node at start (status 2, one line).
    ``paper`` runs the laws above with the parameters above.  Any other plug-in gets
    ``control_period`` (read only) and its own parameters, declared with their defaults,
    description, unit and bounds (``ros2 param describe``); a change is validated (a finite
    float within the bounds; a refusal names the rule and keeps the running value) and acts at
    the next reset of the plant (stamp 0), when a new instance is made.  The paper's gains in
    the params file are ignored then (one file serves every controller).  Each measurement
    is answered with the plug-in's ``step`` and ``controller_state`` carries its ``state()``
    (names of the first call).  A plug-in that raises, returns the wrong shape or a command
    that is not finite: a zero command (a safe input) is published for that stamp, the error
    with the stamp is logged and diagnostics go to ERROR with it (``controller_state`` gets
    nothing for that stamp); the node answers nothing more until the plant is reset (a
    measurement of t = 0), and stays up.  ``failure`` holds the reason (what ``timo twin``
    reports, exit status 6).

Wire format: ``boundary_state`` is read raw and decoded by :mod:`timo_msgs_py.cdr` (one
``struct`` call; other layouts fall back to a full deserialization with the same checks), and
``command`` / ``controller_state`` are published as CDR bytes through
:class:`timo_msgs_py.intra.Publisher`.

Run: ``ros2 run timo_controller_node controller_node --ros-args --params-file
paper_scenario.yaml`` (or ``python -m timo_controller_node.controller_node``).
"""
from __future__ import annotations

import dataclasses
import math
import sys
from collections.abc import Iterable

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import (
    FloatingPointRange,
    IntegerRange,
    ParameterDescriptor,
    SetParametersResult,
)
from rclpy.clock import Clock, ClockType
from rclpy.node import Node
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState

from timo_controller_node import plugins
from timo_controller_node.core.gains import ControllerGains
from timo_controller_node.core.laws import initial_state, update
from timo_msgs_py import cdr, convert, intra, runtime, topics

#: Exit status when the closed loop diverged (a non-finite command).
DIVERGED_EXIT_CODE = 4
#: Exit status when a second plant or controller publishes on the loop's topics.
CONFLICT_EXIT_CODE = 5
#: Stray messages, after a second publisher appeared, that make it a conflict.
CONFLICT_EVIDENCE = 5

#: Strictly positive parameters: the ROS range is inclusive, so it starts at 0 and the on-set
#: callback refuses 0 itself (ControllerGains validation).
_POSITIVE = FloatingPointRange(from_value=0.0, to_value=math.inf, step=0.0)

#: name → (description with units and equation, range or None, read_only).
_PARAMETERS: dict[str, tuple[str, FloatingPointRange | None, bool]] = {
    'k1': ('k1, feedback gain on ζ1 in the tip force u (eq. 11), N s/m; > 0', _POSITIVE, False),
    'k2': ('k2, feedback gain on ζ3 in the hub torque γ1 (eq. 12), N m s/rad; > 0',
           _POSITIVE, False),
    'k3': ('k3, feedback gain on e in the hub torque γ1 (eq. 12), N m/rad; > 0',
           _POSITIVE, False),
    'k4': ('k4, feedback gain on θ̇ in the hub torque γ1 (eq. 12), N m s/rad; > 0',
           _POSITIVE, False),
    'k5': ('k5, feedback gain on ζ2 in the tip torque γ2 (eq. 13), N m s/rad; > 0',
           _POSITIVE, False),
    'adaptation_gain1': ('Γ1, diagonal of the adaptation gain of P̂1 = [K̂, M̂] (eq. 22), '
                         '2 entries, each > 0', None, False),
    'adaptation_gain2': ('Γ2, diagonal of the adaptation gain of P̂2 = [EÎ, Ĵ] (eq. 24), '
                         '2 entries, each > 0', None, False),
    'chi1': ('χ1, leakage of the P̂1 law (eq. 22), 1/s; > 0', _POSITIVE, False),
    'chi2': ('χ2, leakage of the P̂2 law (eq. 24), 1/s; > 0', _POSITIVE, False),
    'chi3': ('χ3, leakage of the Îh law (eq. 23), 1/s; > 0', _POSITIVE, False),
    'iota1': ('ι1, leakage of the D̂1 observer (eq. 25), 1/s; > 0', _POSITIVE, False),
    'iota2': ('ι2, leakage of the D̂2 observer (eq. 26), 1/s; > 0', _POSITIVE, False),
    'iota3': ('ι3, leakage of the D̂3 observer (eq. 27), 1/s; > 0', _POSITIVE, False),
    'theta_desired': ('θd, desired hub angle (eq. 14), rad; finite; acts from the next sample',
                      None, False),
    'k_hat0': ('K̂(0), initial shear stiffness estimate (eq. 22), N; acts at the next reset',
               None, False),
    'm_hat0': ('M̂(0), initial tip mass estimate (eq. 22), kg; acts at the next reset',
               None, False),
    'ei_hat0': ('EÎ(0), initial bending stiffness estimate (eq. 24), N m²; acts at the next '
                'reset', None, False),
    'j_hat0': ('Ĵ(0), initial tip inertia estimate (eq. 24), kg m²; acts at the next reset',
               None, False),
    'ih_hat0': ('Îh(0), initial hub inertia estimate (eq. 23), kg m²; acts at the next reset',
                None, False),
    'd1_hat0': ('D̂1(0), initial bound on |d1| (eq. 25), N; acts at the next reset',
                None, False),
    'd2_hat0': ('D̂2(0), initial bound on |d2| (eq. 26), N m; acts at the next reset',
                None, False),
    'd3_hat0': ('D̂3(0), initial bound on |d3| (eq. 27), N m; acts at the next reset',
                None, False),
    'control_period': ('Tc, control period: the adaptive laws (22)-(27) advance by one forward '
                       'Euler step of Tc per measurement, s; > 0; read only', _POSITIVE, True),
    'link_length': ('l, link length in ẏ(l) = ω̇(l) + l θ̇ inside ζ1 (eq. 8), m; known '
                    'geometry, not estimated; > 0; read only', _POSITIVE, True),
    'project_inertia_estimates': ('clamp M̂ and Ĵ at >= 0 after each step (not in the paper, '
                                  'SPEC.md)', None, False),
}


def _parameter_value(gains: ControllerGains, name: str) -> object:
    value = getattr(gains, name)
    return list(value) if isinstance(value, tuple) else value


def gains_with(gains: ControllerGains, parameters: Iterable[Parameter]) -> ControllerGains:
    """A validated copy of ``gains`` with the given ROS parameters applied.

    :raises ValueError: from :class:`ControllerGains`, naming the parameter, value and range.
    """
    changes = {p.name: p.value for p in parameters if p.name in _PARAMETERS}
    for name in ('adaptation_gain1', 'adaptation_gain2'):
        if name in changes:
            changes[name] = tuple(changes[name])
    return dataclasses.replace(gains, **changes) if changes else gains


_ZERO_COMMAND = (0.0, 0.0, 0.0)


class ControllerNode(Node):
    """Thin shell: parameters → ControllerGains; boundary_state → ``update`` → command."""

    def __init__(self, **kwargs) -> None:
        super().__init__(topics.CONTROLLER_NODE, **kwargs)
        assert set(_PARAMETERS) == {f.name for f in dataclasses.fields(ControllerGains)}
        self._spec = self.declare_parameter('controller', plugins.PAPER, ParameterDescriptor(
            description='the controller: a short name of the timo.controllers entry points '
            '(paper, ...), package.module:Class or path/to/file.py:Class '
            '(timo_controller_node.plugins); read only', read_only=True)).value
        # A spec that does not load raises PluginError (a ValueError): the node does not start.
        cls = plugins.load_controller(self._spec)
        self._plugin: plugins.Controller | None = None
        self._plugin_specs: dict[str, plugins.ParameterSpec] = {}
        #: The reason a plug-in failed (None while it runs): timo twin reports it.
        self.failure: str | None = None
        defaults = ControllerGains()
        if issubclass(cls, plugins.PaperController):
            declared = self.declare_parameters('', [
                (name, _parameter_value(defaults, name), ParameterDescriptor(
                    description=description, read_only=read_only,
                    floating_point_range=[] if fp_range is None else [fp_range]))
                for name, (description, fp_range, read_only) in _PARAMETERS.items()
            ])
            # A bad value in the params file raises here (ValueError): the node does not start.
            self._gains = gains_with(defaults, declared)
        else:
            period = self.declare_parameter('control_period', defaults.control_period,
                                            ParameterDescriptor(
                description=_PARAMETERS['control_period'][0].replace(
                    'the adaptive laws (22)-(27) advance by one forward Euler step of Tc per '
                    'measurement', "the plug-in's period argument"),
                read_only=True, floating_point_range=[_POSITIVE])).value
            self._gains = dataclasses.replace(defaults, control_period=period)
            self._plugin_specs = plugins.parameter_specs(cls, self._spec)
            values = {}
            for name, spec in self._plugin_specs.items():
                values[name] = self.declare_parameter(name, spec.default, ParameterDescriptor(
                    description=spec.text(), floating_point_range=_plugin_range(spec))).value
            # finite and within the bounds, or the node does not start (ValueError)
            self._plugin = plugins.Controller(self._spec, values, period, cls)
            self._plugin_values = dict(self._plugin.params)
            self._state_layout: cdr.JointStateLayout | None = None
        self._start_subscribers = self.declare_parameter(
            'start_subscribers', 1, ParameterDescriptor(
                description='matched command subscribers (the plant, plus recorders or '
                'monitors) to wait for before answering the first measurement; until then '
                'the latest measurement is held and answered once they are matched',
                read_only=True,
                integer_range=[IntegerRange(from_value=1, to_value=1000, step=1)])).value
        self._start_listeners = self.declare_parameter(
            'start_listeners', 0, ParameterDescriptor(
                description='matched controller_state subscribers (a recorder) to wait for '
                'before answering the first measurement', read_only=True,
                integer_range=[IntegerRange(from_value=0, to_value=1000, step=1)])).value
        self._ready = False
        #: The latest measurement that came before the start condition held (its CDR bytes).
        self._held: bytes | None = None
        self._open_loop = self.declare_parameter(
            'open_loop', False, ParameterDescriptor(
                description='answer every measurement with u = γ1 = γ2 = 0 and leave the '
                'estimates at their initial values (the paper\'s open-loop run, figs. 2-3)',
                read_only=True)).value
        self._max_jump_ns = round(1e9 * self.declare_parameter(
            'max_stamp_jump', 1.0, ParameterDescriptor(
                description='s: a measurement stamped more than this ahead of the last one is '
                'not the plant\'s next one and is refused', read_only=True,
                floating_point_range=[FloatingPointRange(from_value=0.0, to_value=1e6,
                                                         step=0.0)])).value)
        cpu_affinity = runtime.declare_cpu_affinity(self)
        if self._plugin is None:
            runtime.warn_undeclared(self)
        else:
            _warn_undeclared_but_gains(self)
        if runtime.apply_cpu_affinity(cpu_affinity):
            self.get_logger().info(f'on CPU {cpu_affinity}')
        if runtime.middleware_setup:
            self.get_logger().info(runtime.middleware_setup)
        self.add_on_set_parameters_callback(self._validate_parameters)
        self.add_post_set_parameters_callback(self._apply_parameters)

        self._state = initial_state(self._gains)
        self._last_stamp_ns: int | None = None
        self._answered = 0
        self._refused = 0
        self._out_of_order = 0
        self._refused_at_last_report = 0
        self._resends = 0
        self._resets = 0
        self._deferred = 0
        #: Exit status for runtime.run_nodes (4 diverged, 5 a second plant or controller).
        self.exit_code = 0
        self._stopped = False
        self._conflict_mark: int | None = None
        # The last answer's bytes: what a re-send gets again.
        self._command_cdr = b''
        self._state_cdr = b''

        self._command_pub = intra.Publisher(self, JointState, topics.COMMAND, topics.CONTROL_QOS)
        self._state_pub = intra.Publisher(self, JointState, topics.CONTROLLER_STATE,
                                          topics.CONTROL_QOS)
        self._diagnostics_pub = self.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                      topics.DIAGNOSTICS_QOS)
        self._measurement_sub = self.create_subscription(
            JointState, topics.BOUNDARY_STATE, self._on_measurement,
            topics.MEASUREMENT_READER_QOS, raw=True)
        # Wall time on purpose: with use_sim_time a paused or lock-stepped plant must not stop
        # the health report.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._diagnostics_timer = self.create_timer(1.0, self._publish_diagnostics,
                                                    clock=steady)
        self.create_timer(0.02, self._check_graph, clock=steady)
        if self._plugin is None:
            self.get_logger().info(
                f'controller ready: Tc = {self._gains.control_period} s, '
                f'θd = {self._gains.theta_desired} rad')
        else:
            self.get_logger().info(
                f'controller {self._spec!r} ready: Tc = {self._gains.control_period} s, '
                + ', '.join(f'{k} = {v!r}' for k, v in self._plugin_values.items()))

    @property
    def gains(self) -> ControllerGains:
        """The running gains (frozen)."""
        return self._gains

    # --- parameters ------------------------------------------------------------------------

    def _validate_parameters(self, parameters: list[Parameter]) -> SetParametersResult:
        """On-set callback: accept only if the changed gains construct; store nothing here."""
        if self._plugin is not None:
            for p in parameters:
                if p.name in self._plugin_specs:
                    try:
                        self._plugin_specs[p.name].check(p.value)
                    except ValueError as exc:
                        return SetParametersResult(successful=False, reason=str(exc))
            return SetParametersResult(successful=True)
        try:
            gains_with(self._gains, parameters)
        except (ValueError, TypeError) as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        return SetParametersResult(successful=True)

    def _apply_parameters(self, parameters: list[Parameter]) -> None:
        """Post-set callback: the change passed validation and is stored; swap the gains in."""
        if self._plugin is not None:
            self._plugin_values.update({p.name: float(p.value) for p in parameters
                                        if p.name in self._plugin_specs})
            self.get_logger().info(
                'parameters changed (they act at the next reset of the plant): '
                + ', '.join(f'{p.name} = {p.value!r}' for p in parameters))
            return
        self._gains = gains_with(self._gains, parameters)
        self.get_logger().info(
            'parameters changed: ' + ', '.join(f'{p.name} = {p.value!r}' for p in parameters))

    # --- hot path ----------------------------------------------------------------------------

    def _on_measurement(self, data: bytes) -> None:
        if self._stopped:
            return
        if self._plugin is not None:
            self._on_measurement_plugin(data)
            return
        try:
            measurement, stamp_ns = convert.measurement_from_cdr(data)
        except convert.MalformedMessage as exc:
            self._refused += 1
            self.get_logger().warning(f'refused measurement: {exc}', throttle_duration_sec=5.0)
            return
        if not self._ready:
            if not self._start_condition():
                self._deferred += 1
                self._held = data
                return
            self._ready = True
            self._held = None
        last = self._last_stamp_ns
        if last is not None:
            if stamp_ns == last:
                self._resends += 1
                self._command_pub.publish_bytes(self._command_cdr)
                self._state_pub.publish_bytes(self._state_cdr)
                return
            if stamp_ns == 0:
                self._reset_estimates(last)
            elif stamp_ns < last or stamp_ns - last > self._max_jump_ns:
                self._out_of_order += 1
                self.get_logger().warning(
                    f'refused measurement stamped {stamp_ns * 1e-9:.6f} s after '
                    f'{last * 1e-9:.6f} s: not the plant\'s next measurement (a stray or '
                    'foreign publisher?)', throttle_duration_sec=5.0)
                return
        gains = self._gains
        state = self._state
        command, new_state, errors = update(state, measurement, gains, gains.control_period)
        if self._open_loop:
            command, new_state = _ZERO_COMMAND, state
        elif not (math.isfinite(command[0]) and math.isfinite(command[1])
                  and math.isfinite(command[2])):
            self._stop(DIVERGED_EXIT_CODE,
                       f'closed loop diverged at t = {stamp_ns * 1e-9:.6f} s: the command is '
                       f'not finite (u, γ1, γ2 = {tuple(command)}, e = {errors[0]!r})')
            return
        self._command_cdr = data = convert.command_to_cdr(command, stamp_ns)
        self._command_pub.publish_bytes(data)
        self._state_cdr = data = convert.controller_state_to_cdr(state, errors, stamp_ns)
        self._state_pub.publish_bytes(data)
        self._state = new_state
        self._last_stamp_ns = stamp_ns
        self._answered += 1

    def _on_measurement_plugin(self, data: bytes) -> None:
        """The hot path of a plug-in: the same bookkeeping as the paper's, ``step`` and
        ``state()`` of :class:`plugins.Controller`, a failure contained (module docstring)."""
        try:
            measurement, stamp_ns = convert.measurement_from_cdr(data)
        except convert.MalformedMessage as exc:
            self._refused += 1
            self.get_logger().warning(f'refused measurement: {exc}', throttle_duration_sec=5.0)
            return
        if not self._ready:
            if not self._start_condition():
                self._deferred += 1
                self._held = data
                return
            self._ready = True
            self._held = None
        last = self._last_stamp_ns
        if self.failure is not None and stamp_ns != 0:
            return                          # stopped until the plant is reset
        if last is not None:
            if stamp_ns == last and self.failure is None:
                self._resends += 1
                self._command_pub.publish_bytes(self._command_cdr)
                if self._state_cdr:
                    self._state_pub.publish_bytes(self._state_cdr)
                return
            if stamp_ns == 0:
                if not self._reset_plugin(last):
                    return
            elif stamp_ns < last or stamp_ns - last > self._max_jump_ns:
                self._out_of_order += 1
                self.get_logger().warning(
                    f'refused measurement stamped {stamp_ns * 1e-9:.6f} s after '
                    f'{last * 1e-9:.6f} s: not the plant\'s next measurement (a stray or '
                    'foreign publisher?)', throttle_duration_sec=5.0)
                return
        t = stamp_ns * 1e-9
        if self._open_loop:
            command, values = _ZERO_COMMAND, None
        else:
            try:
                command = self._plugin.checked_step(t, measurement)
                values = self._plugin.state(t)
            except plugins.ControllerFault as fault:
                self._fail(stamp_ns, str(fault))
                return
        self._command_cdr = data = convert.command_to_cdr(command, stamp_ns)
        self._command_pub.publish_bytes(data)
        if values is not None:
            if self._state_layout is None:
                self._state_layout = cdr.JointStateLayout(list(values), position=len(values))
            self._state_cdr = data = self._state_layout.encode(stamp_ns, tuple(values.values()))
            self._state_pub.publish_bytes(data)
        self._last_stamp_ns = stamp_ns
        self._answered += 1

    def _fail(self, stamp_ns: int, reason: str) -> None:
        """A plug-in fault: a zero command for this stamp, ERROR, nothing more until a reset."""
        self.failure = reason
        self.exit_code = plugins.FAULT_EXIT_CODE
        self._command_cdr = convert.command_to_cdr(_ZERO_COMMAND, stamp_ns)
        self._command_pub.publish_bytes(self._command_cdr)
        self._state_cdr = b''
        self._last_stamp_ns = stamp_ns
        self.get_logger().error(
            f'{reason} (measurement stamped {stamp_ns * 1e-9:.6f} s): a zero command was '
            'sent for it; the run is stopped until the plant is reset (t = 0)')
        self._publish_diagnostics(error=f'{reason} at stamp {stamp_ns * 1e-9:.6f} s')

    def _reset_plugin(self, last_ns: int) -> bool:
        """The plant restarted: a new instance with the parameters now set; False if that
        failed (the failure is reported and kept)."""
        self._resets += 1
        try:
            self._plugin = plugins.Controller(self._spec, self._plugin_values,
                                              self._gains.control_period, self._plugin.cls)
        except (plugins.PluginError, ValueError) as error:
            self._fail(0, str(error))
            return False
        self.failure = None
        self.exit_code = 0
        self._state_layout = None
        self.get_logger().info(
            f'measurement of t = 0 after {last_ns * 1e-9:.6f} s: plant reset, a new '
            f'{self._spec!r} instance')
        return True

    def _start_condition(self) -> bool:
        """``start_subscribers`` readers of ``command`` and ``start_listeners`` of
        ``controller_state`` are matched."""
        return (self._command_pub.get_subscription_count() >= self._start_subscribers
                and self._state_pub.get_subscription_count() >= self._start_listeners)

    def _answer_held(self) -> None:
        """Answer the measurement held before the start condition, once it holds."""
        if self._held is not None and self._start_condition():
            self._on_measurement(self._held)

    def _reset_estimates(self, last_ns: int) -> None:
        self._state = initial_state(self._gains)
        self._resets += 1
        self.get_logger().info(
            f'measurement of t = 0 after {last_ns * 1e-9:.6f} s: plant reset, estimates back '
            'to their initial values')

    def _check_graph(self) -> None:
        """A second plant or controller on the loop's topics, seen in the graph and in stray
        messages (module docstring), ends this node (status 5)."""
        if self._stopped:
            return
        self._answer_held()
        for topic in (topics.BOUNDARY_STATE, topics.COMMAND):
            name = self.resolve_topic_name(topic)
            if self.count_publishers(name) > 1:
                break
        else:
            self._conflict_mark = None
            return
        if self._conflict_mark is None:
            self._conflict_mark = self._out_of_order
            return
        if self._out_of_order - self._conflict_mark >= CONFLICT_EVIDENCE:
            nodes = sorted(f'{i.node_namespace.rstrip("/")}/{i.node_name}'
                           for i in self.get_publishers_info_by_topic(name))
            self._stop(CONFLICT_EXIT_CODE,
                       f'{len(nodes)} publishers on {name} ({", ".join(nodes)}) and '
                       f'{self._out_of_order - self._conflict_mark} stray measurements: a '
                       'second plant or controller (another twin in this namespace, or a bag '
                       'played into it) would mix two loops; stopping')

    def _stop(self, code: int, reason: str) -> None:
        self._stopped = True
        self.exit_code = code
        self.get_logger().error(reason)
        self._publish_diagnostics(error=reason)
        runtime.stop_requested.set()

    # --- diagnostics -------------------------------------------------------------------------

    def _publish_diagnostics(self, error: str = '') -> None:
        refused_now = self._refused - self._refused_at_last_report
        self._refused_at_last_report = self._refused
        if not error and self.failure is not None:
            error = self.failure
        if error:
            level, message = DiagnosticStatus.ERROR, error
        elif refused_now:
            level = DiagnosticStatus.WARN
            message = f'{refused_now} malformed measurement(s) refused in the last report period'
        else:
            level = DiagnosticStatus.OK
            message = 'ok'
        last = self._last_stamp_ns
        self._diagnostics_pub.publish(convert.diagnostics_to_msg(
            name=topics.CONTROLLER_NODE, hardware_id=self.get_fully_qualified_name(),
            level=level, message=message,
            values={
                'answered': self._answered,
                'refused_measurements': self._refused,
                'out_of_order_measurements': self._out_of_order,
                'resends_answered': self._resends,
                'resets': self._resets,
                'deferred_before_start': self._deferred,
                'last_stamp_s': '' if last is None else last * 1e-9,
                'theta_desired': self._gains.theta_desired,
            },
            stamp_ns=self.get_clock().now().nanoseconds))


def _plugin_range(spec: plugins.ParameterSpec) -> list[FloatingPointRange]:
    """The ROS range of a plug-in parameter (none when unbounded; a missing side is the
    largest float, which ROS can hold where it cannot hold an infinity)."""
    if math.isinf(spec.low) and math.isinf(spec.high):
        return []
    big = sys.float_info.max
    return [FloatingPointRange(from_value=spec.low if math.isfinite(spec.low) else -big,
                               to_value=spec.high if math.isfinite(spec.high) else big,
                               step=0.0)]


def _warn_undeclared_but_gains(node: Node) -> None:
    """runtime.warn_undeclared without the paper's gains: a plug-in's node ignores them on
    purpose (the scenario file carries them for the paper's controller)."""
    gains = set(_PARAMETERS)
    overrides = getattr(node, '_parameter_overrides', {})
    kept = {name: value for name, value in overrides.items() if name not in gains}
    node._parameter_overrides = kept
    try:
        runtime.warn_undeclared(node)
    finally:
        node._parameter_overrides = overrides


def main(args: list[str] | None = None) -> int:
    """Entry point of ``controller_node``: 0 after SIGINT/SIGTERM, 2 for invalid start-up
    parameters, 4 when the loop diverged, 5 with a second plant or controller."""
    return runtime.run_nodes(lambda: [ControllerNode()], args, name=topics.CONTROLLER_NODE)


if __name__ == '__main__':
    sys.exit(main())
