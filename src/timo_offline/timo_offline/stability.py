"""The stability verdict of a scenario: the paper's sufficient conditions (44)-(53) and the
linearised closed loop, as ``timo stability`` prints them and ``timo sweep`` tabulates them."""
from __future__ import annotations

from typing import Any


def stability_report(scenario: Any, estimates: tuple[float, ...] | None = None
                     ) -> dict[str, Any]:
    """Conditions, bounds and closed-loop spectrum of ``scenario`` as a JSON-ready dict.

    The linearised loop uses the scenario's grid; D̂ enters only through tanh(ζ)D̂ → D̂ ζ and
    is frozen at the scenario's initial D̂.
    """
    from timo_controller_node.core import initial_state
    from timo_controller_node.core.stability import check_conditions, closed_loop_eigenvalues
    from timo_sim_node.core import linear_model

    plant, gains = scenario.plant, scenario.gains
    report = check_conditions(plant, gains)
    frozen = initial_state(gains)
    if estimates is None:
        estimates = (plant.shear_stiffness, plant.tip_mass, plant.bending_stiffness,
                     plant.tip_inertia, plant.hub_inertia)
    frozen = frozen._replace(k_hat=estimates[0], m_hat=estimates[1], ei_hat=estimates[2],
                             j_hat=estimates[3], ih_hat=estimates[4])
    spectrum = closed_loop_eigenvalues(linear_model(plant), gains, frozen)
    out = report.to_dict()
    out['linearised_closed_loop'] = spectrum.to_dict()
    out['linearised_closed_loop']['frozen_estimates'] = dict(frozen._asdict())
    out['linearised_closed_loop']['segments'] = plant.segments
    return out
