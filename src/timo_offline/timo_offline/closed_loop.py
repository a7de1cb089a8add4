"""The closed loop in one process: plant core + controller core with sampled control.

Semantics (SPEC.md, "Sampled control"): at each control instant t_k = k Tc the plant's
boundary measurement y_k is sampled, the controller answers with the command c_k (computed with
the estimates from before the sample, which it then advances by one forward-Euler step of
Tc), and the plant integrates Tc/Δt steps with c_k held.  The ROS graph does exactly the same
calls in two processes, so this run is the reference it must equal bit for bit.

Open loop: c_k = 0 (u = γ1 = γ2 = 0) with the same disturbances; the controller is not run and
its estimates stay at their initial values.

Realism (:mod:`timo_sim_node.core.realism`, off by default): an event of instant k is applied
before y_k is taken; the sensor model turns the exact y_k into what the controller is given
(``measurement``; the exact one is ``measurement_true``); c_k reaches the plant through the
actuators (saturation, lag: ``u_applied`` ...).  The row check reads the exact y_k.

Recorded arrays (:data:`ARRAY_DOCS` documents every name written to the ``.npz``); a row per
control instant k = 0..K (K = duration/Tc), the last row's command never being applied.

:func:`replay_reference` is the plant alone driven open loop by given inputs (the reference of
the compiled replay ``timo_offline.batch_loop.replay_inputs`` that ``timo calibrate`` uses).
"""
from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from timo_controller_node.core import initial_state
from timo_controller_node.plugins import PAPER_STATE_NAMES, ControllerFault
from timo_msgs_py import layout
from timo_offline.scenario import ROS_PARAMETERS, Scenario
from timo_sim_node.core import InitialState, Plant, PlantParameters
from timo_sim_node.core.disturbances import Disturbance
from timo_sim_node.core.realism import Actuators, Sensor, apply_event, event_arrays

#: Every array of a run record, with its shape and units (K+1 rows, P profile rows; E events).
#: θ, θ̇, ω(l), φ(l) are the exact (plant) values.
ARRAY_DOCS: dict[str, str] = {
    't': '(K+1,) s, control instants t_k = k Tc',
    'theta': '(K+1,) rad, hub angle θ',
    'theta_dot': '(K+1,) rad/s, θ̇',
    'w_tip': '(K+1,) m, tip deflection ω(l)',
    'phi_tip': '(K+1,) rad, tip rotation φ(l)',
    'measurement': '(K+1, 10) the boundary measurement the controller was given (published on '
                   'boundary_state), columns = measurement_fields',
    'measurement_true': '(K+1, 10) the exact boundary measurement (boundary_state_true); '
                        'equal to measurement without the sensor model',
    'measurement_fields': '(10,) names of the measurement columns (timo_msgs_py.layout)',
    'u': '(K+1,) N, tip force u (eq. 11) answering the measurement of the same row',
    'gamma1': '(K+1,) N m, hub torque γ1 (eq. 12)',
    'gamma2': '(K+1,) N m, tip torque γ2 (eq. 13)',
    'u_applied': '(K+1,) N, u applied by the actuator at t_k (saturated, lagged; equal to u '
                 'without actuator limits)',
    'gamma1_applied': '(K+1,) N m, γ1 applied at t_k',
    'gamma2_applied': '(K+1,) N m, γ2 applied at t_k',
    'K_hat': '(K+1,) N, K̂ used in the row\'s command (before that sample\'s update)',
    'M_hat': '(K+1,) kg, M̂',
    'EI_hat': '(K+1,) N m², EÎ',
    'J_hat': '(K+1,) kg m², Ĵ',
    'Ih_hat': '(K+1,) kg m², Îh',
    'D_hat': '(K+1, 3) D̂1 (N), D̂2 (N m), D̂3 (N m)',
    'e': '(K+1,) rad, e = θ − θd (NaN in open loop)',
    'zeta': '(K+1, 3) ζ1, ζ2, ζ3 of eqs. (8)-(10) (NaN in open loop)',
    'disturbance': '(K+1, 3) d1 (N), d2 (N m), d3 (N m) acting at t_k',
    'energy': '(K+1,) J, total energy E of SPEC.md',
    'beam_energy': '(K+1,) J, V_e of eq. (29)',
    'z': '(N+1,) m, node positions',
    't_profile': '(P,) s, times of the profile rows (every profile_decimation periods)',
    'w_profile': '(P, N+1) m, ω(z, t)',
    'phi_profile': '(P, N+1) rad, φ(z, t)',
    'event_t': '(E,) s, times of the events applied in the run',
    'event_parameters': '(P,) names of the parameters an event may change',
    'event_values': '(E, P) those parameters after each event',
    'event_values_before': '(E, P) those parameters before each event',
    'open_loop': '() bool',
    'controller': "() str, the controller's spec (timo_controller_node.plugins)",
    'controller_state': '(K+1, S) the controller\'s state() after answering the row (the '
                        "paper's: K_hat .. D3_hat, e, zeta1-3, as on controller_state; NaN "
                        'where not run)',
    'controller_state_fields': '(S,) names of the controller_state columns',
    'scenario_yaml': '() str, the scenario that produced the run (params-file layout)',
}

