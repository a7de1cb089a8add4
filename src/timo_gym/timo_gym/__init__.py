"""The twin as a Gymnasium environment (:mod:`timo_gym.env`, :mod:`timo_gym.vector`) and a
trained policy as a controller plug-in (:mod:`timo_gym.policy`).

Importing the package registers ``timo/FlexibleArm-v0`` (:mod:`timo_gym.registration`), so
``gymnasium.make('timo_gym:timo/FlexibleArm-v0')`` works without an import of ours (Gymnasium
1.x imports the module named before the colon; it has no plug-in entry points any more).
"""
from timo_gym.registration import ENV_ID, register_envs

register_envs()

__all__ = ['ENV_ID', 'register_envs']
