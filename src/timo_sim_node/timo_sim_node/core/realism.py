"""What real hardware adds to the paper's ideal loop: actuator limits and lag, a sensor model,
and events that change the plant during a run (no ROS import).

Every option is off by default; with all of them off the loops take exactly the paths they took
before these options existed (the same bits).  The same objects run in the plant node
(``timo_sim_node.plant_node``) and the Python loop (``timo_offline.closed_loop``), and
:mod:`.realism_compiled` ports them line for line for the compiled batch loop, so the three
give the same bits with every option on.

**Actuators** (the plant's inputs u, γ1, γ2, ``layout.COMMAND_FIELDS`` order).  Per input, a
bound b (``<input>_limit``, 0: none) and a time constant τ (``<input>_time_constant``, 0:
none)::

    c_sat = min(max(c, −b), b)         the command, saturated
    τ ȧ + a = c_sat                    the applied input a, first order; a = c_sat when τ = 0

The saturation comes first (a bounded actuator reference), so the lag's output never leaves
[−b, b] either.  c_sat is held over the control period (zero-order hold) and the lag is
integrated exactly over each plant step, a_{j+1} = c_sat + (a_j − c_sat) e^{−Δt/τ}; the plant
takes a at the step ends, as it samples the disturbances.  Every lag starts at rest (a = 0 at
t = 0).  The *applied input of period k* is a(t_k) (with lag) or c_sat(c_k); a period whose
command exceeds a bound counts as saturated.

**Sensor** (what the plant publishes on ``boundary_state``; per measured quantity i of
``layout.MEASUREMENT_FIELDS``: ``noise_<i>`` = σ_i, ``bias_<i>`` = b_i, ``quantisation_<i>`` =
q_i; ``sensor_delay`` = d periods; ``noise_seed``)::

    s_k,i = Q_i(y_k,i + b_i + σ_i n_k,i)     n_k,i ~ N(0, 1)
    Q_i(x) = q_i ⌊x / q_i + ½⌋                (the nearest multiple, halves up; q_i = 0: x)
    published_k = s_{k−d}                     (s_0 while k < d)

y_k is the plant's exact measurement (published on ``boundary_state_true``).  The noise is
sampled at the measurement (before the delay, as a sensor and its ADC would), so a delay shifts
the published stream by d periods and nothing else.  n comes from numpy's
``default_rng(noise_seed)`` (PCG64) in blocks of :data:`NOISE_BLOCK` periods × 10 channels,
row k for period k (:func:`noise_table`); it is drawn only when some σ_i > 0, and all ten
channels are drawn every period, so changing one channel's σ leaves the others' noise as it
was.  The stamp of a published measurement is its publication instant t_k (the lock-step
protocol answers stamps).

**Events** (``events``): time-stamped changes of the plant's parameters, e.g. a payload
picked up at t = 10 s::

    events: 't=10.0 tip_mass=3.0 tip_inertia=0.15; t=12.0 disturbance_scale=2.0'

(a string with ``;`` between events, or a list of one string per event).  The time is a
whole number of control periods (a step boundary) after t = 0; the parameters that can change
are :data:`EVENT_PARAMETERS`.  An event of t_e = k Tc applies at control instant k before its
measurement is taken: the state (positions and velocities) is kept, so a tip-mass jump ΔM
changes the energy by ½ ΔM ẏ(l)² (and ΔJ by ½ ΔJ φ̇(l)²), and the steps from t_e on use the new
values (the disturbance too: d(t_e) of row k is the new one).  Each event's parameters are
validated as a whole, the leapfrog stability bound included.
"""
from __future__ import annotations

import math
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_sim_node.core.parameters import PlantParameters

#: Units of the measured quantities, ``layout.MEASUREMENT_FIELDS`` order.
MEASUREMENT_UNITS: tuple[str, ...] = ('rad', 'rad/s', 'm', 'm/s', '1', '1/s', 'rad', 'rad/s',
                                      'rad/m', 'rad/(m s)')
#: Units of the inputs, ``layout.COMMAND_FIELDS`` order (u, γ1, γ2).
COMMAND_UNITS: tuple[str, ...] = ('N', 'N m', 'N m')
_SYMBOLS = {'tip_force': 'u', 'hub_torque': 'γ1', 'tip_torque': 'γ2'}

