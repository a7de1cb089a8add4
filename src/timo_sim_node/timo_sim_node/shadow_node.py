"""``mode: shadow`` of the plant node: a twin that follows another arm and says when it departs.

A thin ROS shell around :mod:`timo_sim_node.core.shadow` (the numerics, no ROS): the plant
node ``timo_plant`` started with ``-p mode:=shadow`` builds a :class:`ShadowMode` instead of
its lock-step or real-time loop.  Its own parameters are the model (the plant section of a
params file: ``calibrated.yaml`` of ``timo calibrate``, or an arm's known parameters) and the
``shadow_*`` settings; ``shadow_calibration`` names the output directory ``DIR`` of ``timo
calibrate`` (the noise of its ``calibration.json``; the node's parameters must be its
``calibrated.yaml``, checked at start) or a ``calibration.json`` alone.  A calibration that
``timo calibrate`` marked ``"fit": "misfit"`` (its model does not explain the arm's data) is
refused in one line naming the file and the channels: at start (exit status 2), when
``shadow_calibration`` is set (the running value kept) and at ``reset``, unless
``shadow_accept_misfit:=true``.  The arm it follows is reached by remapping::

    plant_node --ros-args -r __ns:=/shadow --params-file DIR/calibrated.yaml -p mode:=shadow \\
        -p shadow_calibration:=DIR \\
        -r real/boundary_state:=/arm/boundary_state \\
        -r real/applied_command:=/arm/applied_command -r real/command:=/arm/command

Topics (relative names of :mod:`timo_msgs_py.topics`): reads ``real/boundary_state`` (the
arm's measurement), ``real/applied_command`` and ``real/command`` (its inputs: the applied
ones when the arm publishes them, else the commands; ``shadow_input_source``; both are read
when the arm has both, and the hold of the applied ones is judged against the commands as
they come: :class:`~timo_sim_node.core.shadow.ShadowStream`, logged once and at each switch,
``input_hold`` and ``input_hold_<input>`` in diagnostics); publishes, in
its own namespace and stamped with the arm's stamps, ``boundary_state`` (the prediction
ŷ_k = C x̂_{k|k−1} + b of each measurement before it is corrected by it), ``residual``
(:data:`timo_msgs_py.layout.RESIDUAL_FIELDS`: measured − predicted, normalised, NIS, CUSUM
per channel) and ``diagnostics`` (level OK / WARN / ERROR of the sequential test, the
channels at each level, the alarms; STALE while no measurement came; at 1 Hz wall time and at
once when a level changes).  Service ``reset`` (std_srvs/Trigger): rebuild the model from the
current parameters and start again at the next measurement.

The rows run as the messages arrive (:class:`~timo_sim_node.core.shadow.ShadowStream`: a row
when its measurement and inputs are there, in stamp order), in the executor's callbacks; no
timer paces them, so the shadow keeps up with a lock-step arm as fast as it runs or falls
behind and catches up from the writers' 0.5 s histories.  The realism options of the arm's
sensor (bias, noise, quantisation) in the shadow's parameters describe the sensor it expects;
actuator models, events and ``duration`` of its parameters are not used (logged).
"""
from __future__ import annotations

import time
from typing import Any

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.node import Node
from sensor_msgs.msg import JointState
from std_srvs.srv import Trigger

from timo_msgs_py import convert, intra, layout, topics
from timo_sim_node.core import shadow
from timo_sim_node.core.realism import Realism

#: DiagnosticStatus level of each channel level (OK, WARN, ERROR).
_LEVELS = (DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR)


def build_shadow_model(values: dict[str, Any], params, run) -> shadow.ShadowModel:
    """The shadow's model from the plant node's parameter values (ValueError naming the
    parameter: a grid too large, a sensor delay, a channel without noise, ...)."""
    options = Realism.from_values(values)
    return shadow.build_model(params, run, options.sensor,
                              shadow.ShadowSettings.from_values(values))


