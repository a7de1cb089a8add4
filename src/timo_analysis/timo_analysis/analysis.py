"""Read a twin bag (rosbag2 MCAP) into named numpy arrays, for reports and notebooks.

Quick start (a notebook, with ``AMENT_PREFIX_PATH`` set so that rclpy finds the messages)::

    from timo_analysis.analysis import load_bag
    run = load_bag('bags/paper_closed')          # a bag directory or one .mcap file
    run.topics                                    # ['boundary_state', 'command', ...]
    bs = run['boundary_state']                    # a TopicArrays
    bs.t, bs.names                                # (K,) s from header stamps; entry names
    bs.position[:, 0]                             # θ (rad); bs.value('hub_angle') is the same
    a = run.arrays()                              # the names of closed_loop.ARRAY_DOCS
    a['theta'], a['u'], a['w_profile']

What is read
------------
Every ``sensor_msgs/JointState`` topic of the twin (:mod:`timo_msgs_py.topics`) becomes a
:class:`TopicArrays`: one row per message, sorted by header stamp, with ``position``,
``velocity`` and ``effort`` as 2-D float64 arrays (columns = ``names``; a field the messages
leave empty has zero columns).  Messages with the same stamp are de-duplicated, keeping the
first one recorded (a lock-step plant may re-send a measurement with the same stamp).  Times
are ``stamp_ns / 1e9`` (simulation time; exact to the nanosecond, so ``t`` may differ from
``k * Tc`` of an in-process run in the last bit; :attr:`TopicArrays.stamp_ns` holds the exact
integers).  Other topics (``link_marker``, ``clock``, ``diagnostics``) are kept as raw CDR
and decoded on demand with :meth:`Run.messages`.

Topic names are matched by their last component, so ``/boundary_state`` and
``/arm2/boundary_state`` are both ``boundary_state``; pass ``namespace='/arm2'`` to
:func:`load_bag` to pick one twin out of a bag that holds several.

:meth:`Run.arrays` maps the topics to the array names of
:data:`timo_offline.closed_loop.ARRAY_DOCS`, aligned on the stamps of ``boundary_state``
(``t``); rows for which a topic has no message of that stamp are NaN.  Differences from an
in-process run, all documented in :data:`BAG_ARRAY_NOTES`: the plant publishes the energy only
with the profiles, so ``energy`` and ``beam_energy`` come with their own times ``t_energy``;
``z`` is parsed from the profile entry names (``w_z0.050``: 1 mm resolution); an open-loop bag
without ``command``/``controller_state`` topics has no ``u``, ``gamma1``, ``gamma2``,
estimates, ``e`` or ``zeta``.

:func:`write_run_bag` does the reverse for tests and demos: it writes an in-process run
(:func:`timo_offline.closed_loop.run_scenario`) as the bag the ROS graph would record.

What is trusted
---------------
:func:`load_bag` reads only a bag that passes every check of
:func:`timo_recorder.bag_reader.open_bag` (CRCs, a cut-short end, metadata.yaml, a ROS 2 bag):
anything else raises :class:`~timo_recorder.bag_reader.BagError`, pointing at
``timo bag repair``.  A whole bag may still be incomplete: :meth:`Run.input_check` says so
(:class:`InputCheck`), from the recorder's own counts in ``metadata.yaml``'s ``custom_data``
(``timo_recorder.stamp_gaps``, ``timo_recorder.messages_lost_events``), from the recorder's
check of the bag against the span the plant announced (``timo_recorder.completeness``: what
it missed after its last sample included, or that the span is unknown), from what
``timo bag repair`` dropped (``timo_recorder.repair``), and from the bag itself: each
JointState topic and ``clock`` against the samples its stamps span (the control period from
``boundary_state``, the profile period from each profile topic), over the span of
``boundary_state``.
"""
from __future__ import annotations

import json
import re
import struct
from collections.abc import Iterable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_msgs_py import topics as twin_topics
from timo_recorder.bag_reader import BagError, open_bag
from timo_recorder.completeness import COMPLETENESS_KEY

#: Notes on the arrays of :meth:`Run.arrays` that differ from an in-process run's.
BAG_ARRAY_NOTES: dict[str, str] = {
    't': 'stamp_ns / 1e9 of boundary_state (equal to k Tc to the nanosecond)',
    't_energy': '(P,) s, stamps of the energy topic (published with the profiles)',
    'energy': '(P,) J, total energy E at t_energy (the in-process run has it every period)',
    'beam_energy': '(P,) J, V_e at t_energy',
    'energy_parts': '(P, 7) J, the seven parts of E (convert.ENERGY_NAMES[2:])',
    'energy_part_names': '(7,) names of the energy_parts columns',
    'z': '(N+1,) m, parsed from the profile entry names (1 mm resolution)',
    'w_rate_profile': '(P, N+1) m/s, ω̇(z, t) (velocity of deflection_profile)',
    'phi_rate_profile': '(P, N+1) rad/s, φ̇(z, t) (velocity of rotation_profile)',
    'open_loop': '() bool, True when the bag has no command or only all-zero commands',
    'measurement_true': '(K+1, 10) from boundary_state_true; a bag without it (no sensor '
                        'model) gives a copy of measurement',
    'u_applied': '(K+1,) N from applied_command (NaN in the last row: a graph applies no '
                 'command after the last measurement); without it (no actuator model) a copy '
                 'of u; likewise gamma1_applied, gamma2_applied',
    'event_t': '(E,) s, stamps of the events topic (empty without events); event_values and '
               'event_values_before (E, P) its two halves, event_parameters (P,) the names',
}

