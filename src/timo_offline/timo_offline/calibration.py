"""Calibration of the plant to recorded runs of an arm: open-loop replay, bounded nonlinear
least squares, confidence intervals and identifiability (no ROS import).

What is fitted
--------------
A recorded run of any arm that publishes the twin's contract: ``boundary_state`` (the boundary
measurement y_k of eqs. (2)-(7), ``layout.MEASUREMENT_FIELDS``) and the inputs the arm applied,
``applied_command`` when the bag has it, else ``command`` (u, γ1, γ2 of eqs. (11)-(13)).  The
model replays those inputs **open loop** through the compiled plant
(:func:`timo_offline.batch_loop.replay_inputs`, bit for bit the Python :class:`Plant` fed the
same inputs) from the scenario's initial state and with the scenario's disturbance shape
(eqs. 61-62, times ``disturbance_scale``), and predicts

    ŷ_k = y_{max(k − d, 0)}(p) + b                (d: ``sensor_delay``, b: ``bias_<channel>``)

How the inputs are held is the one rule of :mod:`timo_sim_node.core.input_hold` (which
``timo shadow`` and the shadow node read too): a plant holds its command over the period, so
``command`` is always replayed held (zero-order hold), through the scenario's actuator model
when it has one (saturation; a lag's output sampled, :func:`actuated`); ``applied_command`` is
held per input where every value is explained by the command (the command, its saturation
bound, an earlier command held in real time, the previous value, the zero fallback) and
sampled otherwise (a lag's or a measured actuator's output: linear between the recorded
instants, as the plant takes a lagged input at its step ends); ``applied_command`` alone is
held as the plant announced it in the bag's metadata (the twin's bags), else sampled, and
``calibration.json`` says so.

The fit minimises Σ_k Σ_c ((y_k,c − ŷ_k,c)/σ_c)² over the chosen keys (:data:`CALIBRATABLE`;
default :data:`PHYSICAL_KEYS`) with SciPy's ``least_squares`` (trust-region reflective, bounds):
the physical parameters and ``disturbance_scale`` as x = ln(p/p_prior), bounded to a factor
:data:`BOUND_FACTOR` either way (positive by construction, relative steps); biases linear,
unbounded, with analytic Jacobian columns.  The Jacobian of the others is forward differences
of whole replays (one per parameter, step :data:`FD_STEP` in x).

Noise levels σ_c, and a misfit
------------------------------
Not known for an arm: estimated.  The first stage weighs each channel by a robust estimate of
its white-noise level from the data alone (:func:`difference_noise`: MAD of the second
differences, which remove a smooth signal sampled at the control rate); every later stage by
the RMS of that channel's own residual at the previous stage's estimate; the last stage
repeats until σ changes by less than 1 %.  This is maximum likelihood with an unknown noise
variance per channel (the weights floored at 1e-9 of the channel's spread).

The residual RMS is what the model leaves, noise and misfit together; the data-only level is
the sensor's alone.  So after the fit each channel's residual RMS is compared with its
data-only level: above :data:`MISFIT_FACTOR` (3) times it, the model does not explain that
channel (an unmodelled lag, a wrong input hold, a wrong model): the calibration is a
**misfit** (``fit``), no parameter is "well" (``untrusted``), and ``timo calibrate`` says so per
channel and exits with :data:`MISFIT_EXIT_CODE`.  Why 3: a right model leaves the sensor's
noise, ratio 1 (quantisation included); the data-only level of a smooth noise-free channel is
an upper bound (the signal's own curvature at the sampling rate), so a right model stays
below 1 there; 3 leaves room for the MAD's sampling error (a few % at 10⁴ samples) and for
noise that is not white, while the misfits seen (a sampled command, an unmodelled 5 ms lag)
are 30-3000 times the level.

``noise_sigma`` (what a shadow's band uses) comes from the sensor, never from a misfit: where
the model explains a channel it is the residual RMS (the maximum-likelihood estimate of the
sensor's noise, quantisation included: the MAD of a quantised channel's second differences,
discrete, reads 20-30 % low), never below the data-only level; on a misfit channel it is the
data-only level, so that a misfit cannot widen the band that would show it.

The data's resolution floors that level (:func:`sensor_noise`).  A channel without noise (exact
to float64, as a twin's channel is) has a data-only level that is its own signal's second
difference at the sampling rate: no noise below that can be told from the signal at that
rate, so it is the floor, and a model that explains the channel stays below it (a shadow's
band on it is then that wide, not a float64 rounding's).  A channel whose values lie on a grid
of step q (a quantised sensor; found from the data: every difference between successive
samples a whole multiple of the smallest one) has at least the rounding error's q/√12 (its
second differences are mostly exactly 0, and the MAD alone would say 0).  A channel with
neither noise nor curvature (constant) gets :data:`EXACT_FLOOR` of its spread, or of its unit.

A poor start
------------
The hub is free and the model is undamped: replayed open loop with wrong parameters, the
predicted run drifts from the recorded one (the hub angle integrates the torque error twice,
and a wave-speed error puts the vibration out of phase after a few periods), so over a whole
run the misfit has many local minima.  **Continuation over the run's length** avoids them:
the first stage fits only the first :data:`FIRST_WINDOW` s (a short window: the phase error of
a ±30 % start is a fraction of a period there), from the prior and from
:data:`STARTS` − 1 Latin-hypercube starts within ±50 % of it (cheap at that length; the best
fit wins), and each next stage doubles the window, starting from the last estimate, up to the
whole run.  Measured on the truth arm (the README): from the paper's values 20 of 20 draws of
the seven within ±30 % and 20 of 20 within ±50 % converged, and the first window alone put
every parameter within 0.2 % of the truth.  The starts are seeded and the fit runs on one BLAS
thread: the same recordings give the same numbers.

``sensor_delay`` (whole control periods, as the plant node applies it) is not differentiable:
when asked for, it is estimated first (FINDINGS: a lag fitted jointly from a wrong start does
not converge): on the first window, fit the rest at the current delay, take the delay from 0 to
:data:`MAX_DELAY_SCAN` that fits best at that estimate (a delay only shifts the replay, so
trying them all costs one replay), and repeat until it stays; after the last stage its
neighbours are refitted on the whole run (the profile of the cost), and the estimate moves
while a neighbour fits better.  Its interval is the set of
delays whose profile cost is within χ²₁(0.95) = 3.84 of the best.

Confidence intervals and identifiability
----------------------------------------
From the Jacobian J of the scaled residuals at the solution: cov(x) = s² (JᵀJ)⁻¹ with
s² = Σ r²/(m − n) from the residuals, 95 % intervals x ± t(0.975, m − n) sd (mapped back
through exp for the log parameters, so the interval of a positive parameter stays positive).
A parameter is **weak** when its interval is wide relative to its estimate (half-width more
than :data:`WEAK_RELATIVE_HALF_WIDTH` of it, the accuracy the truth test asks of a "well"
parameter; for a bias: wider than its channel's σ) or when it is nearly collinear with the
others (variance inflation factor (JᵀJ)⁻¹_ii (JᵀJ)_ii ≥ :data:`WEAK_VIF`: its column is within
0.1 % of the span of the other columns, so only a combination with them is seen), or when the
cost is not quadratic over its interval, so that the Jacobian's interval cannot be trusted: at
each end of the interval (the others moved as the linearised model re-optimises them) Δχ²
should be 3.84; outside [1/1.2², 1.2²] × 3.84 the interval is off by more than
:data:`WEAK_NONLINEARITY` − 1 = 20 % on that side.  For a weak parameter the profile-likelihood
interval (the others refitted with it held; open when a bound comes first) is reported beside
the Jacobian's, which stays ``ci95``.
"""
from __future__ import annotations

import math
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_msgs_py import topics as twin_topics
from timo_offline.batch_loop import replay_inputs
from timo_offline.scenario import PLANT_SECTION, Scenario
from timo_sim_node.core import PlantParameters, input_hold, natural_frequencies, realism
from timo_sim_node.core.disturbances import resolve

#: The seven physical parameters of eqs. (2)-(7): ρ, M, EI, Iρ, J, Ih, K (the default keys).
PHYSICAL_KEYS: tuple[str, ...] = layout.EVENT_PARAMETERS[:-1]
SCALE_KEY = 'disturbance_scale'
DELAY_KEY = realism.SENSOR_DELAY
BIAS_KEYS: tuple[str, ...] = realism.BIAS_KEYS
#: Every key ``timo calibrate --params`` takes (plant-section names).
CALIBRATABLE: tuple[str, ...] = PHYSICAL_KEYS + (SCALE_KEY,) + BIAS_KEYS + (DELAY_KEY,)
#: Keys fitted as x = ln(p / p_prior).
LOG_KEYS: tuple[str, ...] = PHYSICAL_KEYS + (SCALE_KEY,)
CHANNELS: tuple[str, ...] = layout.MEASUREMENT_FIELDS

