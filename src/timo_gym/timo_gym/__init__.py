"""The twin as a Gymnasium environment (:mod:`timo_gym.env`), registered as
``timo/FlexibleArm-v0`` (:mod:`timo_gym.registration`)."""