_JOINT_STATE = 'sensor_msgs/msg/JointState'
_HEADER_RE = re.compile(r'_z(-?[0-9.]+)$')
_EMPTY = np.empty(0)


# --- reading -------------------------------------------------------------------------------

@dataclass
class TopicArrays:
    """The messages of one JointState topic as arrays, one row per (de-duplicated) stamp.

    :ivar topic: the recorded topic name (e.g. ``/boundary_state``).
    :ivar names: the entry names (``msg.name``) of the first message.
    :ivar stamp_ns: (K,) int64 header stamps, ns of simulation time, strictly increasing.
    :ivar t: (K,) float64 s, ``stamp_ns / 1e9``.
    :ivar log_time_ns: (K,) int64 MCAP log times of the kept messages.
    :ivar position, velocity, effort: (K, n) float64 (n = 0 if the field is empty).
    :ivar duplicates: how many messages were dropped because their stamp was already seen.
    """

    topic: str
    names: tuple[str, ...]
    stamp_ns: NDArray[np.int64]
    t: NDArray[np.float64]
    log_time_ns: NDArray[np.int64]
    position: NDArray[np.float64]
    velocity: NDArray[np.float64]
    effort: NDArray[np.float64]
    duplicates: int = 0

    def __len__(self) -> int:
        return int(self.stamp_ns.size)

    def column(self, name: str) -> int:
        """Index of the entry ``name`` in :attr:`names` (KeyError if absent)."""
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(f'{self.topic}: no entry {name!r}; entries: {self.names}') from None

    def value(self, name: str) -> NDArray[np.float64]:
        """The ``position`` column of entry ``name`` (e.g. ``'hub_angle'``, ``'e'``)."""
        return self.position[:, self.column(name)]

    def rate(self, name: str) -> NDArray[np.float64]:
        """The ``velocity`` column of entry ``name``."""
        return self.velocity[:, self.column(name)]

    def effort_of(self, name: str) -> NDArray[np.float64]:
        """The ``effort`` column of entry ``name`` (e.g. ``'tip_force'``)."""
        return self.effort[:, self.column(name)]


