"""The compiled batch loop: the sampled closed loop of :mod:`timo_offline.closed_loop` in one
numba function (plant kernel + observers + the controller's laws (8)-(27)), for sweeps.

:func:`run_compiled` returns the same record as :func:`timo_offline.closed_loop.run_scenario`
(every array of ``ARRAY_DOCS``, the open loop included) and, by construction, the same bits:

- the initial state, the lumped masses and the disturbance come from a :class:`Plant` built
  exactly as ``run_scenario`` builds it; the disturbance is sampled once for the whole run at
  the times ``Plant.advance`` would use (k Δt for every step k; numpy's ``sin``/``cos`` give
  the same value for a time whether it is sampled alone or in an array);
- the plant steps with the same compiled kernel (``timo_sim_node.core.kernel.advance``), the
  measurement and energy with :mod:`timo_sim_node.core.observers`, the controller with
  :mod:`timo_controller_node.core.compiled`, each a line-for-line port of the Python code with
  its operation order;
- the divergence check is the one of ``run_scenario`` (same quantities, same order, same bound);
- the realism options (:mod:`timo_sim_node.core.realism`) run through their compiled ports
  (:mod:`timo_sim_node.core.realism_compiled`), the sensor noise is numpy's, drawn in Python
  before the run (``realism.noise_table``: the rows the Python loop's ``Sensor`` draws), and
  the events are applied between segments of the run with the Python loop's own function.

The tests compare both loops with ``np.array_equal`` on every array (paper scenario, open loop,
clamped hub, another N, Tc = 2Δt, non-zero initial estimates, projection on, a diverging run).
The Python loop stays the reference: it is what the ROS graph is tested against.

Sampling per control period k (as in ``run_scenario``): record y_k, the estimates, d(t_k) and
E(t_k) (profiles every ``profile_decimation`` rows); answer y_k with c_k (closed loop); check the
row; integrate Tc/Δt plant steps with c_k held.

Beside it, :func:`replay_inputs` (:func:`replay_compiled`) drives the plant open loop with
*given* inputs (an arm's recorded ``applied_command``, for ``timo calibrate``) and records only
its exact measurement; its reference is :func:`timo_offline.closed_loop.replay_reference`, the
Python :class:`Plant` fed the same inputs, and the two give the same bits.
"""
from __future__ import annotations

import time
from collections.abc import Sequence
from pathlib import Path

import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_controller_node.core.compiled import (
    DIAGNOSTICS_SIZE,
    STATE_SIZE,
    gains_vector,
    update_into,
)
from timo_controller_node.core.laws import initial_state
from timo_controller_node.plugins import (
    CompiledForm,
    ControllerFault,
    PluginError,
    compiled_form,
)
from timo_msgs_py import layout
from timo_offline.closed_loop import (
    CHECKED_QUANTITIES,
    DIVERGENCE_BOUND,
    ControllerFailed,
    Diverged,
    _plugin_record,
    assemble_record,
    empty_arrays,
)
from timo_offline.scenario import Scenario
from timo_sim_node.core import InitialState, Plant, PlantParameters
from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import energy_into, measure_into
from timo_sim_node.core.realism import apply_event, noise_table
from timo_sim_node.core.realism_compiled import actuate_into, limit_into, sense_into

_MEAS = layout.MEASUREMENT_SIZE
_ENERGY_INDEX = _MEAS                        # index of 'energy' in CHECKED_QUANTITIES
_STATE_INDEX = _MEAS + 1
_COMMAND_INDEX = _MEAS + 1 + STATE_SIZE
assert CHECKED_QUANTITIES[_ENERGY_INDEX] == 'energy'
assert len(CHECKED_QUANTITIES) == _COMMAND_INDEX + layout.COMMAND_SIZE


@njit(cache=True)
def _first_out_of_bounds(y, energy, state, command, bound):  # pragma: no cover - compiled
    """closed_loop.first_out_of_bounds over (y, energy, state, command): index or -1."""
    for i in range(y.shape[0]):
        if not abs(y[i]) <= bound:
            return i
    if not abs(energy) <= bound:
        return _ENERGY_INDEX
    for i in range(state.shape[0]):
        if not abs(state[i]) <= bound:
            return _STATE_INDEX + i
    for i in range(command.shape[0]):
        if not abs(command[i]) <= bound:
            return _COMMAND_INDEX + i
    return -1