ProgressCallback = Callable[[int, int], None]

#: A run has diverged when a checked quantity (:data:`CHECKED_QUANTITIES`) of a row is not
#: finite or exceeds this bound in magnitude (SI units: m, rad, rad/s, N, N m, kg, J).  The
#: paper's run stays below 1e3 in every one of them; 1e6 is far from any physical state of this
#: arm and far from float overflow, so a blow-up is caught within a few periods of leaving the
#: physical range, long before an OverflowError.
DIVERGENCE_BOUND = 1e6

#: What is checked on every row k, in this order (the first one out of bounds is reported):
#: the exact measurement y_k, the energy E(t_k), the estimates used in the command, the
#: command c_k.
CHECKED_QUANTITIES: tuple[str, ...] = (
    *layout.MEASUREMENT_FIELDS, 'energy', 'K_hat', 'M_hat', 'EI_hat', 'J_hat', 'Ih_hat',
    'D1_hat', 'D2_hat', 'D3_hat', 'u', 'gamma1', 'gamma2')


_ENERGY = layout.MEASUREMENT_SIZE          # index of 'energy' in CHECKED_QUANTITIES
_PAPER_ESTIMATES = 8                       # the paper's estimates checked after it


class ControllerFailed(ControllerFault):
    """A run stopped by its controller plug-in (it raised, returned the wrong shape or a
    command that is not finite): :class:`ControllerFault` with the rows up to the failure.

    :ivar period: the row k whose measurement it was answering.
    :ivar record: the arrays of :data:`ARRAY_DOCS` of rows 0 .. k − 1 (nothing of row k is
        recorded as if it were the controller's output).
    """

    def __init__(self, fault: ControllerFault, period: int, record: dict[str, NDArray]) -> None:
        super().__init__(fault.spec, fault.time, fault.reason)
        self.period = period
        self.record = record


class Diverged(RuntimeError):
    """A run whose state left the bound :data:`DIVERGENCE_BOUND` (or stopped being finite).

    :ivar time: t_k of the first row out of bounds, s.
    :ivar period: its index k (of ``periods``).
    :ivar quantity: the first quantity of :data:`CHECKED_QUANTITIES` out of bounds.
    :ivar value: its value there.
    :ivar record: the arrays of :data:`ARRAY_DOCS` up to and including row k.
    :ivar reason: one line: when, what, and how the scenario differs from the paper's.
    """

    def __init__(self, scenario: Scenario, period: int, periods: int, quantity: str,
                 value: float, bound: float, record: dict[str, NDArray]) -> None:
        self.time = period * scenario.control_period
        self.period = period
        self.quantity = quantity
        self.value = value
        self.bound = bound
        self.record = record
        what = 'is not finite' if not math.isfinite(value) else f'exceeds {bound:g}'
        self.reason = (f'diverged at t = {self.time:.6g} s (period {period} of {periods}): '
                       f'|{quantity}| = {abs(value):.3g} {what}; {scenario_changes(scenario)}')
        super().__init__(self.reason)


