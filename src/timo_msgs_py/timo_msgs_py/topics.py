"""Topic and service names, message types and QoS profiles of the twin: the one source of truth.

Every name is relative, so ``--ros-args -r __ns:=/arm2`` moves a whole twin (clock and
diagnostics included) into ``/arm2`` and a second twin runs beside the first without cross-talk.
In the default namespace ``clock`` resolves to ``/clock`` and ``diagnostics`` to
``/diagnostics``, where ROS tools expect them.

=======================  =============================  ==========================  ===========
topic                    type                           rate                        QoS
=======================  =============================  ==========================  ===========
``boundary_state``       sensor_msgs/JointState         every control period        CONTROL
``boundary_state_true``  sensor_msgs/JointState         every period (sensor model) CONTROL
``applied_command``      sensor_msgs/JointState         every period (see below)    CONTROL
``events``               sensor_msgs/JointState         at each event               TELEMETRY
``command``              sensor_msgs/JointState         one per boundary_state      CONTROL
``disturbance``          sensor_msgs/JointState         every control period        CONTROL
``controller_state``     sensor_msgs/JointState         one per boundary_state      CONTROL
``deflection_profile``   sensor_msgs/JointState         every profile_decimation    TELEMETRY
``rotation_profile``     sensor_msgs/JointState         every profile_decimation    TELEMETRY
``energy``               sensor_msgs/JointState         every profile_decimation    TELEMETRY
``link_marker``          visualization_msgs/Marker      every profile_decimation    TELEMETRY
``clock``                rosgraph_msgs/Clock            every control period        CLOCK
``diagnostics``          diagnostic_msgs/DiagnosticArray  1 Hz wall clock           DIAGNOSTICS
``residual``             sensor_msgs/JointState         shadow: one per measurement CONTROL
=======================  =============================  ==========================  ===========

``boundary_state_true`` (the exact measurement, for analysis: the controller never reads it)
and ``events`` (the plant's parameters after each event) carry the realism options of
``timo_sim_node.core.realism``; the plant publishes them only when those options are on.
``applied_command`` is the input the plant held over each integrated period, stamped with the
period's start (after saturation; a lagged input's value at that start): published every
period with an actuator model, and in ``realtime`` mode always, since there the input of a
period may be a stale command or the zero fallback, which the ``command`` topic does not
show.  A lock-step plant without actuator model applies each period exactly the command of
that stamp and does not publish it.

A plant in ``mode: shadow`` (:mod:`timo_sim_node.shadow_node`) follows another arm: it reads
that arm's ``real/boundary_state`` and ``real/applied_command`` (else ``real/command``), names
under its own namespace that a user remaps onto the arm (``-r
real/boundary_state:=/arm/boundary_state``; :data:`SHADOW_INPUTS`), and publishes its
prediction on ``boundary_state``, the residuals on ``residual`` and its verdict on
``diagnostics``, all in its own namespace.

Services: ``reset`` (std_srvs/Trigger: back to the initial state, t = 0), ``pause``
(std_srvs/SetBool: true pauses, false resumes).
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


def _reliable(depth: int) -> QoSProfile:
    """Reliable, volatile, keep last ``depth``: every twin topic but the clock."""
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


# Plant → controller and back, once per control period.
BOUNDARY_STATE = 'boundary_state'
COMMAND = 'command'
# Plant telemetry.
DISTURBANCE = 'disturbance'
# Realism options (published only when on): the exact measurement behind a sensor model, the
# input applied by the actuators, and the events that change the plant's parameters.
BOUNDARY_STATE_TRUE = 'boundary_state_true'
APPLIED_COMMAND = 'applied_command'
EVENTS = 'events'
DEFLECTION_PROFILE = 'deflection_profile'
ROTATION_PROFILE = 'rotation_profile'
ENERGY = 'energy'
LINK_MARKER = 'link_marker'
CLOCK = 'clock'
DIAGNOSTICS = 'diagnostics'
# Controller telemetry: estimates and errors used for the command of the same stamp.
CONTROLLER_STATE = 'controller_state'
# Shadow twin (plant in mode: shadow): measured − predicted, normalised, NIS and CUSUM.
RESIDUAL = 'residual'
# What a shadow twin reads of the arm it follows: relative names under the shadow's namespace,
# to be remapped onto the arm's topics (-r real/boundary_state:=/arm/boundary_state).
SHADOW_MEASUREMENT = 'real/boundary_state'
SHADOW_APPLIED_COMMAND = 'real/applied_command'
SHADOW_COMMAND = 'real/command'

# Services of the plant node.
RESET_SERVICE = 'reset'
PAUSE_SERVICE = 'pause'

# Node names (the sections of the scenario YAML).
PLANT_NODE = 'timo_plant'
CONTROLLER_NODE = 'timo_controller'

#: The loop's own topics: reliable, so that lock-step never loses a sample.  The depth is
#: 0.5 s of samples at the 2 kHz control rate: a reader that falls behind (a recorder starved
#: of CPU, a monitor or an echo slow to start) is repaired from the writer's history instead
#: of losing samples (tests/test_recorder.py starves the recorder for 0.3 s), and the loop
#: never waits for it.  With 100, a test monitor starting while the loop already ran at full
#: speed lost 200 samples.
CONTROL_QOS = _reliable(depth=1000)
#: The controller's own reader of boundary_state: shallow, so that a controller that falls
#: behind in real time (a restarted one warming up) answers measurements at most 10 periods
#: old instead of working through a 0.5 s backlog of stale ones.  In lock-step there is only
#: ever one measurement outstanding, so nothing is lost.  (A backlog is the suspected cause
#: of the real-time loop diverging after a controller restart, seen in 2 of 7 suite runs
#: while this reader was as deep as CONTROL_QOS; see the git history of this file.)
MEASUREMENT_READER_QOS = _reliable(depth=10)
#: Lower-rate plant telemetry (profiles, energy, marker): 5 s of samples at 100 Hz.
TELEMETRY_QOS = _reliable(depth=500)
#: /clock as ROS publishes it for simulators: best effort, only the newest matters.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
#: /diagnostics as diagnostic_updater publishes it.
DIAGNOSTICS_QOS = _reliable(depth=10)


def _types() -> dict[str, tuple[str, QoSProfile]]:
    return {
        BOUNDARY_STATE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        COMMAND: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        DISTURBANCE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        BOUNDARY_STATE_TRUE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        APPLIED_COMMAND: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        EVENTS: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        CONTROLLER_STATE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        DEFLECTION_PROFILE: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        ROTATION_PROFILE: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        ENERGY: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        LINK_MARKER: ('visualization_msgs/msg/Marker', TELEMETRY_QOS),
        CLOCK: ('rosgraph_msgs/msg/Clock', CLOCK_QOS),
        DIAGNOSTICS: ('diagnostic_msgs/msg/DiagnosticArray', DIAGNOSTICS_QOS),
        RESIDUAL: ('sensor_msgs/msg/JointState', CONTROL_QOS),
    }


#: Every twin topic (relative name) → (ROS type name, QoS).  The recorder records these.
TOPICS: dict[str, tuple[str, QoSProfile]] = _types()

#: A shadow twin's readers of the arm: reliable and deep (50 s at 2 kHz, as the recorder's),
#: since a lock-step arm never waits for its shadow: DDS keeps delivering into the reader's
#: history while the shadow works through a backlog, and nothing is lost unless it falls
#: that far behind.
SHADOW_READER_QOS = _reliable(depth=100_000)
#: The arm's topics a shadow twin reads (relative names to remap) → (ROS type, QoS): the arm's
#: measurement and the inputs it applied (applied_command when it publishes one, else command).
SHADOW_INPUTS: dict[str, tuple[str, QoSProfile]] = {
    SHADOW_MEASUREMENT: ('sensor_msgs/msg/JointState', SHADOW_READER_QOS),
    SHADOW_APPLIED_COMMAND: ('sensor_msgs/msg/JointState', SHADOW_READER_QOS),
    SHADOW_COMMAND: ('sensor_msgs/msg/JointState', SHADOW_READER_QOS),
}

#: Which of the twin's nodes publish each topic ('plant', 'controller'): an in-process reader
#: (:mod:`timo_msgs_py.intra`) has a topic complete through the hand-off when every role that
#: publishes it runs in its process.
PUBLISHED_BY: dict[str, tuple[str, ...]] = {
    BOUNDARY_STATE: ('plant',), DISTURBANCE: ('plant',), CLOCK: ('plant',),
    DEFLECTION_PROFILE: ('plant',), ROTATION_PROFILE: ('plant',), ENERGY: ('plant',),
    LINK_MARKER: ('plant',), BOUNDARY_STATE_TRUE: ('plant',), APPLIED_COMMAND: ('plant',),
    EVENTS: ('plant',),
    COMMAND: ('controller',), CONTROLLER_STATE: ('controller',),
    DIAGNOSTICS: ('plant', 'controller'), RESIDUAL: ('plant',),
}
assert set(PUBLISHED_BY) == set(TOPICS)


#: Topics whose bytes the twin writes itself (fixed-layout CDR, :mod:`timo_msgs_py.cdr`) and hands
#: to in-process readers; ``link_marker`` and ``diagnostics`` are published as messages (rclpy
#: serializes them) and reach every reader, in-process ones too, over DDS (a few a second).
HANDED_OFF: tuple[str, ...] = (BOUNDARY_STATE, COMMAND, DISTURBANCE, CONTROLLER_STATE, CLOCK,
                               DEFLECTION_PROFILE, ROTATION_PROFILE, ENERGY,
                               BOUNDARY_STATE_TRUE, APPLIED_COMMAND, RESIDUAL)

#: Topics published at irregular instants of simulation time (``events``): a reader that
#: counts the samples missing from a periodic topic's stamps (the recorder) leaves them out.
IRREGULAR: tuple[str, ...] = (EVENTS,)


#: How often the periodic twin topics carry a sample, in simulation time: ``'control'`` every
#: control period (t = 0, Tc, 2 Tc, ...), ``'profile'`` every ``profile_decimation`` periods.
#: ``events`` (irregular) and ``diagnostics`` (wall clock) have none.
CADENCE: dict[str, str] = {
    BOUNDARY_STATE: 'control', COMMAND: 'control', DISTURBANCE: 'control',
    CONTROLLER_STATE: 'control', CLOCK: 'control', BOUNDARY_STATE_TRUE: 'control',
    APPLIED_COMMAND: 'control',
    DEFLECTION_PROFILE: 'profile', ROTATION_PROFILE: 'profile', ENERGY: 'profile',
    LINK_MARKER: 'profile',
}

#: The run's span, announced by the plant in every ``diagnostics`` status (values of these
#: keys): which run since start-up (each ``reset`` begins the next), the control period (ns),
#: the profile decimation, and per plant topic the samples it published in this run
#: (:func:`published_key`), so that a reader knows what it should hold, including the samples
#: after the last one it got.  The plant publishes a status when a run starts, when it ends,
#: before a reset and once a second.
RUN_INDEX_KEY = 'run_index'
CONTROL_PERIOD_KEY = 'control_period_ns'
PROFILE_DECIMATION_KEY = 'profile_decimation'

#: How the plant applies its inputs (u, γ1, γ2), announced in the same statuses: one word per
#: input, comma-separated, :data:`HOLD_HELD` (held over the period: the command, saturated)
#: or :data:`HOLD_LAGGED` (through a first-order actuator lag: it moves within the period).
INPUT_HOLD_KEY = 'input_hold'
HOLD_HELD = 'held'
HOLD_LAGGED = 'lagged'
#: The plant's counts (since it started) of real-time periods that did not apply the answer
#: to their measurement: a stale command held, or the zero fallback of a silent controller.
STALE_PERIODS_KEY = 'stale_commands'
FALLBACK_PERIODS_KEY = 'fallback_periods'
#: metadata.yaml custom_data key where a recorder (and ``write_run_bag``) writes the latest
#: such announcement: JSON of :func:`inputs_announcement`.
INPUTS_METADATA_KEY = 'timo_recorder.inputs'


def input_hold_text(lagged: Sequence[bool]) -> str:
    """The :data:`INPUT_HOLD_KEY` value of a plant whose inputs are lagged as given."""
    return ','.join(HOLD_LAGGED if lag else HOLD_HELD for lag in lagged)


def inputs_announcement(values: Mapping[str, object]) -> dict | None:
    """What a plant status (its diagnostic key/values) says of the inputs, or None if it
    says nothing (an older plant, a real arm): ``{'hold': ['held' | 'lagged'] * 3, 'mode':
    'lockstep' | 'realtime', 'stale_periods': n, 'fallback_periods': n}``."""
    text = values.get(INPUT_HOLD_KEY)
    if not isinstance(text, str):
        return None
    hold = text.split(',')
    if len(hold) != 3 or not set(hold) <= {HOLD_HELD, HOLD_LAGGED}:
        return None
    try:
        stale = int(values.get(STALE_PERIODS_KEY, 0))
        fallback = int(values.get(FALLBACK_PERIODS_KEY, 0))
    except (TypeError, ValueError):
        return None
    return {'hold': hold, 'mode': str(values.get('mode', '')), 'stale_periods': stale,
            'fallback_periods': fallback}


def published_key(topic: str) -> str:
    """The diagnostics key of the plant's count of ``topic`` samples in the current run."""
    return f'published_{topic}'


def in_process_topics(roles: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The twin topics (relative names) that an in-process reader gets completely through the
    hand-off when the nodes of ``roles`` run in its process: every publisher of the topic is
    one of them, and the topic is handed off."""
    return tuple(name for name, by in PUBLISHED_BY.items()
                 if set(by) <= set(roles) and name in HANDED_OFF)