#: Length of the first continuation window, s (the module docstring: why short).
FIRST_WINDOW = 0.25
#: Starts of the first window's fit: the prior and STARTS − 1 Latin-hypercube points.
STARTS = 9
#: Half-range of the Latin-hypercube starts, as a factor on the prior (±50 %: ln 1.5).
START_SPREAD = 1.5
#: Bounds of the log parameters: prior / BOUND_FACTOR to prior × BOUND_FACTOR.
BOUND_FACTOR = 10.0
#: Forward-difference step of the Jacobian in x = ln p (a relative step of 1e-6).
FD_STEP = 1e-6
#: Largest sensor delay tried, control periods.
MAX_DELAY_SCAN = 100
#: "weak" thresholds: 95 % half-width over |estimate|, the variance inflation factor, and how
#: far the Jacobian interval may be off on a side (the cost at its end, see the docstring).
WEAK_RELATIVE_HALF_WIDTH = 0.02
WEAK_VIF = 1000.0
WEAK_NONLINEARITY = 1.2
#: Non-zero natural frequencies reported (the free hub's rigid rotation at 0 left out).
MODES = 5
#: Relative floor of σ_c: a fraction of the channel's spread.
SIGMA_FLOOR = 1e-9
#: A channel's residual RMS above this many times its data-only noise level: a misfit.
MISFIT_FACTOR = 3.0
#: Exit status of ``timo calibrate`` on a misfit (without ``--accept-misfit``).
MISFIT_EXIT_CODE = 3
#: Noise floor of a channel without noise or curvature, relative to its spread (absolute,
#: in the channel's unit, when it has none): the module docstring.
EXACT_FLOOR = 1e-9
#: Successive differences within this fraction of a whole multiple of the smallest one: the
#: channel is quantised at that step (float64 sums of k q + b stay far inside it).
QUANTUM_TOLERANCE = 1e-6
#: Evaluations allowed to one least-squares fit.
MAX_EVALUATIONS = 100
#: Cost of a parameter set the plant refuses (leapfrog bound) or a replay that blows up, per
#: residual: larger than any misfit, finite so that the trust region just shrinks.
_REFUSED = 1e6


class CalibrationError(ValueError):
    """Input that cannot be calibrated (a key, a bag, a scenario): one line naming what and why;
    ``timo`` prints it and exits with :attr:`exit_code`."""

    exit_code = 2


# --- keys ----------------------------------------------------------------------------------

def qualified(key: str) -> str:
    """``'tip_mass'`` → ``'timo_plant.tip_mass'`` (the names of ``calibration.json``)."""
    return f'{PLANT_SECTION}.{key}'


def parse_keys(text: str | Sequence[str] | None) -> tuple[str, ...]:
    """The keys of ``--params KEY,KEY...`` (with or without ``timo_plant.``), in
    :data:`CALIBRATABLE` order; None: :data:`PHYSICAL_KEYS`.

    :raises CalibrationError: an unknown or repeated key, or none.
    """
    import difflib

    if text is None:
        return PHYSICAL_KEYS
    items = text.split(',') if isinstance(text, str) else list(text)
    keys = []
    for item in items:
        key = item.strip()
        if key.startswith(PLANT_SECTION + '.'):
            key = key[len(PLANT_SECTION) + 1:]
        if not key:
            continue
        if key not in CALIBRATABLE:
            close = difflib.get_close_matches(key, CALIBRATABLE, n=1)
            hint = f"did you mean '{close[0]}'? " if close else ''
            raise CalibrationError(
                f'--params: {item.strip()!r} cannot be calibrated ({hint}must be one of '
                f'{", ".join(PHYSICAL_KEYS)}, {SCALE_KEY}, bias_<channel> for a channel of '
                f'{", ".join(CHANNELS)}, or {DELAY_KEY})')
        if key in keys:
            raise CalibrationError(f'--params: {key!r} is given twice')
        keys.append(key)
    if not keys:
        raise CalibrationError('--params: no key given (default: the seven physical '
                               f'parameters {",".join(PHYSICAL_KEYS)})')
    return tuple(k for k in CALIBRATABLE if k in keys)


def scenario_values(scenario: Scenario) -> dict[str, float]:
    """The value of every :data:`CALIBRATABLE` key in ``scenario`` (the priors)."""
    values: dict[str, float] = {k: float(getattr(scenario.plant, k)) for k in PHYSICAL_KEYS}
    values[SCALE_KEY] = float(scenario.disturbance_scale)
    sensor = scenario.realism.sensor
    values.update(zip(BIAS_KEYS, map(float, sensor.bias), strict=True))
    values[DELAY_KEY] = float(sensor.delay)
    return values


def with_values(scenario: Scenario, values: dict[str, float]) -> Scenario:
    """``scenario`` with the calibratable ``values`` put in (validated as a scenario)."""
    plant = scenario.plant.replace(**{k: float(values[k]) for k in PHYSICAL_KEYS
                                      if k in values})
    sensor = scenario.realism.sensor
    bias = tuple(float(values.get(k, b)) for k, b in zip(BIAS_KEYS, sensor.bias, strict=True))
    delay = int(round(values.get(DELAY_KEY, sensor.delay)))
    options = replace(scenario.realism, sensor=replace(sensor, bias=bias, delay=delay))
    return replace(scenario, plant=plant, realism=options,
                   disturbance_scale=float(values.get(SCALE_KEY, scenario.disturbance_scale)))


# --- recordings ----------------------------------------------------------------------------

@dataclass(frozen=True)
class Recording:
    """One recorded run on the scenario's control-period grid, ready to be replayed.

    :ivar source: where it came from (a bag path).
    :ivar measurement: (R, 10) y_k of ``boundary_state``; NaN rows where the bag has none.
    :ivar inputs: (R, 3) the inputs (u, γ1, γ2) of each row.
    :ivar held: per input, held over its period (True) or sampled (False); module docstring.
    :ivar input_topic: ``applied_command`` or ``command``.
    :ivar period: the control period Tc of the rows, s.
    :ivar hold: why each input is held or sampled (:mod:`timo_sim_node.core.input_hold`).
    :ivar notes: what the replay of this recording cannot know (e.g. stale periods of a
        real-time run recorded without ``applied_command``); in ``calibration.json``.
    """

    source: str
    measurement: NDArray[np.float64]
    inputs: NDArray[np.float64]
    held: tuple[bool, bool, bool]
    input_topic: str
    period: float
    hold: input_hold.InputHold | None = None
    notes: tuple[str, ...] = ()

    @property
    def rows(self) -> int:
        return self.measurement.shape[0]

    @property
    def present(self) -> NDArray[np.bool_]:
        return np.all(np.isfinite(self.measurement), axis=1)


def _grid(stamp_ns: NDArray[np.int64], period: float, source: str, topic: str
          ) -> NDArray[np.int64]:
    """Row index k of each stamp on the grid k Tc (within 1 µs), or CalibrationError."""
    period_ns = period * 1e9
    k = np.rint(stamp_ns / period_ns).astype(np.int64)
    off = np.abs(stamp_ns - k * period_ns)
    if off.size and off.max() > 1000.0:
        i = int(np.argmax(off))
        raise CalibrationError(
            f'{source}: {topic} stamp {stamp_ns[i] / 1e9:.9f} s is not on the grid of the '
            f"scenario's control_period = {period!r} s: give the scenario the arm ran with "
            '(--scenario)')
    return k


def _on_grid(k: NDArray[np.int64], values: NDArray[np.float64], rows: int) -> NDArray:
    out = np.full((rows, values.shape[1]), np.nan)
    keep = (k >= 0) & (k < rows)
    out[k[keep]] = values[keep]
    return out