@njit(cache=True)
def closed_loop_compiled(
        w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped, dt,
        steps, dist, beam_m, beam_j, tip_mass, tip_inertia, hub_inertia,
        gains, period, state, open_loop, every, bound,
        measurement, command, estimates, diagnostics, disturbance, energy, beam_energy,
        w_profile, phi_profile, k_start, k_end,
        sensor_on, sigma, bias, quantisation, noisy, noise, line, delay, measurement_true,
        actuator_on, limits, factors, lagged, any_lag, actuator_state, saturated,
        applied):  # pragma: no cover - compiled
    """Run rows ``k_start`` to ``k_end - 1`` of the sampled loop in place; return (rows done,
    index of the quantity out of bounds in ``CHECKED_QUANTITIES`` or -1, its value).

    :param w, phi, v, phid, hub: the plant state (overwritten), as in ``Plant``.
    :param dist: (L, 3) disturbances at every plant step time from k_start Tc on, L = the
        steps of the rows' periods + 1.
    :param gains: ``gains_vector(gains)``; ``state``: (8,) initial estimates (overwritten).
    :param measurement … phi_profile, measurement_true, applied: the raw arrays of
        ``closed_loop.empty_arrays``.
    :param sensor_on … measurement_true: the sensor model (``realism_compiled.sense_into``);
        ``noise`` (K+1, 10) the run's noise (read when ``noisy``), ``line`` its delay line.
    :param actuator_on … applied: the actuator model (``realism_compiled.actuate_into``).
    """
    count = measurement.shape[0]
    n = w.shape[0] - 1
    acc = np.zeros((2, n + 1))
    scratch = np.zeros((3, n + 1))
    parts = np.zeros(7)
    zero = np.zeros(3)
    diag = np.empty(DIAGNOSTICS_SIZE)
    forcing = np.zeros((steps + 1, 3))
    applied_now = np.zeros(3)
    for k in range(k_start, k_end):
        y = measurement[k]
        if sensor_on:
            y_true = measurement_true[k]
            measure_into(w, phi, v, phid, hub, z, dz, y_true)
            sense_into(y_true, sigma, bias, quantisation, noisy, noise[k if noisy else 0],
                       line, k, delay, y)
        else:
            measure_into(w, phi, v, phid, hub, z, dz, y)
            y_true = y
        estimates[k, :] = state
        disturbance[k, :] = dist[(k - k_start) * steps]
        energy_into(w, phi, v, phid, hub, dz, beam_m, beam_j, bending, shear, tip_mass,
                    tip_inertia, hub_inertia, scratch, parts)
        total = 0.0 + parts[0]
        for i in range(1, 7):
            total += parts[i]
        energy[k] = total
        beam_energy[k] = parts[0] + parts[1] + parts[2] + parts[3]
        if k % every == 0:
            w_profile[k // every, :] = w
            phi_profile[k // every, :] = phi
        if open_loop:
            c = zero
        else:
            c = command[k]
            update_into(state, y, gains, period, c, diag)
            diagnostics[k, :] = diag
        # the estimates used in c_k are those recorded in row k (update_into moved state on)
        bad = _first_out_of_bounds(y_true, total, estimates[k], c, bound)
        if bad >= 0:
            if bad < _MEAS:
                value = y_true[bad]
            elif bad == _ENERGY_INDEX:
                value = total
            elif bad < _COMMAND_INDEX:
                value = estimates[k, bad - _STATE_INDEX]
            else:
                value = c[bad - _COMMAND_INDEX]
            return k + 1, bad, value
        if k + 1 < count:
            first = (k - k_start) * steps
            window = dist[first:first + steps + 1]
            if not actuator_on:
                advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                        clamped, dt, c, window, acc)
            else:
                lag = actuate_into(c, limits, factors, lagged, any_lag, actuator_state,
                                   saturated, steps, window, forcing, applied_now)
                applied[k, :] = applied_now
                if lag:
                    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending,
                            shear, clamped, dt, zero, forcing, acc)
                else:
                    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending,
                            shear, clamped, dt, applied_now, window, acc)
        elif actuator_on:            # the last row: what the actuators would apply now
            limit_into(c, limits, applied_now)
            for i in range(3):
                if lagged[i]:
                    applied_now[i] = actuator_state[i]
            applied[k, :] = applied_now
    return k_end, -1, 0.0