LIMIT_KEYS = tuple(f'{name}_limit' for name in layout.COMMAND_FIELDS)
TIME_CONSTANT_KEYS = tuple(f'{name}_time_constant' for name in layout.COMMAND_FIELDS)
NOISE_KEYS = tuple(f'noise_{name}' for name in layout.MEASUREMENT_FIELDS)
BIAS_KEYS = tuple(f'bias_{name}' for name in layout.MEASUREMENT_FIELDS)
QUANTISATION_KEYS = tuple(f'quantisation_{name}' for name in layout.MEASUREMENT_FIELDS)
SENSOR_DELAY = 'sensor_delay'
NOISE_SEED = 'noise_seed'
EVENTS = 'events'
#: Largest sensor delay, control periods.
MAX_DELAY = 100_000
#: Periods of noise drawn at a time (rows of one ``standard_normal((NOISE_BLOCK, 10))``).
NOISE_BLOCK = 1000
#: Plant parameters an event may change (the grid, the step and the clamp stay).
EVENT_PARAMETERS: tuple[str, ...] = layout.EVENT_PARAMETERS
_PLANT_EVENT_PARAMETERS = EVENT_PARAMETERS[:-1]


def _key_docs() -> dict[str, tuple[Any, str]]:
    docs: dict[str, tuple[Any, str]] = {}
    for key, name, unit in zip(LIMIT_KEYS, layout.COMMAND_FIELDS, COMMAND_UNITS, strict=True):
        docs[key] = (0.0, f'saturation bound of {_SYMBOLS[name]} at the plant, {unit} (>= 0; '
                          '0: none)')
    for key, name in zip(TIME_CONSTANT_KEYS, layout.COMMAND_FIELDS, strict=True):
        docs[key] = (0.0, f'time constant τ of the first-order lag of {_SYMBOLS[name]}, s '
                          '(>= 0; 0: none)')
    for keys, what in ((NOISE_KEYS, 'standard deviation σ of the Gaussian noise on'),
                       (BIAS_KEYS, 'bias added to'),
                       (QUANTISATION_KEYS, 'quantisation step of')):
        for key, name, unit in zip(keys, layout.MEASUREMENT_FIELDS, MEASUREMENT_UNITS,
                                   strict=True):
            bound = '' if keys is BIAS_KEYS else ' (>= 0; 0: none)'
            docs[key] = (0.0, f'{what} the measured {name}, {unit}{bound}')
    docs[SENSOR_DELAY] = (0, 'delay of the published boundary_state, control periods '
                             f'(0 to {MAX_DELAY})')
    docs[NOISE_SEED] = (0, 'seed of the sensor noise (numpy default_rng; >= 0)')
    docs[EVENTS] = ('', "changes of plant parameters during the run, e.g. 't=10.0 "
                        "tip_mass=3.0 tip_inertia=0.15; t=12.0 disturbance_scale=2.0' (times "
                        'whole control periods; parameters: ' + ', '.join(EVENT_PARAMETERS)
                        + "; '' none)")
    return docs


#: Every realism key of the plant section: default and description (with units).
KEYS: dict[str, tuple[Any, str]] = _key_docs()


def declared_range(name: str) -> tuple[type, Any, Any] | None:
    """The range the plant node declares for realism key ``name``: (int or float, low, high),
    or None (``events``: a string or a list of strings).  One table for the node's
    descriptors and the scenario loader's copy of them."""
    if name == EVENTS:
        return None
    if name == SENSOR_DELAY:
        return int, 0, MAX_DELAY
    if name == NOISE_SEED:
        return int, 0, 2 ** 63 - 1
    if name in BIAS_KEYS:
        return float, -1e9, 1e9
    return float, 0.0, 1e9


