"""Plant core: the paper's Timoshenko manipulator (eqs. 2-7) by finite differences.

No ROS import anywhere in this package.  Parameters in :mod:`.parameters`, grid and linear
operators in :mod:`.discretisation`, time stepping in :mod:`.kernel` (numba) and
:mod:`.reference` (numpy), disturbances (eqs. 61-62) in :mod:`.disturbances`, and the state
object that ties them together in :mod:`.plant`.
"""
from timo_sim_node.core.discretisation import (
                                               LinearModel,
                                               linear_model,
                                               natural_frequencies,
                                               stable_time_step,
)
from timo_sim_node.core.disturbances import paper_disturbance, zero_disturbance
from timo_sim_node.core.parameters import PlantParameters
from timo_sim_node.core.plant import (
                                               EnergyParts,
                                               InitialState,
                                               Plant,
                                               paper_initial_state,
                                               rest_state,
)

__all__ = [
    'EnergyParts', 'InitialState', 'LinearModel', 'Plant', 'PlantParameters',
    'linear_model', 'natural_frequencies', 'paper_disturbance', 'paper_initial_state',
    'rest_state', 'stable_time_step', 'zero_disturbance',
]