def _closed_loop_plugin(
        w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped, dt,
        steps, dist, beam_m, beam_j, tip_mass, tip_inertia, hub_inertia,
        step, x, p, controller_state, checked, period, open_loop, every, bound,
        measurement, command, disturbance, energy, beam_energy,
        w_profile, phi_profile, k_start, k_end,
        sensor_on, sigma, bias, quantisation, noisy, noise, line, delay, measurement_true,
        actuator_on, limits, factors, lagged, any_lag, actuator_state, saturated,
        applied):  # pragma: no cover - compiled
    """:func:`closed_loop_compiled` with the controller a plug-in's compiled step, called
    through a function pointer (``timo_controller_node.plugins``, "Compiled form").

    :param step: the plug-in's ``step(t, y, x, p, u)``; ``x`` its state (overwritten), ``p``
        its parameter vector.
    :param controller_state: (K+1, S) written with ``x[:S]`` after each row's step (before it
        in the open loop, where the step is not run).
    :param checked: the leading entries of ``x`` checked for divergence after the step (the
        paper's 8 estimates used in the command; 0 for a plug-in).

    :param w, phi, v, phid, hub: the plant state (overwritten), as in ``Plant``.
    :param dist: (L, 3) disturbances at every plant step time from k_start Tc on, L = the
        steps of the rows' periods + 1.
    The other arguments are those of :func:`closed_loop_compiled`.
    """
    count = measurement.shape[0]
    n = w.shape[0] - 1
    acc = np.zeros((2, n + 1))
    scratch = np.zeros((3, n + 1))
    parts = np.zeros(7)
    zero = np.zeros(3)
    forcing = np.zeros((steps + 1, 3))
    applied_now = np.zeros(3)
    for k in range(k_start, k_end):
        y = measurement[k]
        if sensor_on:
            y_true = measurement_true[k]
            measure_into(w, phi, v, phid, hub, z, dz, y_true)
            sense_into(y_true, sigma, bias, quantisation, noisy, noise[k if noisy else 0],
                       line, k, delay, y)
        else:
            measure_into(w, phi, v, phid, hub, z, dz, y)
            y_true = y
        disturbance[k, :] = dist[(k - k_start) * steps]
        energy_into(w, phi, v, phid, hub, dz, beam_m, beam_j, bending, shear, tip_mass,
                    tip_inertia, hub_inertia, scratch, parts)
        total = 0.0 + parts[0]
        for i in range(1, 7):
            total += parts[i]
        energy[k] = total
        beam_energy[k] = parts[0] + parts[1] + parts[2] + parts[3]
        if k % every == 0:
            w_profile[k // every, :] = w
            phi_profile[k // every, :] = phi
        if open_loop:
            c = zero
        else:
            c = command[k]
            step(k * period, y, x, p, c)
        for i in range(controller_state.shape[1]):
            controller_state[k, i] = x[i]
        bad = _first_out_of_bounds(y_true, total, x[:checked], c, bound)
        if bad >= 0:
            if bad < _MEAS:
                value = y_true[bad]
            elif bad == _ENERGY_INDEX:
                value = total
            elif bad < _COMMAND_INDEX:
                value = x[bad - _STATE_INDEX]
            else:
                value = c[bad - _COMMAND_INDEX]
            return k + 1, bad, value
        if k + 1 < count:
            first = (k - k_start) * steps
            window = dist[first:first + steps + 1]
            if not actuator_on:
                advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                        clamped, dt, c, window, acc)
            else:
                lag = actuate_into(c, limits, factors, lagged, any_lag, actuator_state,
                                   saturated, steps, window, forcing, applied_now)
                applied[k, :] = applied_now
                if lag:
                    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending,
                            shear, clamped, dt, zero, forcing, acc)
                else:
                    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending,
                            shear, clamped, dt, applied_now, window, acc)
        elif actuator_on:            # the last row: what the actuators would apply now
            limit_into(c, limits, applied_now)
            for i in range(3):
                if lagged[i]:
                    applied_now[i] = actuator_state[i]
            applied[k, :] = applied_now
    return k_end, -1, 0.0


