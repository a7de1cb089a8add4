"""Compiled rows of the shadow twin (numba, cached): predict, compare, test, correct.

:func:`shadow_rows` is the one function both the plant node in ``mode: shadow`` (one row per
call, as the arm's messages arrive) and ``timo shadow`` (a whole recording in one call) run,
so the two give the same numbers for the same input.  :func:`timo_sim_node.core.shadow.
shadow_rows_reference` is its readable numpy twin (tests compare them).

Per row k (``measurement[k]`` = y_k, the arm's measurement at t_k; ``inputs[k]`` = a_k, the
input (u, γ1, γ2) the arm applied from t_k on, or its command):

1. **predict** (k > k_start, or ``predict_first``): integrate the model from t_{k−1} to t_k with
   the plant kernel (:func:`timo_sim_node.core.kernel.advance`: the arm's own scheme, eqs.
   2-7) under the disturbance samples ``dist`` and, per input (``first_order``: (3,) bool),
   a_{k−1} held (zero-order hold) or going linearly from a_{k−1} to a_k (first-order hold: a
   sampled continuous input, the arm's actuator lag); the inputs are folded into the
   disturbance samples (d1 + u, d2 + γ2, d3 + γ1) as the arm's own lag does, so an exact
   model reproduces the arm's bits;
2. **compare**: the predicted measurement ŷ_k = C x̂_{k|k−1} + b (the boundary observers of
   :mod:`timo_sim_node.core.observers`, plus the sensor bias b the model expects), the
   innovation ν_k = y_k − ŷ_k, z_k,i = ν_k,i / √S_ii and νᵀ S⁻¹ ν;
3. **test** (k ≥ ``alarm_from``): per channel in ``use``, Page's CUSUM on the normalised
   innovation squared, g ← min(max(0, g + z² − c), ceiling), and its level: ERROR when
   g ≥ ``error``, WARN when g ≥ ``warn``, kept until g is back at 0;
4. **correct**: x̂_{k|k} = x̂_{k|k−1} + L ν_k with the steady-state Kalman gain L.

State arrays as in the kernel: ``w`` ω_i, ``phi`` φ_i, ``v`` ẏ_i, ``phid`` φ̇_i (N+1 each,
node 0 clamped), ``hub`` = [θ, θ̇]; the gain's rows follow the state vector
(ω_1..N, φ_1..N, ẏ_1..N, φ̇_1..N[, θ, θ̇]) of :mod:`timo_sim_node.core.shadow`.
``dist``: (L, 3) disturbance (d1, d2, d3) at every plant step from t_{k_start−1} on when the
first row predicts (``predict_first``), else from t_{k_start} on; ``steps`` per row.
"""
from __future__ import annotations

import numpy as np
from numba import njit

from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import measure_into


@njit(cache=True)
def predict_into(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped,
                 dt, steps, first_order, previous, current, dist, first, forcing,
                 acc):  # pragma: no cover - compiled
    """Integrate one control period of ``steps`` plant steps with each input i going from
    ``previous`` (a_{k−1}) to ``current`` (a_k) where ``first_order[i]`` (first-order hold)
    or held at ``previous``; ``dist[first:first + steps + 1]`` are the disturbance samples
    (d1, d2, d3)."""
    for j in range(steps + 1):
        frac = j / steps
        keep = 1.0 - frac
        u = previous[0] * keep + current[0] * frac if first_order[0] else previous[0]
        g1 = previous[1] * keep + current[1] * frac if first_order[1] else previous[1]
        g2 = previous[2] * keep + current[2] * frac if first_order[2] else previous[2]
        forcing[j, 0] = dist[first + j, 0] + u
        forcing[j, 1] = dist[first + j, 1] + g2
        forcing[j, 2] = dist[first + j, 2] + g1
    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped, dt,
            np.zeros(3), forcing, acc)


@njit(cache=True)
def shadow_rows(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped,
                dt, steps, gain, bias, inv_std, s_inv, use, offset, warn, error, ceiling,
                first_order, measurement, inputs, dist, k_start, k_end, predict_first,
                alarm_from, g, level, predicted, residual, normalised, nis, cusum,
                levels):  # pragma: no cover - compiled
    """Rows ``k_start`` to ``k_end - 1`` (module docstring); the state, ``g`` (10,) and
    ``level`` (10,) int64 are advanced in place, the outputs written at each row k:
    ``predicted``, ``residual``, ``normalised``, ``cusum`` (R, 10), ``nis`` (R,), ``levels``
    (R, 10) int64."""
    n = w.shape[0] - 1
    size = gain.shape[0]
    channels = gain.shape[1]
    acc = np.zeros((2, n + 1))
    forcing = np.zeros((steps + 1, 3))
    y_hat = np.zeros(channels)
    nu = np.zeros(channels)
    base = k_start - 1 if predict_first else k_start        # the row dist[0] starts at
    for k in range(k_start, k_end):
        if k > k_start or predict_first:
            first = (k - 1 - base) * steps
            predict_into(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                         clamped, dt, steps, first_order, inputs[k - 1], inputs[k], dist,
                         first, forcing, acc)
        measure_into(w, phi, v, phid, hub, z, dz, y_hat)
        for i in range(channels):
            y_hat[i] = y_hat[i] + bias[i]
            nu[i] = measurement[k, i] - y_hat[i]
            predicted[k, i] = y_hat[i]
            residual[k, i] = nu[i]
            normalised[k, i] = nu[i] * inv_std[i]
        total = 0.0
        for i in range(channels):
            row = 0.0
            for j in range(channels):
                row += s_inv[i, j] * nu[j]
            total += nu[i] * row
        nis[k] = total
        if k >= alarm_from:
            for i in range(channels):
                if not use[i]:
                    continue
                zi = normalised[k, i]
                gi = g[i] + zi * zi - offset
                if gi < 0.0:
                    gi = 0.0
                elif gi > ceiling:
                    gi = ceiling
                g[i] = gi
                if gi >= error:
                    level[i] = 2
                elif gi >= warn:
                    if level[i] < 1:
                        level[i] = 1
                elif gi == 0.0:
                    level[i] = 0
        for i in range(channels):
            cusum[k, i] = g[i]
            levels[k, i] = level[i]
        # x̂ += L ν over the state vector (ω_1..N, φ_1..N, ẏ_1..N, φ̇_1..N[, θ, θ̇])
        for r in range(size):
            delta = 0.0
            for j in range(channels):
                delta += gain[r, j] * nu[j]
            block = r // n
            i = r - block * n + 1
            if block == 0:
                w[i] += delta
            elif block == 1:
                phi[i] += delta
            elif block == 2:
                v[i] += delta
            elif block == 3:
                phid[i] += delta
            else:
                hub[r - 4 * n] += delta
    return k_end
