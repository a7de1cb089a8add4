"""The native vector env: ``gymnasium.make_vec('timo/FlexibleArm-v0', num_envs=N, ...)``.

``num_envs`` plants of one scenario, advanced together: one step is one compiled call
(:func:`advance_batch`, numba, ``nogil``) that integrates every plant over its control period
with its command held and writes its boundary measurement, plus one numpy call that samples
every env's disturbance at its step times.  Each env is exactly the single env
(:class:`timo_gym.env.FlexibleArmEnv`) with the same arguments: the same kernel, the same
disturbance samples, the same bits (``tests/test_gym.py`` compares N single envs with the
vector env).

Seeds and episodes (as ``SyncVectorEnv``): ``reset(seed=s)`` seeds env i with s + i (or a list
of seeds, one an env); each env draws its randomised parameters per episode from its own
stream.  Autoreset mode ``NEXT_STEP`` (``metadata['autoreset_mode']``): the step after an env's
episode ended resets that env (its action is ignored) and returns its first observation with
reward 0, ``terminated`` and ``truncated`` False.  ``info`` holds ``'period'`` (N,) and, where
an episode ended, ``'reason'`` (N,) strings.

The actuator model (saturation, lag) runs in the compiled call (the batch loop's port of
``realism.Actuators``); the sensor model per env in Python after it (each env's own
``Sensor``, seeded from its stream as the single env's: ~5 µs an env and step).  Not (yet) in
the vector env: events (they change an env's plant between periods) and ``history`` > 1; a
scenario with them is refused when the env is made.  A custom reward is
called once per env and step from Python; the default reward is one numpy expression.
"""
from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from numba import njit
from numpy.typing import NDArray

from timo_gym.env import REWARD_SCALES, REWARD_WEIGHTS, ActionError, FlexibleArmEnv, default_reward
from timo_msgs_py import layout
from timo_sim_node.core.disturbances import NAMED_DISTURBANCES
from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import measure_into
from timo_sim_node.core.realism_compiled import actuate_into


@njit(cache=True, nogil=True)
def advance_batch(active, w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                  clamped, dt, command, dist, acc, y, actuator_on, limits, factors, lagged,
                  any_lag, actuator_state, saturated, forcing, applied
                  ):  # pragma: no cover - compiled
    """For every env i with ``active[i]``: the plant kernel over one period with
    ``command[i]`` held and disturbances ``dist[i]`` ((steps + 1, 3), :func:`kernel.advance`),
    through the actuators when ``actuator_on`` (``realism_compiled.actuate_into``, the batch
    loop's port of ``realism.Actuators``: ``actuator_state[i]`` its lag state,
    ``saturated[i]`` its counts, ``applied[i]`` the input at the period's start), then its
    measurement into ``y[i]`` (:func:`observers.measure_into`).  Arrays (N, ...), rows as in
    :class:`timo_sim_node.core.Plant`."""
    steps = dist.shape[1] - 1
    zero = np.zeros(3)
    for i in range(w.shape[0]):
        if not active[i]:
            continue
        if not actuator_on:
            advance(w[i], phi[i], v[i], phid[i], hub[i], z[i], inv_m[i], inv_j[i], inv_hub[i],
                    dz[i], bending[i], shear[i], clamped[i], dt[i], command[i], dist[i],
                    acc[i])
        elif actuate_into(command[i], limits, factors, lagged, any_lag, actuator_state[i],
                          saturated[i], steps, dist[i], forcing[i], applied[i]):
            advance(w[i], phi[i], v[i], phid[i], hub[i], z[i], inv_m[i], inv_j[i], inv_hub[i],
                    dz[i], bending[i], shear[i], clamped[i], dt[i], zero, forcing[i], acc[i])
        else:
            advance(w[i], phi[i], v[i], phid[i], hub[i], z[i], inv_m[i], inv_j[i], inv_hub[i],
                    dz[i], bending[i], shear[i], clamped[i], dt[i], applied[i], dist[i],
                    acc[i])
        measure_into(w[i], phi[i], v[i], phid[i], hub[i], z[i], dz[i], y[i])