@njit(cache=True)
def replay_compiled(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                    clamped, dt, steps, dist, inputs, held, measurement
                    ):  # pragma: no cover - compiled
    """Drive the plant open loop with given inputs and record its exact measurement per row.

    Row k records y_k (``observers.measure_into``), then the plant integrates the ``steps``
    steps of period k with the inputs of that period: an input with ``held[i]`` is c_k,i held
    (zero-order hold, :meth:`Plant.advance`); the others are a signal sampled at the step ends,
    linear from c_k,i at t_k to c_{k+1},i at t_{k+1} (:meth:`Plant.advance_inputs`, the way the
    plant applies a lagged actuator's output).  Rows 0 .. R − 1 with R = ``measurement.shape[0]``.

    :param dist: ((R − 1) steps + 1, 3) disturbances at every plant step time.
    :param inputs: (R, 3) inputs (u, γ1, γ2) of each row (row R − 1 is read only where an input
        is sampled: the end value of the last period).
    :param held: (3,) bool.
    :param measurement: (R, 10) written.
    """
    rows = measurement.shape[0]
    n = w.shape[0] - 1
    acc = np.zeros((2, n + 1))
    forcing = np.zeros((steps + 1, 3))
    zero = np.zeros(3)
    all_held = held[0] and held[1] and held[2]
    # disturbance column of each input: d1 with u, d2 with γ2, d3 with γ1
    columns = (0, 2, 1)
    for k in range(rows):
        measure_into(w, phi, v, phid, hub, z, dz, measurement[k])
        if k + 1 == rows:
            break
        first = k * steps
        window = dist[first:first + steps + 1]
        c = inputs[k]
        if all_held:
            advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                    clamped, dt, c, window, acc)
            continue
        nxt = inputs[k + 1]
        for i in range(3):
            column = columns[i]
            for j in range(steps + 1):
                if held[i]:
                    value = c[i]
                else:
                    s = j / steps
                    value = (1.0 - s) * c[i] + s * nxt[i]
                forcing[j, column] = window[j, column] + value
        advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped,
                dt, zero, forcing, acc)


def _dependency_digest() -> str:
    """SHA-256 of the sources compiled into :func:`closed_loop_compiled` from other files."""
    import hashlib
    import inspect

    from timo_controller_node.core import compiled as controller_compiled
    from timo_sim_node.core import kernel, observers, realism_compiled

    digest = hashlib.sha256()
    for module in (kernel, observers, realism_compiled, controller_compiled, layout):
        digest.update(Path(inspect.getfile(module)).read_bytes())
    return digest.hexdigest()


def _drop_stale_cache() -> None:
    """Flush the on-disk cache of the loops when a function they call from another file
    changed.

    numba's cache of a function is invalidated by a change of *its own* file only; the loops
    carry compiled copies of the kernel, the observers and the controller's laws, which
    would stay stale after an edit of those files.  A stamp beside the cache holds their
    digest.
    """
    digest = None
    for function in (closed_loop_compiled, replay_compiled, closed_loop_plugin):
        cache = getattr(function, '_cache', None)
        path = getattr(cache, 'cache_path', None)
        if cache is None or path is None:
            continue
        stamp = Path(path) / f'batch_loop.{function.__name__}.deps'
        digest = digest or _dependency_digest()
        try:
            if stamp.read_text() == digest:
                continue
        except OSError:
            pass
        cache.flush()
        try:
            stamp.write_text(digest)
        except OSError:
            pass                        # an unwritable cache: numba will not save either



#: The plug-in loop, compiled once per argument types for any plug-in (the step is a function
#: pointer of ``plugins.COMPILED_STEP_SIGNATURE``, so numba's on-disk cache serves every one).
closed_loop_plugin = njit(cache=True)(_closed_loop_plugin)
_drop_stale_cache()


def _step_type():
    from numba import types
    vector = types.float64[::1]
    return types.FunctionType(types.void(types.float64, vector, vector, vector, vector))


