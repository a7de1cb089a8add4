"""Natural frequencies of the finite-difference plant against the exact Timoshenko mode-shape ODE.

The exact frequencies come from :mod:`exact_modes` (tests/exact_modes.py), which solves the
harmonic-motion ODE of eqs. (2)-(7) by matrix exponentials and shares no code with the plant.
The model's frequencies are :func:`timo_sim_node.core.natural_frequencies` (eigenvalues of the
mass-normalised stiffness of the semi-discrete staggered-grid system).

Cases, both without damping, input or disturbance:
  (a) clamped-free beam: hub clamped (θ ≡ 0, no eq. 7), M = J = 0, the paper's ρ, l, EI, Iρ, K;
  (c) the paper's free-hub manipulator, ρ = 0.1, M = 2, l = 1, EI = 10, Iρ = 1, J = 0.1, Ih = 1,
      K = 2 (a very thick beam: √(Iρ/ρ) = 3.2 l); it has a rigid-body mode at 0, which is
      skipped — the first four NON-ZERO modes are compared, matched by sorted order.
"""
from __future__ import annotations

import functools
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import brentq

sys.path.insert(0, str(Path(__file__).parent))
import exact_modes  # noqa: E402

from timo_sim_node.core import PlantParameters, natural_frequencies  # noqa: E402

MODES = 4
GRIDS = (20, 40, 80, 160)
#: Scan step of the exact solver, rad/s: far below the smallest gap between the modes compared
#: (≈ 0.94 rad/s between 13.41 and 14.35 in case (c)); checked in the tests.
SCAN_STEP = 0.01

_PAPER = dict(rho=0.1, length=1.0, ei=10.0, i_rho=1.0, hub_inertia=1.0, k=2.0)
CASES = {
    # (beam, upper end of the scan: between the 4th and 5th non-zero mode)
    'a_clamped_free': (exact_modes.Beam(tip_mass=0.0, tip_inertia=0.0, hub_clamped=True, **_PAPER),
                       23.0),
    'c_free_hub': (exact_modes.Beam(tip_mass=2.0, tip_inertia=0.1, hub_clamped=False, **_PAPER),
                   18.0),
}


def plant(beam: exact_modes.Beam, segments: int) -> PlantParameters:
    return PlantParameters(
        mass_per_length=beam.rho, tip_mass=beam.tip_mass, length=beam.length,
        bending_stiffness=beam.ei, rotary_inertia=beam.i_rho, tip_inertia=beam.tip_inertia,
        hub_inertia=beam.hub_inertia, shear_stiffness=beam.k, segments=segments,
        time_step=1e-5, hub_clamped=beam.hub_clamped)


@functools.cache
def exact(case: str) -> np.ndarray:
    beam, cut = CASES[case]
    return exact_modes.frequencies(beam, cut, SCAN_STEP)


@functools.cache
def model(case: str, segments: int) -> np.ndarray:
    """Non-zero model frequencies, ascending (the rigid mode of a free hub removed)."""
    beam, _ = CASES[case]
    freq = natural_frequencies(plant(beam, segments))
    if not beam.hub_clamped:
        # rigid rotation y = zθ: zero up to the round-off of the eigen-solve, √eps ω_max
        assert freq[0] < 1e-6 * freq[-1], (freq[:2], freq[-1])
        freq = freq[1:]
    return freq


def test_exact_solver_euler_bernoulli_limit() -> None:
    """Exact solver vs the Euler-Bernoulli cantilever ω_n = (β_n l)² √(EI/(ρ l⁴)).

    β_n l = 1.8751040687, 4.6940911330, 7.8547574382, 10.9955407349 (roots of
    1 + cosh βl cos βl = 0), with ρ = EI = l = 1 and K = 1e8, Iρ = 1e-8, where the Timoshenko
    corrections are ~1e-6; the first four frequencies must agree to 1e-4 relative.
    """
    beam = exact_modes.Beam(rho=1.0, tip_mass=0.0, length=1.0, ei=1.0, i_rho=1e-8,
                            tip_inertia=0.0, hub_inertia=1.0, k=1e8, hub_clamped=True)
    expected = exact_modes.euler_bernoulli_cantilever(beam, 4)
    found = exact_modes.frequencies(beam, 1.05 * expected[-1], 0.05)
    assert found.size == 4, found
    np.testing.assert_allclose(found, expected, rtol=1e-4)


