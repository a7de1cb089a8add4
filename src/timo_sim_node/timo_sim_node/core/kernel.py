"""Compiled time stepping of the semi-discrete plant (numba, cached on disk).

Scheme: velocity Verlet (kick-drift-kick leapfrog) in the coordinates (y, φ, θ) of
:mod:`timo_sim_node.core.discretisation`, where the mass matrix is diagonal and the scheme is
explicit, symplectic and second order in time.  Positions are stored as the elastic deflection
ω = y − zθ, so the drift reads ω_i += Δt (v_i − z_i θ̇).  Per step t_k → t_{k+1}:

    kick   v += Δt/2 a(x_k, c, d(t_k))           (a: accelerations of eqs. 2-7, hub included)
    drift  x += Δt ẋ
    kick   v += Δt/2 a(x_{k+1}, c, d(t_{k+1}))

The command c = (u, γ1, γ2) is held over the whole call (zero-order hold), the disturbance is
sampled at the step ends.  Without input the scheme conserves the modified energy
Ẽ = E − Δt²/8 Σ f_k²/m_k exactly (up to round-off) and E itself to O((ω_max Δt)²); it is stable
for Δt < 2/ω_max.

Array names inside the kernel: ``w`` ω_i, ``phi`` φ_i, ``v`` ẏ_i = ω̇_i + z_i θ̇, ``phid`` φ̇_i
(all of length N+1, node 0 clamped and never written), ``hub`` = [θ, θ̇], ``z`` node positions,
``inv_m``/``inv_j`` inverse lumped masses/inertias, ``acc`` scratch of shape (2, N+1).
"""
from __future__ import annotations

import numpy as np
from numba import njit
from numpy.typing import NDArray


@njit(cache=True, inline='always')
def _accelerations(w, phi, dz, bending, shear, inv_m, inv_j, inv_hub, clamped,
                   tip_force, tip_torque, hub_torque, acc):  # pragma: no cover - compiled
    """Fill acc[0] = ÿ_i, acc[1] = φ̈_i for i = 1..N; return θ̈ (eqs. 2, 3, 5-7)."""
    n = w.shape[0] - 1
    half_shear_dz = 0.5 * shear * dz
    gamma_prev = 0.0
    kappa_prev = 0.0
    gamma_sum = 0.0
    for s in range(n):
        gamma = (w[s + 1] - w[s]) / dz - 0.5 * (phi[s] + phi[s + 1])
        kappa = (phi[s + 1] - phi[s]) / dz
        gamma_sum += gamma
        if s > 0:
            acc[0, s] = shear * (gamma - gamma_prev) * inv_m[s]
            acc[1, s] = (bending * (kappa - kappa_prev)
                         + half_shear_dz * (gamma_prev + gamma)) * inv_j[s]
        gamma_prev = gamma
        kappa_prev = kappa
    acc[0, n] = (tip_force - shear * gamma_prev) * inv_m[n]
    acc[1, n] = (tip_torque - bending * kappa_prev + half_shear_dz * gamma_prev) * inv_j[n]
    if clamped:
        return 0.0
    return (shear * dz * gamma_sum + hub_torque) * inv_hub


@njit(cache=True)
def advance(w: NDArray[np.float64], phi: NDArray[np.float64], v: NDArray[np.float64],
            phid: NDArray[np.float64], hub: NDArray[np.float64], z: NDArray[np.float64],
            inv_m: NDArray[np.float64], inv_j: NDArray[np.float64], inv_hub: float,
            dz: float, bending: float, shear: float, clamped: bool, dt: float,
            command: NDArray[np.float64], dist: NDArray[np.float64],
            acc: NDArray[np.float64]) -> None:  # pragma: no cover - compiled
    """Advance the state in place by ``dist.shape[0] - 1`` steps of ``dt``.

    :param command: (u, γ1, γ2), held over all steps.
    :param dist: (n_steps + 1, 3) disturbances (d1, d2, d3) at t_k, k = 0..n_steps.
    """
    n = w.shape[0] - 1
    half = 0.5 * dt
    u, g1, g2 = command[0], command[1], command[2]
    th = hub[0]
    thd = hub[1]
    ath = _accelerations(w, phi, dz, bending, shear, inv_m, inv_j, inv_hub, clamped,
                         u + dist[0, 0], g2 + dist[0, 1], g1 + dist[0, 2], acc)
    for k in range(dist.shape[0] - 1):
        thd += half * ath
        for i in range(1, n + 1):
            v[i] += half * acc[0, i]
            phid[i] += half * acc[1, i]
        th += dt * thd
        for i in range(1, n + 1):
            w[i] += dt * (v[i] - z[i] * thd)
            phi[i] += dt * phid[i]
        ath = _accelerations(w, phi, dz, bending, shear, inv_m, inv_j, inv_hub, clamped,
                             u + dist[k + 1, 0], g2 + dist[k + 1, 1], g1 + dist[k + 1, 2], acc)
        thd += half * ath
        for i in range(1, n + 1):
            v[i] += half * acc[0, i]
            phid[i] += half * acc[1, i]
    hub[0] = th
    hub[1] = thd
