"""The closed loop in one process: plant core + controller core with sampled control.

Semantics (SPEC.md, "Sampled control"): at each control instant t_k = k Tc the plant's
boundary measurement y_k is sampled, the controller answers with the command c_k (computed with
the estimates from before the sample, which it then advances by one forward-Euler step of
Tc), and the plant integrates Tc/Δt steps with c_k held.  The ROS graph does exactly the same
calls in two processes, so this run is the reference it must equal bit for bit.

Open loop: c_k = 0 (u = γ1 = γ2 = 0) with the same disturbances; the controller is not run and
its estimates stay at their initial values.

Recorded arrays (:data:`ARRAY_DOCS` documents every name written to the ``.npz``); a row per
control instant k = 0..K (K = duration/Tc), the last row's command never being applied.
"""
from __future__ import annotations

import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from timo_controller_node.core import initial_state, update
from timo_msgs_py import layout
from timo_offline.scenario import Scenario
from timo_sim_node.core import Plant

#: Every array of a run record, with its shape and units (K+1 rows, P profile rows).
ARRAY_DOCS: dict[str, str] = {
    't': '(K+1,) s, control instants t_k = k Tc',
    'theta': '(K+1,) rad, hub angle θ',
    'theta_dot': '(K+1,) rad/s, θ̇',
    'w_tip': '(K+1,) m, tip deflection ω(l)',
    'phi_tip': '(K+1,) rad, tip rotation φ(l)',
    'measurement': '(K+1, 10) the boundary measurement, columns = measurement_fields',
    'measurement_fields': '(10,) names of the measurement columns (timo_msgs_py.layout)',
    'u': '(K+1,) N, tip force u (eq. 11) answering the measurement of the same row',
    'gamma1': '(K+1,) N m, hub torque γ1 (eq. 12)',
    'gamma2': '(K+1,) N m, tip torque γ2 (eq. 13)',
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
    'open_loop': '() bool',
    'scenario_yaml': '() str, the scenario that produced the run (params-file layout)',
}

ProgressCallback = Callable[[int, int], None]


def run_scenario(scenario: Scenario, open_loop: bool = False,
                 progress: ProgressCallback | None = None) -> dict[str, NDArray]:
    """Run ``scenario`` in one process and return the arrays of :data:`ARRAY_DOCS`.

    :param progress: called as ``progress(k, K)`` about a hundred times during the run.
    """
    import yaml

    plant = Plant(scenario.plant, initial=scenario.initial_state(),
                  disturbance=scenario.disturbance)
    gains = scenario.gains
    period = scenario.control_period
    steps = scenario.steps_per_period
    count = scenario.periods + 1
    every = scenario.profile_decimation
    n_profiles = (count - 1) // every + 1

    measurement = np.empty((count, layout.MEASUREMENT_SIZE))
    command = np.zeros((count, layout.COMMAND_SIZE))
    estimates = np.empty((count, 8))
    diagnostics = np.full((count, 4), np.nan)
    disturbance = np.empty((count, 3))
    energy = np.empty(count)
    beam_energy = np.empty(count)
    w_profile = np.empty((n_profiles, plant.z.size))
    phi_profile = np.empty((n_profiles, plant.z.size))

    state = initial_state(gains)
    zero = np.zeros(3)
    report_every = max(1, count // 100)
    for k in range(count):
        y = plant.measurement()
        measurement[k] = y
        estimates[k] = state
        disturbance[k] = plant.last_disturbance
        parts = plant.energy()
        energy[k] = parts.total
        beam_energy[k] = parts.beam
        if k % every == 0:
            w_profile[k // every] = plant.w
            phi_profile[k // every] = plant.phi
        if open_loop:
            c = zero
        else:
            c, state, diag = update(state, y, gains, period)
            command[k] = c
            diagnostics[k] = diag
        if k + 1 < count:
            plant.advance(steps, c)
        if progress is not None and (k % report_every == 0 or k + 1 == count):
            progress(k, count - 1)

    t = np.arange(count) * period
    return {
        't': t,
        'theta': measurement[:, layout.HUB_ANGLE].copy(),
        'theta_dot': measurement[:, layout.HUB_ANGLE_RATE].copy(),
        'w_tip': measurement[:, layout.TIP_DEFLECTION].copy(),
        'phi_tip': measurement[:, layout.TIP_ROTATION].copy(),
        'measurement': measurement,
        'measurement_fields': np.array(layout.MEASUREMENT_FIELDS),
        'u': command[:, layout.TIP_FORCE].copy(),
        'gamma1': command[:, layout.HUB_TORQUE].copy(),
        'gamma2': command[:, layout.TIP_TORQUE].copy(),
        'K_hat': estimates[:, 0].copy(),
        'M_hat': estimates[:, 1].copy(),
        'EI_hat': estimates[:, 2].copy(),
        'J_hat': estimates[:, 3].copy(),
        'Ih_hat': estimates[:, 4].copy(),
        'D_hat': estimates[:, 5:8].copy(),
        'e': diagnostics[:, 0].copy(),
        'zeta': diagnostics[:, 1:4].copy(),
        'disturbance': disturbance,
        'energy': energy,
        'beam_energy': beam_energy,
        'z': plant.z.copy(),
        't_profile': t[::every].copy(),
        'w_profile': w_profile,
        'phi_profile': phi_profile,
        'open_loop': np.array(open_loop),
        'scenario_yaml': np.array(yaml.safe_dump(scenario.to_yaml_dict(), sort_keys=False)),
    }


def save_run(path: str | Path, record: dict[str, NDArray]) -> Path:
    """Write ``record`` to ``path`` (``.npz``, uncompressed, loads with ``np.load``)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, 'wb') as handle:
        np.savez(handle, **record)
    return path


class ProgressLine:
    """A one-line progress indicator on stderr (rewritten in place on a terminal)."""

    def __init__(self, label: str, stream=sys.stderr) -> None:
        self.label = label
        self.stream = stream
        self.start = time.perf_counter()
        self.tty = stream.isatty()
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
