"""Run settings of the plant: what a run does beyond the physics (no ROS import).

Shared by the plant node (which reads them as ROS parameters) and the one-process runner (which
reads them from the scenario YAML), so that both validate a run the same way.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

from timo_sim_node.core.disturbances import NAMED_DISTURBANCES, Disturbance, resolve, scaled
from timo_sim_node.core.parameters import PlantParameters
from timo_sim_node.core.plant import InitialState, paper_initial_state, rest_state

INITIAL_SHAPES = ('paper', 'rest')
#: Plant-node settings that do not change the numbers of a run (mode, pacing, time-outs).  The
#: scenario loader accepts them in the plant section and the one-process runner ignores them.
NODE_ONLY_KEYS = ('mode', 'real_time_factor', 'busy_wait', 'answer_grace', 'controller_timeout',
                  'resend_interval', 'give_up_timeout', 'frame_id', 'divergence_bound',
                  'start_subscribers', 'start_listeners', 'cpu_affinity', 'realtime_priority',
                  'realtime_cpu', 'lock_memory', 'freeze_gc')


@dataclass(frozen=True)
class RunSettings:
    """How a run goes, validated against the plant's time step.

    :param duration: simulated time, s; a whole number of control periods; 0: the run goes
        on until it is stopped (the nodes only: :attr:`periods` is then 0).
    :param control_period: Tc, s; an integer multiple (>= 1) of the plant step.
    :param initial_shape: ``'paper'`` (ω = φ = z/(2l)) or ``'rest'``.
    :param initial_hub_angle: θ(0), rad.
    :param disturbance: a name of :data:`~.disturbances.NAMED_DISTURBANCES`.
    :param profile_decimation: profiles and energy every this many control periods (>= 1).
    :param disturbance_scale: factor on d1, d2, d3 of the named disturbance (finite, >= 0;
        1.0: as named), e.g. for sweeps of the disturbance's size.
    """

    time_step: float = 0.5e-3
    duration: float = 19.0
    control_period: float = 0.5e-3
    initial_shape: str = 'paper'
    initial_hub_angle: float = math.pi / 3 + 0.1
    disturbance: str = 'paper'
    profile_decimation: int = 20
    disturbance_scale: float = 1.0

    def __post_init__(self) -> None:
        if self.initial_shape not in INITIAL_SHAPES:
            raise ValueError(f'initial_shape = {self.initial_shape!r} is not known: must be one '
                             f'of {list(INITIAL_SHAPES)}')
        if self.disturbance not in NAMED_DISTURBANCES:
            raise ValueError(f'disturbance = {self.disturbance!r} is not known: must be one of '
                             f'{sorted(NAMED_DISTURBANCES)}')
        if not isinstance(self.initial_hub_angle, float) or not math.isfinite(
                self.initial_hub_angle):
            raise ValueError(f'initial_hub_angle = {self.initial_hub_angle!r} is out of range: '
                             'must be a finite float')
        if isinstance(self.profile_decimation, bool) or not isinstance(
                self.profile_decimation, int) or self.profile_decimation < 1:
            raise ValueError(f'profile_decimation = {self.profile_decimation!r} is out of '
                             'range: must be an integer >= 1')
        if isinstance(self.disturbance_scale, bool) or not isinstance(
                self.disturbance_scale, float) or not (
                math.isfinite(self.disturbance_scale) and self.disturbance_scale >= 0.0):
            raise ValueError(f'disturbance_scale = {self.disturbance_scale!r} is out of range: '
                             'must be a finite float >= 0')
        dt = self.time_step
        if not (isinstance(self.control_period, float) and self.control_period > 0
                and math.isfinite(self.control_period)):
            raise ValueError(f'control_period = {self.control_period!r} s is out of range: '
                             'must be > 0')
        ratio = self.control_period / dt
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-9 * ratio:
            raise ValueError(f'control_period = {self.control_period!r} s is out of range: '
                             f'must be a whole multiple (>= 1) of time_step = {dt!r} s')
        periods = self.duration / self.control_period if isinstance(
            self.duration, float) else math.nan
        if not (self.duration >= 0 and math.isfinite(self.duration)) or abs(
                periods - round(periods)) > 1e-9 * max(periods, 1.0):
            raise ValueError(f'duration = {self.duration!r} s is out of range: must be >= 0 (0: '
                             'until stopped) and a whole number of control periods '
                             f'({self.control_period!r} s)')

    @property
    def steps_per_period(self) -> int:
        """Plant steps per control period."""
        return round(self.control_period / self.time_step)

    @property
    def periods(self) -> int:
        """Control periods in the run (0: until stopped)."""
        return round(self.duration / self.control_period)

    def disturbance_function(self) -> Disturbance:
        """The named disturbance times :attr:`disturbance_scale`, as a function of time."""
        return scaled(resolve(self.disturbance), self.disturbance_scale)

    def initial_state(self, params: PlantParameters) -> InitialState:
        if self.initial_shape == 'rest':
            return rest_state(params, self.initial_hub_angle)
        return paper_initial_state(params, self.initial_hub_angle)