@dataclass
class Run:
    """A loaded bag: :class:`TopicArrays` by relative topic name, plus raw other topics.

    ``run['boundary_state']`` (or ``run.boundary_state``) is a :class:`TopicArrays`;
    ``'command' in run`` tells whether the bag has that topic; :meth:`arrays` gives the
    twin's array names.
    """

    path: Path
    joint_states: dict[str, TopicArrays]
    raw: dict[str, tuple[str, str, list[tuple[int, bytes]]]] = field(default_factory=dict)
    message_counts: dict[str, int] = field(default_factory=dict)
    custom_data: dict[str, str] = field(default_factory=dict)

    @property
    def topics(self) -> list[str]:
        """Relative names of every topic in the bag."""
        return sorted(set(self.joint_states) | set(self.raw))

    def __getitem__(self, topic: str) -> TopicArrays:
        return self.joint_states[topic.rsplit('/', 1)[-1]]

    def __contains__(self, topic: object) -> bool:
        return isinstance(topic, str) and topic.rsplit('/', 1)[-1] in self.joint_states

    def __getattr__(self, name: str) -> TopicArrays:
        joint_states = self.__dict__.get('joint_states', {})
        if name in joint_states:
            return joint_states[name]
        raise AttributeError(name)

    def keys(self) -> list[str]:
        return sorted(self.joint_states)

    def messages(self, topic: str) -> Iterator[tuple[int, Any]]:
        """Decode a non-JointState topic on demand: yields (log_time_ns, message object)."""
        from rclpy.serialization import deserialize_message
        from rosidl_runtime_py.utilities import get_message

        _, type_name, records = self.raw[topic.rsplit('/', 1)[-1]]
        msg_type = get_message(type_name)
        for log_time, data in records:
            yield log_time, deserialize_message(data, msg_type)

    @property
    def inputs_announced(self) -> dict | None:
        """How the twin's plant said it applied its inputs, from the bag's metadata
        (:data:`timo_msgs_py.topics.INPUTS_METADATA_KEY`, written by the recorder and by
        :func:`write_run_bag`): ``{'hold': ['held' | 'lagged'] * 3, 'mode': 'lockstep' |
        'realtime', 'stale_periods': n, 'fallback_periods': n}``; None for a bag without it
        (a real arm's, an older recorder's) or with a malformed one."""
        value = _custom_json(self.custom_data, twin_topics.INPUTS_METADATA_KEY)
        if not isinstance(value, dict):
            return None
        hold = value.get('hold')
        if (not isinstance(hold, list) or len(hold) != 3
                or not set(hold) <= {twin_topics.HOLD_HELD, twin_topics.HOLD_LAGGED}):
            return None
        return value

    @property
    def open_loop(self) -> bool:
        """True when the bag has no command topic or every command is exactly zero."""
        command = self.joint_states.get(twin_topics.COMMAND)
        if command is None or len(command) == 0:
            return True
        return bool(np.all(command.effort == 0.0))

    def input_check(self) -> InputCheck:
        """Whether this bag holds every sample of its run (see the module docstring)."""
        return input_check(self)

    def arrays(self) -> dict[str, NDArray]:
        """The run as the arrays of :data:`timo_offline.closed_loop.ARRAY_DOCS`.

        Only the names the bag has data for are present; see :data:`BAG_ARRAY_NOTES` for the
        extra names and for what differs from an in-process run.  Rows are the stamps of
        ``boundary_state``; other control-rate topics are aligned on them by stamp.
        """
        out: dict[str, NDArray] = {}
        js = self.joint_states
        base = js.get(twin_topics.BOUNDARY_STATE)
        if base is None or len(base) == 0:
            raise BagError(f'{self.path}: no {twin_topics.BOUNDARY_STATE} messages (topics: '
                           f'{", ".join(self.topics) or "none"}): not a twin run, nothing to '
                           'analyse')
        if base is not None:
            n = len(layout.BOUNDARY_QUANTITIES)
            if base.position.shape[1] != n or base.velocity.shape[1] != n:
                raise ValueError(f'{base.topic}: expected {n} positions and velocities')
            measurement = np.empty((len(base), 2 * n))
            measurement[:, 0::2] = base.position
            measurement[:, 1::2] = base.velocity
            out['t'] = base.t.copy()
            stamps = base.stamp_ns
            truth = js.get(twin_topics.BOUNDARY_STATE_TRUE)
            if truth is not None and truth.position.shape[1] == n \
                    and truth.velocity.shape[1] == n:
                exact = np.empty((len(truth), 2 * n))
                exact[:, 0::2] = truth.position
                exact[:, 1::2] = truth.velocity
                exact = _align(stamps, truth.stamp_ns, exact)
            else:
                exact = measurement.copy()
            # θ, ω(l), φ(l): the exact values, as in a run record
            out['theta'] = exact[:, layout.HUB_ANGLE].copy()
            out['theta_dot'] = exact[:, layout.HUB_ANGLE_RATE].copy()
            out['w_tip'] = exact[:, layout.TIP_DEFLECTION].copy()
            out['phi_tip'] = exact[:, layout.TIP_ROTATION].copy()
            out['measurement'] = measurement
            out['measurement_true'] = exact
            out['measurement_fields'] = np.array(layout.MEASUREMENT_FIELDS)
            command = js.get(twin_topics.COMMAND)
            applied = js.get(twin_topics.APPLIED_COMMAND)
            if command is not None and command.effort.shape[1] == layout.COMMAND_SIZE:
                c = _align(stamps, command.stamp_ns, command.effort)
                out['u'] = c[:, layout.TIP_FORCE].copy()
                out['gamma1'] = c[:, layout.HUB_TORQUE].copy()
                out['gamma2'] = c[:, layout.TIP_TORQUE].copy()
                if applied is None:
                    for name in ('u', 'gamma1', 'gamma2'):
                        out[f'{name}_applied'] = out[name].copy()
            if applied is not None and applied.effort.shape[1] == layout.COMMAND_SIZE:
                a = _align(stamps, applied.stamp_ns, applied.effort)
                out['u_applied'] = a[:, layout.TIP_FORCE].copy()
                out['gamma1_applied'] = a[:, layout.HUB_TORQUE].copy()
                out['gamma2_applied'] = a[:, layout.TIP_TORQUE].copy()
            state = js.get(twin_topics.CONTROLLER_STATE)
            if state is not None and state.position.shape[1] == 12:
                s = _align(stamps, state.stamp_ns, state.position)
                for i, name in enumerate(('K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat')):
                    out[name] = s[:, i].copy()
                out['D_hat'] = s[:, 5:8].copy()
                out['e'] = s[:, 8].copy()
                out['zeta'] = s[:, 9:12].copy()
            disturbance = js.get(twin_topics.DISTURBANCE)
            if disturbance is not None and disturbance.effort.shape[1] == 3:
                out['disturbance'] = _align(stamps, disturbance.stamp_ns, disturbance.effort)
        energy = js.get(twin_topics.ENERGY)
        if energy is not None and energy.position.shape[1] >= 2:
            out['t_energy'] = energy.t.copy()
            out['energy'] = energy.position[:, 0].copy()
            out['beam_energy'] = energy.position[:, 1].copy()
            out['energy_parts'] = energy.position[:, 2:].copy()
            out['energy_part_names'] = np.array(energy.names[2:])
        deflection = js.get(twin_topics.DEFLECTION_PROFILE)
        rotation = js.get(twin_topics.ROTATION_PROFILE)
        if deflection is not None:
            out['z'] = np.array([_node_position(name) for name in deflection.names])
            out['t_profile'] = deflection.t.copy()
            out['w_profile'] = deflection.position.copy()
            out['w_rate_profile'] = deflection.velocity.copy()
            if rotation is not None:
                out['phi_profile'] = _align(deflection.stamp_ns, rotation.stamp_ns,
                                            rotation.position)
                out['phi_rate_profile'] = _align(deflection.stamp_ns, rotation.stamp_ns,
                                                 rotation.velocity)
        elif rotation is not None:
            out['z'] = np.array([_node_position(name) for name in rotation.names])
            out['t_profile'] = rotation.t.copy()
            out['phi_profile'] = rotation.position.copy()
            out['phi_rate_profile'] = rotation.velocity.copy()
        out.update(self._events())
        out['open_loop'] = np.array(self.open_loop)
        return out

    def _events(self) -> dict[str, NDArray]:
        """The event arrays of a run record from the ``events`` topic (empty without it)."""
        names = layout.EVENT_PARAMETERS
        count = len(names)
        events = self.joint_states.get(twin_topics.EVENTS)
        if events is None or len(events) == 0 or events.position.shape[1] != 2 * count:
            values = before = np.empty((0, count))
            t = np.empty(0)
        else:
            t = events.t.copy()
            values = events.position[:, :count].copy()
            before = events.position[:, count:].copy()
        return {'event_t': t, 'event_parameters': np.array(names), 'event_values': values,
                'event_values_before': before}