def _call_plugin_loop(arguments: tuple) -> tuple[int, int, float]:
    """Run :data:`closed_loop_plugin` (argument 21 is the step) through the overload for
    these argument types, compiled (or loaded from the cache) on first use."""
    from numba import typeof
    signature = tuple(_step_type() if i == _STEP_ARGUMENT else typeof(a)
                      for i, a in enumerate(arguments))
    overload = closed_loop_plugin.overloads.get(signature)
    if overload is None:
        closed_loop_plugin.compile(signature)
        overload = closed_loop_plugin.overloads[signature]
    return overload.entry_point(*arguments)


_STEP_ARGUMENT = 21


def controller_form(scenario: Scenario) -> CompiledForm | None:
    """The compiled form of the scenario's controller for one run (None: it has none, it
    runs only through ``closed_loop.run_scenario``).

    :raises PluginError: the controller does not load or its compiled form fails.
    """
    return compiled_form(scenario.make_controller())


def run_compiled(scenario: Scenario, open_loop: bool = False,
                 divergence_bound: float = DIVERGENCE_BOUND, views: bool = False
                 ) -> dict[str, NDArray]:
    """Run ``scenario`` through the compiled loop with its controller's compiled form
    (``timo_controller_node.plugins``); the record of ``run_scenario``, the same bits.

    The paper's controller runs through the same plug-in loop as any other
    (``core.compiled.paper_step``); :func:`run_compiled_direct` is the loop that calls its
    laws directly, kept as the bench's reference of what the plug-in call costs.

    :raises Diverged: as ``run_scenario`` does, at the same row with the same reason.
    :raises ControllerFailed: the plug-in's command is not finite (as ``run_scenario``).
    :raises PluginError: the controller has no compiled form (run it with ``run_scenario``).
    """
    controller = scenario.make_controller()
    form = compiled_form(controller)
    if form is None:
        raise PluginError(scenario.controller, 'has no compiled form (a compiled attribute): '
                          'it runs through the Python loop (timo_offline.closed_loop.'
                          'run_scenario; timo sim without --compiled)')
    paper = controller.is_paper
    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.run.disturbance_function())
    steps = scenario.steps_per_period
    count = scenario.periods + 1
    every = scenario.profile_decimation
    raw = empty_arrays(count, every, plant.z.size)
    names = form.state_names
    cs = np.full((count, len(names)), np.nan)
    x = form.state
    sensor = _sensor_arguments(scenario, count)
    actuator = _actuator_arguments(scenario)
    events: dict[int, list] = {}
    for scheduled in scenario.event_schedule():
        events.setdefault(scheduled.period, []).append(scheduled)
    starts = [0] + sorted(k for k in events if k < count)
    checked = STATE_SIZE if paper else 0

    def record_of(rows: int | None) -> dict[str, NDArray]:
        if paper:
            raw['estimates'] = cs[:, :STATE_SIZE]
            raw['diagnostics'] = cs[:, STATE_SIZE:STATE_SIZE + DIAGNOSTICS_SIZE]
            return assemble_record(raw, scenario, plant.z, open_loop, rows=rows, views=views)
        return _plugin_record(raw, scenario, plant.z, cs, names,
                              count if rows is None else rows)

    for k_start, k_end in zip(starts, starts[1:] + [count], strict=True):
        for scheduled in events.get(k_start, ()):
            apply_event(plant, scheduled, scenario.disturbance)
        p = plant.params
        last = k_end if k_end < count else count - 1
        times = (k_start * steps + np.arange((last - k_start) * steps + 1)) * p.time_step
        dist = np.ascontiguousarray(plant.disturbance(times), dtype=np.float64)
        dz = plant._dz
        beam_m = np.full(plant.z.size, p.mass_per_length * dz)
        beam_m[0] = beam_m[-1] = 0.5 * p.mass_per_length * dz
        beam_j = beam_m * (p.rotary_inertia / p.mass_per_length)
        arguments = (
            plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
            plant._inv_j, plant._inv_hub, dz, p.bending_stiffness, p.shear_stiffness,
            p.hub_clamped, p.time_step, steps, dist, beam_m, beam_j, p.tip_mass,
            p.tip_inertia, p.hub_inertia, form.step, x, form.parameters, cs, checked,
            scenario.control_period, open_loop, every, float(divergence_bound),
            raw['measurement'], raw['command'], raw['disturbance'], raw['energy'],
            raw['beam_energy'], raw['w_profile'], raw['phi_profile'], k_start, k_end,
            *sensor, raw['measurement_true'], *actuator, raw['applied'])
        assert arguments[_STEP_ARGUMENT] is form.step
        try:
            rows, bad, value = _call_plugin_loop(arguments)
        except Exception as error:  # noqa: BLE001 - a plug-in's compiled step raised
            if paper:
                raise
            raise ControllerFault(scenario.controller, None, f'compiled step raised '
                                  f'{type(error).__name__}: {error}') from error
        if bad >= 0:
            k = rows - 1
            if (not paper and bad >= len(CHECKED_QUANTITIES) - layout.COMMAND_SIZE
                    and not np.isfinite(value)):
                fault = ControllerFault(
                    scenario.controller, k * scenario.control_period,
                    'step returned a command that is not finite: (u, γ1, γ2) = '
                    f'{tuple(float(v) for v in raw["command"][k])}')
                raise ControllerFailed(fault, k, record_of(k))
            raise Diverged(scenario, k, count - 1, CHECKED_QUANTITIES[bad],
                           float(value), divergence_bound, record_of(rows))
    return record_of(None)


