"""Converters between the twin's messages and the cores' arrays (field orders: :mod:`.layout`).

Every number on the wire is labelled: a sensor_msgs/JointState carries one named entry per
quantity, ``position`` = value, ``velocity`` = its time derivative, ``effort`` = a force or
torque, so ``ros2 topic echo`` shows what each number is.  Stamps are simulation time.

``*_from_msg`` functions refuse malformed messages (wrong names or lengths, NaN, infinity) by
raising :class:`MalformedMessage`; callers count and report those and never integrate them.
Hot path: the loop's own messages (boundary_state, command, controller_state, disturbance,
clock) have fixed layouts; ``*_to_cdr`` writes their CDR bytes in one ``struct`` call and
``*_from_cdr`` reads them back (:mod:`timo_msgs_py.cdr`: the same bytes as rclpy's serializer),
which the nodes publish and take with ``raw=True``.  Bytes of any other layout fall back to a
full deserialization and the message checks below, so a malformed message is refused with the
same reason either way.  The ``*_to_msg`` functions fill a message object for the tools.
"""
from __future__ import annotations

import math
from collections.abc import Sequence

from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState
from visualization_msgs.msg import Marker

from timo_msgs_py import cdr, layout

#: Names of the command entries (effort = u [N], γ1 [N m], γ2 [N m]).
COMMAND_NAMES: list[str] = list(layout.COMMAND_FIELDS)
#: Names of the applied disturbances (effort = d1 [N], d2 [N m], d3 [N m]).
DISTURBANCE_NAMES: list[str] = ['d1_tip_force', 'd2_tip_torque', 'd3_hub_torque']
#: Names of the controller_state entries (position = value): the estimates used for the
#: command of the same stamp (before that sample's adaptive step), then e and ζ1..ζ3.
CONTROLLER_STATE_NAMES: list[str] = [
    'K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat', 'D1_hat', 'D2_hat', 'D3_hat',
    'e', 'zeta1', 'zeta2', 'zeta3',
]
#: Names of the energy entries (position = value, J): total first, then the parts.
ENERGY_NAMES: list[str] = ['total', 'beam', 'beam_kinetic', 'beam_rotary', 'bending', 'shear',
                           'tip_kinetic', 'tip_rotary', 'hub_kinetic']

#: Names of the events entries (position = value): the parameters after the event, then the
#: same parameters before it (``<name>_before``).
EVENT_NAMES: list[str] = [*layout.EVENT_PARAMETERS,
                          *(f'{name}_before' for name in layout.EVENT_PARAMETERS)]

_BOUNDARY_NAMES = list(layout.BOUNDARY_QUANTITIES)

#: CDR layouts of the loop's messages (position, velocity, effort counts as on the wire).
MEASUREMENT = cdr.JointStateLayout(_BOUNDARY_NAMES, position=len(_BOUNDARY_NAMES),
                                   velocity=len(_BOUNDARY_NAMES))
COMMAND = cdr.JointStateLayout(COMMAND_NAMES, effort=layout.COMMAND_SIZE)
CONTROLLER_STATE = cdr.JointStateLayout(CONTROLLER_STATE_NAMES,
                                        position=len(CONTROLLER_STATE_NAMES))
DISTURBANCE = cdr.JointStateLayout(DISTURBANCE_NAMES, effort=len(DISTURBANCE_NAMES))
CLOCK = cdr.ClockLayout()
#: The shadow twin's residual: every entry in position (``layout.RESIDUAL_FIELDS``).
RESIDUAL_NAMES: list[str] = list(layout.RESIDUAL_FIELDS)
RESIDUAL = cdr.JointStateLayout(RESIDUAL_NAMES, position=layout.RESIDUAL_SIZE)


class MalformedMessage(ValueError):
    """A message that does not follow the contract; it is refused, counted and reported."""


def stamp_from_nanoseconds(nanoseconds: int, out: Time | None = None) -> Time:
    """builtin_interfaces/Time from integer nanoseconds of simulation time."""
    out = Time() if out is None else out
    out.sec, out.nanosec = divmod(int(nanoseconds), 1_000_000_000)
    return out