def test_exact_solver_timoshenko_cantilever_equation() -> None:
    """Exact solver vs the closed-form Timoshenko clamped-free frequency equation.

    Han, Benaroya & Wei, J. Sound Vib. 225 (1999) 935, below the cut-off b r s < 1:
        2 + [b²(r² − s²)² + 2] cosh bα cos bβ − b(r² + s²)/√(1 − b² r² s²) sinh bα sin bβ = 0,
        α, β = {[∓(r² + s²) + √((r² − s²)² + 4/b²)] / 2}^½,
    with b² = ρΩ² l⁴/EI, r² = Iρ/(ρ l²), s² = EI/(K l²).  For r² = 0.0025, s² = 0.0064 (a
    moderately thick beam, ρ = EI = l = 1) the first four roots must agree to 1e-9 relative.
    """
    r2, s2 = 0.0025, 0.0064
    beam = exact_modes.Beam(rho=1.0, tip_mass=0.0, length=1.0, ei=1.0, i_rho=r2,
                            tip_inertia=0.0, hub_inertia=1.0, k=1.0 / s2, hub_clamped=True)

    def equation(b: float) -> float:
        root = np.sqrt((r2 - s2) ** 2 + 4.0 / b ** 2)
        alpha, beta = np.sqrt((root - (r2 + s2)) / 2.0), np.sqrt((root + (r2 + s2)) / 2.0)
        value = (2.0 + (b ** 2 * (r2 - s2) ** 2 + 2.0) * np.cosh(b * alpha) * np.cos(b * beta)
                 - b * (r2 + s2) / np.sqrt(1.0 - b ** 2 * r2 * s2)
                 * np.sinh(b * alpha) * np.sin(b * beta))
        return float(value / np.cosh(b * alpha))

    grid = np.linspace(0.5, 100.0, 5000)           # b = Ω here (ρ = EI = l = 1)
    values = np.array([equation(b) for b in grid])
    idx = np.nonzero(np.sign(values[:-1]) != np.sign(values[1:]))[0][:4]
    expected = np.array([brentq(equation, grid[i], grid[i + 1], xtol=1e-13) for i in idx])
    assert expected.size == 4 and expected[-1] < 1.0 / np.sqrt(r2 * s2)
    found = exact_modes.frequencies(beam, 1.02 * expected[-1], 0.02)
    assert found.size == 4, (found, expected)
    np.testing.assert_allclose(found, expected, rtol=1e-9)


@pytest.mark.parametrize('case', sorted(CASES))
def test_mode_count_matches(case: str) -> None:
    """The exact solver finds as many non-zero modes below the scan's end as the model has.

    Exact solution: the roots of the exact characteristic function (exact_modes.frequencies) in
    (0, cut]; guards against a near-coincident pair slipping between two scan points.
    """
    _, cut = CASES[case]
    freq = exact(case)
    assert freq.size == MODES, freq
    assert np.min(np.diff(np.concatenate([[0.0], freq]))) > 20 * SCAN_STEP
    for segments in (40, 80):
        assert np.count_nonzero(model(case, segments) <= cut) == MODES


@pytest.mark.parametrize('case', sorted(CASES))
def test_frequencies_within_one_percent_at_40_segments(case: str) -> None:
    """First four non-zero model frequencies at N = 40 agree with the exact ones within 1%.

    Exact solution: roots Ω of the harmonic-motion ODE of eqs. (2)-(7) with the clamp (4) and the
    tip/hub conditions (5)-(7) (exact_modes, transfer matrix expm(A(Ω) z)), matched in sorted
    order.
    """
    freq = exact(case)
    np.testing.assert_allclose(model(case, 40)[:MODES], freq, rtol=1e-2)


@pytest.mark.parametrize('case', sorted(CASES))
def test_frequency_error_is_second_order(case: str) -> None:
    """The relative frequency error of the first four non-zero modes falls as dz².

    Exact solution: as above (exact_modes roots of the mode-shape ODE).  For each mode the slope
    of log|error| against log dz over N = 20, 40, 80, 160 must be 2 ± 0.2; every error used is far
    above the round-off of the solvers (> 1e-9 relative).
    """
    freq = exact(case)
    dz = np.array([CASES[case][0].length / n for n in GRIDS])
    err = np.array([np.abs(model(case, n)[:MODES] - freq) / freq for n in GRIDS])
    assert np.all(err > 1e-9), err
    slopes = np.array([np.polyfit(np.log(dz), np.log(err[:, m]), 1)[0] for m in range(MODES)])
    assert np.all(np.abs(slopes - 2.0) < 0.2), (slopes, err)