def recording_from_run(run, scenario: Scenario) -> Recording:
    """A :class:`Recording` from a loaded bag (:func:`timo_analysis.analysis.load_bag`).

    :raises CalibrationError: no measurement or input, stamps off the scenario's grid, a run
        that does not start at t = 0, a gap in the inputs, or events (the plant changed).
    """
    source = str(run.path)
    if twin_topics.BOUNDARY_STATE not in run or len(run[twin_topics.BOUNDARY_STATE]) == 0:
        raise CalibrationError(f'{source}: no {twin_topics.BOUNDARY_STATE} messages: nothing '
                               'to calibrate against')
    if twin_topics.EVENTS in run and len(run[twin_topics.EVENTS]) > 0:
        t = ', '.join(f'{s:g}' for s in run[twin_topics.EVENTS].t[:3])
        raise CalibrationError(f'{source}: the plant changed during the run (events at t = {t}'
                               ' s): a calibration fits constant parameters; use a run without '
                               'events')
    base = run[twin_topics.BOUNDARY_STATE]
    n = len(layout.BOUNDARY_QUANTITIES)
    if base.position.shape[1] != n or base.velocity.shape[1] != n:
        raise CalibrationError(f'{source}: {twin_topics.BOUNDARY_STATE} must carry {n} '
                               'positions and velocities (timo_msgs_py.layout)')
    period = scenario.control_period
    k = _grid(base.stamp_ns, period, source, twin_topics.BOUNDARY_STATE)
    if k[0] != 0:
        raise CalibrationError(
            f'{source}: {twin_topics.BOUNDARY_STATE} starts at t = {base.t[0]:g} s: the replay '
            "starts from the scenario's initial state at t = 0")
    rows = int(k[-1]) + 1
    values = np.empty((len(base), 2 * n))
    values[:, 0::2] = base.position
    values[:, 1::2] = base.velocity
    measurement = _on_grid(k, values, rows)

    def effort(topic: str) -> NDArray | None:
        if topic not in run or len(run[topic]) == 0:
            return None
        arrays = run[topic]
        if arrays.effort.shape[1] != layout.COMMAND_SIZE:
            raise CalibrationError(f'{source}: {topic} must carry {layout.COMMAND_SIZE} '
                                   'efforts (u, γ1, γ2)')
        return _on_grid(_grid(arrays.stamp_ns, period, source, topic), arrays.effort, rows)

    command = effort(twin_topics.COMMAND)
    applied = effort(twin_topics.APPLIED_COMMAND)
    if applied is None and command is None:
        raise CalibrationError(f'{source}: neither {twin_topics.APPLIED_COMMAND} nor '
                               f'{twin_topics.COMMAND}: the inputs to replay are missing')
    announced = getattr(run, 'inputs_announced', None)
    notes: list[str] = []
    if applied is not None:
        hold = input_hold.input_hold(input_hold.APPLIED_COMMAND, applied, command,
                                     _announced_hold(announced))
        topic, inputs = twin_topics.APPLIED_COMMAND, applied
        if command is None:
            notes.append(hold.reasons[0] if hold.all_held or hold.none_held
                         else '; '.join(hold.reasons))
    else:
        hold = input_hold.input_hold(input_hold.COMMAND)
        topic = twin_topics.COMMAND
        inputs, held = actuated(command, scenario.realism.actuator, scenario.plant.time_step,
                                scenario.steps_per_period)
        if not all(held):
            lagged = [f for f, h in zip(layout.COMMAND_FIELDS, held, strict=True) if not h]
            notes.append('the commands went through the scenario\'s actuator lags ('
                         + ', '.join(lagged) + '): their outputs are sampled')
            hold = replace(hold, held=held)
        said = _announced_hold(announced)
        if said is not None:
            unmodelled = [f for f, s, h in zip(layout.COMMAND_FIELDS, said, held, strict=True)
                          if h and not s]
            if unmodelled:
                notes.append('the plant announced actuator lags on ' + ', '.join(unmodelled)
                             + " that the scenario does not model (its *_time_constant): "
                             'their commands replay held; expect a misfit')
        stale = _stale_periods(announced)
        if stale:
            notes.append(f'the plant announced {stale} periods in which it did not apply the '
                         'answering command (stale commands held or the zero fallback, real '
                         f'time): this bag has no {twin_topics.APPLIED_COMMAND}, so those '
                         'periods replay the wrong input; record applied_command')
    return _trimmed(Recording(source, measurement, inputs, hold.held, topic, period,
                              hold=hold, notes=tuple(notes)))


def _announced_hold(announced) -> tuple[bool, bool, bool] | None:
    """Per input, held as the plant announced it (a bag's metadata, ``Run.inputs_announced``:
    ``{"hold": ["held" | "lagged", ×3], ...}``), or None."""
    if not isinstance(announced, dict):
        return None
    hold = announced.get('hold')
    if not isinstance(hold, (list, tuple)) or len(hold) != layout.COMMAND_SIZE:
        return None
    return tuple(str(h) == 'held' for h in hold)


def _stale_periods(announced) -> int:
    """Periods the plant announced it did not apply the answering command (0 if unknown)."""
    if not isinstance(announced, dict):
        return 0
    total = 0
    for key in ('stale_periods', 'fallback_periods'):
        try:
            total += int(announced.get(key) or 0)
        except (TypeError, ValueError):
            pass
    return total


def actuated(command: NDArray[np.float64], model: realism.ActuatorModel, time_step: float,
             steps: int) -> tuple[NDArray[np.float64], tuple[bool, bool, bool]]:
    """The inputs a plant holding ``command`` applies through the scenario's actuators
    (:class:`timo_sim_node.core.realism.Actuators`): each command saturated at its bound and
    held over its period; a lagged input's output a(t_k) at each period's start, sampled
    (exact at one plant step a period, linear between the step ends otherwise).

    :return: (R, 3) inputs and, per input, held (True) or sampled (False).
    """
    if not model.enabled:
        return command, (True, True, True)
    inputs = command.copy()
    for i, bound in enumerate(model.limits):
        if bound > 0.0:
            inputs[:, i] = np.clip(inputs[:, i], -bound, bound)
    factors = model.lag_factors(time_step)
    held = tuple(tau <= 0.0 for tau in model.time_constants)
    for i in range(layout.COMMAND_SIZE):
        if held[i]:
            continue
        factor, a = factors[i], 0.0
        column = inputs[:, i].tolist()
        out = np.empty(len(column))
        for k, target in enumerate(column):
            out[k] = a
            if target != target:              # no command: the rows past the last one
                out[k:] = np.nan
                break
            for _ in range(steps):            # the same operations as Actuators.advance
                a = target + (a - target) * factor
        inputs[:, i] = out
    return inputs, held


def _trimmed(recording: Recording) -> Recording:
    """Cut the rows the inputs do not reach (a graph applies no input after its last
    measurement); a gap inside the inputs is an error."""
    inputs, held = recording.inputs, recording.held
    rows = recording.rows
    usable = rows
    for i in range(layout.COMMAND_SIZE):
        finite = np.isfinite(inputs[:, i])
        # a held input is read up to row R − 2, a sampled one up to row R − 1
        needed = rows - 1 if held[i] else rows
        missing = np.flatnonzero(~finite[:needed])
        if missing.size == 0:
            continue
        first = int(missing[0])
        if finite[first:].any():
            raise CalibrationError(
                f'{recording.source}: {recording.input_topic} has no {layout.COMMAND_FIELDS[i]}'
                f' at t = {first * recording.period:g} s (row {first}) but has later ones: '
                'the replay needs the input of every period'
                + ''.join(f'; {note}' for note in recording.notes))
        usable = min(usable, first + 1 if held[i] else first)
    if usable < 2:
        raise CalibrationError(f'{recording.source}: fewer than two rows with inputs: nothing '
                               'to replay')
    if usable == rows:
        return recording
    inputs = inputs[:usable].copy()
    inputs[~np.isfinite(inputs)] = 0.0          # a held input's last row is never read
    return replace(recording, measurement=recording.measurement[:usable], inputs=inputs)


def load_recording(path: str | Path, scenario: Scenario, namespace: str | None = None
                   ) -> Recording:
    """Read a bag (checked: :func:`timo_analysis.analysis.load_bag`) as a :class:`Recording`."""
    from timo_analysis.analysis import load_bag

    run = load_bag(path, namespace=namespace, topics=(
        twin_topics.BOUNDARY_STATE, twin_topics.COMMAND, twin_topics.APPLIED_COMMAND,
        twin_topics.EVENTS))
    return recording_from_run(run, scenario)


# --- the model -----------------------------------------------------------------------------