class ShadowMode:
    """The shadow's endpoints and state on the plant node ``node`` (module docstring)."""

    def __init__(self, node: Node, values: dict[str, Any]) -> None:
        self.node = node
        self._values = values
        start = time.monotonic()
        self.model = build_shadow_model(values, node.params, node.run)
        built = time.monotonic() - start
        shadow.warm_up()
        self.stream = shadow.ShadowStream(self.model)
        self.counts = dict(refused_messages=0)
        self._last_stamp: int | None = None
        self._hold_logged = False
        self._changes_logged = 0
        self._pub_prediction = intra.Publisher(node, JointState, topics.BOUNDARY_STATE,
                                               topics.CONTROL_QOS)
        self._pub_residual = intra.Publisher(node, JointState, topics.RESIDUAL,
                                             topics.CONTROL_QOS)
        self._pub_diagnostics = node.create_publisher(DiagnosticArray, topics.DIAGNOSTICS,
                                                      topics.DIAGNOSTICS_QOS)
        source = self.model.settings.input_source
        subscriptions = []
        for topic, wanted in ((topics.SHADOW_APPLIED_COMMAND, 'applied_command'),
                              (topics.SHADOW_COMMAND, 'command')):
            if source in ('auto', wanted):
                subscriptions.append(node.create_subscription(
                    JointState, topic, lambda data, s=wanted: self._on_input(s, data),
                    topics.SHADOW_INPUTS[topic][1], raw=True))
        self._sub_measurement = node.create_subscription(
            JointState, topics.SHADOW_MEASUREMENT, self._on_measurement,
            topics.SHADOW_INPUTS[topics.SHADOW_MEASUREMENT][1], raw=True)
        self._subscriptions = subscriptions       # the inputs' readers (kept with the node)
        node.create_service(Trigger, topics.RESET_SERVICE, self._on_reset)
        node.create_timer(1.0, self._publish_diagnostics)
        log = node.get_logger()
        options = Realism.from_values(values)
        for note in (shadow.calibration_notes(self.model.settings, node.params, node.run,
                                              options.sensor)
                     + shadow.unused_options(options)):
            log.warn(f'shadow mode: {note}')
        m = self.model
        log.info(f'shadow plant: N = {m.params.segments}, Tc = {m.run.control_period} s, '
                 f'noise from {m.settings.calibration or "the noise_<q> keys"}; filter built '
                 f'in {built:.2f} s (error map radius {m.error_radius:.6f}); following '
                 f'{self._resolved(topics.SHADOW_MEASUREMENT)}')

    def _resolved(self, topic: str) -> str:
        return self.node.resolve_topic_name(topic)

    # --- messages ------------------------------------------------------------------------

    def _on_measurement(self, data: bytes) -> None:
        try:
            values, stamp = convert.measurement_from_cdr(data)
        except convert.MalformedMessage as error:
            self._refused(error)
            return
        self.stream.add_measurement(stamp, values)
        self._run()

    def _on_input(self, source: str, data: bytes) -> None:
        try:
            values, stamp = convert.command_from_cdr(data)
        except convert.MalformedMessage as error:
            self._refused(error)
            return
        self.stream.add_input(source, stamp, values)
        self._run()

    def _log_hold(self) -> None:
        """Say once how the inputs are held, and each input switched to first order."""
        stream = self.stream
        if stream.shadow is None:
            return
        log = self.node.get_logger()
        if not self._hold_logged:
            self._hold_logged = True
            first = stream.shadow.first_order_inputs
            log.info(f'shadow: inputs from {stream.source}, '
                     f'{shadow.hold_name(first).replace("_", " ")} hold ('
                     + ', '.join(f'{n} {h.replace("_", " ")}' for n, h in
                                 shadow.hold_per_input(first).items())
                     + f'): {"; ".join(sorted(set(stream.hold.reasons)))}')
        for stamp, name in stream.hold_changes[self._changes_logged:]:
            log.warn(f'shadow: applied_command {name} at t = {stamp / 1e9:.6g} s is not '
                     'explained by the command (a lag or a measured actuator output): '
                     'first-order hold from here')
        self._changes_logged = len(stream.hold_changes)

    def _refused(self, error: Exception) -> None:
        self.counts['refused_messages'] += 1
        self.node.get_logger().warn(f'refused message: {error}', throttle_duration_sec=1.0)

    def _run(self) -> None:
        """Run the rows that are ready; publish each row's prediction and residual, and the
        diagnostics at once when a row raised an alarm."""
        alarmed = False
        rows = self.stream.poll()
        self._log_hold()
        for row in rows:
            stamp = row.stamp_ns
            self._pub_prediction.publish_bytes(
                convert.measurement_to_cdr(row.predicted.tolist(), stamp))
            self._pub_residual.publish_bytes(convert.residual_to_cdr(
                [*row.residual.tolist(), *row.normalised.tolist(), row.nis,
                 *row.cusum.tolist()], stamp))
            self._last_stamp = stamp
            for alarm in row.alarms:
                alarmed = True
                text = (f'shadow: {alarm.channel} {alarm.level} at t = {alarm.t:.6g} s (CUSUM '
                        f'{row.cusum[shadow.CHANNELS.index(alarm.channel)]:.1f})')
                # one call site per severity: rclpy refuses a site whose severity changes
                if alarm.level == 'ERROR':
                    self.node.get_logger().error(text)
                else:
                    self.node.get_logger().warn(text)
        if alarmed:
            self._publish_diagnostics()

    # --- service and diagnostics -----------------------------------------------------------

    def _on_reset(self, request: Trigger.Request, response: Trigger.Response
                  ) -> Trigger.Response:
        from timo_sim_node.plant_node import build_configuration
        node = self.node
        try:
            params, run, _, _ = build_configuration(node._pending_values)
            model = build_shadow_model(node._pending_values, params, run)
        except Exception as error:  # noqa: BLE001 - a model the filter cannot run, say
            response.success, response.message = False, str(error)
            return response
        node.params, node.run = params, run
        self.model = model
        self.stream = shadow.ShadowStream(model)
        self._last_stamp = None
        self._hold_logged, self._changes_logged = False, 0
        response.success = True
        response.message = 'shadow restarted: starts again at the next measurement'
        node.get_logger().info(response.message)
        return response

    def diagnostics_values(self) -> dict[str, Any]:
        stream = self.stream
        levels = stream.levels
        values: dict[str, Any] = {
            'mode': 'shadow',
            'input_source': stream.source or 'undecided',
            'input_hold': ('' if stream.shadow is None
                           else shadow.hold_name(stream.shadow.first_order_inputs)),
            'rows_run': stream.rows_run,
            'restarts': stream.restarts,
            'dropped_resends': stream.dropped,
            'alarms': len(stream.alarms),
            'first_alarm_t': '' if not stream.alarms else f'{stream.alarms[0].t:.6f}',
            'sim_time_s': '' if self._last_stamp is None else f'{self._last_stamp / 1e9:.6f}',
            **self.counts,
        }
        if stream.shadow is not None:
            for name, hold in shadow.hold_per_input(stream.shadow.first_order_inputs).items():
                values[f'input_hold_{name}'] = hold
        g = stream.shadow.g if stream.shadow is not None else None
        for i, name in enumerate(layout.MEASUREMENT_FIELDS):
            values[f'level_{name}'] = shadow.LEVEL_NAMES[int(levels[i])]
            values[f'cusum_{name}'] = '' if g is None else f'{g[i]:.2f}'
        return values

    def _publish_diagnostics(self) -> None:
        values = self.diagnostics_values()
        levels = self.stream.levels
        worst = int(levels.max())
        if self._last_stamp is None:
            level = DiagnosticStatus.STALE
            message = f'waiting for the arm ({self._resolved(topics.SHADOW_MEASUREMENT)})'
        else:
            level = _LEVELS[worst]
            message = 'following the arm: residuals in their band'
            if worst:
                names = [n for n, v in zip(layout.MEASUREMENT_FIELDS, levels, strict=True) if v]
                message = (f'{shadow.LEVEL_NAMES[worst]}: residuals out of their band on '
                           + ', '.join(names))
        self._pub_diagnostics.publish(convert.diagnostics_to_msg(
            name=topics.PLANT_NODE, hardware_id=self.node.get_fully_qualified_name(),
            level=level, message=message, values=values,
            stamp_ns=self._last_stamp or 0))