def _floats(values: Sequence[Any], keys: Sequence[str], non_negative: bool
            ) -> tuple[float, ...]:
    out = []
    for key, value in zip(keys, values, strict=True):
        if isinstance(value, str):
            raise ValueError(f'{key} = {value!r} is not a number (YAML reads 1e-3 as text: '
                             'write 1.0e-3)')
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(
                value):
            raise ValueError(f'{key} = {value!r} is out of range: must be a finite float')
        if non_negative and value < 0:
            raise ValueError(f'{key} = {value!r} is out of range: must be >= 0 (0: none)')
        out.append(float(value))
    return tuple(out)


@dataclass(frozen=True)
class ActuatorModel:
    """Saturation bounds and lag time constants of u, γ1, γ2 (0: none), see the module doc."""

    limits: tuple[float, float, float] = (0.0, 0.0, 0.0)
    time_constants: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, 'limits', _floats(self.limits, LIMIT_KEYS, True))
        object.__setattr__(self, 'time_constants',
                           _floats(self.time_constants, TIME_CONSTANT_KEYS, True))

    @property
    def enabled(self) -> bool:
        return any(self.limits) or any(self.time_constants)

    def lag_factors(self, time_step: float) -> tuple[float, float, float]:
        """e^{−Δt/τ} per input (0.0 without lag)."""
        return tuple(math.exp(-time_step / tau) if tau > 0.0 else 0.0
                     for tau in self.time_constants)


@dataclass(frozen=True)
class SensorModel:
    """Noise σ, bias and quantisation step per measured quantity (``MEASUREMENT_FIELDS``
    order), the delay in control periods and the noise seed; see the module doc."""

    noise: tuple[float, ...] = (0.0,) * layout.MEASUREMENT_SIZE
    bias: tuple[float, ...] = (0.0,) * layout.MEASUREMENT_SIZE
    quantisation: tuple[float, ...] = (0.0,) * layout.MEASUREMENT_SIZE
    delay: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        object.__setattr__(self, 'noise', _floats(self.noise, NOISE_KEYS, True))
        object.__setattr__(self, 'bias', _floats(self.bias, BIAS_KEYS, False))
        object.__setattr__(self, 'quantisation',
                           _floats(self.quantisation, QUANTISATION_KEYS, True))
        for key, value, high in ((SENSOR_DELAY, self.delay, MAX_DELAY),
                                 (NOISE_SEED, self.seed, 2 ** 63 - 1)):
            if isinstance(value, bool) or not isinstance(value, int) or not 0 <= value <= high:
                raise ValueError(f'{key} = {value!r} is out of range: must be an integer from '
                                 f'0 to {high}')

    @property
    def enabled(self) -> bool:
        return (any(self.noise) or any(self.bias) or any(self.quantisation)
                or self.delay > 0)

    @property
    def noisy(self) -> bool:
        return any(self.noise)


@dataclass(frozen=True)
class Event:
    """A change of plant parameters at ``time`` (s): ``changes`` = ((name, value), ...)."""

    time: float
    changes: tuple[tuple[str, float], ...]

    def text(self) -> str:
        return ' '.join([f't={self.time!r}'] + [f'{n}={v!r}' for n, v in self.changes])


def parse_events(value: str | Sequence[str]) -> tuple[Event, ...]:
    """Events from their text (module doc): ``'t=10.0 tip_mass=3.0; t=12.0 ...'`` or a list
    of one such string per event ('', [] or None for none), sorted by time (stable)."""
    if value is None:                          # YAML's empty value
        return ()
    if isinstance(value, str):
        parts = value.split(';')
    elif isinstance(value, (list, tuple)) and all(isinstance(v, str) for v in value):
        parts = [p for v in value for p in v.split(';')]
    else:
        raise ValueError(f'{EVENTS} = {value!r} must be a string or a list of strings')
    events = []
    for part in parts:
        tokens = part.split()
        if not tokens:
            continue
        where = f'{EVENTS}: {part.strip()!r}'
        pairs = []
        for token in tokens:
            name, sep, text = token.partition('=')
            if not sep:
                raise ValueError(f'{where}: {token!r} must be NAME=VALUE')
            try:
                number = float(text)
            except ValueError:
                raise ValueError(f'{where}: {name} = {text!r} is not a number') from None
            if not math.isfinite(number):
                raise ValueError(f'{where}: {name} = {text!r} must be finite')
            pairs.append((name, number))
        if pairs[0][0] != 't':
            raise ValueError(f'{where}: an event starts with its time, t=<s>')
        changes = pairs[1:]
        if not changes:
            raise ValueError(f'{where}: an event needs at least one NAME=VALUE change')
        for name, _ in changes:
            if name not in EVENT_PARAMETERS:
                raise ValueError(f'{where}: {name!r} cannot change in an event: must be one '
                                 f'of {list(EVENT_PARAMETERS)}')
        names = [n for n, _ in changes]
        if len(set(names)) != len(names):
            raise ValueError(f'{where}: a parameter is changed twice')
        if not pairs[0][1] > 0.0:
            raise ValueError(f'{where}: t = {pairs[0][1]!r} s is out of range: must be > 0')
        events.append(Event(pairs[0][1], tuple(changes)))
    return tuple(sorted(events, key=lambda e: e.time))