class Replay:
    """The scenario's plant replaying recordings: calibratable values → predicted y.

    :param scenario: grid, step, control period, initial state, disturbance shape; its values
        of the calibratable keys are the defaults of :meth:`predict`.
    :param rows: the longest recording's rows (the disturbance is sampled once for it).
    """

    def __init__(self, scenario: Scenario, rows: int) -> None:
        self.scenario = scenario
        self.steps = scenario.steps_per_period
        self.initial = scenario.initial_state()
        times = np.arange((rows - 1) * self.steps + 1) * scenario.plant.time_step
        # the named shape unscaled: ``disturbances.scaled`` multiplies it by the scale
        self.disturbance_shape = np.ascontiguousarray(resolve(scenario.disturbance)(times),
                                                      dtype=np.float64)
        self.evaluations = 0

    def plant(self, values: dict[str, float]) -> PlantParameters:
        """The plant parameters of ``values`` (ValueError: refused, e.g. the leapfrog bound)."""
        return self.scenario.plant.replace(**{k: float(values[k]) for k in PHYSICAL_KEYS})

    def exact(self, values: dict[str, float], recording: Recording, rows: int
              ) -> NDArray[np.float64]:
        """The exact measurement y_0 .. y_{rows−1} of the replay (no bias, no delay)."""
        params = self.plant(values)
        scale = values[SCALE_KEY]
        shape = self.disturbance_shape[:(rows - 1) * self.steps + 1]
        dist = shape if scale == 1.0 else scale * shape
        self.evaluations += 1
        return replay_inputs(params, self.initial, dist, recording.inputs[:rows],
                             recording.held, self.steps)

    def predict(self, values: dict[str, float], recording: Recording, rows: int | None = None
                ) -> NDArray[np.float64]:
        """ŷ_k = y_{max(k − d, 0)} + b for k < ``rows`` (default: all of the recording)."""
        rows = recording.rows if rows is None else rows
        y = self.exact(values, recording, rows)
        return sensed(y, values)


def sensed(y: NDArray[np.float64], values: dict[str, float]) -> NDArray[np.float64]:
    """The sensor's systematic part on an exact measurement: delay d (the first sample
    repeated, as ``realism.Sensor``), then + bias."""
    delay = int(round(values[DELAY_KEY]))
    if delay > 0:
        y = np.concatenate([np.repeat(y[:1], min(delay, y.shape[0]), axis=0),
                            y[:max(y.shape[0] - delay, 0)]])
    bias = np.array([values[k] for k in BIAS_KEYS])
    return y + bias if np.any(bias) else y


# --- the fit -------------------------------------------------------------------------------

@dataclass
class Stage:
    """One least-squares fit of the continuation."""

    name: str
    window: float
    rows: int
    evaluations: int
    cost_per_dof: float
    seconds: float
    delay: int


@dataclass
class ParameterResult:
    key: str
    estimate: float
    prior: float
    ci95: tuple[float, float]
    constrained: str
    relative_half_width: float
    vif: float
    why: str = ''
    #: profile-likelihood 95 % interval (weak parameters only) and whether a side is open
    profile_ci95: tuple[float, float] | None = None
    profile_open: bool = False
    #: Δχ² at the low and high end of the Jacobian interval over its predicted 3.84 (1: the
    #: cost is quadratic there)
    curvature: tuple[float, float] = (1.0, 1.0)


@dataclass
class Calibration:
    """Everything :func:`calibrate` found (what ``calibration_report`` writes)."""

    scenario: Scenario
    calibrated: Scenario
    keys: tuple[str, ...]
    parameters: dict[str, ParameterResult]
    values: dict[str, float]
    prior_values: dict[str, float]
    correlation: NDArray[np.float64]
    correlation_keys: tuple[str, ...]
    noise_sigma: NDArray[np.float64]
    rmse: NDArray[np.float64]
    rmse_prior: NDArray[np.float64]
    holdout_rmse: dict[str, NDArray[np.float64]] | None
    frequencies_prior: NDArray[np.float64]
    frequencies: NDArray[np.float64]
    frequencies_ci95: NDArray[np.float64]
    cost_per_dof: float
    residual_count: int
    stages: list[Stage]
    recordings: list[Recording]
    holdout: Recording | None
    seconds: float
    evaluations: int
    delay_profile: dict[int, float] = field(default_factory=dict)
    #: per channel, the sensor's noise level from the data alone (:func:`sensor_noise`) and
    #: the fit's residual RMS (``rmse``); ``noise_sigma`` is max(residual, level) where the
    #: model explains the channel and the level on a misfit (module docstring)
    data_noise: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    residual_rms: NDArray[np.float64] = field(default_factory=lambda: np.zeros(0))
    #: 'ok', or 'misfit' when a channel's residual is above MISFIT_FACTOR × its level
    fit: str = 'ok'
    #: channel → residual RMS / level, the misfit channels only
    misfit: dict[str, float] = field(default_factory=dict)

    @property
    def holdout_source(self) -> str | None:
        return None if self.holdout is None else self.holdout.source


Progress = Callable[[str], None]


