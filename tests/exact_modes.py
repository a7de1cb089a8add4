"""Exact natural frequencies of the Timoshenko manipulator, eqs. (2)-(7), from the mode-shape ODE.

Test-support module, independent of the project's code (it shares no line with
``timo_sim_node``): it takes plain floats and uses numpy/scipy only.

Harmonic motion ω = W(z) e^{iΩt}, φ = Φ(z) e^{iΩt}, θ = Θ e^{iΩt} turns eqs. (2)-(7) (no input,
no disturbance, no damping) into a linear constant-coefficient ODE in z.  The state is

    X = [W, Φ, Q, B, P, s, Θ],   Q = K(W' − Φ) (shear force),  B = EI Φ' (bending moment),
                                 P = ∫₀ᶻ Q dz = K(W − ∫₀ᶻ Φ dz),  s = zΘ,

equivalent to [W, W', Φ, Φ', ∫Φ, s, Θ] by a constant change of variables but well conditioned
as K → ∞ (W' − Φ → 0 while Q stays finite; with W' and Φ as separate states the shear force is a
difference of nearly equal numbers and the Euler-Bernoulli limit loses ~8 digits):

    W' = Φ + Q/K,   Φ' = B/EI,
    Q' = −ρΩ² (W + s)                           (2)
    B' = −Q − IρΩ² Φ                            (3)
    P' = Q,   s' = Θ,   Θ' = 0,

so X(l) = expm(A(Ω) l) X(0).  The clamp (4) leaves X(0) = Q(0) e₃ + B(0) e₄ + Θ e₇ (Θ = 0 for
a clamped hub; P(0) = s(0) = 0), and the remaining conditions are linear in these unknowns:

    M Ω² (W(l) + s(l)) − Q(l) = 0               (5)
    J Ω² Φ(l) − B(l) = 0                        (6)
    Ih Ω² Θ + P(l) = 0                          (7)   (free hub only; P(l) = K(W(l) − ∫₀ˡΦ))

Ω is a natural frequency iff the 3 × 3 (2 × 2 for a clamped hub) matrix of these conditions is
singular.  The propagation is split into n steps of h = l/n with e^{|Re μ| h} ≲ e⁵ (μ the
eigenvalues of A) and the propagated basis is re-orthonormalised after every step (Y ← Q with
Y = QR, diag R > 0; "continuous orthonormalisation"), so nothing overflows and the basis keeps
its digits however fast the solutions grow.  Since Y_final = Q R_n ⋯ R_1 with det R_k > 0, the
characteristic function

    f(Ω) = det(C Q),     C = the boundary rows (5)-(7), each scaled to unit norm,

has the sign and the zeros of the true determinant, is bounded by 1 in magnitude, and is
continuous in Ω (the positive-diagonal QR factor is unique).  Roots are found by a fine scan for
sign changes and refined by brentq.  Ω = 0 is always a root for a free hub (rigid rotation
y = zθ); f is even in Ω, so the scan starts just above 0 and never sees it.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import expm
from scipy.optimize import brentq

# state indices
_W, _PHI, _Q, _B, _P, _S, _THETA = range(7)


@dataclass(frozen=True)
class Beam:
    """Plain physical parameters (SI) of eqs. (2)-(7); ``hub_clamped`` drops eq. (7), θ ≡ 0."""

    rho: float          # ρ, mass per length
    tip_mass: float     # M
    length: float       # l
    ei: float           # EI
    i_rho: float        # Iρ
    tip_inertia: float  # J
    hub_inertia: float  # Ih
    k: float            # K = kGA
    hub_clamped: bool


def system_matrix(beam: Beam, omega: np.ndarray) -> np.ndarray:
    """A(Ω), shape (len(Ω), 7, 7), with X' = A X."""
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    w2 = omega ** 2
    a = np.zeros((omega.size, 7, 7))
    a[:, _W, _PHI] = 1.0
    a[:, _W, _Q] = 1.0 / beam.k
    a[:, _PHI, _B] = 1.0 / beam.ei
    a[:, _Q, _W] = -beam.rho * w2
    a[:, _Q, _S] = -beam.rho * w2
    a[:, _B, _Q] = -1.0
    a[:, _B, _PHI] = -beam.i_rho * w2
    a[:, _P, _Q] = 1.0
    a[:, _S, _THETA] = 1.0
    return a


def _boundary(beam: Beam, omega: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Initial basis (7 × k) and unit-norm boundary rows C (len(Ω) × k × 7)."""
    w2 = omega ** 2
    cols = [_Q, _B] if beam.hub_clamped else [_Q, _B, _THETA]
    basis = np.zeros((7, len(cols)))
    for j, c in enumerate(cols):
        basis[c, j] = 1.0
    rows = np.zeros((omega.size, len(cols), 7))
    rows[:, 0, _W] = beam.tip_mass * w2            # (5)
    rows[:, 0, _S] = beam.tip_mass * w2
    rows[:, 0, _Q] = -1.0
    rows[:, 1, _PHI] = beam.tip_inertia * w2       # (6)
    rows[:, 1, _B] = -1.0
    if not beam.hub_clamped:
        rows[:, 2, _THETA] = beam.hub_inertia * w2  # (7)
        rows[:, 2, _P] = 1.0
    rows /= np.linalg.norm(rows, axis=2, keepdims=True)
    return basis, rows


def characteristic(beam: Beam, omega: np.ndarray | float) -> np.ndarray:
    """f(Ω) = det(C Q) (see the module docstring), vectorised over Ω; zero at the frequencies."""
    omega = np.atleast_1d(np.asarray(omega, dtype=float))
    a = system_matrix(beam, omega)
    growth = np.max(np.abs(np.linalg.eigvals(a).real)) * beam.length
    steps = max(4, int(np.ceil(growth / 5.0)))
    step = expm(a * (beam.length / steps))
    basis, rows = _boundary(beam, omega)
    y = np.broadcast_to(basis, (omega.size,) + basis.shape)
    for _ in range(steps):
        q, r = np.linalg.qr(step @ y)
        y = q * np.sign(np.diagonal(r, axis1=1, axis2=2))[:, None, :]
    return np.linalg.det(rows @ y)


def frequencies(beam: Beam, omega_max: float, d_omega: float,
                omega_min: float | None = None) -> np.ndarray:
    """All natural frequencies in (0, omega_max], rad/s, ascending (the rigid mode 0 excluded).

    The scan step ``d_omega`` must be well below the smallest gap between frequencies; roots are
    the sign changes of :func:`characteristic` on the grid, refined by brentq to ~1e-14 relative.
    """
    lo = d_omega * 1e-3 if omega_min is None else omega_min
    grid = np.arange(lo, omega_max + d_omega, d_omega)
    values = np.concatenate([characteristic(beam, chunk)
                             for chunk in np.array_split(grid, max(1, grid.size // 2000))])
    if np.any(values == 0.0):
        raise ArithmeticError('characteristic function exactly 0 on the scan grid; shift it')
    idx = np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0]

    def f(w: float) -> float:
        return float(characteristic(beam, w)[0])

    roots = [brentq(f, grid[i], grid[i + 1], xtol=1e-14, rtol=1e-15) for i in idx]
    return np.array(roots)


def euler_bernoulli_cantilever(beam: Beam, count: int) -> np.ndarray:
    """Euler-Bernoulli clamped-free frequencies (β_n l)² √(EI/(ρ l⁴)) (tabulated β_n l)."""
    beta_l = np.array([1.8751040687, 4.6940911330, 7.8547574382, 10.9955407349])[:count]
    return beta_l ** 2 * np.sqrt(beam.ei / (beam.rho * beam.length ** 4))
