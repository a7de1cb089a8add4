"""ROS-free core of the boundary robust adaptive controller (paper eqs. 8-60).

``gains``: the design parameters; ``laws``: the sampled control and adaptive laws;
``stability``: the paper's sufficient conditions (44)-(53) and a linearised closed-loop check.
"""
from .gains import PAPER_GAINS, ControllerGains
from .laws import (
    ControllerDiagnostics,
    ControllerState,
    feedback_matrix,
    initial_state,
    update,
    update_reference,
)
from .stability import (
    PAPER_DISTURBANCE_BOUNDS,
    PAPER_PLANT,
    ClosedLoopSpectrum,
    ConditionResult,
    PlantConstants,
    StabilityReport,
    check_conditions,
    closed_loop_eigenvalues,
    conforming_gains,
)

__all__ = [
    'PAPER_GAINS', 'ControllerDiagnostics', 'ControllerGains', 'ControllerState',
    'feedback_matrix', 'initial_state', 'update', 'update_reference',
    'PAPER_DISTURBANCE_BOUNDS', 'PAPER_PLANT', 'ClosedLoopSpectrum', 'ConditionResult',
    'PlantConstants', 'StabilityReport', 'check_conditions', 'closed_loop_eigenvalues',
    'conforming_gains',
]
