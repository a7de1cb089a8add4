"""A trained MLP policy as a controller plug-in (:mod:`timo_controller_node.plugins`).

The policy is a ``.npz`` of plain numpy arrays (:func:`save_policy` writes one,
:func:`export_sb3` makes one from a Stable-Baselines3 PPO or SAC model file):

``w0, b0, w1, b1, ...``
    the layers: h_{j+1} = act(w_j h_j + b_j), the last one without ``act``; w_j (out, in).
``activation``
    ``'tanh'`` or ``'relu'`` (the hidden layers').
``squash``
    ``'clip'`` (PPO: the mean action clipped to [-1, 1]) or ``'tanh'`` (SAC).
``obs_mean``, ``obs_std``
    optional: the observation normalised as (o − mean) / std first (VecNormalize's).
``bounds``
    (3,) the env's action scale (u N, γ1 N m, γ2 N m): command = action ⊙ bounds.
``extras``, ``hub_target``
    the observation the policy was trained on (:class:`timo_gym.env.FlexibleArmEnv`: the 10
    measurements, then ``'hub_error'`` θ − θd, ``'last_action'``); history 1.

The forward pass is numpy (no deep-learning framework at run time): the same numbers as the
env gives the policy when trained, so the policy sees on the twin what it saw in training.

Naming the policy's file.  A plug-in's parameters are floats (ROS double parameters), so a
file cannot be one: either set ``TIMO_POLICY_FILE=path/to/policy.npz`` and use the short
name ``policy`` (``timo sim --controller policy``), or write a two-line plug-in file::

    from timo_gym.policy import policy_class
    Policy = policy_class('path/to/policy.npz')

and use ``--controller my_policy.py:Policy`` (a file of its own for each policy).
"""
from __future__ import annotations

import math
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from timo_msgs_py import layout

#: The environment variable the short name ``policy`` reads its file from.
POLICY_FILE_VARIABLE = 'TIMO_POLICY_FILE'
ACTIVATIONS = ('tanh', 'relu')
SQUASHES = ('clip', 'tanh')


class PolicyError(ValueError):
    """A policy file that does not load or does not fit the env's observation."""


def save_policy(path: str | Path, weights: Sequence[NDArray], biases: Sequence[NDArray],
                bounds: Sequence[float], activation: str = 'tanh', squash: str = 'clip',
                extras: Sequence[str] = (), hub_target: float = math.pi / 3,
                obs_mean: NDArray | None = None, obs_std: NDArray | None = None) -> Path:
    """Write a policy ``.npz`` (module docstring); it is loaded back and checked first."""
    arrays: dict[str, Any] = {'activation': np.array(activation), 'squash': np.array(squash),
                              'bounds': np.asarray(bounds, dtype=np.float64),
                              'extras': np.array(list(extras), dtype=str),
                              'hub_target': np.array(float(hub_target))}
    for j, (w, b) in enumerate(zip(weights, biases, strict=True)):
        arrays[f'w{j}'] = np.asarray(w, dtype=np.float64)
        arrays[f'b{j}'] = np.asarray(b, dtype=np.float64)
    if obs_mean is not None:
        arrays['obs_mean'] = np.asarray(obs_mean, dtype=np.float64)
        arrays['obs_std'] = np.asarray(obs_std, dtype=np.float64)
    MLPPolicy(arrays, 'policy')
    path = Path(path)
    with open(path, 'wb') as handle:
        np.savez(handle, **arrays)
    return path


class MLPPolicy:
    """The forward pass of a policy file's arrays (checked on load)."""

    def __init__(self, arrays: Any, source: str) -> None:
        def get(name: str) -> NDArray:
            if name not in arrays:
                raise PolicyError(f'{source}: no array {name!r} (see timo_gym.policy)')
            return np.asarray(arrays[name])

        self.activation = str(get('activation'))
        self.squash = str(get('squash'))
        if self.activation not in ACTIVATIONS:
            raise PolicyError(f'{source}: activation = {self.activation!r} must be one of '
                              f'{ACTIVATIONS}')
        if self.squash not in SQUASHES:
            raise PolicyError(f'{source}: squash = {self.squash!r} must be one of {SQUASHES}')
        self.bounds = get('bounds').astype(np.float64)
        self.extras = tuple(str(e) for e in get('extras'))
        self.hub_target = float(get('hub_target'))
        unknown = [e for e in self.extras if e not in ('hub_error', 'last_action')]
        if unknown:
            raise PolicyError(f'{source}: extras {unknown} not known')
        self.weights, self.biases = [], []
        while f'w{len(self.weights)}' in arrays:
            j = len(self.weights)
            self.weights.append(get(f'w{j}').astype(np.float64))
            self.biases.append(get(f'b{j}').astype(np.float64))
        if not self.weights:
            raise PolicyError(f'{source}: no layers (w0, b0, ...)')
        self.obs_size = layout.MEASUREMENT_SIZE + ('hub_error' in self.extras) \
            + 3 * ('last_action' in self.extras)
        size = self.obs_size
        for j, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            if w.ndim != 2 or w.shape[1] != size or b.shape != (w.shape[0],):
                raise PolicyError(f'{source}: layer {j} is w {w.shape}, b {b.shape}: it must '
                                  f'take {size} inputs, b one value per output')
            if not (np.isfinite(w).all() and np.isfinite(b).all()):
                raise PolicyError(f'{source}: layer {j} has weights that are not finite')
            size = w.shape[0]
        if size != 3 or self.bounds.shape != (3,) or not (self.bounds > 0).all():
            raise PolicyError(f'{source}: the last layer must give 3 actions and bounds be 3 '
                              f'numbers > 0 (got {size}, {self.bounds.tolist()})')
        self.mean = np.asarray(arrays['obs_mean'], dtype=np.float64) \
            if 'obs_mean' in arrays else None
        self.std = np.asarray(arrays['obs_std'], dtype=np.float64) \
            if 'obs_std' in arrays else None

    def action(self, observation: NDArray[np.float64]) -> NDArray[np.float64]:
        """The action in [-1, 1]³ for one observation."""
        h = observation
        if self.mean is not None:
            h = (h - self.mean) / self.std
        last = len(self.weights) - 1
        for j, (w, b) in enumerate(zip(self.weights, self.biases, strict=True)):
            h = w @ h + b
            if j < last:
                h = np.tanh(h) if self.activation == 'tanh' else np.maximum(h, 0.0)
        return np.tanh(h) if self.squash == 'tanh' else np.clip(h, -1.0, 1.0)