def _node_position(name: str) -> float:
    match = _HEADER_RE.search(name)
    if match is None:
        raise BagError(f'profile entry {name!r} does not end in _z<position>: not a twin '
                       'profile')
    return float(match.group(1))


def _align(base: NDArray[np.int64], stamps: NDArray[np.int64], values: NDArray) -> NDArray:
    """Rows of ``values`` (at sorted unique ``stamps``) placed on ``base`` stamps; NaN gaps."""
    out = np.full((base.size,) + values.shape[1:], np.nan)
    if stamps.size == 0 or base.size == 0:
        return out
    index = np.searchsorted(base, stamps)
    inside = index < base.size
    hit = np.zeros(stamps.size, dtype=bool)
    hit[inside] = base[index[inside]] == stamps[inside]
    out[index[hit]] = values[hit]
    return out



class _JointStateParser:
    """A CDR (little/big-endian XCDR1) parser for sensor_msgs/JointState, ~20x faster than
    generic deserialisation; falls back to rclpy for anything unexpected."""

    def __init__(self) -> None:
        self._names_cache: dict[bytes, tuple[str, ...]] = {}
        self._f64 = {0: np.dtype('>f8'), 1: np.dtype('<f8')}

    def parse(self, data: bytes | memoryview
              ) -> tuple[int, tuple[str, ...], NDArray, NDArray, NDArray]:
        """(stamp ns, names, position, velocity, effort) of one serialised JointState."""
        kind = data[1]
        if data[0] != 0 or kind not in (0, 1):     # 0x0000 CDR_BE, 0x0001 CDR_LE
            raise ValueError('unsupported CDR encapsulation')
        order = '<' if kind == 1 else '>'
        f64 = self._f64[kind]
        unpack = struct.unpack_from
        sec, nsec, length = unpack(order + 'iII', data, 4)
        pos = 16 + length                         # CDR alignment is relative to byte 4
        pos = ((pos - 4 + 3) & ~3) + 4
        count, = unpack(order + 'I', data, pos)
        pos += 4
        start = pos
        for _ in range(count):
            pos = ((pos - 4 + 3) & ~3) + 4
            length, = unpack(order + 'I', data, pos)
            pos += 4 + length
        key = bytes(data[start:pos])
        names = self._names_cache.get(key)
        if names is None:
            names, p = [], start
            for _ in range(count):
                p = ((p - 4 + 3) & ~3) + 4
                length, = unpack(order + 'I', data, p)
                names.append(bytes(data[p + 4:p + 3 + length]).decode())
                p += 4 + length
            names = tuple(names)
            self._names_cache[key] = names
        arrays = []
        for _ in range(3):
            pos = ((pos - 4 + 3) & ~3) + 4
            count, = unpack(order + 'I', data, pos)
            pos += 4
            if count:
                pos = ((pos - 4 + 7) & ~7) + 4
                arrays.append(np.frombuffer(data, f64, count, pos))
                pos += 8 * count
            else:
                arrays.append(_EMPTY)
        if pos > len(data):
            raise ValueError('truncated JointState')
        return sec * 1_000_000_000 + nsec, names, arrays[0], arrays[1], arrays[2]


def _stack(rows: list[NDArray], what: str, topic: str) -> NDArray:
    if not rows:
        return np.empty((0, 0))
    widths = {r.size for r in rows}
    if len(widths) != 1:
        raise BagError(f'{topic}: {what} has varying lengths {sorted(widths)}')
    return np.array(rows, dtype=np.float64).reshape(len(rows), widths.pop())


def load_bag(path: str | Path, namespace: str | None = None,
             topics: Iterable[str] | None = None) -> Run:
    """Load a twin bag: a rosbag2 directory (``<run>_0.mcap`` + ``metadata.yaml``) or a file.

    :param path: the bag directory or one ``.mcap`` file.
    :param namespace: keep only topics in this namespace (e.g. ``'/arm2'``); default: any,
        but a bag with the same relative topic in two namespaces is an error.
    :param topics: relative topic names to read (default: all).
    :return: a :class:`Run`; ``run.arrays()`` gives the names of ``closed_loop.ARRAY_DOCS``.
    """
    path = Path(path)
    wanted = None if topics is None else {t.rsplit('/', 1)[-1] for t in topics}
    prefix = None if namespace is None else '/' + namespace.strip('/')
    parser = _JointStateParser()
    # relative topic -> (full name, type, [(log_time, stamp, names, pos, vel, eff)])
    collected: dict[str, tuple[str, list]] = {}
    raw: dict[str, tuple[str, str, list[tuple[int, bytes]]]] = {}
    counts: dict[str, int] = {}
    fallback = None
    bag = open_bag(path)                # checked: raises BagError unless the bag is whole
    for message in bag.messages(ordered=False):
        full = message.topic
        parent, _, relative = full.rpartition('/')
        if prefix is not None and (parent or '/') != prefix:
            continue
        if wanted is not None and relative not in wanted:
            continue
        type_name = message.type
        counts[relative] = counts.get(relative, 0) + 1
        if _normal_type(type_name) != _JOINT_STATE:
            entry = raw.setdefault(relative, (full, _normal_type(type_name), []))
            _same_topic(entry[0], full)
            entry[2].append((message.log_time_ns, message.data))
            continue
        entry = collected.setdefault(relative, (full, []))
        _same_topic(entry[0], full)
        try:
            parsed = parser.parse(message.data)
        except (ValueError, IndexError, struct.error):
            if fallback is None:
                fallback = _rclpy_joint_state()
            try:
                parsed = fallback(message.data)
            except Exception as error:  # noqa: BLE001 - rclpy's deserialiser raises bare ones
                raise BagError(f'{path}: a {full} message at log time {message.log_time_ns} '
                               f'ns is not a JointState ({error})') from None
        entry[1].append((message.log_time_ns,) + parsed)
    joint_states = {}
    for relative, (full, rows) in collected.items():
        joint_states[relative] = _topic_arrays(full, rows)
    return Run(path=path, joint_states=joint_states, raw=raw, message_counts=counts,
               custom_data=bag.custom_data)


