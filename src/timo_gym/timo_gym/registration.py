"""Registration of ``timo/FlexibleArm-v0`` with Gymnasium.

Importing ``timo_gym`` calls :func:`register_envs`; ``gymnasium.make('timo_gym:timo/
FlexibleArm-v0')`` (and ``make_vec``) imports it by the prefix.  Gymnasium 1.x has no
``gymnasium.envs`` entry-point group any more (0.x loaded it at import): a declared entry point
would be read by nobody.
No ``max_episode_steps``: the env truncates at its scenario's duration itself (a TimeLimit
would have to know the duration of a scenario given to ``make``).
"""
from __future__ import annotations

import gymnasium

ENV_ID = 'timo/FlexibleArm-v0'


def register_envs() -> None:
    """Register :data:`ENV_ID` (the env and its native vector env); safe to call twice."""
    if ENV_ID in gymnasium.registry:
        return
    gymnasium.register(ENV_ID, entry_point='timo_gym.env:FlexibleArmEnv',
                       vector_entry_point='timo_gym.vector:FlexibleArmVectorEnv',
                       disable_env_checker=False)
