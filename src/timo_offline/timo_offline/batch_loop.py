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
- the divergence check is the one of ``run_scenario`` (same quantities, same order, same bound).

The tests compare both loops with ``np.array_equal`` on every array (paper scenario, open loop,
clamped hub, another N, Tc = 2Δt, non-zero initial estimates, projection on, a diverging run).
The Python loop stays the reference: it is what the ROS graph is tested against.

Sampling per control period k (as in ``run_scenario``): record y_k, the estimates, d(t_k) and
E(t_k) (profiles every ``profile_decimation`` rows); answer y_k with c_k (closed loop); check the
row; integrate Tc/Δt plant steps with c_k held.
"""
from __future__ import annotations

import time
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
from timo_msgs_py import layout
from timo_offline.closed_loop import (
    CHECKED_QUANTITIES,
    DIVERGENCE_BOUND,
    Diverged,
    assemble_record,
    empty_arrays,
)
from timo_offline.scenario import Scenario
from timo_sim_node.core import Plant
from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import energy_into, measure_into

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
        w_profile, phi_profile):  # pragma: no cover - compiled
    """Run the sampled loop in place; return (rows done, index of the quantity out of bounds
    in ``CHECKED_QUANTITIES`` or -1, its value).

    :param w, phi, v, phid, hub: the plant state (overwritten), as in ``Plant``.
    :param dist: (K·steps + 1, 3) disturbances at every plant step time k Δt.
    :param gains: ``gains_vector(gains)``; ``state``: (8,) initial estimates (overwritten).
    :param measurement … phi_profile: the raw arrays of ``closed_loop.empty_arrays``.
    """
    count = measurement.shape[0]
    n = w.shape[0] - 1
    acc = np.zeros((2, n + 1))
    scratch = np.zeros((3, n + 1))
    parts = np.zeros(7)
    zero = np.zeros(3)
    diag = np.empty(DIAGNOSTICS_SIZE)
    for k in range(count):
        y = measurement[k]
        measure_into(w, phi, v, phid, hub, z, dz, y)
        estimates[k, :] = state
        disturbance[k, :] = dist[k * steps]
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
        bad = _first_out_of_bounds(y, total, estimates[k], c, bound)
        if bad >= 0:
            if bad < _MEAS:
                value = y[bad]
            elif bad == _ENERGY_INDEX:
                value = total
            elif bad < _COMMAND_INDEX:
                value = estimates[k, bad - _STATE_INDEX]
            else:
                value = c[bad - _COMMAND_INDEX]
            return k + 1, bad, value
        if k + 1 < count:
            advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                    clamped, dt, c, dist[k * steps:(k + 1) * steps + 1], acc)
    return count, -1, 0.0


def _dependency_digest() -> str:
    """SHA-256 of the sources compiled into :func:`closed_loop_compiled` from other files."""
    import hashlib
    import inspect

    from timo_controller_node.core import compiled as controller_compiled
    from timo_sim_node.core import kernel, observers

    digest = hashlib.sha256()
    for module in (kernel, observers, controller_compiled, layout):
        digest.update(Path(inspect.getfile(module)).read_bytes())
    return digest.hexdigest()


def _drop_stale_cache() -> None:
    """Flush the on-disk cache of the loop when a function it calls from another file changed.

    numba's cache of a function is invalidated by a change of *its own* file only; the loop
    carries compiled copies of the kernel, the observers and the controller's laws, which
    would stay stale after an edit of those files.  A stamp beside the cache holds their
    digest.
    """
    cache = getattr(closed_loop_compiled, '_cache', None)
    path = getattr(cache, 'cache_path', None)
    if cache is None or path is None:
        return
    stamp = Path(path) / 'batch_loop.closed_loop_compiled.deps'
    digest = _dependency_digest()
    try:
        if stamp.read_text() == digest:
            return
    except OSError:
        pass
    cache.flush()
    try:
        stamp.write_text(digest)
    except OSError:
        pass                            # an unwritable cache: numba will not save either


_drop_stale_cache()


def run_compiled(scenario: Scenario, open_loop: bool = False,
                 divergence_bound: float = DIVERGENCE_BOUND) -> dict[str, NDArray]:
    """Run ``scenario`` through the compiled loop; the record of ``run_scenario``.

    Memory beyond the record: the disturbance of every plant step, 24 bytes a step (0.9 MB for
    the paper's 38000 steps).

    :raises Diverged: as ``run_scenario`` does, at the same row with the same reason.
    """
    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.run.disturbance_function())
    p = scenario.plant
    steps = scenario.steps_per_period
    count = scenario.periods + 1
    every = scenario.profile_decimation
    raw = empty_arrays(count, every, plant.z.size)
    # The times Plant.advance samples: (step_index + arange(n + 1)) * dt, i.e. k Δt.
    times = np.arange((count - 1) * steps + 1) * p.time_step
    dist = np.ascontiguousarray(plant.disturbance(times), dtype=np.float64)
    # the Plant's own constants (what Plant._kernel passes), so the kernel sees the same bits
    dz = plant._dz
    beam_m = np.full(plant.z.size, p.mass_per_length * dz)
    beam_m[0] = beam_m[-1] = 0.5 * p.mass_per_length * dz
    beam_j = beam_m * (p.rotary_inertia / p.mass_per_length)
    state = np.array(initial_state(scenario.gains), dtype=np.float64)
    rows, bad, value = closed_loop_compiled(
        plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z, plant._inv_m,
        plant._inv_j, plant._inv_hub, dz, p.bending_stiffness, p.shear_stiffness,
        p.hub_clamped, p.time_step, steps, dist, beam_m, beam_j, p.tip_mass, p.tip_inertia,
        p.hub_inertia, gains_vector(scenario.gains), scenario.control_period, state,
        open_loop, every, float(divergence_bound), raw['measurement'], raw['command'],
        raw['estimates'], raw['diagnostics'], raw['disturbance'], raw['energy'],
        raw['beam_energy'], raw['w_profile'], raw['phi_profile'])
    if bad >= 0:
        raise Diverged(scenario, rows - 1, count - 1, CHECKED_QUANTITIES[bad], float(value),
                       divergence_bound,
                       assemble_record(raw, scenario, plant.z, open_loop, rows=rows))
    return assemble_record(raw, scenario, plant.z, open_loop)


def warm_up() -> float:
    """Load (or compile) the compiled loop now with a two-period run; return the seconds."""
    start = time.perf_counter()
    scenario = Scenario(duration=2 * Scenario.control_period)
    run_compiled(scenario)
    run_compiled(scenario, open_loop=True)
    return time.perf_counter() - start