class _Problem:
    """The scaled residuals of the recordings' first ``rows`` rows as a function of x."""

    def __init__(self, replay: Replay, recordings: Sequence[Recording], keys: Sequence[str],
                 prior: dict[str, float]) -> None:
        self.replay = replay
        self.recordings = list(recordings)
        self.keys = tuple(k for k in keys if k != DELAY_KEY)
        self.prior = dict(prior)
        self.log = np.array([k in LOG_KEYS for k in self.keys])
        self.bias_channel = np.array([BIAS_KEYS.index(k) if k in BIAS_KEYS else -1
                                      for k in self.keys])
        self.rows = [r.rows for r in self.recordings]
        self.sigma = np.ones(layout.MEASUREMENT_SIZE)
        self.floor = np.zeros(layout.MEASUREMENT_SIZE)
        self.delay = int(round(prior[DELAY_KEY]))

    # x <-> values
    def x_of(self, values: dict[str, float]) -> NDArray[np.float64]:
        x = np.empty(len(self.keys))
        for i, k in enumerate(self.keys):
            x[i] = math.log(values[k] / self.prior[k]) if self.log[i] else values[k]
        return x

    def values_of(self, x: NDArray[np.float64]) -> dict[str, float]:
        values = dict(self.prior)
        for i, k in enumerate(self.keys):
            values[k] = self.prior[k] * math.exp(x[i]) if self.log[i] else float(x[i])
        values[DELAY_KEY] = float(self.delay)
        return values

    def bounds(self) -> tuple[NDArray, NDArray]:
        span = math.log(BOUND_FACTOR)
        lower = np.where(self.log, -span, -np.inf)
        upper = np.where(self.log, span, np.inf)
        return lower, upper

    def window(self, rows: Sequence[int]) -> None:
        self.rows = [min(r, rec.rows) for r, rec in zip(rows, self.recordings, strict=True)]
        self._masks = [rec.present[:n] for rec, n in zip(self.recordings, self.rows,
                                                            strict=True)]
        self.size = sum(int(m.sum()) for m in self._masks) * layout.MEASUREMENT_SIZE

    def exact(self, x: NDArray[np.float64]) -> list[NDArray] | None:
        """Exact replays of every recording's window; None: refused or blown up."""
        values = self.values_of(x)
        out = []
        try:
            for rec, n in zip(self.recordings, self.rows, strict=True):
                y = self.replay.exact(values, rec, n)
                if not np.all(np.isfinite(y)) or np.max(np.abs(y)) > 1e6:
                    return None
                out.append(y)
        except ValueError:
            return None
        return out

    def scaled(self, x: NDArray[np.float64], exact: list[NDArray]) -> NDArray[np.float64]:
        values = self.values_of(x)
        parts = []
        for rec, n, mask, y in zip(self.recordings, self.rows, self._masks, exact,
                                   strict=True):
            r = (rec.measurement[:n] - sensed(y, values)) / self.sigma
            parts.append(r[mask].ravel())
        return np.concatenate(parts)

    def residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        exact = self.exact(x)
        if exact is None:
            return np.full(self.size, _REFUSED)
        self._last = (x.copy(), exact)
        return self.scaled(x, exact)

    def jacobian(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        last = getattr(self, '_last', None)
        exact = last[1] if last is not None and np.array_equal(last[0], x) else self.exact(x)
        jac = np.zeros((self.size, len(self.keys)))
        if exact is None:
            return jac
        base = self.scaled(x, exact)
        for i in range(len(self.keys)):
            channel = self.bias_channel[i]
            if channel >= 0:                  # ∂r/∂b_c = −1/σ_c on channel c's rows
                column = np.zeros(layout.MEASUREMENT_SIZE)
                column[channel] = -1.0 / self.sigma[channel]
                jac[:, i] = np.tile(column, self.size // layout.MEASUREMENT_SIZE)
                continue
            step = x.copy()
            step[i] += FD_STEP
            moved = self.exact(step)
            if moved is None:                 # at a bound of the plant: the other side
                step[i] -= 2 * FD_STEP
                moved = self.exact(step)
                if moved is None:
                    continue
                jac[:, i] = (base - self.scaled(step, moved)) / FD_STEP
            else:
                jac[:, i] = (self.scaled(step, moved) - base) / FD_STEP
        return jac

    def channel_residuals(self, x: NDArray[np.float64]) -> NDArray[np.float64]:
        """(n, 10) unscaled residuals of the window's present rows."""
        exact = self.exact(x)
        if exact is None:
            raise CalibrationError('the replay at the estimate blew up')
        values = self.values_of(x)
        return np.concatenate([
            (rec.measurement[:n] - sensed(y, values))[mask]
            for rec, n, mask, y in zip(self.recordings, self.rows, self._masks, exact,
                                       strict=True)])

    def delay_costs(self, x: NDArray[np.float64], limit: int) -> NDArray[np.float64]:
        """½ Σ r² of the window for each delay 0 .. ``limit`` at ``x`` (one replay)."""
        exact = self.exact(x)
        costs = np.full(limit + 1, np.inf)
        if exact is None:
            return costs
        values = self.values_of(x)
        for delay in range(limit + 1):
            values[DELAY_KEY] = float(delay)
            total = 0.0
            for rec, n, mask, y in zip(self.recordings, self.rows, self._masks, exact,
                                       strict=True):
                r = ((rec.measurement[:n] - sensed(y, values)) / self.sigma)[mask]
                total += 0.5 * float(np.sum(r * r))
            costs[delay] = total
        return costs

    def fit(self, x0: NDArray[np.float64], max_nfev: int = MAX_EVALUATIONS):
        from scipy.optimize import least_squares

        lower, upper = self.bounds()
        x0 = np.clip(x0, lower + 1e-12, upper - 1e-12)
        scale = np.array([0.1 if self.log[i] else self.sigma[c] if c >= 0 else 1.0
                          for i, c in enumerate(self.bias_channel)])
        return least_squares(self.residuals, x0, jac=self.jacobian, bounds=(lower, upper),
                             method='trf', x_scale=scale, max_nfev=max_nfev)

    def fit_fixed(self, x0: NDArray[np.float64], index: int, value: float,
                  max_nfev: int = MAX_EVALUATIONS):
        """Fit every parameter but ``index``, which is held at ``value`` (a profile point);
        the solution's ``x`` is the full vector."""
        from scipy.optimize import least_squares

        keep = np.arange(len(self.keys)) != index
        base = x0.copy()
        base[index] = value

        def full(reduced: NDArray) -> NDArray:
            z = base.copy()
            z[keep] = reduced
            return z

        lower, upper = self.bounds()
        start = np.clip(base[keep], lower[keep] + 1e-12, upper[keep] - 1e-12)
        scale = np.array([0.1 if self.log[i] else self.sigma[c] if c >= 0 else 1.0
                          for i, c in enumerate(self.bias_channel)])[keep]
        solution = least_squares(lambda r: self.residuals(full(r)), start,
                                 jac=lambda r: self.jacobian(full(r))[:, keep],
                                 bounds=(lower[keep], upper[keep]), method='trf',
                                 x_scale=scale, max_nfev=max_nfev)
        solution.x = full(solution.x)
        return solution


def noise_floor(recordings: Sequence[Recording]) -> NDArray[np.float64]:
    """:data:`SIGMA_FLOOR` × each channel's spread (at least 1e-300)."""
    stacked = np.concatenate([r.measurement[r.present] for r in recordings])
    return np.maximum(SIGMA_FLOOR * np.std(stacked, axis=0), 1e-300)


def difference_noise(recordings: Sequence[Recording]) -> NDArray[np.float64]:
    """White-noise σ per channel from the data alone: 1.4826 MAD(Δ²y)/√6 (Δ² y of white noise
    has variance 6σ²; the MAD ignores the few samples at sharp fronts), at least
    :func:`noise_floor`."""
    parts = []
    for r in recordings:
        d2 = r.measurement[2:] - 2.0 * r.measurement[1:-1] + r.measurement[:-2]
        parts.append(d2[np.all(np.isfinite(d2), axis=1)])
    d2 = np.concatenate(parts)
    mad = np.median(np.abs(d2 - np.median(d2, axis=0)), axis=0)
    return np.maximum(1.4826 * mad / math.sqrt(6.0), noise_floor(recordings))


def quantum(recordings: Sequence[Recording]) -> NDArray[np.float64]:
    """Per channel, the step q of the grid its values lie on (every difference between
    successive samples a whole multiple of the smallest non-zero one, to
    :data:`QUANTUM_TOLERANCE`), or 0 where they do not (a continuous channel)."""
    out = np.zeros(layout.MEASUREMENT_SIZE)
    for c in range(layout.MEASUREMENT_SIZE):
        steps = np.concatenate([np.abs(np.diff(r.measurement[r.present, c]))
                                for r in recordings])
        steps = steps[steps > 0.0]
        if steps.size < 2:
            continue
        q = float(steps.min())
        multiples = steps / q
        if np.all(np.abs(multiples - np.rint(multiples)) <= QUANTUM_TOLERANCE
                  * np.maximum(multiples, 1.0)):
            out[c] = q
    return out


def sensor_noise(recordings: Sequence[Recording]) -> NDArray[np.float64]:
    """The sensor's noise level per channel from the data alone, floored at the data's
    resolution (module docstring): max(:func:`difference_noise`, q/√12 of a quantised
    channel, :data:`EXACT_FLOOR` × its spread, or EXACT_FLOOR where it has none)."""
    stacked = np.concatenate([r.measurement[r.present] for r in recordings])
    spread = np.std(stacked, axis=0)
    floor = np.where(spread > 0.0, EXACT_FLOOR * spread, EXACT_FLOOR)
    return np.maximum.reduce([difference_noise(recordings), quantum(recordings) / math.sqrt(12),
                              floor])


def misfit_channels(residual_rms: NDArray[np.float64], level: NDArray[np.float64]
                    ) -> dict[str, float]:
    """Channel → residual RMS / data-only level, for every channel above
    :data:`MISFIT_FACTOR` (module docstring)."""
    ratio = residual_rms / level
    return {name: float(ratio[i]) for i, name in enumerate(CHANNELS)
            if not ratio[i] <= MISFIT_FACTOR}


def _window_rows(problem: _Problem, seconds: float, period: float) -> list[int]:
    return [min(rec.rows, int(round(seconds / period)) + 1) for rec in problem.recordings]


def _cost_per_dof(problem: _Problem, solution) -> float:
    dof = max(problem.size - len(problem.keys), 1)
    return float(2.0 * solution.cost / dof)


def _latin_starts(count: int, size: int, spread: float, seed: int = 0) -> NDArray:
    """``count`` Latin-hypercube points in [−ln spread, ln spread]^size: each coordinate takes
    each of ``count`` equal strata once, at a random place in it (seeded: the same starts every
    run)."""
    if count <= 0 or size == 0:
        return np.empty((0, size))
    rng = np.random.default_rng(seed)
    strata = np.column_stack([rng.permutation(count) for _ in range(size)])
    sample = (strata + rng.random((count, size))) / count
    return (2.0 * sample - 1.0) * math.log(spread)


def calibrate(recordings: Sequence[Recording], scenario: Scenario,
              keys: Sequence[str] = PHYSICAL_KEYS, holdout: Recording | None = None,
              progress: Progress | None = None, profile: Sequence[str] = ()) -> Calibration:
    """Fit ``keys`` of ``scenario`` to ``recordings`` (module docstring: how).

    Runs with one BLAS thread: the fit's linear algebra is SVDs of tall, thin Jacobians
    (10 rows a period × the keys), which OpenBLAS's two threads made 5-25× slower on this
    shared 2-vCPU machine (2.4 ms vs 63 ms for 5000 × 7; equal at 380000 × 17).

    :param recordings: one or more runs of the same arm, fitted jointly.
    :param scenario: the prior: its values are the start, its grid, step, initial state and
        disturbance shape the model's.
    :param holdout: a run not fitted, for the RMSE before and after.
    :param progress: called with one line per stage.
    :param profile: keys whose profile-likelihood interval is computed too (``profile_ci95``;
        the "weak" ones always get one): a check of the Jacobian's interval, ~10-20 s a key
        on a 19 s run.
    :raises CalibrationError: a key the scenario cannot start from (a log parameter at 0).
    """
    from threadpoolctl import threadpool_limits

    with threadpool_limits(limits=1, user_api='blas'):
        return _calibrate(recordings, scenario, keys, holdout, progress, tuple(profile))


def _calibrate(recordings: Sequence[Recording], scenario: Scenario, keys: Sequence[str],
               holdout: Recording | None, progress: Progress | None,
               profile: tuple[str, ...] = ()) -> Calibration:
    start_time = time.perf_counter()
    say = progress or (lambda text: None)
    keys = tuple(k for k in CALIBRATABLE if k in keys)
    prior = scenario_values(scenario)
    for k in keys:
        if k in LOG_KEYS and not prior[k] > 0.0:
            raise CalibrationError(
                f'{qualified(k)} = {prior[k]!r} in the scenario: a fitted {k} starts from a '
                'value > 0 (it is fitted on a log scale); give one in --scenario')
    recordings = list(recordings)
    period = scenario.control_period
    longest = max(r.rows for r in recordings + ([holdout] if holdout is not None else []))
    replay = Replay(scenario, longest)
    problem = _Problem(replay, recordings, keys, prior)
    n_free = len(problem.keys)
    present_rows = sum(int(r.present.sum()) for r in recordings)
    if present_rows * layout.MEASUREMENT_SIZE <= n_free:
        raise CalibrationError(f'{present_rows} measured rows cannot determine {n_free} '
                               'parameters')
    stages: list[Stage] = []
    floor = noise_floor(recordings)
    problem.floor = floor
    problem.sigma = difference_noise(recordings)
    duration = max(r.rows for r in recordings) * period

    def run_stage(name: str, x0: NDArray, seconds: float) -> tuple[NDArray, object]:
        began = time.perf_counter()
        used = replay.evaluations
        problem.window(_window_rows(problem, seconds, period))
        solution = problem.fit(x0)
        stage = Stage(name, min(seconds, duration), max(problem.rows), replay.evaluations - used,
                      _cost_per_dof(problem, solution), time.perf_counter() - began,
                      problem.delay)
        stages.append(stage)
        say(f'{name}: window {stage.window:.3g} s of {duration:.3g} s, {stage.evaluations} '
            f'replays, cost/dof {stage.cost_per_dof:.4g}, {stage.seconds:.1f} s')
        return solution.x, solution

    def reweight(x: NDArray) -> None:
        res = problem.channel_residuals(x)
        problem.sigma = np.maximum(np.sqrt(np.mean(res ** 2, axis=0)), floor)

    x = problem.x_of(prior)
    first = min(FIRST_WINDOW, duration)
    delay_profile: dict[int, float] = {}
    if DELAY_KEY in keys:
        problem.delay = _scan_delay(problem, x, first, period, say)
    # first window: the prior and Latin-hypercube starts of the log parameters
    candidates = [x]
    log_index = np.flatnonzero(problem.log)
    for point in _latin_starts(STARTS - 1, log_index.size, START_SPREAD):
        start = x.copy()
        start[log_index] = point
        candidates.append(start)
    problem.window(_window_rows(problem, first, period))
    best = None
    winner = 0
    began = time.perf_counter()
    used = replay.evaluations
    for number, start in enumerate(candidates):
        solution = problem.fit(start)
        if best is None or solution.cost < best.cost:
            best, winner = solution, number
    which = 'the prior' if winner == 0 else f'Latin-hypercube start {winner}'
    stages.append(Stage(f'first window, {len(candidates)} starts (best: {which})', first,
                        max(problem.rows), replay.evaluations - used,
                        _cost_per_dof(problem, best), time.perf_counter() - began,
                        problem.delay))
    say(f'{stages[-1].name}: window {first:.3g} s, {stages[-1].evaluations} replays, best '
        f'cost/dof {stages[-1].cost_per_dof:.4g}, {stages[-1].seconds:.1f} s')
    x = best.x
    reweight(x)
    window = first
    while window < duration:
        window = min(2.0 * window, duration)
        if duration - window < 0.25 * window:     # not a sliver of a last stage
            window = duration
        x, solution = run_stage(f'window {len(stages)}', x, window)
        reweight(x)
    for _ in range(3):                          # the last window until σ settles
        before = problem.sigma.copy()
        x, solution = run_stage('reweighted', x, duration)
        reweight(x)
        if np.all(np.abs(problem.sigma / before - 1.0) < 0.01):
            break
    if DELAY_KEY in keys:
        x, solution, delay_profile = _profile_delay(problem, x, solution, run_stage, duration)
    problem.window(_window_rows(problem, duration, period))
    solution = _final(problem, x)
    result = _result(problem, solution, scenario, keys, prior, recordings, holdout, replay,
                     stages, delay_profile, profile)
    result.seconds = time.perf_counter() - start_time
    result.evaluations = replay.evaluations
    return result


def _final(problem: _Problem, x: NDArray):
    """The solution at ``x`` on the whole run: x, fun, jac, cost as ``least_squares``'s."""
    from types import SimpleNamespace

    fun = problem.residuals(x)
    return SimpleNamespace(x=x, fun=fun, jac=problem.jacobian(x), cost=0.5 * float(fun @ fun))


def _curvature(problem: _Problem, x: NDArray, cov: NDArray, quantile: float, cost: float,
               s2: float) -> list[tuple[float, float]]:
    """Per parameter, Δχ² = 2 Δcost / s² at the two ends of its Jacobian interval over the
    quantile² (3.84) the linearised model predicts there, the others moved as that model
    re-optimises them (x ± q sd_i cov[:, i] / sd_i): 1 where the cost is quadratic over the
    interval; r ≠ 1 means the profile's half-width on that side is about 1/√r of the
    Jacobian's."""
    out = []
    for i in range(x.size):
        variance = cov[i, i]
        if not (math.isfinite(variance) and variance > 0.0):
            out.append((math.inf, math.inf))
            continue
        scale = 1.0 if problem.log[i] else problem.sigma[problem.bias_channel[i]]
        if quantile * math.sqrt(variance) < 1e-7 * scale:
            # an interval at round-off (data without noise): the cost cannot tell there
            out.append((math.nan, math.nan))
            continue
        ratios = []
        for sign in (-1.0, 1.0):
            point = x + sign * quantile * cov[:, i] / math.sqrt(variance)
            r = problem.residuals(point)
            ratios.append(float(2.0 * (0.5 * float(r @ r) - cost) / s2 / quantile ** 2))
        out.append((ratios[0], ratios[1]))
    return out


def _profile_interval(problem: _Problem, x: NDArray, cov: NDArray, index: int,
                      quantile: float, cost: float, s2: float) -> tuple[float, float, bool]:
    """The profile-likelihood 95 % interval of parameter ``index`` in x: where the cost,
    refitted over the others with it held, has risen by quantile² s² / 2 (Δχ² = 3.84) on
    each side; (low, high, open) with ``open`` when a side reaches the bound first.

    Searched from the Jacobian's interval (doubling while the profile stays below the
    threshold, then interpolating √Δχ², which is linear in the parameter for a quadratic
    cost, twice within the bracket and once more for the end), each refit starting where the
    linear model puts the others.  It stops at the first
    crossing: on a rippled cost (undamped fast modes) that is the first ripple, not the
    interval (README, "Limits").
    """
    target = quantile ** 2
    lower, upper = problem.bounds()
    half = quantile * math.sqrt(max(cov[index, index], 0.0))
    if not (math.isfinite(half) and half > 0.0):
        half = 0.1
    slope = cov[:, index] / cov[index, index] if cov[index, index] > 0 else np.zeros(x.size)
    ends = []
    opened = False
    for sign in (-1.0, 1.0):
        limit = (upper[index] - x[index]) if sign > 0 else (x[index] - lower[index])

        def chi(step: float, sign: float = sign) -> float:
            guess = x + slope * (sign * step)
            solution = problem.fit_fixed(guess, index, x[index] + sign * step, max_nfev=50)
            return max(2.0 * (solution.cost - cost) / s2, 0.0)

        below, chi_below = 0.0, 0.0
        step = min(half, limit)
        value = chi(step)
        while value < target and step < limit:
            below, chi_below = step, value
            step = min(2.0 * step, limit)
            value = chi(step)
        if value < target:                       # the bound comes first: open on this side
            ends.append(x[index] + sign * limit)
            opened = True
            continue
        for _ in range(2):
            guess = _crossing(below, chi_below, step, value, target)
            trial = chi(guess)
            if trial < target:
                below, chi_below = guess, trial
            else:
                step, value = guess, trial
        # the crossing in the last bracket (its midpoint was up to half the interval short
        # when every trial landed above the threshold and the bracket kept its end at 0)
        ends.append(x[index] + sign * _crossing(below, chi_below, step, value, target))
    return ends[0], ends[1], opened


def _crossing(below: float, chi_below: float, above: float, chi_above: float,
              target: float) -> float:
    """Where √Δχ², linear between (below, √chi_below) and (above, √chi_above), reaches
    √target (chi_below < target <= chi_above): exact for a quadratic cost."""
    root_below, root_above = math.sqrt(chi_below), math.sqrt(chi_above)
    return below + (above - below) * (math.sqrt(target) - root_below) / (
        root_above - root_below)


def _scan_delay(problem: _Problem, x: NDArray, first: float, period: float,
                say: Progress) -> int:
    """The delay, estimated on the first window before the rest: fit at the current delay,
    then take the delay 0 .. MAX_DELAY_SCAN that fits best at that estimate (one replay: a
    delay only shifts it), and again until the delay stays."""
    problem.window(_window_rows(problem, first, period))
    limit = min(MAX_DELAY_SCAN, max(problem.rows) // 2)
    began = time.perf_counter()
    tried = []
    for _ in range(8):
        solution = problem.fit(x)
        costs = problem.delay_costs(solution.x, limit)
        best = int(np.argmin(costs))
        tried.append(problem.delay)
        if best == problem.delay or best in tried:
            problem.delay = best
            break
        problem.delay = best
    say(f'sensor_delay: {problem.delay} periods (first window, delays 0 to {limit} tried at '
        f'each fit: {" -> ".join(map(str, tried + [problem.delay]))}; '
        f'{time.perf_counter() - began:.1f} s)')
    return problem.delay


def _profile_delay(problem: _Problem, x: NDArray, solution, run_stage, duration: float):
    """Move the delay to a neighbour while it fits the whole run better; the profile."""
    profile = {problem.delay: float(solution.cost)}
    fits = {problem.delay: (x, solution)}

    def at(delay: int):
        if delay not in fits:
            keep = problem.delay
            problem.delay = delay
            fits[delay] = run_stage(f'sensor_delay = {delay}', fits[keep][0], duration)
            profile[delay] = float(fits[delay][1].cost)
            problem.delay = keep
        return profile[delay]

    best = problem.delay
    while True:
        moved = False
        for neighbour in (best - 1, best + 1):
            if 0 <= neighbour <= realism.MAX_DELAY and at(neighbour) < profile[best]:
                best = neighbour
                moved = True
                break
        if not moved:
            break
    # the interval: extend while the profile cost stays within χ²₁(0.95) of the best
    s2 = 2.0 * profile[best] / max(problem.size - len(problem.keys), 1)
    for direction in (-1, 1):
        d = best + direction
        while 0 <= d <= realism.MAX_DELAY and 2.0 * (at(d) - profile[best]) / s2 <= 3.84:
            d += direction
    problem.delay = best
    return fits[best][0], fits[best][1], profile


def _result(problem: _Problem, solution, scenario: Scenario, keys: tuple[str, ...],
            prior: dict[str, float], recordings: list[Recording], holdout: Recording | None,
            replay: Replay, stages: list[Stage], delay_profile: dict[int, float],
            profile: tuple[str, ...] = ()) -> Calibration:
    from scipy.special import stdtrit

    x = solution.x
    jac = solution.jac
    m, n = jac.shape
    dof = max(m - n, 1)
    s2 = 2.0 * solution.cost / dof
    # A channel at its σ floor (no noise above float64's: its residual RMS is below 1e-9 of
    # its spread) has scaled residuals far below 1: pooled into s² it would shrink every
    # interval by √(share of noisy channels); s² is the noisy channels' own.
    noisy = problem.sigma > problem.floor * (1.0 + 1e-9)
    if noisy.any() and not noisy.all():
        per_channel = solution.fun.reshape(-1, layout.MEASUREMENT_SIZE)
        used = per_channel[:, noisy]
        s2 = float(np.sum(used * used)) / max(used.size - n, 1)
    jtj = jac.T @ jac
    # inverted with unit diagonal (Jacobi scaling): exact channels' bias columns weigh ~1e18
    # times a noisy channel's, beyond a plain pseudo-inverse's rcond
    norms = np.sqrt(np.diag(jtj))
    norms[~(norms > 0.0)] = 1.0
    inverse = (np.linalg.pinv(jtj / np.outer(norms, norms), rcond=1e-15, hermitian=True)
               / np.outer(norms, norms))
    cov = s2 * inverse
    sd = np.sqrt(np.clip(np.diag(cov), 0.0, None))
    singular = np.diag(jtj) <= 0.0
    sd[singular] = np.inf
    with np.errstate(divide='ignore', invalid='ignore'):
        corr = cov / np.outer(sd, sd)
        vif = np.diag(inverse) * np.diag(jtj)
    corr[~np.isfinite(corr)] = 0.0
    vif[singular] = np.inf
    quantile = float(stdtrit(dof, 0.975))     # Student's t, two-sided 95 %
    values = problem.values_of(x)
    sigma = problem.sigma
    # residuals all exactly 0 (data without noise, replayed by its own model): the intervals
    # are points and the cost has no scale to profile
    exact_fit = not s2 > 0.0
    curvature = ([(math.nan, math.nan)] * len(problem.keys) if exact_fit
                 else _curvature(problem, x, cov, quantile, solution.cost, s2))
    parameters: dict[str, ParameterResult] = {}
    for i, k in enumerate(problem.keys):
        half = quantile * sd[i]
        if problem.log[i]:
            estimate = values[k]
            ci = (prior[k] * math.exp(x[i] - half), prior[k] * math.exp(x[i] + half)) \
                if math.isfinite(half) else (0.0, math.inf)
            relative = (ci[1] - ci[0]) / 2.0 / abs(estimate)
            wide = relative > WEAK_RELATIVE_HALF_WIDTH
        else:
            estimate = values[k]
            ci = (estimate - half, estimate + half)
            relative = half / abs(estimate) if estimate != 0.0 else math.inf
            wide = half > sigma[BIAS_KEYS.index(k)]
        collinear = vif[i] >= WEAK_VIF
        low, high = WEAK_NONLINEARITY ** -2, WEAK_NONLINEARITY ** 2
        nonlinear = not all(low <= c <= high for c in curvature[i] if not math.isnan(c))
        parameters[k] = ParameterResult(
            k, float(estimate), float(prior[k]), (float(ci[0]), float(ci[1])),
            'weak' if (wide or collinear or nonlinear or not math.isfinite(half)) else 'well',
            float(relative), float(vif[i]), curvature=curvature[i])
    for i, k in enumerate(problem.keys):
        result = parameters[k]
        if ((result.constrained != 'weak' and k not in profile) or not math.isfinite(sd[i])
                or exact_fit):
            continue
        low, high, opened = _profile_interval(problem, x, cov, i, quantile, solution.cost, s2)
        if problem.log[i]:
            low, high = prior[k] * math.exp(low), prior[k] * math.exp(high)
        result.profile_ci95 = (float(low), float(high))
        result.profile_open = opened
    if DELAY_KEY in keys:
        best = problem.delay
        s2_delay = 2.0 * delay_profile[best] / dof
        inside = [d for d, c in delay_profile.items() if 2.0 * (c - delay_profile[best])
                  / s2_delay <= 3.84]
        parameters[DELAY_KEY] = ParameterResult(
            DELAY_KEY, float(best), float(prior[DELAY_KEY]), (float(min(inside)),
                                                              float(max(inside))),
            'well' if len(inside) == 1 else 'weak', 0.0, 1.0)
    calibrated = with_values(scenario, values)
    res = problem.channel_residuals(x)
    rmse = np.sqrt(np.mean(res ** 2, axis=0))
    prior_res = []
    for rec in recordings:
        pred = replay.predict(prior, rec)
        prior_res.append((rec.measurement - pred)[rec.present])
    rmse_prior = _rms(np.concatenate(prior_res))
    holdout_rmse = None
    if holdout is not None:
        holdout_rmse = {}
        for label, vals in (('before', prior), ('after', values)):
            pred = replay.predict(vals, holdout)
            holdout_rmse[label] = _rms((holdout.measurement - pred)[holdout.present])
    log_index = [i for i, k in enumerate(problem.keys) if k in PHYSICAL_KEYS]
    f_prior = modes(scenario.plant)
    f_fit = modes(calibrated.plant)
    f_ci = _frequency_intervals(problem, x, cov, log_index, quantile, f_fit)
    level = sensor_noise(recordings)
    misfit = misfit_channels(rmse, level)
    # the shadow's σ: the residual where the model explains the channel (the sensor's noise,
    # quantisation included), never below the data's own level; that level on a misfit
    noise = np.where([name in misfit for name in CHANNELS], level, np.maximum(rmse, level))
    if misfit:
        for result in parameters.values():
            if result.constrained == 'well':
                result.constrained = 'untrusted'
    _explain(parameters, corr, problem.keys, calibrated.plant, sigma)
    if misfit:
        for result in parameters.values():
            result.why = ('the model does not explain the data (misfit: '
                          + ', '.join(misfit) + '), so no interval can be trusted'
                          + (f'; {result.why}' if result.why else ''))
    return Calibration(
        scenario=scenario, calibrated=calibrated, keys=keys, parameters=parameters,
        values=values, prior_values=prior, correlation=corr, correlation_keys=problem.keys,
        noise_sigma=noise, data_noise=level, residual_rms=rmse,
        fit='misfit' if misfit else 'ok', misfit=misfit, rmse=rmse, rmse_prior=rmse_prior,
        holdout_rmse=holdout_rmse,
        frequencies_prior=f_prior, frequencies=f_fit, frequencies_ci95=f_ci,
        cost_per_dof=s2, residual_count=m, stages=stages, recordings=recordings,
        holdout=holdout, seconds=0.0, evaluations=0, delay_profile=delay_profile)


def _rms(residuals: NDArray) -> NDArray[np.float64]:
    return np.sqrt(np.mean(residuals ** 2, axis=0))


def modes(plant: PlantParameters, count: int = MODES) -> NDArray[np.float64]:
    """The first ``count`` non-zero natural frequencies of the linearised plant, Hz.

    Eigenvalues of the semi-discrete model's mass-normalised stiffness
    (:func:`timo_sim_node.core.natural_frequencies`, the linear model of the stability
    check); a free hub's rigid rotation (0 up to round-off) is left out.
    """
    omega = natural_frequencies(plant)
    if not plant.hub_clamped:
        omega = omega[1:]
    return omega[:count] / (2.0 * math.pi)


def _frequency_intervals(problem: _Problem, x: NDArray, cov: NDArray, index: list[int],
                         quantile: float, fitted: NDArray) -> NDArray[np.float64]:
    """(modes, 2) 95 % intervals of the fitted frequencies (delta method on the log
    parameters)."""
    out = np.column_stack([fitted, fitted])
    if not index:
        return out
    grad = np.zeros((fitted.size, len(index)))
    for j, i in enumerate(index):
        step = x.copy()
        step[i] += FD_STEP
        try:
            moved = modes(problem.replay.plant(problem.values_of(step)), fitted.size)
        except ValueError:
            continue
        grad[:, j] = (moved - fitted) / FD_STEP
    sub = cov[np.ix_(index, index)]
    if not np.all(np.isfinite(sub)):
        return np.column_stack([np.zeros_like(fitted), np.full_like(fitted, np.inf)])
    sd = np.sqrt(np.clip(np.einsum('ij,jk,ik->i', grad, sub, grad), 0.0, None))
    return np.column_stack([fitted - quantile * sd, fitted + quantile * sd])


#: What the data see of a pair of log parameters whose estimates move together (+: the data
#: fix their ratio) or against each other (−: a sum), in physical terms.
_PAIRS = {
    ('mass_per_length', 'shear_stiffness', 1): 'the shear wave speed √(K/ρ) of the link',
    ('bending_stiffness', 'rotary_inertia', 1): 'the rotation (bending) wave speed √(EI/Iρ)',
    ('bending_stiffness', 'mass_per_length', 1):
        'the Euler–Bernoulli bending frequencies √(EI/(ρ l⁴))',
    ('rotary_inertia', 'shear_stiffness', 1): 'the shear–rotation frequency √(K/Iρ)',
    ('bending_stiffness', 'tip_mass', 1): "the payload's bending frequency √(3EI/(M l³))",
    ('mass_per_length', 'tip_mass', 1): 'the payload-to-link mass ratio M/(ρ l)',
    ('rotary_inertia', 'tip_inertia', 1): 'the payload-to-link rotary inertia ratio J/(Iρ l)',
    ('mass_per_length', 'tip_mass', -1): 'the mass that translates, ρ l + M',
    ('rotary_inertia', 'tip_inertia', -1): 'the rotary inertia of link and payload, Iρ l + J',
    ('hub_inertia', 'tip_mass', -1): 'the inertia about the hub, Ih + M l² + ρ l³/3',
    ('hub_inertia', 'mass_per_length', -1): 'the inertia about the hub, Ih + M l² + ρ l³/3',
}


def _pair(first: str, second: str, correlation: float) -> str | None:
    a, b = sorted((first, second))
    return _PAIRS.get((a, b, 1 if correlation > 0 else -1))


def slenderness(plant: PlantParameters) -> tuple[float, float]:
    """(l/r, l/h): r = √(Iρ/ρ) the radius of gyration of the section, h = √12 r the depth of
    the rectangular section with that r (the L/h of the Euler–Bernoulli vs Timoshenko
    literature, which switches near 19)."""
    r = math.sqrt(plant.rotary_inertia / plant.mass_per_length)
    return plant.length / r, plant.length / (math.sqrt(12.0) * r)


def _explain(parameters: dict[str, ParameterResult], corr: NDArray, keys: tuple[str, ...],
             plant: PlantParameters, sigma: NDArray) -> None:
    """Say in physical terms why each parameter is weak (and what its partners are)."""

    def sigma_of(key: str) -> float:
        return float(sigma[BIAS_KEYS.index(key)])

    l_over_r, l_over_h = slenderness(plant)
    for i, k in enumerate(keys):
        result = parameters[k]
        partners = [(abs(corr[i, j]), keys[j], corr[i, j]) for j in range(len(keys))
                    if j != i and abs(corr[i, j]) >= 0.9]
        partners.sort(reverse=True)
        notes = []
        for _, other, c in partners[:2]:
            what = _pair(k, other, c)
            sign = 'together' if c > 0 else 'against each other'
            notes.append(f'moves {sign} with {other} (correlation {c:+.3f})'
                         + (f': the data fix {what}' if what else ''))
        if k in ('shear_stiffness', 'rotary_inertia') and result.constrained == 'weak' \
                and l_over_h > 10.0:
            notes.append(f'a slender link (l/h = {l_over_h:.3g}, l/r = {l_over_r:.3g}): shear '
                         'and rotary inertia change its low modes little (the Euler–Bernoulli '
                         'vs Timoshenko evidence switches near l/h ≈ 19)')
        if result.constrained == 'weak':
            reasons = []
            if not math.isfinite(result.relative_half_width) and k not in BIAS_KEYS:
                reasons.append('it does not change the replayed measurement')
            elif k in BIAS_KEYS and result.ci95[1] - result.ci95[0] > 2.0 * sigma_of(k):
                reasons.append('its interval is wider than the channel noise')
            elif k not in BIAS_KEYS and result.relative_half_width > WEAK_RELATIVE_HALF_WIDTH:
                reasons.append(f'its interval is ±{100 * result.relative_half_width:.2g} % of '
                               'the estimate')
            if result.vif >= WEAK_VIF:
                reasons.append(f'nearly collinear with the others (VIF {result.vif:.3g})')
            low, high = WEAK_NONLINEARITY ** -2, WEAK_NONLINEARITY ** 2
            if not all(low <= c <= high for c in result.curvature if not math.isnan(c)):
                reasons.append('the cost is not quadratic over its interval (Δχ² at its ends '
                               f'{result.curvature[0]:.2g} and {result.curvature[1]:.2g} × the '
                               '3.84 of a quadratic)')
            notes[:0] = reasons
        if result.profile_ci95 is not None:
            low, high = result.profile_ci95
            notes.append(f'profile-likelihood interval [{low:.4g}, {high:.4g}]'
                         + (f' (open: a side reaches the bound, a factor {BOUND_FACTOR:g} from '
                            'the prior)' if result.profile_open else '')
                         + ': the Jacobian interval is a local approximation')
        result.why = '; '.join(notes)