def load_policy(path: str | Path) -> MLPPolicy:
    """The policy of a ``.npz`` file; :class:`PolicyError` naming the file otherwise."""
    try:
        with np.load(path, allow_pickle=False) as data:
            arrays = {name: data[name] for name in data.files}
    except (OSError, ValueError) as error:
        raise PolicyError(f'policy file {str(path)!r} does not load: {error}') from None
    return MLPPolicy(arrays, f'policy file {str(path)!r}')


class PolicyController:
    """The controller plug-in of a policy file (short name ``policy``: the file named by
    ``TIMO_POLICY_FILE``; :func:`policy_class` binds another).  ``step`` builds the env's
    observation from the measurement (and its own last action) and answers
    action ⊙ bounds."""

    policy_file: str | None = None

    def __init__(self, params: dict[str, float], period: float) -> None:
        path = self.policy_file or os.environ.get(POLICY_FILE_VARIABLE)
        if not path:
            raise PolicyError(f'no policy file: set {POLICY_FILE_VARIABLE}=path/to/policy.npz '
                              'or bind one with timo_gym.policy.policy_class(path)')
        self.policy = load_policy(path)
        self.period = period
        self.reset()

    def reset(self) -> None:
        self.last_action = np.zeros(3)

    def step(self, t: float, measurement: NDArray[np.float64]) -> tuple[float, float, float]:
        policy = self.policy
        parts = [np.asarray(measurement, dtype=np.float64)]
        if 'hub_error' in policy.extras:
            parts.append(np.array([parts[0][layout.HUB_ANGLE] - policy.hub_target]))
        if 'last_action' in policy.extras:
            parts.append(self.last_action)
        observation = np.concatenate(parts) if len(parts) > 1 else parts[0]
        action = policy.action(observation)
        self.last_action = action
        command = action * policy.bounds
        return float(command[0]), float(command[1]), float(command[2])


def policy_class(path: str | Path) -> type:
    """A :class:`PolicyController` bound to the policy file ``path`` (checked now)."""
    load_policy(path)
    return type('Policy', (PolicyController,), {'policy_file': str(path)})


def export_sb3(model_file: str | Path, out: str | Path, bounds: Sequence[float],
               extras: Sequence[str] = (), hub_target: float = math.pi / 3) -> Path:
    """Write the policy ``.npz`` of a Stable-Baselines3 PPO or SAC model file (needs SB3 and
    torch, which the twin does not install: ``pip install stable-baselines3``).  PPO:
    ``mlp_extractor.policy_net`` then ``action_net``, the mean action clipped; SAC:
    ``actor.latent_pi`` then ``actor.mu``, squashed by tanh."""
    try:
        import stable_baselines3 as sb3
        import torch
    except ImportError as error:
        raise PolicyError(f'exporting an SB3 model needs stable-baselines3 and torch '
                          f'(not installed with the twin: pip install stable-baselines3): '
                          f'{error}') from None
    model_file = str(model_file)
    try:
        model = sb3.PPO.load(model_file, device='cpu')
        layers = [*model.policy.mlp_extractor.policy_net, model.policy.action_net]
        squash = 'clip'
    except Exception:  # noqa: BLE001 - not a PPO file: try SAC
        model = sb3.SAC.load(model_file, device='cpu')
        layers = [*model.policy.actor.latent_pi, model.policy.actor.mu]
        squash = 'tanh'
    weights, biases, activation = [], [], 'tanh'
    for layer in layers:
        if isinstance(layer, torch.nn.Linear):
            weights.append(layer.weight.detach().double().numpy())
            biases.append(layer.bias.detach().double().numpy())
        elif isinstance(layer, torch.nn.ReLU):
            activation = 'relu'
        elif not isinstance(layer, torch.nn.Tanh):
            raise PolicyError(f'{model_file}: layer {layer!r} is not Linear, Tanh or ReLU')
    return save_policy(out, weights, biases, bounds, activation, squash, extras, hub_target)