def events_text(events: Sequence[Event]) -> str:
    """The canonical text of ``events`` (what :func:`parse_events` reads back)."""
    return '; '.join(e.text() for e in events)


@dataclass(frozen=True)
class Realism:
    """All realism options of a run (module doc); the default is the paper's ideal loop."""

    actuator: ActuatorModel = field(default_factory=ActuatorModel)
    sensor: SensorModel = field(default_factory=SensorModel)
    events: tuple[Event, ...] = ()

    @property
    def enabled(self) -> bool:
        return self.actuator.enabled or self.sensor.enabled or bool(self.events)

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> Realism:
        """From plant-section values by key (:data:`KEYS`; missing keys keep their default,
        other keys are ignored)."""
        def get(key: str) -> Any:
            return values.get(key, KEYS[key][0])

        def ints(key: str) -> Any:
            value = get(key)
            return int(value) if isinstance(value, float) and value.is_integer() else value

        return cls(
            actuator=ActuatorModel(tuple(get(k) for k in LIMIT_KEYS),
                                   tuple(get(k) for k in TIME_CONSTANT_KEYS)),
            sensor=SensorModel(tuple(get(k) for k in NOISE_KEYS),
                               tuple(get(k) for k in BIAS_KEYS),
                               tuple(get(k) for k in QUANTISATION_KEYS),
                               ints(SENSOR_DELAY), ints(NOISE_SEED)),
            events=parse_events(get(EVENTS)))

    def values(self) -> dict[str, Any]:
        """Every key of :data:`KEYS` with its value (events as their canonical text)."""
        a, s = self.actuator, self.sensor
        out: dict[str, Any] = {}
        out.update(zip(LIMIT_KEYS, a.limits, strict=True))
        out.update(zip(TIME_CONSTANT_KEYS, a.time_constants, strict=True))
        out.update(zip(NOISE_KEYS, s.noise, strict=True))
        out.update(zip(BIAS_KEYS, s.bias, strict=True))
        out.update(zip(QUANTISATION_KEYS, s.quantisation, strict=True))
        out[SENSOR_DELAY] = s.delay
        out[NOISE_SEED] = s.seed
        out[EVENTS] = events_text(self.events)
        return out

    def changed_values(self) -> dict[str, Any]:
        """The keys whose value differs from the default (what a scenario file needs)."""
        return {k: v for k, v in self.values().items() if v != KEYS[k][0]}

    def schedule(self, params: PlantParameters, disturbance_scale: float,
                 control_period: float, duration: float) -> list[ScheduledEvent]:
        """The events as control-period indices with the parameters in effect after each,
        validated (raises ValueError naming the event and the parameter)."""
        out: list[ScheduledEvent] = []
        scale = disturbance_scale
        for event in self.events:
            where = f'{EVENTS}: {event.text()!r}'
            ratio = event.time / control_period
            period = round(ratio)
            if period < 1 or abs(ratio - period) > 1e-9 * ratio:
                raise ValueError(f'{where}: t = {event.time!r} s is out of range: must be a '
                                 f'whole number (>= 1) of control periods ({control_period!r} s)')
            if duration > 0 and event.time > duration * (1 + 1e-12):
                raise ValueError(f'{where}: t = {event.time!r} s is out of range: after the end '
                                 f'of the run (duration = {duration!r} s)')
            before = (params, scale)
            changes = dict(event.changes)
            new_scale = changes.pop('disturbance_scale', scale)
            if not new_scale >= 0.0:
                raise ValueError(f'{where}: disturbance_scale = {new_scale!r} is out of range: '
                                 'must be >= 0')
            try:
                new_params = params.replace(**changes) if changes else params
            except ValueError as error:
                raise ValueError(f'{where}: {error}') from None
            out.append(ScheduledEvent(period, event, before[0], before[1], new_params,
                                      new_scale))
            params, scale = new_params, new_scale
        return out