def nanoseconds_from_stamp(stamp: Time) -> int:
    return stamp.sec * 1_000_000_000 + stamp.nanosec


def sim_time_nanoseconds(step_index: int, time_step: float) -> int:
    """Stamp of plant step k: round(k Δt · 1e9) ns (exact for Δt in whole nanoseconds)."""
    return round(step_index * time_step * 1e9)


def _finite(values: Sequence[float], what: str) -> None:
    for v in values:
        if not math.isfinite(v):
            raise MalformedMessage(f'{what}: non-finite value {v!r}')


# --- boundary measurement ------------------------------------------------------------------

def measurement_to_msg(measurement: Sequence[float], stamp_ns: int,
                       msg: JointState | None = None) -> JointState:
    """Fill a JointState with the measurement (``layout.MEASUREMENT_FIELDS`` order)."""
    msg = JointState() if msg is None else msg
    values = list(measurement)
    if not msg.name:
        msg.name = _BOUNDARY_NAMES
    msg.position = values[0::2]
    msg.velocity = values[1::2]
    stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    return msg


def measurement_from_msg(msg: JointState) -> tuple[list[float], int]:
    """(measurement in ``MEASUREMENT_FIELDS`` order as floats, stamp in ns)."""
    if list(msg.name) != _BOUNDARY_NAMES:
        raise MalformedMessage(f'boundary_state: names {list(msg.name)} != {_BOUNDARY_NAMES}')
    position, velocity = msg.position, msg.velocity
    if len(position) != len(_BOUNDARY_NAMES) or len(velocity) != len(_BOUNDARY_NAMES):
        raise MalformedMessage(f'boundary_state: {len(position)} positions and {len(velocity)}'
                               f' velocities, expected {len(_BOUNDARY_NAMES)} of each')
    values = [0.0] * layout.MEASUREMENT_SIZE
    values[0::2] = position
    values[1::2] = velocity
    _finite(values, 'boundary_state')
    return values, nanoseconds_from_stamp(msg.header.stamp)


# --- command -------------------------------------------------------------------------------

def command_to_msg(command: Sequence[float], stamp_ns: int,
                   msg: JointState | None = None) -> JointState:
    """Fill a JointState with (u, γ1, γ2) as effort, stamped with the answered measurement."""
    msg = JointState() if msg is None else msg
    if not msg.name:
        msg.name = COMMAND_NAMES
    msg.effort = list(command)
    stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    return msg


def command_from_msg(msg: JointState) -> tuple[list[float], int]:
    """((u, γ1, γ2), stamp in ns of the measurement it answers)."""
    if list(msg.name) != COMMAND_NAMES:
        raise MalformedMessage(f'command: names {list(msg.name)} != {COMMAND_NAMES}')
    effort = list(msg.effort)
    if len(effort) != layout.COMMAND_SIZE:
        raise MalformedMessage(f'command: {len(effort)} efforts, expected {layout.COMMAND_SIZE}')
    _finite(effort, 'command')
    return effort, nanoseconds_from_stamp(msg.header.stamp)


# --- the loop's messages as CDR bytes ------------------------------------------------------

def measurement_to_cdr(measurement: Sequence[float], stamp_ns: int) -> bytes:
    """boundary_state bytes of the measurement (``layout.MEASUREMENT_FIELDS`` order)."""
    return MEASUREMENT.encode(stamp_ns, measurement[0::2], measurement[1::2])


def measurement_from_cdr(data: bytes) -> tuple[list[float], int]:
    """(measurement in ``MEASUREMENT_FIELDS`` order, stamp in ns) of boundary_state bytes.

    :raises MalformedMessage: as :func:`measurement_from_msg` (names, lengths, NaN, ...).
    """
    try:
        stamp, position, velocity, _ = MEASUREMENT.decode(data)
    except cdr.LayoutMismatch:
        return measurement_from_msg(_deserialize(data, 'boundary_state'))
    values = [0.0] * layout.MEASUREMENT_SIZE
    values[0::2] = position
    values[1::2] = velocity
    _finite(values, 'boundary_state')
    return values, stamp