def run_compiled_direct(scenario: Scenario, open_loop: bool = False,
                        divergence_bound: float = DIVERGENCE_BOUND, views: bool = False
                        ) -> dict[str, NDArray]:
    """The paper's run through the loop that calls its laws directly
    (:func:`closed_loop_compiled`, ``core.compiled.update_into`` inlined): the loop before
    the plug-in API, kept for the bench's ``plugin_overhead`` (the same bits as
    :func:`run_compiled`); the record of ``run_scenario``
    (``views``: its columns as views into the loop's arrays and no ``scenario_yaml``, see
    ``closed_loop.assemble_record``: what a sweep computes its metrics from).

    Memory beyond the record: the disturbance of every plant step, 24 bytes a step (0.9 MB for
    the paper's 38000 steps), and with sensor noise the noise of every row (80 bytes a row).
    Events split the run into segments at their instants: between two segments the event is
    applied to the plant in Python (``realism.apply_event``, as ``run_scenario`` does) and the
    next segment's disturbance and constants are taken from the changed plant.

    :raises Diverged: as ``run_scenario`` does, at the same row with the same reason.
    """
    if not scenario.is_paper:
        raise PluginError(scenario.controller, "run_compiled_direct runs the paper's "
                          'controller only (use run_compiled)')
    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.run.disturbance_function())
    steps = scenario.steps_per_period
    count = scenario.periods + 1
    every = scenario.profile_decimation
    raw = empty_arrays(count, every, plant.z.size)
    state = np.array(initial_state(scenario.gains), dtype=np.float64)
    gains = gains_vector(scenario.gains)
    sensor = _sensor_arguments(scenario, count)
    actuator = _actuator_arguments(scenario)
    events: dict[int, list] = {}
    for scheduled in scenario.event_schedule():
        events.setdefault(scheduled.period, []).append(scheduled)
    starts = [0] + sorted(k for k in events if k < count)
    for k_start, k_end in zip(starts, starts[1:] + [count], strict=True):
        for scheduled in events.get(k_start, ()):
            apply_event(plant, scheduled, scenario.disturbance)
        p = plant.params
        # The times Plant.advance samples: (step_index + arange(n + 1)) * dt, i.e. k Δt.
        last = k_end if k_end < count else count - 1
        times = (k_start * steps + np.arange((last - k_start) * steps + 1)) * p.time_step
        dist = np.ascontiguousarray(plant.disturbance(times), dtype=np.float64)
        # the Plant's own constants (what Plant._kernel passes), so the kernel sees the same
        # bits
        dz = plant._dz
        beam_m = np.full(plant.z.size, p.mass_per_length * dz)
        beam_m[0] = beam_m[-1] = 0.5 * p.mass_per_length * dz
        beam_j = beam_m * (p.rotary_inertia / p.mass_per_length)
        rows, bad, value = closed_loop_compiled(
            plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
            plant._inv_j, plant._inv_hub, dz, p.bending_stiffness, p.shear_stiffness,
            p.hub_clamped, p.time_step, steps, dist, beam_m, beam_j, p.tip_mass,
            p.tip_inertia, p.hub_inertia, gains, scenario.control_period, state,
            open_loop, every, float(divergence_bound), raw['measurement'], raw['command'],
            raw['estimates'], raw['diagnostics'], raw['disturbance'], raw['energy'],
            raw['beam_energy'], raw['w_profile'], raw['phi_profile'], k_start, k_end,
            *sensor, raw['measurement_true'], *actuator, raw['applied'])
        if bad >= 0:
            raise Diverged(scenario, rows - 1, count - 1, CHECKED_QUANTITIES[bad],
                           float(value), divergence_bound,
                           assemble_record(raw, scenario, plant.z, open_loop, rows=rows))
    return assemble_record(raw, scenario, plant.z, open_loop, views=views)