@dataclass(frozen=True)
class ScheduledEvent:
    """An event at control instant ``period`` with the parameters before and after it."""

    period: int
    event: Event
    params_before: PlantParameters
    scale_before: float
    params: PlantParameters
    disturbance_scale: float

    def values_before(self) -> list[float]:
        return [getattr(self.params_before, n) for n in _PLANT_EVENT_PARAMETERS] + [
            self.scale_before]

    def values(self) -> list[float]:
        """The :data:`EVENT_PARAMETERS` after the event."""
        return [getattr(self.params, n) for n in _PLANT_EVENT_PARAMETERS] + [
            self.disturbance_scale]

    def description(self) -> str:
        """``tip_mass 2.0 -> 3.0, tip_inertia 0.1 -> 0.15`` (what changed)."""
        before, after = self.values_before(), self.values()
        return ', '.join(f'{n} {b!r} -> {a!r}' for n, b, a in
                         zip(EVENT_PARAMETERS, before, after, strict=True) if b != a) or (
            'no change')


def apply_event(plant, scheduled: ScheduledEvent, disturbance_name: str) -> None:
    """Apply ``scheduled`` to ``plant`` (a :class:`~.plant.Plant`) now: new parameters, and a
    new disturbance when its scale changes (the state is kept)."""
    from timo_sim_node.core.disturbances import resolve, scaled
    if scheduled.params != plant.params:
        plant.set_parameters(scheduled.params)
    if scheduled.disturbance_scale != scheduled.scale_before:
        plant.set_disturbance(scaled(resolve(disturbance_name), scheduled.disturbance_scale))


def event_arrays(schedule: Sequence[ScheduledEvent], rows: int) -> dict[str, NDArray]:
    """``event_t`` (E,) s, ``event_parameters`` (P,), ``event_values`` and
    ``event_values_before`` (E, P) of the events applied within the first ``rows`` rows."""
    applied = [s for s in schedule if s.period < rows]
    count = len(EVENT_PARAMETERS)
    return {
        'event_t': np.array([s.event.time for s in applied], dtype=np.float64),
        'event_parameters': np.array(EVENT_PARAMETERS),
        'event_values': np.array([s.values() for s in applied],
                                 dtype=np.float64).reshape(-1, count),
        'event_values_before': np.array([s.values_before() for s in applied],
                                        dtype=np.float64).reshape(-1, count),
    }


# --- running: the state of one run --------------------------------------------------------