def command_to_cdr(command: Sequence[float], stamp_ns: int) -> bytes:
    """command bytes of (u, γ1, γ2), stamped with the answered measurement."""
    return COMMAND.encode(stamp_ns, (), (), command)


def command_from_cdr(data: bytes) -> tuple[list[float], int]:
    """((u, γ1, γ2), stamp in ns) of command bytes; raises MalformedMessage."""
    try:
        stamp, _, _, effort = COMMAND.decode(data)
    except cdr.LayoutMismatch:
        return command_from_msg(_deserialize(data, 'command'))
    _finite(effort, 'command')
    return list(effort), stamp


def applied_command_to_cdr(applied: Sequence[float], stamp_ns: int) -> bytes:
    """applied_command bytes of the (u, γ1, γ2) the actuators apply from ``stamp_ns`` on (the
    command's layout)."""
    return COMMAND.encode(stamp_ns, (), (), applied)


def residual_to_cdr(values: Sequence[float], stamp_ns: int) -> bytes:
    """residual bytes: the ``layout.RESIDUAL_FIELDS`` values of one measurement's stamp."""
    return RESIDUAL.encode(stamp_ns, values)


def residual_from_cdr(data: bytes) -> tuple[list[float], int]:
    """(``layout.RESIDUAL_FIELDS`` values, stamp in ns) of residual bytes."""
    try:
        stamp, position, _, _ = RESIDUAL.decode(data)
    except cdr.LayoutMismatch:
        values, stamp = named_values_from_msg(_deserialize(data, 'residual'), RESIDUAL_NAMES)
        return values, stamp
    return list(position), stamp


def controller_state_to_cdr(estimates: Sequence[float], errors: Sequence[float],
                            stamp_ns: int) -> bytes:
    """controller_state bytes: estimates (K̂, M̂, EÎ, Ĵ, Îh, D̂1-3), then e, ζ1-3."""
    return CONTROLLER_STATE.encode(stamp_ns, (*estimates, *errors))


def disturbance_to_cdr(disturbance: Sequence[float], stamp_ns: int) -> bytes:
    """disturbance bytes of (d1, d2, d3)."""
    return DISTURBANCE.encode(stamp_ns, (), (), disturbance)


def clock_to_cdr(stamp_ns: int) -> bytes:
    return CLOCK.encode(stamp_ns)


ENERGY = cdr.JointStateLayout(ENERGY_NAMES, position=len(ENERGY_NAMES))


def energy_to_cdr(total: float, beam: float, parts: Sequence[float], stamp_ns: int) -> bytes:
    """energy bytes: E, V_e (eq. 29) and the seven parts of E (J)."""
    return ENERGY.encode(stamp_ns, (total, beam, *parts))


def profile_layout(names: list[str]) -> cdr.JointStateLayout:
    """The layout of a profile ω(z) or φ(z) with these node names (position and velocity)."""
    return cdr.JointStateLayout(names, position=len(names), velocity=len(names))


def _deserialize(data: bytes, topic: str) -> JointState:
    from rclpy.serialization import deserialize_message
    try:
        return deserialize_message(data, JointState)
    except Exception as error:  # noqa: BLE001 - rclpy raises several kinds for bad bytes
        raise MalformedMessage(f'{topic}: {len(data)} bytes that are not a JointState '
                               f'({type(error).__name__})') from None


# --- telemetry -----------------------------------------------------------------------------

def named_values_to_msg(names: list[str], values: Sequence[float], stamp_ns: int,
                        field: str = 'position', msg: JointState | None = None) -> JointState:
    """A JointState with ``names`` and ``values`` in ``field`` (position or effort)."""
    msg = JointState() if msg is None else msg
    if not msg.name:
        msg.name = names
    setattr(msg, field, [float(v) for v in values])
    stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    return msg


def named_values_from_msg(msg: JointState, names: list[str], field: str = 'position'
                          ) -> tuple[list[float], int]:
    if list(msg.name) != names:
        raise MalformedMessage(f'names {list(msg.name)} != {names}')
    values = list(getattr(msg, field))
    if len(values) != len(names):
        raise MalformedMessage(f'{len(values)} values in {field}, expected {len(names)}')
    return values, nanoseconds_from_stamp(msg.header.stamp)