class FlexibleArmVectorEnv(VectorEnv):
    """``num_envs`` flexible arms in one compiled call a step (module docstring); the other
    arguments are :class:`timo_gym.env.FlexibleArmEnv`'s."""

    metadata = {'render_modes': [], 'autoreset_mode': AutoresetMode.NEXT_STEP}

    def __init__(self, num_envs: int = 1, **kwargs: Any) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f'num_envs = {num_envs!r} is out of range: must be an integer >= 1')
        if kwargs.get('history', 1) != 1:
            raise ValueError('history > 1 is not supported by the vector env (yet): wrap it')
        kwargs.pop('render_mode', None)
        self.num_envs = num_envs
        self.envs = [FlexibleArmEnv(**kwargs) for _ in range(num_envs)]
        first = self.envs[0]
        realism = first.base.realism
        if realism.events:
            raise ValueError('the vector env does not run the realism events yet: use the '
                             'single env')
        model = realism.actuator
        lagged = np.array([tau > 0.0 for tau in model.time_constants])
        self._actuators = (model.enabled, np.array(model.limits, dtype=np.float64),
                           np.array(model.lag_factors(first.base.plant.time_step)), lagged,
                           bool(lagged.any()))
        self._sensing = realism.sensor.enabled
        if any(name == 'time_step' for _, name, _ in first.draws):
            raise ValueError('randomise: timo_plant.time_step cannot vary across the vector '
                             "env's plants (the steps per period must be the same)")
        self.single_observation_space = first.observation_space
        self.single_action_space = first.action_space
        self.observation_space = batch_space(self.single_observation_space, num_envs)
        self.action_space = batch_space(self.single_action_space, num_envs)
        self.bounds = first.bounds
        self.hub_target = first.hub_target
        self.extras = first.extras
        self._custom_reward = first.reward_function is not default_reward
        nodes = first.base.plant.segments + 1
        self._steps = first.base.steps_per_period
        n = num_envs
        self._w, self._phi, self._v, self._phid, self._z, self._inv_m, self._inv_j = (
            np.zeros((n, nodes)) for _ in range(7))
        self._hub = np.zeros((n, 2))
        self._inv_hub, self._dz, self._bending, self._shear, self._dt = (
            np.zeros(n) for _ in range(5))
        self._clamped = np.zeros(n, dtype=np.bool_)
        self._acc = np.zeros((n, 2, nodes))
        self._y = np.zeros((n, layout.MEASUREMENT_SIZE))
        self._seen = self._y if not self._sensing else np.zeros((n, layout.MEASUREMENT_SIZE))
        self._step_index = np.zeros(n, dtype=np.int64)
        self._period = np.zeros(n, dtype=np.int64)
        self._periods = np.zeros(n, dtype=np.int64)
        self._scale = np.ones(n)
        self._zero = np.zeros(n, dtype=np.bool_)
        self._last_action = np.zeros((n, 3))
        self._offsets = np.arange(self._steps + 1)
        self._actuator_state = np.zeros((n, 3))
        self._saturated = np.zeros((n, 4), dtype=np.int64)
        self._forcing = np.zeros((n, self._steps + 1, 3))
        self._applied = np.zeros((n, 3))
        self._autoreset = np.zeros(n, dtype=np.bool_)
        self._started = False

    def _load(self, i: int) -> None:
        """Env i's freshly reset plant into row i of the batch."""
        env = self.envs[i]
        plant = env._plant
        p = plant.params
        for batch, row in ((self._w, plant.w), (self._phi, plant.phi), (self._v, plant.v),
                           (self._phid, plant.phid), (self._hub, plant.hub),
                           (self._z, plant.z), (self._inv_m, plant._inv_m),
                           (self._inv_j, plant._inv_j)):
            batch[i] = row
        self._inv_hub[i] = plant._inv_hub
        self._dz[i] = plant._dz
        self._bending[i] = p.bending_stiffness
        self._shear[i] = p.shear_stiffness
        self._clamped[i] = p.hub_clamped
        self._dt[i] = p.time_step
        self._y[i] = env._true
        if self._sensing:
            self._seen[i] = env._seen
        self._step_index[i] = 0
        self._period[i] = 0
        self._periods[i] = env.scenario.periods
        name, scale = env.scenario.disturbance, env.scenario.disturbance_scale
        if name not in ('paper', 'zero'):
            raise ValueError(f'disturbance = {name!r}: the vector env samples paper or zero')
        self._zero[i] = name == 'zero'
        self._scale[i] = scale
        self._last_action[i] = 0.0
        self._actuator_state[i] = 0.0
        self._saturated[i] = 0

    def _observations(self) -> NDArray[np.float64]:
        seen = self._seen
        parts = [seen]
        if 'hub_error' in self.extras:
            parts.append(seen[:, layout.HUB_ANGLE:layout.HUB_ANGLE + 1] - self.hub_target)
        if 'last_action' in self.extras:
            parts.append(self._last_action)
        return np.concatenate(parts, axis=1) if len(parts) > 1 else seen.copy()

    def reset(self, *, seed: int | Sequence[int | None] | None = None,
              options: dict[str, Any] | None = None
              ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        if seed is None or isinstance(seed, (int, np.integer)):
            seeds = [None if seed is None else int(seed) + i for i in range(self.num_envs)]
        else:
            seeds = list(seed)
            if len(seeds) != self.num_envs:
                raise ValueError(f'seed: {len(seeds)} seeds for {self.num_envs} envs')
        for i, env_seed in enumerate(seeds):
            self.envs[i].reset(seed=env_seed, options=options)
            self._load(i)
        self._autoreset[:] = False
        self._started = True
        return self._observations(), {'period': self._period.copy()}

    def step(self, actions: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_],
                        NDArray[np.bool_], dict[str, Any]]:
        a = np.asarray(actions, dtype=np.float64)
        if a.shape != (self.num_envs, 3):
            raise ActionError(f'actions shape {a.shape} is wrong: must be ({self.num_envs}, 3) '
                              '(u, γ1, γ2 in [-1, 1] per env); the env is unchanged')
        if not np.isfinite(a).all():
            bad = np.flatnonzero(~np.isfinite(a).all(axis=1)).tolist()
            raise ActionError(f'actions of envs {bad} are not finite: must be numbers in '
                              '[-1, 1]; the env is unchanged')
        if not self._started:
            raise RuntimeError('step() before reset()')
        a = np.clip(a, -1.0, 1.0)
        active = ~self._autoreset
        command = a * self.bounds
        # the times Plant.advance samples: (step_index + 0..steps) Δt
        times = (self._step_index[:, None] + self._offsets) * self._dt[:, None]
        dist = NAMED_DISTURBANCES['paper'](times.ravel()).reshape(self.num_envs, -1, 3)
        scaled = active & (self._scale != 1.0)
        if scaled.any():
            dist[scaled] = self._scale[scaled, None, None] * dist[scaled]
        if self._zero.any():
            dist[self._zero] = 0.0
        advance_batch(active, self._w, self._phi, self._v, self._phid, self._hub, self._z,
                      self._inv_m, self._inv_j, self._inv_hub, self._dz, self._bending,
                      self._shear, self._clamped, self._dt, command, dist, self._acc, self._y,
                      *self._actuators, self._actuator_state, self._saturated, self._forcing,
                      self._applied)
        self._step_index[active] += self._steps
        self._period[active] += 1
        self._last_action[active] = a[active]
        y = self._y
        if self._sensing:
            for i in np.flatnonzero(active):
                self._seen[i] = self.envs[i]._sensor.measure(y[i].tolist())
        bound = self.envs[0].divergence_bound
        envelope = self.envs[0].envelope
        lengths = np.array([env.scenario.plant.length for env in self.envs]) \
            if self.envs[0].draws else self.envs[0].base.plant.length
        diverged = ~(np.abs(y) <= bound).all(axis=1)
        left = (np.abs(y[:, layout.HUB_ANGLE] - self.hub_target) > envelope['hub_error']) | (
            np.abs(y[:, layout.TIP_DEFLECTION]) > envelope['tip_deflection'] * lengths)
        terminated = active & (diverged | left)
        truncated = active & ~terminated & (self._period >= self._periods)
        reward = self._rewards(self._seen, a)
        reward[diverged] = -bound
        reasons = None
        if terminated.any():
            reasons = np.array([''] * self.num_envs, dtype=object)
            for i in np.flatnonzero(terminated):
                reasons[i] = ('diverged' if diverged[i] else 'left the envelope')
        for i in np.flatnonzero(self._autoreset):
            self.envs[i].reset(seed=None)
            self._load(i)
        reward[self._autoreset] = 0.0
        self._autoreset = terminated | truncated
        info: dict[str, Any] = {'period': self._period.copy()}
        if reasons is not None:
            info['reason'] = reasons
        return self._observations(), reward, terminated, truncated, info

    def _rewards(self, y: NDArray[np.float64], a: NDArray[np.float64]) -> NDArray[np.float64]:
        if self._custom_reward:
            return np.array([self.envs[0].reward_function(y[i], a[i], self.hub_target)
                             for i in range(self.num_envs)], dtype=np.float64)
        tip = y[:, layout.TIP_DEFLECTION] / REWARD_SCALES['tip']
        hub = (y[:, layout.HUB_ANGLE] - self.hub_target) / REWARD_SCALES['hub']
        effort = (a[:, 0] * a[:, 0] + a[:, 1] * a[:, 1] + a[:, 2] * a[:, 2]) / 3.0
        return -(REWARD_WEIGHTS['tip'] * tip * tip + REWARD_WEIGHTS['hub'] * hub * hub
                 + REWARD_WEIGHTS['effort'] * effort)

    def close_extras(self, **kwargs: Any) -> None:
        for env in self.envs:
            env.close()