class Actuators:
    """The actuators of one run: saturation, lag state, saturated-period counts.

    :param model: the bounds and time constants.
    :param time_step: Δt of the plant, s (the lag is integrated exactly over each step).
    """

    def __init__(self, model: ActuatorModel, time_step: float) -> None:
        self.limits = list(model.limits)
        self.factors = list(model.lag_factors(time_step))
        self.lagged = [tau > 0.0 for tau in model.time_constants]
        self.any_lag = any(self.lagged)
        #: a(t) of the lagged inputs (the others' entries stay 0)
        self.state = [0.0, 0.0, 0.0]
        #: periods with each input beyond its bound, and with any input beyond
        self.saturated = [0, 0, 0]
        self.saturated_periods = 0

    def limit(self, command: Sequence[float]) -> list[float]:
        """The command saturated at the bounds (no count)."""
        out = [0.0, 0.0, 0.0]
        for i in range(3):
            c = float(command[i])
            b = self.limits[i]
            if b > 0.0:
                if c > b:
                    c = b
                elif c < -b:
                    c = -b
            out[i] = c
        return out

    def applied(self, command: Sequence[float]) -> list[float]:
        """What the actuators apply at this instant for ``command`` (no state change)."""
        c = self.limit(command)
        for i in range(3):
            if self.lagged[i]:
                c[i] = self.state[i]
        return c

    def advance(self, plant, steps: int, command: Sequence[float]) -> list[float]:
        """Apply ``command`` through the actuators to ``plant`` over one control period of
        ``steps`` plant steps; return the applied input at the period's start."""
        c = self.limit(command)
        limits = self.limits
        beyond = False
        for i in range(3):
            if limits[i] > 0.0 and c[i] != command[i]:
                self.saturated[i] += 1
                beyond = True
        if beyond:
            self.saturated_periods += 1
        if not self.any_lag:
            plant.advance(steps, c)
            return c
        rows = [list(c) for _ in range(steps + 1)]
        for i in range(3):
            if self.lagged[i]:
                target = c[i]
                factor = self.factors[i]
                a = self.state[i]
                rows[0][i] = a
                for j in range(steps):
                    a = target + (a - target) * factor
                    rows[j + 1][i] = a
                self.state[i] = a
        plant.advance_inputs(steps, rows)
        return rows[0]


def noise_blocks(seed: int) -> Iterator[NDArray[np.float64]]:
    """The sensor noise n of a run, :data:`NOISE_BLOCK` periods at a time ((B, 10) arrays)."""
    rng = np.random.default_rng(seed)
    while True:
        yield rng.standard_normal((NOISE_BLOCK, layout.MEASUREMENT_SIZE))


def noise_table(seed: int, rows: int) -> NDArray[np.float64]:
    """The first ``rows`` rows of the noise n (what :class:`Sensor` draws period by period)."""
    blocks = noise_blocks(seed)
    out = np.empty((rows, layout.MEASUREMENT_SIZE))
    for start in range(0, rows, NOISE_BLOCK):
        block = next(blocks)
        out[start:start + NOISE_BLOCK] = block[:rows - start]
    return out


#: |x / q| at and above which x is already a whole multiple of q in float64 (2^52).
QUANTISATION_LIMIT = 4503599627370496.0


class Sensor:
    """The sensor of one run: noise, bias, quantisation and delay of the measurement.

    :meth:`measure` takes the exact measurement of each control instant in order (k = 0, 1,
    ...) and returns what is published for it; plain floats (a list of 10).
    """

    def __init__(self, model: SensorModel) -> None:
        self.sigma = list(model.noise)
        self.bias = list(model.bias)
        self.quantisation = list(model.quantisation)
        self.delay = model.delay
        self._blocks = noise_blocks(model.seed) if model.noisy else None
        self._block: list[list[float]] = []
        self._block_end = 0
        if self._blocks is not None:        # the first block now, not in the run's first period
            self._noise(0)
        self._k = 0
        self._line: list[list[float]] = []

    def _noise(self, k: int) -> list[float]:
        if k >= self._block_end:
            self._block = next(self._blocks).tolist()
            self._block_end += NOISE_BLOCK
        return self._block[k - (self._block_end - NOISE_BLOCK)]

    def measure(self, truth: Sequence[float]) -> list[float]:
        """The published measurement of the next control instant for its exact one."""
        k = self._k
        self._k = k + 1
        noise = self._noise(k) if self._blocks is not None else None
        sigma, bias, quantisation = self.sigma, self.bias, self.quantisation
        sample = [0.0] * layout.MEASUREMENT_SIZE
        for i in range(layout.MEASUREMENT_SIZE):
            x = truth[i] + bias[i]
            if noise is not None:
                x = x + sigma[i] * noise[i]
            q = quantisation[i]
            if q > 0.0:
                r = x / q
                if abs(r) < QUANTISATION_LIMIT:
                    x = q * math.floor(r + 0.5)
            sample[i] = x
        d = self.delay
        if d == 0:
            return sample
        line = self._line
        if k == 0:
            line[:] = [sample] * (d + 1)
        else:
            line[k % (d + 1)] = sample
        return line[(k + 1) % (d + 1)]        # = k − d modulo d + 1
