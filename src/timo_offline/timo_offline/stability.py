"""The stability verdict of a scenario: the paper's sufficient conditions (44)-(53) and the
linearised closed loop, as ``timo stability`` prints them and ``timo sweep`` tabulates them."""
from __future__ import annotations

import dataclasses
from typing import Any

#: The initial estimates the stability verdict does not read: the linearised loop freezes
#: K̂, M̂, EÎ, Ĵ, Îh at the plant's true values (only D̂ stays at the scenario's initial D̂).
UNREAD_ESTIMATES = ('k_hat0', 'm_hat0', 'ei_hat0', 'j_hat0', 'ih_hat0')


def stability_key(scenario: Any) -> tuple[Any, Any]:
    """What :func:`stability_report` depends on: the plant and the gains without the initial
    estimates it does not read (not the run length, the disturbance, the initial state or the
    realism options).  Two scenarios with equal keys have equal reports, so a sweep over the
    initial estimates or the disturbance computes one."""
    return scenario.plant, dataclasses.replace(
        scenario.gains, **{name: 0.0 for name in UNREAD_ESTIMATES})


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