def scenario_changes(scenario: Scenario) -> str:
    """How ``scenario`` differs from the paper's, as ``--set`` overrides, in one phrase."""
    mine = scenario.to_yaml_dict()
    paper = Scenario().to_yaml_dict()
    changes = []
    for section_key, section in mine.items():
        section_name = section_key.rsplit('/', 1)[-1]
        base = paper[section_key][ROS_PARAMETERS]
        for name, value in section[ROS_PARAMETERS].items():
            if base.get(name) != value:
                changes.append(f'{section_name}.{name}={value!r}')
    if not changes:
        return "the scenario is the paper's"
    return "the scenario differs from the paper's in " + ', '.join(changes)


def first_out_of_bounds(values: list[float], bound: float) -> int:
    """Index of the first value that is not finite or exceeds ``bound`` in magnitude, or -1."""
    if sum(map(abs, values)) <= bound:     # fast path: all finite and each below the bound
        return -1
    for index, value in enumerate(values):
        if not abs(value) <= bound:
            return index
    return -1


def _energy(plant: Plant) -> tuple[float, float]:
    """(E, V_e) of the plant; (inf, inf) where computing them overflows."""
    try:
        parts = plant.energy()
        return parts.total, parts.beam
    except (OverflowError, FloatingPointError):
        return math.inf, math.inf