def _normal_type(name: str) -> str:
    # 'sensor_msgs/JointState' (ROS 1 style) and 'sensor_msgs/msg/JointState' are the same.
    parts = name.split('/')
    if len(parts) == 2:
        return f'{parts[0]}/msg/{parts[1]}'
    return name


def _same_topic(first: str, other: str) -> None:
    if first != other:
        raise BagError(f'the bag has both {first} and {other}: choose one twin with its '
                       'namespace (namespace=, timo report --namespace)')


def _rclpy_joint_state():
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import JointState

    def parse(data: bytes):
        msg = deserialize_message(bytes(data), JointState)
        stamp = msg.header.stamp.sec * 1_000_000_000 + msg.header.stamp.nanosec
        return (stamp, tuple(msg.name), np.array(msg.position, dtype=np.float64),
                np.array(msg.velocity, dtype=np.float64), np.array(msg.effort, dtype=np.float64))
    return parse


def _topic_arrays(topic: str, rows: list) -> TopicArrays:
    stamps = np.array([r[1] for r in rows], dtype=np.int64)
    order = np.argsort(stamps, kind='stable')
    sorted_stamps = stamps[order]
    keep = np.ones(order.size, dtype=bool)
    keep[1:] = sorted_stamps[1:] != sorted_stamps[:-1]   # first recorded of each stamp
    chosen = order[keep]
    kept = [rows[i] for i in chosen]
    names = kept[0][2] if kept else ()
    for r in kept:
        if r[2] != names:
            raise BagError(f'{topic}: entry names change from {names} to {r[2]}')
    stamp_ns = sorted_stamps[keep]
    return TopicArrays(
        topic=topic, names=tuple(names), stamp_ns=stamp_ns, t=stamp_ns / 1e9,
        log_time_ns=np.array([r[0] for r in kept], dtype=np.int64),
        position=_stack([r[3] for r in kept], 'position', topic),
        velocity=_stack([r[4] for r in kept], 'velocity', topic),
        effort=_stack([r[5] for r in kept], 'effort', topic),
        duplicates=int(order.size - chosen.size))


def load_arrays(path: str | Path, namespace: str | None = None) -> dict[str, NDArray]:
    """The arrays of a bag (``load_bag(path).arrays()``) or of a ``timo sim`` ``.npz``."""
    path = Path(path)
    if path.suffix == '.npz':
        return load_npz(path)
    return load_bag(path, namespace=namespace).arrays()


def load_npz(path: str | Path) -> dict[str, NDArray]:
    """The arrays of a ``timo sim`` ``.npz``.

    :raises BagError: not there, not an ``.npz``, or without the run's arrays.
    """
    import zipfile
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {k: data[k] for k in data.files}
    except FileNotFoundError:
        raise BagError(f'{path}: no such file') from None
    except (OSError, ValueError, EOFError, zipfile.BadZipFile) as error:
        raise BagError(f'{path}: not a timo sim .npz ({error})') from None
    missing = [k for k in ('t', 'theta', 'w_tip') if k not in arrays]
    if missing:
        raise BagError(f'{path}: not a timo sim run (no {", ".join(missing)} array)')
    return arrays


# --- completeness ------------------------------------------------------------------------

#: Topics with one sample per control period, and topics at the profile rate.
CONTROL_RATE_TOPICS = (twin_topics.BOUNDARY_STATE, twin_topics.COMMAND,
                       twin_topics.CONTROLLER_STATE, twin_topics.DISTURBANCE, twin_topics.CLOCK)
PROFILE_RATE_TOPICS = (twin_topics.DEFLECTION_PROFILE, twin_topics.ROTATION_PROFILE,
                       twin_topics.ENERGY, twin_topics.LINK_MARKER)
#: custom_data keys: the recorder's stamp gaps and lost events, what repair dropped.
STAMP_GAPS_KEY = 'timo_recorder.stamp_gaps'
LOST_EVENTS_KEY = 'timo_recorder.messages_lost_events'
REPAIR_KEY = 'timo_recorder.repair'
OLD_REPAIR_KEY = 'timo_recorder.repaired'


