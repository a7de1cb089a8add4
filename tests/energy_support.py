"""The power balance of SPEC.md step by step: what the boundary inputs and the disturbances do
on the plant over one step (shared by the plant-core and the realism energy tests)."""
from __future__ import annotations

import numpy as np

from timo_sim_node.core import Plant


def tip_displacement(plant: Plant) -> float:
    """y(l) = ω(l) + l θ (the grid's last node: z[-1] = l)."""
    return float(plant.w[-1] + plant.z[-1] * plant.hub[0])


def advance_with_work(plant: Plant, command: np.ndarray) -> float:
    """Advance ``plant`` one step under ``command`` = (u, γ1, γ2) and return the work of the
    inputs and the disturbances over it: (u + d1) Δy(l) + (γ2 + d2) Δφ(l) + (γ1 + d3) Δθ, each
    force at the mean of its values at the step's two ends (the trapezoidal rule)."""
    d_start = plant.last_disturbance.copy()
    before = (tip_displacement(plant), float(plant.phi[-1]), float(plant.hub[0]))
    plant.advance(1, command)
    d_mean = 0.5 * (d_start + plant.last_disturbance)
    after = (tip_displacement(plant), float(plant.phi[-1]), float(plant.hub[0]))
    return ((command[0] + d_mean[0]) * (after[0] - before[0])
            + (command[2] + d_mean[1]) * (after[1] - before[1])
            + (command[1] + d_mean[2]) * (after[2] - before[2]))