def run_scenario(scenario: Scenario, open_loop: bool = False,
                 progress: ProgressCallback | None = None,
                 divergence_bound: float = DIVERGENCE_BOUND) -> dict[str, NDArray]:
    """Run ``scenario`` in one process and return the arrays of :data:`ARRAY_DOCS`.

    This Python loop is the reference: the ROS graph and the compiled batch loop
    (:mod:`timo_offline.batch_loop`) are tested against it.

    :param progress: called as ``progress(k, K)`` about a hundred times during the run.
    :param divergence_bound: see :data:`DIVERGENCE_BOUND`.
    :raises Diverged: when a row's checked quantities leave the bound.
    """
    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.run.disturbance_function())
    gains = scenario.gains
    period = scenario.control_period
    steps = scenario.steps_per_period
    count = scenario.periods + 1
    every = scenario.profile_decimation
    raw = empty_arrays(count, every, plant.z.size)
    measurement, command, estimates = raw['measurement'], raw['command'], raw['estimates']
    diagnostics, disturbance = raw['diagnostics'], raw['disturbance']
    energy, beam_energy = raw['energy'], raw['beam_energy']
    w_profile, phi_profile = raw['w_profile'], raw['phi_profile']
    realism = scenario.realism
    sensor = Sensor(realism.sensor) if realism.sensor.enabled else None
    actuators = (Actuators(realism.actuator, scenario.plant.time_step)
                 if realism.actuator.enabled else None)
    measurement_true, applied = raw['measurement_true'], raw['applied']
    events: dict[int, list] = {}
    for scheduled in scenario.event_schedule():
        events.setdefault(scheduled.period, []).append(scheduled)
    next_event = min(events, default=-1)

    state = initial_state(gains)
    zero = np.zeros(3)
    report_every = max(1, count // 100)
    controller = None if open_loop else scenario.make_controller()
    paper = controller.impl if controller is not None and controller.is_paper else None
    plugin = controller if controller is not None and paper is None else None
    states: list[list[float]] = []
    names: tuple[str, ...] = ()
    checked_state: tuple | list = ()
    for k in range(count):
        if k == next_event:
            for scheduled in events.pop(k):
                apply_event(plant, scheduled, scenario.disturbance)
            next_event = min(events, default=-1)
        try:
            y = plant.measurement()
        except FloatingPointError:      # numpy scalars under np.errstate(over='raise')
            y = np.full(layout.MEASUREMENT_SIZE, math.inf)
        if sensor is None:
            seen = y
        else:
            measurement_true[k] = y
            seen = sensor.measure(y.tolist())
        measurement[k] = seen
        estimates[k] = state
        disturbance[k] = plant.last_disturbance
        energy[k], beam_energy[k] = _energy(plant)
        if k % every == 0:
            w_profile[k // every] = plant.w
            phi_profile[k // every] = plant.phi
        if open_loop:
            c = zero
        elif paper is not None:
            # the paper's plug-in: laws.update with the estimates held before the sample
            c = paper.step(k * period, seen)
            command[k] = c
            diagnostics[k] = paper.diagnostics
            checked_state = state
        else:
            try:
                c = plugin.step(k * period, seen)
                row = plugin.state(k * period)
            except ControllerFault as fault:
                raise ControllerFailed(fault, k, _plugin_record(
                    raw, scenario, plant.z, states, names, k)) from None
            if k == 0:
                names = tuple(row)
            states.append(list(row.values()))
            command[k] = c
        checked = [*y.tolist(), float(energy[k]), *checked_state, *c]
        bad = first_out_of_bounds(checked, divergence_bound)
        if bad >= 0:
            if plugin is not None and bad >= len(checked) - 3 and not math.isfinite(
                    checked[bad]):
                try:
                    plugin.check_finite(k * period, c)
                except ControllerFault as fault:
                    raise ControllerFailed(fault, k, _plugin_record(
                        raw, scenario, plant.z, states[:-1], names, k)) from None
            record = (assemble_record(raw, scenario, plant.z, open_loop, rows=k + 1)
                      if plugin is None else
                      _plugin_record(raw, scenario, plant.z, states, names, k + 1))
            # a plug-in's row has no estimates: its command follows the energy
            quantity = CHECKED_QUANTITIES[bad if plugin is None or bad <= _ENERGY
                                          else bad + _PAPER_ESTIMATES]
            raise Diverged(scenario, k, count - 1, quantity, float(checked[bad]),
                           divergence_bound, record)
        if paper is not None:
            state = paper.estimates
        if actuators is None:
            if k + 1 < count:
                plant.advance(steps, c)
        elif k + 1 < count:
            applied[k] = actuators.advance(plant, steps, c)
        else:
            applied[k] = actuators.applied(c)
        if progress is not None and (k % report_every == 0 or k + 1 == count):
            progress(k, count - 1)
    if plugin is not None:
        return _plugin_record(raw, scenario, plant.z, states, names, count)
    return assemble_record(raw, scenario, plant.z, open_loop)


def _plugin_record(raw: dict[str, NDArray], scenario: Scenario, z: NDArray,
                   states: list[list[float]] | NDArray, names: tuple[str, ...], rows: int
                   ) -> dict[str, NDArray]:
    """The record of a plug-in's run of ``rows`` rows: its state() rows (a list of rows, or
    the (K+1, S) array) as ``controller_state``; the paper's estimates and e, ζ NaN (it did not
    run)."""
    raw['estimates'][:rows] = math.nan
    if isinstance(states, np.ndarray):
        cs = states
    else:
        cs = np.full((raw['energy'].shape[0], len(names)), math.nan)
        if states:
            cs[:len(states)] = states
    raw['controller_state'] = cs
    return assemble_record(raw, scenario, z, False, rows=rows, state_fields=names)


def replay_reference(params: PlantParameters, initial: InitialState, disturbance: Disturbance,
                     inputs: NDArray, held: Sequence[bool], steps: int) -> NDArray:
    """The plant driven open loop by given inputs, through :class:`Plant` (the reference of
    :func:`timo_offline.batch_loop.replay_inputs`, which gives the same bits).

    Row k records ``plant.measurement()`` (y_k, exact); then period k is integrated: with every
    input held, ``plant.advance(steps, c_k)`` (zero-order hold, as the plant applies a command);
    otherwise ``plant.advance_inputs`` with the held inputs at c_k and the others sampled at the
    step ends, linear from c_k at t_k to c_{k+1} at t_{k+1} (as the plant applies a lagged
    actuator's output, which ``applied_command`` records at each t_k).

    :param disturbance: a function of time (the scenario's shape and scale).
    :param inputs: (R, 3) the inputs (u, γ1, γ2) of each row, ``layout.COMMAND_FIELDS`` order.
    :param held: per input, True: held over its period; False: sampled.
    :return: (R, 10) measurements.
    """
    plant = Plant(params, initial=initial, disturbance=disturbance)
    inputs = np.asarray(inputs, dtype=np.float64)
    rows = inputs.shape[0]
    out = np.empty((rows, layout.MEASUREMENT_SIZE))
    fractions = [j / steps for j in range(steps + 1)]
    all_held = all(held)
    for k in range(rows):
        out[k] = plant.measurement()
        if k + 1 == rows:
            break
        c = inputs[k].tolist()
        if all_held:
            plant.advance(steps, c)
            continue
        nxt = inputs[k + 1].tolist()
        plant.advance_inputs(steps, [
            [c[i] if held[i] else (1.0 - s) * c[i] + s * nxt[i] for i in range(3)]
            for s in fractions])
    return out


def empty_arrays(count: int, every: int, nodes: int) -> dict[str, NDArray]:
    """The raw per-row arrays a loop fills (command 0 and diagnostics NaN where not run;
    ``measurement_true`` and ``applied`` only with the sensor model and the actuator model)."""
    n_profiles = (count - 1) // every + 1
    return {
        'measurement': np.empty((count, layout.MEASUREMENT_SIZE)),
        'measurement_true': np.empty((count, layout.MEASUREMENT_SIZE)),
        'command': np.zeros((count, layout.COMMAND_SIZE)),
        'applied': np.zeros((count, layout.COMMAND_SIZE)),
        'estimates': np.empty((count, 8)),
        'diagnostics': np.full((count, 4), np.nan),
        'disturbance': np.empty((count, 3)),
        'energy': np.empty(count),
        'beam_energy': np.empty(count),
        'w_profile': np.empty((n_profiles, nodes)),
        'phi_profile': np.empty((n_profiles, nodes)),
    }


def assemble_record(raw: dict[str, NDArray], scenario: Scenario, z: NDArray,
                    open_loop: bool, rows: int | None = None, views: bool = False,
                    state_fields: tuple[str, ...] | None = None) -> dict[str, NDArray]:
    """The record of :data:`ARRAY_DOCS` from the raw arrays of :func:`empty_arrays`.

    :param rows: keep only the first ``rows`` rows (a diverged run); None keeps all.
    :param views: columns as views into ``raw`` instead of contiguous copies, and no
        ``scenario_yaml`` (nor, for the paper's controller, ``controller_state``, which
        repeats the estimates and e, ζ): for a caller that only reads the run (a sweep's
        metrics) before the raw arrays go; the values are the same.
    :param state_fields: a plug-in's state names (``raw['controller_state']`` holds its
        columns); None: the paper's (``controller_state`` = estimates then e, ζ).
    """
    import yaml

    count = raw['energy'].shape[0] if rows is None else rows
    every = scenario.profile_decimation
    n_profiles = (count - 1) // every + 1
    measurement = raw['measurement'][:count]
    command = raw['command'][:count]
    realism = scenario.realism

    def column(array: NDArray) -> NDArray:
        return array if views else array.copy()

    # without the sensor (actuator) model the exact measurement is the one given (the input
    # applied is the command): copies, so the loops do no extra work per row
    truth = (raw['measurement_true'][:count] if realism.sensor.enabled
             else column(measurement))
    applied = raw['applied'][:count] if realism.actuator.enabled else command
    estimates = raw['estimates'][:count]
    diagnostics = raw['diagnostics'][:count]
    t = np.arange(count) * scenario.control_period
    record = {
        't': t,
        'theta': column(truth[:, layout.HUB_ANGLE]),
        'theta_dot': column(truth[:, layout.HUB_ANGLE_RATE]),
        'w_tip': column(truth[:, layout.TIP_DEFLECTION]),
        'phi_tip': column(truth[:, layout.TIP_ROTATION]),
        'measurement': measurement,
        'measurement_true': truth,
        'measurement_fields': np.array(layout.MEASUREMENT_FIELDS),
        'u': column(command[:, layout.TIP_FORCE]),
        'gamma1': column(command[:, layout.HUB_TORQUE]),
        'gamma2': column(command[:, layout.TIP_TORQUE]),
        'u_applied': column(applied[:, layout.TIP_FORCE]),
        'gamma1_applied': column(applied[:, layout.HUB_TORQUE]),
        'gamma2_applied': column(applied[:, layout.TIP_TORQUE]),
        'K_hat': column(estimates[:, 0]),
        'M_hat': column(estimates[:, 1]),
        'EI_hat': column(estimates[:, 2]),
        'J_hat': column(estimates[:, 3]),
        'Ih_hat': column(estimates[:, 4]),
        'D_hat': column(estimates[:, 5:8]),
        'e': column(diagnostics[:, 0]),
        'zeta': column(diagnostics[:, 1:4]),
        'disturbance': raw['disturbance'][:count],
        'energy': raw['energy'][:count],
        'beam_energy': raw['beam_energy'][:count],
        'z': np.array(z, dtype=np.float64),
        't_profile': column(t[::every]),
        'w_profile': raw['w_profile'][:n_profiles],
        'phi_profile': raw['phi_profile'][:n_profiles],
        **event_arrays(scenario.event_schedule(), count),
        'open_loop': np.array(open_loop),
        'controller': np.array(scenario.controller),
    }
    if state_fields is not None:
        record['controller_state'] = raw['controller_state'][:count]
        record['controller_state_fields'] = np.array(state_fields, dtype=str)
    elif not views:
        record['controller_state'] = np.concatenate([estimates, diagnostics], axis=1)
        record['controller_state_fields'] = np.array(PAPER_STATE_NAMES)
    if not views:
        record['scenario_yaml'] = np.array(yaml.safe_dump(scenario.to_yaml_dict(),
                                                          sort_keys=False))
    return record


def save_run(path: str | Path, record: dict[str, NDArray]) -> Path:
    """Write ``record`` to ``path`` (``.npz``, uncompressed, loads with ``np.load``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'wb') as handle:
        np.savez(handle, **record)
    return path


class ProgressLine:
    """A one-line progress indicator on stderr (rewritten in place on a terminal)."""

    def __init__(self, label: str, stream=None) -> None:
        self.label = label
        self.stream = sys.stderr if stream is None else stream   # the one of the call's time
        self.start = time.perf_counter()
        self.tty = self.stream.isatty()
        self.last_percent = -1

    def __call__(self, k: int, total: int) -> None:
        percent = 100 * k // max(total, 1)
        if not self.tty and self.last_percent >= 0 and percent < self.last_percent + 10 \
                and k < total:
            return
        self.last_percent = percent
        elapsed = time.perf_counter() - self.start
        text = f'{self.label}: {percent:3d}% ({k}/{total} periods, {elapsed:.1f} s)'
        if self.tty:
            self.stream.write('\r' + text + ('\n' if k >= total else ''))
        else:
            self.stream.write(text + '\n')
        self.stream.flush()