@dataclass(frozen=True)
class InputCheck:
    """Whether a run's input is complete.

    :ivar complete: no sample is known or seen to be missing.
    :ivar missing: relative topic → samples missing (the larger of what the stamps show and
        what the recorder or repair counted).
    :ivar expected: relative topic → samples its stamps' period spans over the run.
    :ivar warnings: one line per finding, for people (``timo report`` prints them).
    """

    complete: bool = True
    missing: dict[str, int] = field(default_factory=dict)
    expected: dict[str, int] = field(default_factory=dict)
    warnings: tuple[str, ...] = ()

    @property
    def missing_total(self) -> int:
        return sum(self.missing.values())

    def to_dict(self) -> dict[str, Any]:
        return {'complete': self.complete, 'missing': dict(self.missing),
                'expected': dict(self.expected), 'warnings': list(self.warnings)}


def _dominant_step(stamps: NDArray[np.int64]) -> int | None:
    steps = np.diff(stamps)
    steps = steps[steps > 0]
    return int(np.median(steps)) if steps.size else None


def missing_samples(stamps: NDArray[np.int64], period: int, start: int, end: int) -> int:
    """Samples missing from sorted unique ``stamps`` of a topic sampled every ``period`` ns
    over [start, end]: the gaps inside, and what is missing before the first and after the
    last (a gap of k periods is k - 1 missing samples, as the recorder counts them)."""
    if stamps.size == 0:
        return (end - start) // period + 1
    gaps = np.rint(np.diff(stamps) / period).astype(np.int64) - 1
    inside = int(gaps[gaps > 0].sum())
    head = max((int(stamps[0]) - start) // period, 0)
    tail = max((end - int(stamps[-1])) // period, 0)
    return inside + head + tail


def _custom_json(custom: Mapping[str, str], key: str) -> Any:
    try:
        return json.loads(custom[key]) if key in custom else None
    except (TypeError, ValueError):
        return None


def input_check(run: Run) -> InputCheck:
    """See :class:`InputCheck` and the module docstring."""
    custom = run.custom_data
    base = run.joint_states.get(twin_topics.BOUNDARY_STATE)
    missing: dict[str, int] = {}
    expected: dict[str, int] = {}
    warnings: list[str] = []
    seen: dict[str, int] = {}
    if base is not None and len(base) >= 2:
        start, end = int(base.stamp_ns[0]), int(base.stamp_ns[-1])
        control = _dominant_step(base.stamp_ns)
        stamps_of: dict[str, NDArray[np.int64]] = {
            name: topic.stamp_ns for name, topic in run.joint_states.items()}
        for name in (twin_topics.CLOCK, twin_topics.LINK_MARKER):
            if name in run.raw:
                stamps_of[name] = np.unique(np.array([log for log, _ in run.raw[name][2]],
                                                     dtype=np.int64))
        for name, stamps in stamps_of.items():
            if name in CONTROL_RATE_TOPICS:
                period = control
            elif name in PROFILE_RATE_TOPICS and stamps.size >= 2:
                period = _dominant_step(stamps)
            else:
                continue
            if not period:
                continue
            expected[name] = (end - start) // period + 1
            inside = stamps[(stamps >= start) & (stamps <= end)]
            seen[name] = missing_samples(inside, period, start, end)
    gaps = _custom_json(custom, STAMP_GAPS_KEY)
    reported: dict[str, int] = {}
    if isinstance(gaps, dict):
        reported = {str(k): int(v) for k, v in gaps.items()
                    if isinstance(v, int) and not isinstance(v, bool)}
    for name in sorted(set(seen) | set(reported)):
        count = max(seen.get(name, 0), reported.get(name, 0))
        if count > 0:
            missing[name] = count
            source = []
            if seen.get(name):
                source.append(f'{seen[name]} in the stamps')
            if reported.get(name):
                source.append(f'{reported[name]} counted by the recorder')
            of = f' of {expected[name]}' if name in expected else ''
            warnings.append(f'{name}: {count}{of} samples missing ({", ".join(source)})')
    span = _custom_json(custom, COMPLETENESS_KEY)
    if isinstance(span, dict):
        for name, count in (span.get('missing') or {}).items():
            if isinstance(count, int) and count > missing.get(name, 0):
                missing[name] = count
                if name in (span.get('expected') or {}):
                    expected[name] = int(span['expected'][name])
        if span.get('complete') is not True and span.get('reason'):
            warnings.append(f"the recorder: {span['reason']}")
    lost = custom.get(LOST_EVENTS_KEY, '0')
    if lost.isdigit() and int(lost) > 0:
        warnings.append(f'the recorder reported {lost} lost-message events')
    repair = _custom_json(custom, REPAIR_KEY)
    if isinstance(repair, dict):
        dropped = repair.get('dropped_messages') or {}
        total = sum(v for v in dropped.values() if isinstance(v, int))
        unknown = repair.get('dropped_unknown_chunks') or 0
        if total or unknown or repair.get('cut_at') is not None:
            what = f'{total} messages' + (f' and {unknown} chunk(s) of unknown content'
                                           if unknown else '')
            cut = ' and its file was cut short' if repair.get('cut_at') is not None else ''
            warnings.append(f'the bag was repaired: {what} were dropped{cut} '
                            '(timo bag repair)')
            for topic, count in dropped.items():
                relative = str(topic).rsplit('/', 1)[-1]
                if isinstance(count, int) and count > missing.get(relative, 0):
                    missing[relative] = count
    elif custom.get(OLD_REPAIR_KEY) == 'true':
        warnings.append('the bag was repaired after its recording was cut short: what was '
                        'lost is not recorded')
    return InputCheck(not warnings, missing, expected, tuple(warnings))


# --- writing (tests, demos) ----------------------------------------------------------------

_PRIMITIVES = {'bool', 'byte', 'char', 'float32', 'float64', 'int8', 'uint8', 'int16',
               'uint16', 'int32', 'uint32', 'int64', 'uint64', 'string', 'wstring'}


class BagWriter:
    """Write ROS message objects into a bag with the recorder's writer
    (:class:`timo_recorder.bag_writer.BagWriter`: rosbag2 layout, ``metadata.yaml``), with
    log time = the given stamp; relative topics are put into ``namespace``.  For tests and
    for turning an in-process run into the bag the graph would have recorded.
    """

    def __init__(self, directory: str | Path, namespace: str = '/',
                 custom_data: Mapping[str, str] | None = None) -> None:
        from timo_recorder.bag_writer import BagWriter as RecorderWriter

        self._bag = RecorderWriter(directory, overwrite=True,
                                   custom_data=dict(custom_data or {}))
        self.directory = self._bag.directory
        self._namespace = '/' + namespace.strip('/')
        self._channels: dict[str, int] = {}

    def write(self, topic: str, type_name: str, message: Any, log_time_ns: int) -> None:
        """Write ``message`` (a message object, or its CDR bytes) at ``log_time_ns``."""
        from rclpy.serialization import serialize_message

        from timo_msgs_py import topics as contract
        full = topic if topic.startswith('/') else (
            self._namespace.rstrip('/') + '/' + topic)
        channel = self._channels.get(full)
        if channel is None:
            qos = contract.TOPICS.get(full.rsplit('/', 1)[-1], (None, contract.CONTROL_QOS))[1]
            channel = self._channels[full] = self._bag.add_topic(full, type_name, qos)
        data = message if isinstance(message, bytes) else serialize_message(message)
        self._bag.write(channel, data, log_time=int(log_time_ns))

    def close(self) -> None:
        self._bag.close()

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def write_run_bag(directory: str | Path, record: Mapping[str, NDArray],
                  namespace: str = '/', controller: bool | None = None,
                  frame_id: str = 'hub', topics: Iterable[str] | None = None) -> Path:
    """Write an in-process run (``closed_loop.run_scenario``) as the bag the ROS graph records.

    The messages are those the plant and controller nodes publish, built with
    :mod:`timo_msgs_py.convert` (the loop's own as the nodes write them, in fixed-layout CDR,
    four times faster than serialising messages): boundary_state, disturbance and clock every
    period; command and controller_state when ``controller`` (default: not
    ``record['open_loop']``); boundary_state_true, applied_command and events when the record
    has them (an exact measurement that differs from the given one, an applied input that
    differs from the command, events), as the plant publishes them only with those options on;
    profiles, energy and link_marker at the rows of ``t_profile``; one diagnostics message
    per simulated second.  What a run record does not hold is written as zeros: the profile
    rates and the seven energy parts.  Stamps are ``round(t * 1e9)`` ns.  ``topics``: only
    these relative names (default: every one above), e.g. those a shadow twin reads.
    ``metadata.yaml`` gets the plant's announcement of its inputs as a recorder writes it
    (:data:`timo_msgs_py.topics.INPUTS_METADATA_KEY`: lock-step, no stale period, lagged
    where the scenario's time constant is > 0).

    :return: the bag directory.
    """
    from builtin_interfaces.msg import Time  # noqa: F401  (ensures the message package loads)
    from diagnostic_msgs.msg import DiagnosticStatus

    from timo_msgs_py import convert

    if controller is None:
        controller = not bool(np.asarray(record.get('open_loop', False)))
    t = np.asarray(record['t'])
    stamps = np.rint(t * 1e9).astype(np.int64)
    measurement = np.asarray(record['measurement'])
    command = np.column_stack([record['u'], record['gamma1'], record['gamma2']])
    # what the plant publishes only with those options on
    truth = np.asarray(record.get('measurement_true', measurement))
    truth = None if np.array_equal(truth, measurement) else truth
    applied = command
    if 'u_applied' in record:
        applied = np.column_stack([record['u_applied'], record['gamma1_applied'],
                                   record['gamma2_applied']])
    applied = None if np.array_equal(applied, command) else applied
    event_t = np.rint(np.asarray(record.get('event_t', ())) * 1e9).astype(np.int64)
    event_rows = {int(s): i for i, s in enumerate(event_t)}
    estimates = np.column_stack([record['K_hat'], record['M_hat'], record['EI_hat'],
                                 record['J_hat'], record['Ih_hat'], record['D_hat']])
    errors = np.column_stack([record['e'], record['zeta']])
    t_profile = np.rint(np.asarray(record['t_profile']) * 1e9).astype(np.int64)
    profile_row = {int(s): i for i, s in enumerate(t_profile)}
    z = np.asarray(record['z'])
    w_names, phi_names = convert.node_names('w', z), convert.node_names('phi', z)
    zeros = [0.0] * z.size
    row_of_stamp = {int(s): k for k, s in enumerate(stamps)}
    T = twin_topics

    def kind(topic: str) -> str:
        return T.TOPICS[topic][0]

    js = kind(T.BOUNDARY_STATE)
    wanted = set(T.TOPICS) if topics is None else set(topics)
    if truth is None:
        wanted.discard(T.BOUNDARY_STATE_TRUE)
    if applied is None:
        wanted.discard(T.APPLIED_COMMAND)
    if not controller:
        wanted -= {T.COMMAND, T.CONTROLLER_STATE}
    profiles = wanted & {T.DEFLECTION_PROFILE, T.ROTATION_PROFILE, T.ENERGY, T.LINK_MARKER}
    # what the plant node announces and the recorder writes: a lock-step run, never stale
    hold = T.input_hold_text(_lagged_inputs(record, command, applied)).split(',')
    announced = {'hold': hold,
                 'mode': 'lockstep', 'stale_periods': 0, 'fallback_periods': 0}
    custom = {T.INPUTS_METADATA_KEY: json.dumps(announced, sort_keys=True)}
    with BagWriter(directory, namespace, custom_data=custom) as bag:
        next_diagnostics = 0
        for k, stamp in enumerate(stamps.tolist()):
            e = event_rows.get(stamp)
            if e is not None and T.EVENTS in wanted:
                bag.write(T.EVENTS, js, convert.events_to_msg(
                    record['event_values'][e].tolist(),
                    record['event_values_before'][e].tolist(), stamp), stamp)
            if T.BOUNDARY_STATE_TRUE in wanted:
                bag.write(T.BOUNDARY_STATE_TRUE, js,
                          convert.measurement_to_cdr(truth[k].tolist(), stamp), stamp)
            if T.BOUNDARY_STATE in wanted:
                bag.write(T.BOUNDARY_STATE, js,
                          convert.measurement_to_cdr(measurement[k].tolist(), stamp), stamp)
            if T.DISTURBANCE in wanted:
                bag.write(T.DISTURBANCE, js,
                          convert.disturbance_to_cdr(record['disturbance'][k].tolist(), stamp),
                          stamp)
            if T.CLOCK in wanted:
                bag.write(T.CLOCK, kind(T.CLOCK), convert.clock_to_cdr(stamp), stamp)
            p = profile_row.get(stamp) if profiles else None
            if p is not None:
                if T.DEFLECTION_PROFILE in wanted:
                    bag.write(T.DEFLECTION_PROFILE, js, convert.profile_to_msg(
                        w_names, record['w_profile'][p].tolist(), zeros, stamp), stamp)
                if T.ROTATION_PROFILE in wanted:
                    bag.write(T.ROTATION_PROFILE, js, convert.profile_to_msg(
                        phi_names, record['phi_profile'][p].tolist(), zeros, stamp), stamp)
                k_e = row_of_stamp.get(stamp, k)
                if T.ENERGY in wanted:
                    bag.write(T.ENERGY, js, convert.energy_to_msg(
                        float(record['energy'][k_e]), float(record['beam_energy'][k_e]),
                        [0.0] * 7, stamp), stamp)
                if T.LINK_MARKER in wanted:
                    bag.write(T.LINK_MARKER, kind(T.LINK_MARKER), convert.link_marker(
                        z.tolist(), record['w_profile'][p].tolist(), float(measurement[k, 0]),
                        stamp, frame_id), stamp)
            if T.APPLIED_COMMAND in wanted:
                bag.write(T.APPLIED_COMMAND, js, convert.applied_command_to_cdr(
                    applied[k].tolist(), stamp), stamp)
            if T.COMMAND in wanted:
                bag.write(T.COMMAND, js, convert.command_to_cdr(command[k].tolist(), stamp),
                          stamp)
            if T.CONTROLLER_STATE in wanted:
                bag.write(T.CONTROLLER_STATE, js, convert.controller_state_to_cdr(
                    estimates[k].tolist(), errors[k].tolist(), stamp), stamp)
            if stamp >= next_diagnostics and T.DIAGNOSTICS in wanted:
                bag.write(T.DIAGNOSTICS, kind(T.DIAGNOSTICS),
                          convert.diagnostics_to_msg(
                              'timo_plant: loop', 'timo_twin', DiagnosticStatus.OK,
                              'written by analysis.write_run_bag', {'t': stamp / 1e9}, stamp),
                          stamp)
                next_diagnostics += 1_000_000_000
    return Path(directory)


def _lagged_inputs(record: Mapping[str, NDArray], command: NDArray,
                   applied: NDArray | None) -> list[bool]:
    """Per input, whether the run's plant lagged it: its scenario's ``<input>_time_constant``
    > 0 (``record['scenario_yaml']``), else (a record without its scenario) an applied input
    that a plant holding commands would not apply
    (:func:`timo_sim_node.core.input_hold.held_inputs`)."""
    text = record.get('scenario_yaml')
    if text is not None:
        import yaml

        from timo_sim_node.core.realism import TIME_CONSTANT_KEYS
        sections = yaml.safe_load(str(np.asarray(text))) or {}
        plant = next((body.get('ros__parameters', {}) for name, body in sections.items()
                      if str(name).rsplit('/', 1)[-1] == twin_topics.PLANT_NODE), {})
        return [float(plant.get(key, 0.0)) > 0.0 for key in TIME_CONSTANT_KEYS]
    if applied is None:
        return [False, False, False]
    from timo_sim_node.core.input_hold import held_inputs
    return [not held for held in held_inputs(applied, command)]