def replay_inputs(params: PlantParameters, initial: InitialState, dist: NDArray[np.float64],
                  inputs: NDArray[np.float64], held: Sequence[bool], steps: int
                  ) -> NDArray[np.float64]:
    """The exact boundary measurement of the plant driven open loop by given inputs.

    The compiled counterpart of :func:`timo_offline.closed_loop.replay_reference` (the same
    bits): the plant of ``params`` starts at ``initial`` and row k records y_k, then period k
    is integrated with the inputs of row k (``held``) or from row k to row k + 1 (sampled), see
    :func:`replay_compiled`.

    :param dist: ((R − 1) steps + 1, 3) the disturbance (d1, d2, d3) at every plant step time
        k Δt (what ``Plant.advance`` samples).
    :param inputs: (R, 3) the inputs (u, γ1, γ2) of each row.
    :param held: per input, True: held over its period; False: sampled (linear in between).
    :param steps: plant steps per control period.
    :return: (R, 10) measurements in ``layout.MEASUREMENT_FIELDS`` order.
    """
    inputs = np.ascontiguousarray(inputs, dtype=np.float64)
    rows = inputs.shape[0]
    if inputs.ndim != 2 or inputs.shape[1] != layout.COMMAND_SIZE or rows < 1:
        raise ValueError(f'inputs must be (rows, {layout.COMMAND_SIZE}), got {inputs.shape}')
    if dist.shape != ((rows - 1) * steps + 1, 3):
        raise ValueError(f'dist must be ({(rows - 1) * steps + 1}, 3) for {rows} rows of '
                         f'{steps} steps, got {dist.shape}')
    plant = Plant(params, initial=initial, disturbance='zero')
    out = np.empty((rows, layout.MEASUREMENT_SIZE))
    replay_compiled(plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
                    plant._inv_j, plant._inv_hub, plant._dz, params.bending_stiffness,
                    params.shear_stiffness, params.hub_clamped, params.time_step, steps,
                    np.ascontiguousarray(dist, dtype=np.float64), inputs,
                    np.array([bool(h) for h in held]), out)
    return out


def _sensor_arguments(scenario: Scenario, count: int) -> tuple:
    """(sensor_on, sigma, bias, quantisation, noisy, noise, line, delay) of the loop."""
    model = scenario.realism.sensor
    noise = (noise_table(model.seed, count) if model.noisy
             else np.zeros((1, layout.MEASUREMENT_SIZE)))
    return (model.enabled, np.array(model.noise), np.array(model.bias),
            np.array(model.quantisation), model.noisy, noise,
            np.zeros((model.delay + 1, layout.MEASUREMENT_SIZE)), model.delay)


def _actuator_arguments(scenario: Scenario) -> tuple:
    """(actuator_on, limits, factors, lagged, any_lag, state, saturated) of the loop."""
    model = scenario.realism.actuator
    lagged = np.array([tau > 0.0 for tau in model.time_constants])
    return (model.enabled, np.array(model.limits),
            np.array(model.lag_factors(scenario.plant.time_step)), lagged,
            bool(lagged.any()), np.zeros(3), np.zeros(4, dtype=np.int64))


def warm_up() -> float:
    """Load (or compile) the compiled loop now with a two-period run; return the seconds."""
    start = time.perf_counter()
    scenario = Scenario(duration=2 * Scenario.control_period)
    run_compiled(scenario)
    run_compiled(scenario, open_loop=True)
    return time.perf_counter() - start

