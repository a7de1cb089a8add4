"""Finite-difference discretisation of eqs. (2)-(7) on a staggered grid.

Grid.  Nodes z_i = i dz, i = 0..N, dz = l/N, carry the deflection ω_i, the rotation φ_i and the
absolute transverse velocity v_i = ẏ_i = ω̇_i + z_i θ̇; the clamp (4) fixes ω_0 = φ_0 = 0.
Segment mid-points z_{s+1/2} carry the strains

    shear    γ_s = (ω_{s+1} − ω_s)/dz − (φ_s + φ_{s+1})/2      (φ averaged: no shear locking)
    bending  κ_s = (φ_{s+1} − φ_s)/dz

and the discrete potential energy U = ½ Σ_s dz (EI κ_s² + K γ_s²).  Masses are lumped on the
nodes: m_i = ρ dz, J_i = Iρ dz inside, m_N = ρ dz/2 + M and J_N = Iρ dz/2 + J at the tip, where
the payload's boundary equations (5) and (6) become the last node's equations of motion.

Equations of motion.  With y_i = ω_i + z_i θ, U depends on (y, θ, φ) only through ω = y − zθ,
and the semi-discrete system is Hamiltonian with a diagonal mass matrix:

    m_i ÿ_i   = F_i = K (γ_i − γ_{i−1})        (2), tip: −K γ_{N−1} + u + d1          (5)
    J_i φ̈_i   = G_i = EI (κ_i − κ_{i−1}) + K dz (γ_{i−1} + γ_i)/2                     (3)
                 tip: −EI κ_{N−1} + K dz γ_{N−1}/2 + γ2 + d2                           (6)
    Ih θ̈      = K dz Σ_s γ_s + γ1 + d3 = K (ω_N − trapezoid ∫φ dz) + γ1 + d3          (7)

so the hub equation is the exact discrete counterpart of (7) (u does not appear in it) and
dE/dt = ẏ_N (u + d1) + φ̇_N (γ2 + d2) + θ̇ (γ1 + d3) holds exactly for the semi-discrete
energy E = ½ Σ m_i v_i² + ½ Σ J_i φ̇_i² + ½ Ih θ̇² + U.  Truncation error is O(dz²)
everywhere, the tip included (the half-cell mass ρ dz/2 is the ghost-node closure of (5), (6)).

This module holds the grid, the linear operators (stiffness, lumped masses, the linear model
used for eigen-analysis and the closed-loop check) and the leapfrog stability bound.  The time
stepping itself is in :mod:`timo_sim_node.core.kernel` (numba) and
:mod:`timo_sim_node.core.reference` (numpy).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout

#: Above this many unknowns the stability bound uses Gershgorin's (safe, slightly smaller)
#: estimate of ω_max instead of a dense eigen-solve.
_DENSE_EIGEN_LIMIT = 801


class PlantLike(Protocol):
    mass_per_length: float
    tip_mass: float
    length: float
    bending_stiffness: float
    rotary_inertia: float
    tip_inertia: float
    hub_inertia: float
    shear_stiffness: float
    segments: int
    time_step: float
    hub_clamped: bool


def nodes(p: PlantLike) -> NDArray[np.float64]:
    """Node positions z_i = i l / N, i = 0..N, m."""
    return np.linspace(0.0, p.length, p.segments + 1)


def lumped_masses(p: PlantLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Lumped translational masses m_i (kg) and rotary inertias J_i (kg m²) of nodes 0..N.

    Node 0 is clamped; its entries are the half cells and are never used to divide.
    """
    n, dz = p.segments, p.length / p.segments
    m = np.full(n + 1, p.mass_per_length * dz)
    j = np.full(n + 1, p.rotary_inertia * dz)
    m[0] *= 0.5
    j[0] *= 0.5
    m[n] = 0.5 * p.mass_per_length * dz + p.tip_mass
    j[n] = 0.5 * p.rotary_inertia * dz + p.tip_inertia
    return m, j