def disturbance_to_msg(disturbance: Sequence[float], stamp_ns: int,
                       msg: JointState | None = None) -> JointState:
    return named_values_to_msg(DISTURBANCE_NAMES, disturbance, stamp_ns, 'effort', msg)


def controller_state_to_msg(estimates: Sequence[float], errors: Sequence[float], stamp_ns: int,
                            msg: JointState | None = None) -> JointState:
    """Estimates (K̂, M̂, EÎ, Ĵ, Îh, D̂1-3) and errors (e, ζ1-3) as labelled positions."""
    return named_values_to_msg(CONTROLLER_STATE_NAMES, list(estimates) + list(errors),
                               stamp_ns, 'position', msg)


def energy_to_msg(total: float, beam: float, parts: Sequence[float], stamp_ns: int,
                  msg: JointState | None = None) -> JointState:
    """E, V_e (eq. 29) and the seven parts of E (J) as labelled positions."""
    return named_values_to_msg(ENERGY_NAMES, [total, beam, *parts], stamp_ns, 'position', msg)


def events_to_msg(after: Sequence[float], before: Sequence[float], stamp_ns: int,
                  msg: JointState | None = None) -> JointState:
    """An event: ``layout.EVENT_PARAMETERS`` after it, then before it, as labelled positions
    (names :data:`EVENT_NAMES`), stamped with its instant."""
    return named_values_to_msg(EVENT_NAMES, [*after, *before], stamp_ns, 'position', msg)


def node_names(prefix: str, z: Sequence[float]) -> list[str]:
    """Profile entry names ``<prefix>_z0.050`` (position along the link, m)."""
    return [f'{prefix}_z{zi:.3f}' for zi in z]


def profile_to_msg(names: list[str], values: Sequence[float], rates: Sequence[float],
                   stamp_ns: int, msg: JointState | None = None) -> JointState:
    """A profile ω(z) or φ(z): one entry per node, position = value, velocity = rate."""
    msg = JointState() if msg is None else msg
    if not msg.name:
        msg.name = names
    msg.position = [float(v) for v in values]
    msg.velocity = [float(v) for v in rates]
    stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    return msg


def clock_to_msg(stamp_ns: int, msg: Clock | None = None) -> Clock:
    msg = Clock() if msg is None else msg
    stamp_from_nanoseconds(stamp_ns, msg.clock)
    return msg


def link_marker(z: Sequence[float], deflection: Sequence[float], hub_angle: float,
                stamp_ns: int, frame_id: str = 'hub', msg: Marker | None = None) -> Marker:
    """The deformed link as a LINE_STRIP in the hub frame (x along the undeformed link at
    θ = 0, y transverse): point z ↦ (z cos θ − ω sin θ, z sin θ + ω cos θ, 0)."""
    msg = Marker() if msg is None else msg
    msg.header.frame_id = frame_id
    stamp_from_nanoseconds(stamp_ns, msg.header.stamp)
    msg.ns = 'timo_link'
    msg.id = 0
    msg.type = Marker.LINE_STRIP
    msg.action = Marker.ADD
    msg.pose.orientation.w = 1.0
    msg.scale.x = 0.02
    msg.color.r, msg.color.g, msg.color.b, msg.color.a = 0.1, 0.5, 0.9, 1.0
    c, s = math.cos(hub_angle), math.sin(hub_angle)
    msg.points = [Point(x=zi * c - wi * s, y=zi * s + wi * c, z=0.0)
                  for zi, wi in zip(z, deflection, strict=True)]
    return msg


def diagnostics_to_msg(name: str, hardware_id: str, level: bytes, message: str,
                       values: dict[str, object], stamp_ns: int) -> DiagnosticArray:
    """One DiagnosticStatus (``DiagnosticStatus.OK``/``WARN``/``ERROR``/``STALE``)."""
    status = DiagnosticStatus(level=level, name=name, message=message,
                              hardware_id=hardware_id,
                              values=[KeyValue(key=k, value=str(v)) for k, v in values.items()])
    out = DiagnosticArray(status=[status])
    stamp_from_nanoseconds(stamp_ns, out.header.stamp)
    return out
