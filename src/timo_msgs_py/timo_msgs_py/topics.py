"""Topic and service names, message types and QoS profiles of the twin: the one source of truth.

Every name is relative, so ``--ros-args -r __ns:=/arm2`` moves a whole twin (clock and
diagnostics included) into ``/arm2`` and a second twin runs beside the first without cross-talk.
In the default namespace ``clock`` resolves to ``/clock`` and ``diagnostics`` to
``/diagnostics``, where ROS tools expect them.

=======================  =============================  ==========================  ===========
topic                    type                           rate                        QoS
=======================  =============================  ==========================  ===========
``boundary_state``       sensor_msgs/JointState         every control period        CONTROL
``command``              sensor_msgs/JointState         one per boundary_state      CONTROL
``disturbance``          sensor_msgs/JointState         every control period        CONTROL
``controller_state``     sensor_msgs/JointState         one per boundary_state      CONTROL
``deflection_profile``   sensor_msgs/JointState         every profile_decimation    TELEMETRY
``rotation_profile``     sensor_msgs/JointState         every profile_decimation    TELEMETRY
``energy``               sensor_msgs/JointState         every profile_decimation    TELEMETRY
``link_marker``          visualization_msgs/Marker      every profile_decimation    TELEMETRY
``clock``                rosgraph_msgs/Clock            every control period        CLOCK
``diagnostics``          diagnostic_msgs/DiagnosticArray  1 Hz wall clock           DIAGNOSTICS
=======================  =============================  ==========================  ===========

Services: ``reset`` (std_srvs/Trigger: back to the initial state, t = 0), ``pause``
(std_srvs/SetBool: true pauses, false resumes).
"""
from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

# Plant → controller and back, once per control period.
BOUNDARY_STATE = 'boundary_state'
COMMAND = 'command'
# Plant telemetry.
DISTURBANCE = 'disturbance'
DEFLECTION_PROFILE = 'deflection_profile'
ROTATION_PROFILE = 'rotation_profile'
ENERGY = 'energy'
LINK_MARKER = 'link_marker'
CLOCK = 'clock'
DIAGNOSTICS = 'diagnostics'
# Controller telemetry: estimates and errors used for the command of the same stamp.
CONTROLLER_STATE = 'controller_state'

# Services of the plant node.
RESET_SERVICE = 'reset'
PAUSE_SERVICE = 'pause'

# Node names (the sections of the scenario YAML).
PLANT_NODE = 'timo_plant'
CONTROLLER_NODE = 'timo_controller'

#: The loop's own topics: reliable, so that lock-step never loses a sample, and deep enough
#: that a recorder or a slow echo does not block the loop.  A reader that falls behind by more
#: than 100 samples (a recorder starved of CPU for ~50 ms) loses samples, which the recorder
#: counts and reports (tests/test_recorder.py).  A history of 1000 repaired a 0.3 s starvation,
#: but the real-time controller-restart test then failed in 2 of 7 suite runs (the plant state
#: diverged after the restart; suspected: a deeper history is a longer backlog of stale
#: measurements for a controller that starts slower than 2 kHz).  That test also failed once
#: in ~8 runs at 100, so this is not settled; 100 until it is understood.
CONTROL_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                         reliability=ReliabilityPolicy.RELIABLE,
                         durability=DurabilityPolicy.VOLATILE)
#: Lower-rate plant telemetry (profiles, energy, marker).
TELEMETRY_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=100,
                           reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.VOLATILE)
#: /clock as ROS publishes it for simulators: best effort, only the newest matters.
CLOCK_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=1,
                       reliability=ReliabilityPolicy.BEST_EFFORT,
                       durability=DurabilityPolicy.VOLATILE)
#: /diagnostics as diagnostic_updater publishes it.
DIAGNOSTICS_QOS = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10,
                             reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.VOLATILE)


def _types() -> dict[str, tuple[str, QoSProfile]]:
    return {
        BOUNDARY_STATE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        COMMAND: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        DISTURBANCE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        CONTROLLER_STATE: ('sensor_msgs/msg/JointState', CONTROL_QOS),
        DEFLECTION_PROFILE: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        ROTATION_PROFILE: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        ENERGY: ('sensor_msgs/msg/JointState', TELEMETRY_QOS),
        LINK_MARKER: ('visualization_msgs/msg/Marker', TELEMETRY_QOS),
        CLOCK: ('rosgraph_msgs/msg/Clock', CLOCK_QOS),
        DIAGNOSTICS: ('diagnostic_msgs/msg/DiagnosticArray', DIAGNOSTICS_QOS),
    }


#: Every twin topic (relative name) → (ROS type name, QoS).  The recorder records these.
TOPICS: dict[str, tuple[str, QoSProfile]] = _types()