def _strain_operators(p: PlantLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Matrices Γ, Κ (N × n) with γ = Γ x, κ = Κ x for x = (y_1..N, φ_1..N[, θ]).

    In the coordinates y = ω + zθ the shear strain is γ_s = (y_{s+1} − y_s)/dz − θ − φ̄_s.
    """
    n, dz = p.segments, p.length / p.segments
    size = 2 * n + (0 if p.hub_clamped else 1)
    gamma = np.zeros((n, size))
    kappa = np.zeros((n, size))
    for s in range(n):
        # node s+1 is unknown column s; node s is column s-1 (node 0 is clamped)
        gamma[s, s] += 1.0 / dz
        gamma[s, n + s] -= 0.5
        kappa[s, n + s] += 1.0 / dz
        if s > 0:
            gamma[s, s - 1] -= 1.0 / dz
            gamma[s, n + s - 1] -= 0.5
            kappa[s, n + s - 1] -= 1.0 / dz
        if not p.hub_clamped:
            gamma[s, 2 * n] -= 1.0
    return gamma, kappa


def stiffness_and_mass(p: PlantLike) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Symmetric stiffness S (Hessian of U) and diagonal mass in x = (y_1..N, φ_1..N[, θ]).

    :return: ``(S, d)`` with U = ½ xᵀ S x and kinetic energy ½ Σ d_k ẋ_k².
    """
    dz = p.length / p.segments
    gamma, kappa = _strain_operators(p)
    s = dz * (p.shear_stiffness * gamma.T @ gamma + p.bending_stiffness * kappa.T @ kappa)
    m, j = lumped_masses(p)
    d = np.concatenate([m[1:], j[1:]] + ([] if p.hub_clamped else [[p.hub_inertia]]))
    return s, d


def natural_frequencies(p: PlantLike) -> NDArray[np.float64]:
    """Angular natural frequencies (rad/s, ascending) of the semi-discrete system.

    Eigenvalues of D^{-1/2} S D^{-1/2}; with a free hub the first one is the rigid rotation (0).
    """
    s, d = stiffness_and_mass(p)
    scale = 1.0 / np.sqrt(d)
    lam = np.linalg.eigvalsh(scale[:, None] * s * scale[None, :])
    return np.sqrt(np.clip(lam, 0.0, None))


def _sparse_stiffness(p: PlantLike):
    """S of :func:`stiffness_and_mass` as a scipy.sparse matrix, in O(N) time and memory."""
    from scipy import sparse

    n, dz = p.segments, p.length / p.segments
    size = 2 * n + (0 if p.hub_clamped else 1)
    s = np.arange(n)
    rows = [s, s, s[1:], s[1:]]
    g_cols = [s, n + s, s[1:] - 1, n + s[1:] - 1]
    g_vals = [np.full(n, 1.0 / dz), np.full(n, -0.5), np.full(n - 1, -1.0 / dz),
              np.full(n - 1, -0.5)]
    if not p.hub_clamped:
        rows.append(s)
        g_cols.append(np.full(n, 2 * n))
        g_vals.append(np.full(n, -1.0))
    gamma = sparse.csr_matrix((np.concatenate(g_vals), (np.concatenate(rows),
                                                         np.concatenate(g_cols))), (n, size))
    k_vals = np.concatenate([np.full(n, 1.0 / dz), np.full(n - 1, -1.0 / dz)])
    k_rows = np.concatenate([s, s[1:]])
    k_cols = np.concatenate([n + s, n + s[1:] - 1])
    kappa = sparse.csr_matrix((k_vals, (k_rows, k_cols)), (n, size))
    return dz * (p.shear_stiffness * (gamma.T @ gamma)
                 + p.bending_stiffness * (kappa.T @ kappa))


def max_frequency(p: PlantLike) -> float:
    """ω_max of the semi-discrete system, rad/s: exact (dense eigenvalues) on small grids, else
    Gershgorin's upper bound on D^{-1/2} S D^{-1/2} from a sparse S, so that checking a large
    grid costs O(N) (a dense S of N = 100000 would need 320 GB)."""
    size = 2 * p.segments + (0 if p.hub_clamped else 1)
    if size <= _DENSE_EIGEN_LIMIT:
        return float(natural_frequencies(p)[-1])
    m, j = lumped_masses(p)
    d = np.concatenate([m[1:], j[1:]] + ([] if p.hub_clamped else [[p.hub_inertia]]))
    scale = 1.0 / np.sqrt(d)
    a = abs(_sparse_stiffness(p)).multiply(scale[:, None]).multiply(scale[None, :])
    return float(np.sqrt(np.max(np.asarray(a.sum(axis=1)).ravel())))


def stable_time_step(p: PlantLike) -> float:
    """Leapfrog (velocity Verlet) stability bound Δt < 2/ω_max, s."""
    return 2.0 / max_frequency(p)


@dataclass(frozen=True)
class LinearModel:
    """The semi-discrete plant as ẋ = A x + B c + E d, measurement m = C x.

    State x = (q, q̇) with q = (ω_1..ω_N, φ_1..φ_N[, θ]) — θ is absent for a clamped hub.
    Commands c in ``layout.COMMAND_FIELDS`` order (u, γ1, γ2), disturbances d in
    ``layout.DISTURBANCE_FIELDS`` order (d1, d2, d3), measurement in
    ``layout.MEASUREMENT_FIELDS`` order.  θ enters the dynamics only through θ̇ (rotating the
    whole link rigidly costs no energy), so a shift of θ by θd leaves A unchanged.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    E: NDArray[np.float64]
    C: NDArray[np.float64]
    labels: tuple[str, ...]


#: The largest grid the dense linear model (and the closed-loop eigenvalues on it) is built
#: for: A is (4N+2)², 0.5 GB and about a minute of eigenvalues at N = 1000, O(N²) memory and
#: O(N³) time beyond.  The plant itself runs to ``MAX_SEGMENTS`` of the node.
MAX_LINEAR_MODEL_SEGMENTS = 1000


def linear_model(p: PlantLike) -> LinearModel:
    """Build :class:`LinearModel` from the stiffness and masses above (dense).

    :raises ValueError: naming ``segments`` beyond :data:`MAX_LINEAR_MODEL_SEGMENTS`.
    """
    n = p.segments
    if n > MAX_LINEAR_MODEL_SEGMENTS:
        raise ValueError(f'segments = {n} is out of range for the linearised model: must be 2 '
                         f'to {MAX_LINEAR_MODEL_SEGMENTS} (dense matrices of size 4N+2, '
                         'O(N²) memory and O(N³) eigenvalues; the stability conditions do not '
                         'depend on the grid)')
    dz = p.length / p.segments
    s, d = stiffness_and_mass(p)
    size = s.shape[0]
    z = nodes(p)[1:]
    # q -> x_y: y = ω + zθ
    t = np.eye(size)
    if not p.hub_clamped:
        t[:n, 2 * n] = z
    t_inv = np.linalg.inv(t)
    stiff_q = t_inv @ (s / d[:, None]) @ t
    force_y = np.zeros((size, 3))
    force_y[n - 1, 0] = 1.0            # u + d1 on y_N
    force_y[2 * n - 1, 2] = 1.0        # γ2 + d2 on φ_N
    if not p.hub_clamped:
        force_y[2 * n, 1] = 1.0        # γ1 + d3 on θ
    input_q = t_inv @ (force_y / d[:, None])
    a = np.zeros((2 * size, 2 * size))
    a[:size, size:] = np.eye(size)
    a[size:, :size] = -stiff_q
    b = np.zeros((2 * size, 3))
    b[size:] = input_q
    e = np.zeros((2 * size, 3))
    # disturbance columns (d1, d2, d3) act like (u, γ2, γ1)
    e[size:, 0], e[size:, 1], e[size:, 2] = input_q[:, 0], input_q[:, 2], input_q[:, 1]

    c = np.zeros((layout.MEASUREMENT_SIZE, 2 * size))
    w_n, w_n1, w_n2 = n - 1, n - 2, n - 3   # columns of ω_N, ω_{N-1}, ω_{N-2} (-1: clamped)
    f_n, f_n1, f_n2 = 2 * n - 1, 2 * n - 2, 2 * n - 3

    def slope(row: int, cols: tuple[int, int, int], offset: int, base: int) -> None:
        # one-sided second-order stencil (3 f_N − 4 f_{N−1} + f_{N−2}) / (2 dz)
        for col, weight in zip(cols, (3.0, -4.0, 1.0), strict=True):
            if col >= base:
                c[row, offset + col] += weight / (2.0 * dz)

    if not p.hub_clamped:
        c[layout.HUB_ANGLE, 2 * n] = 1.0
        c[layout.HUB_ANGLE_RATE, size + 2 * n] = 1.0
    c[layout.TIP_DEFLECTION, w_n] = 1.0
    c[layout.TIP_DEFLECTION_RATE, size + w_n] = 1.0
    slope(layout.TIP_SLOPE, (w_n, w_n1, w_n2), 0, 0)
    slope(layout.TIP_SLOPE_RATE, (w_n, w_n1, w_n2), size, 0)
    c[layout.TIP_ROTATION, f_n] = 1.0
    c[layout.TIP_ROTATION_RATE, size + f_n] = 1.0
    slope(layout.TIP_ROTATION_SLOPE, (f_n, f_n1, f_n2), 0, n)
    slope(layout.TIP_ROTATION_SLOPE_RATE, (f_n, f_n1, f_n2), size, n)
    labels = tuple(f'w{i}' for i in range(1, n + 1)) + tuple(
        f'phi{i}' for i in range(1, n + 1)) + (() if p.hub_clamped else ('theta',))
    labels = labels + tuple(name + '_rate' for name in labels)
    return LinearModel(A=a, B=b, E=e, C=c, labels=labels)
