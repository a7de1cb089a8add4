"""Registration of ``timo/FlexibleArm-v0`` with Gymnasium.

Gymnasium calls :func:`register_envs` through the ``gymnasium.envs`` entry point that
``setup.py`` declares, when the package is installed; without the install call it yourself.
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
