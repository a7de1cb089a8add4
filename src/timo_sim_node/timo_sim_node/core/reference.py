"""Plain numpy reference of the scheme in :mod:`timo_sim_node.core.kernel`.

Same equations, same order of the kick-drift-kick sub-steps, written with whole-array
operations so that it reads like the discretisation's docstring.  Kept for the tests (the
compiled kernel must agree with it to 1e-12) and as a readable specification; it is about two
orders of magnitude slower.
"""
from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def accelerations(w: NDArray[np.float64], phi: NDArray[np.float64], dz: float, bending: float,
                  shear: float, inv_m: NDArray[np.float64], inv_j: NDArray[np.float64],
                  inv_hub: float, clamped: bool, tip_force: float, tip_torque: float,
                  hub_torque: float) -> tuple[NDArray[np.float64], NDArray[np.float64], float]:
    """ÿ_i, φ̈_i (arrays of length N+1, entry 0 unused = 0) and θ̈ from eqs. (2), (3), (5)-(7).

    :param tip_force: u + d1, N.  :param tip_torque: γ2 + d2, N m.
    :param hub_torque: γ1 + d3, N m.
    """
    gamma = np.diff(w) / dz - 0.5 * (phi[:-1] + phi[1:])   # shear strain at mid-points
    kappa = np.diff(phi) / dz                               # curvature at mid-points
    force = np.zeros_like(w)
    moment = np.zeros_like(w)
    force[1:-1] = shear * np.diff(gamma)
    moment[1:-1] = bending * np.diff(kappa) + 0.5 * shear * dz * (gamma[:-1] + gamma[1:])
    force[-1] = tip_force - shear * gamma[-1]
    moment[-1] = tip_torque - bending * kappa[-1] + 0.5 * shear * dz * gamma[-1]
    hub_acc = 0.0 if clamped else (shear * dz * np.sum(gamma) + hub_torque) * inv_hub
    return force * inv_m * (np.arange(w.size) > 0), moment * inv_j * (np.arange(w.size) > 0), \
        hub_acc


def advance(w: NDArray[np.float64], phi: NDArray[np.float64], v: NDArray[np.float64],
            phid: NDArray[np.float64], hub: NDArray[np.float64], z: NDArray[np.float64],
            inv_m: NDArray[np.float64], inv_j: NDArray[np.float64], inv_hub: float,
            dz: float, bending: float, shear: float, clamped: bool, dt: float,
            command: NDArray[np.float64], dist: NDArray[np.float64],
            acc: NDArray[np.float64] | None = None) -> None:
    """Same contract as :func:`timo_sim_node.core.kernel.advance` (``acc`` is ignored)."""
    u, g1, g2 = command
    th, thd = hub
    args = (dz, bending, shear, inv_m, inv_j, inv_hub, clamped)
    ay, aphi, ath = accelerations(w, phi, *args, u + dist[0, 0], g2 + dist[0, 1],
                                  g1 + dist[0, 2])
    for k in range(dist.shape[0] - 1):
        thd += 0.5 * dt * ath
        v += 0.5 * dt * ay
        phid += 0.5 * dt * aphi
        th += dt * thd
        w[1:] += dt * (v[1:] - z[1:] * thd)
        phi[1:] += dt * phid[1:]
        ay, aphi, ath = accelerations(w, phi, *args, u + dist[k + 1, 0], g2 + dist[k + 1, 1],
                                      g1 + dist[k + 1, 2])
        thd += 0.5 * dt * ath
        v += 0.5 * dt * ay
        phid += 0.5 * dt * aphi
    hub[0], hub[1] = th, thd
