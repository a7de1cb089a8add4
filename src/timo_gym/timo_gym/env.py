"""The twin as a Gymnasium environment: ``gymnasium.make('timo/FlexibleArm-v0', ...)``.

One step is one control period Tc of the scenario, exactly as :func:`timo_offline.closed_loop.
run_scenario` runs it (SPEC.md, "Sampled control"):

* ``reset`` puts the plant in the scenario's initial state and returns y_0, the boundary
  measurement of row 0 (through the sensor model when the scenario has one);
* ``step(a_k)`` scales the action to the command c_k = a_k ⊙ :attr:`FlexibleArmEnv.bounds`,
  holds it over the period (through the actuator model when there is one: saturation, lag),
  applies the realism events of instant k + 1 and returns y_{k+1}.  Row K = duration/Tc ends
  the episode with ``truncated``.

Observation: the 10 boundary measurements (``timo_msgs_py.layout.MEASUREMENT_FIELDS``, SI),
then the optional ``extras``: ``'hub_error'`` θ − θd, ``'last_action'`` (3), and ``history``
k ≥ 1 frames of all that, newest first.  Action: Box [-1, 1]³ (u, γ1, γ2), float64; a value
outside is clipped, NaN or the wrong shape is refused (:class:`ActionError`, the env
unchanged).  The default bounds :data:`DEFAULT_BOUNDS` are powers of two (so the scaling is
exact in float64: a command c with |c| ≤ bound round-trips c / b * b bit for bit) above the
paper run's peaks (6.09 N, 28.0 N m, 1.64 N m); with actuator limits in the scenario they are
those limits.

Reward (:func:`default_reward`): −(w_tip (ω(l)/0.1 m)² + w_hub ((θ − θd)/0.1 rad)² +
w_effort |a|²/3) with :data:`REWARD_WEIGHTS` (1, 1, 0.01): every term 1 at a 10 cm tip
deflection, a 0.1 rad hub error and full effort.  ``reward=`` takes a callable or a
``'module:function'`` spec of the same signature ``(measurement, action, hub_target) ->
float``; it is called once at construction on y_0 as a conformance check, a non-finite or
non-real answer is a :class:`RewardError` naming it.

``terminated``: the run diverged (a measurement or command not finite or beyond
``divergence_bound``, the twin's :data:`~timo_offline.closed_loop.DIVERGENCE_BOUND`), or left
the envelope :data:`DEFAULT_ENVELOPE` (|θ − θd| ≤ π rad, |ω(l)| ≤ l; the paper's initial
shape has ω(l) = l/2).  ``info['reason']`` says which.

Seeding: ``reset(seed=s)`` reseeds ``np_random``; every random thing of the episode is drawn
from it: the randomised parameters, then the sensor's noise seed.  ``reset(options=...)``
pins ``'plant'`` ``{name: value}`` (plant parameters, over any draw), ``'hub_angle'`` θ(0),
``'initial_shape'`` ``'paper'``/``'rest'``, ``'disturbance'`` ``'paper'``/``'zero'``,
``'disturbance_scale'``, ``'noise_seed'``.  ``randomise={'timo_plant.tip_mass':
{'relative': 0.5}, ...}`` draws per episode from ranges written as a sweep's ``random:``
section, validated by the sweep's rules when the env is made (a bad range is refused before
anything runs).

``render_mode='rgb_array'``: the link drawn in the plane (θ rotating it), the hub low in the
middle, its deflection ω(z) times :data:`RENDER_MAGNIFICATION`: an (H, W, 3) uint8 image.
"""
from __future__ import annotations

import importlib
import math
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np
from numba import njit
from numpy.typing import NDArray

from timo_msgs_py import layout
from timo_offline import sweep
from timo_offline.closed_loop import DIVERGENCE_BOUND, first_out_of_bounds
from timo_offline.scenario import (
    PLANT_SECTION,
    Scenario,
    ScenarioError,
    load_scenario,
    with_values,
)
from timo_sim_node.core import Plant
from timo_sim_node.core.kernel import advance
from timo_sim_node.core.observers import measure_into
from timo_sim_node.core.realism import Actuators, Sensor, apply_event

#: Action bounds (u N, γ1 N m, γ2 N m) without actuator limits: powers of two (exact scaling).
DEFAULT_BOUNDS = (8.0, 32.0, 2.0)
#: Weights of the default reward's terms: tip deflection, hub error, effort.
REWARD_WEIGHTS = {'tip': 1.0, 'hub': 1.0, 'effort': 0.01}
#: The scales at which each reward term is 1 (m, rad).
REWARD_SCALES = {'tip': 0.1, 'hub': 0.1}
#: The envelope: |θ − θd| ≤ hub_error (rad), |ω(l)| ≤ tip_deflection × l.
DEFAULT_ENVELOPE = {'hub_error': math.pi, 'tip_deflection': 1.0}
#: Extras an observation may carry after the 10 measurements.
EXTRAS = ('hub_error', 'last_action')
#: Control periods of disturbance samples computed at once on the fast path (~100 kB).
DISTURBANCE_BLOCK = 4096
RENDER_SIZE = (240, 320)
RENDER_MAGNIFICATION = 1.0     # ω(l) reaches l/2 in the paper's run: true scale

Reward = Callable[[NDArray[np.float64], NDArray[np.float64], float], float]


@njit(cache=True, nogil=True)
def advance_and_measure(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear,
                        clamped, dt, command, dist, acc, y):  # pragma: no cover - compiled
    """``Plant.advance`` then ``Plant.measurement`` in one compiled call (the same kernel and
    the observers' port of the measurement: the same bits), y (10,) written in place."""
    advance(w, phi, v, phid, hub, z, inv_m, inv_j, inv_hub, dz, bending, shear, clamped, dt,
            command, dist, acc)
    measure_into(w, phi, v, phid, hub, z, dz, y)


class ActionError(ValueError):
    """An action that is not 3 finite numbers: the env is unchanged."""


class RewardError(ValueError):
    """A reward function that does not load or does not answer a finite float."""


def default_reward(measurement: NDArray[np.float64], action: NDArray[np.float64],
                   hub_target: float) -> float:
    """The default reward (module docstring): minus the weighted squares of the tip
    deflection, the hub error and the effort."""
    tip = measurement[layout.TIP_DEFLECTION] / REWARD_SCALES['tip']
    hub = (measurement[layout.HUB_ANGLE] - hub_target) / REWARD_SCALES['hub']
    effort = (action[0] * action[0] + action[1] * action[1] + action[2] * action[2]) / 3.0
    return -float(REWARD_WEIGHTS['tip'] * tip * tip + REWARD_WEIGHTS['hub'] * hub * hub
                  + REWARD_WEIGHTS['effort'] * effort)


def load_reward(spec: str | Reward | None) -> Reward:
    """A reward callable from a callable, a ``'module:function'`` spec or None (default)."""
    if spec is None:
        return default_reward
    if callable(spec):
        return spec
    if not isinstance(spec, str) or spec.count(':') != 1:
        raise RewardError(f"reward = {spec!r} must be a callable or 'module:function'")
    module_name, name = spec.split(':')
    try:
        function = getattr(importlib.import_module(module_name), name)
    except (ImportError, AttributeError) as error:
        raise RewardError(f'reward = {spec!r} does not load: {error}') from None
    if not callable(function):
        raise RewardError(f'reward = {spec!r} is not callable')
    return function


def make_scenario(scenario: Scenario | str | Path | None, overrides: Sequence[str] = ()
                  ) -> Scenario:
    """The env's scenario: a :class:`Scenario`, a scenario file, or None (the paper's)."""
    if isinstance(scenario, Scenario):
        if overrides:
            raise ValueError('overrides apply to a scenario file, not a Scenario object')
        return scenario
    return load_scenario(scenario, tuple(overrides))


def parse_randomise(base: Scenario, randomise: Mapping[str, Any] | None
                    ) -> tuple[tuple[str, str, sweep.Draw], ...]:
    """Validate ranges written as a sweep's ``random:`` section (the sweep's rules: the key,
    the draw, its support within the declared range and its ends making valid scenarios);
    :class:`timo_offline.sweep.SweepError` otherwise, before anything runs."""
    if randomise is None:
        return ()
    if not isinstance(randomise, Mapping):
        raise sweep.SweepError(f'randomise = {randomise!r} must be a mapping key -> draw')
    out = []
    for key, spec in randomise.items():
        section, name = sweep._key(key, 'randomise')
        draw = sweep._draw(key, spec, base)
        sweep._check_draw(base, key, draw)
        out.append((section, name, draw))
    return tuple(out)


class FlexibleArmEnv(gym.Env):
    """The flexible arm, one control period a step (module docstring).

    :param scenario: a :class:`~timo_offline.scenario.Scenario`, a scenario file or None
        (the paper's scenario).
    :param overrides: ``section.name=value`` overrides of the scenario file (as ``--set``).
    :param reward: None (:func:`default_reward`), a callable or ``'module:function'``.
    :param extras: names of :data:`EXTRAS` appended to the observation.
    :param history: frames in the observation (≥ 1), newest first.
    :param randomise: per-episode draws, ``{key: draw}`` as a sweep's ``random:`` section.
    :param bounds: the action's scale (u, γ1, γ2); default: actuator limits, else
        :data:`DEFAULT_BOUNDS`.
    :param envelope: ``{'hub_error': rad, 'tip_deflection': fraction of l}``.
    :param divergence_bound: see :data:`timo_offline.closed_loop.DIVERGENCE_BOUND`.
    :param render_mode: None or ``'rgb_array'``.
    """

    metadata = {'render_modes': ['rgb_array'], 'render_fps': 30}

    def __init__(self, scenario: Scenario | str | Path | None = None,
                 overrides: Sequence[str] = (), reward: str | Reward | None = None,
                 extras: Sequence[str] = (), history: int = 1,
                 randomise: Mapping[str, Any] | None = None,
                 bounds: Sequence[float] | None = None,
                 envelope: Mapping[str, float] | None = None,
                 divergence_bound: float = DIVERGENCE_BOUND,
                 render_mode: str | None = None) -> None:
        self.base = make_scenario(scenario, overrides)
        if render_mode not in (None, 'rgb_array'):
            raise ValueError(f"render_mode = {render_mode!r} must be None or 'rgb_array'")
        self.render_mode = render_mode
        unknown = [e for e in extras if e not in EXTRAS]
        if unknown:
            raise ValueError(f'extras = {list(extras)!r}: {unknown} not known; known: {EXTRAS}')
        self.extras = tuple(extras)
        if isinstance(history, bool) or not isinstance(history, int) or history < 1:
            raise ValueError(f'history = {history!r} is out of range: must be an integer >= 1')
        self.history = history
        self.draws = parse_randomise(self.base, randomise)
        limits = self.base.realism.actuator.limits
        if bounds is None:
            bounds = limits if all(x > 0 for x in limits) else DEFAULT_BOUNDS
        self.bounds = np.array(bounds, dtype=np.float64)
        if self.bounds.shape != (3,) or not np.all(np.isfinite(self.bounds)) \
                or not np.all(self.bounds > 0):
            raise ValueError(f'bounds = {bounds!r} must be 3 finite numbers > 0 (u, γ1, γ2)')
        self.envelope = dict(DEFAULT_ENVELOPE, **(envelope or {}))
        self.divergence_bound = float(divergence_bound)
        self.hub_target = float(self.base.gains.theta_desired)
        frame = layout.MEASUREMENT_SIZE + ('hub_error' in self.extras) \
            + 3 * ('last_action' in self.extras)
        self.frame_size = frame
        # finite bounds (check_env warns on infinite ones): a value beyond ends the episode
        bound = self.divergence_bound
        self.observation_space = gym.spaces.Box(-bound, bound, (frame * history,), np.float64)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (3,), np.float64)
        self.reward_function = load_reward(reward)
        self.scenario = self.base
        self._plant: Plant | None = None
        self._done = True
        self._build(self.base, noise_seed=self.base.realism.sensor.seed)
        self._check_reward()
        self._done = True          # reset() first

    # ------------------------------------------------------------------ episode
    def _build(self, scenario: Scenario, noise_seed: int) -> None:
        """A new episode of ``scenario``: plant, sensor, actuators, events; y_0 taken."""
        import dataclasses
        self.scenario = scenario
        realism = scenario.realism
        if self._plant is not None and self._plant.params == scenario.plant:
            self._plant.set_disturbance(scenario.run.disturbance_function())
            self._plant.reset(scenario.initial_state())
        else:
            self._plant = Plant(scenario.plant, initial=scenario.initial_state(),
                                disturbance=scenario.run.disturbance_function())
        sensor_model = dataclasses.replace(realism.sensor, seed=noise_seed)
        self._sensor = Sensor(sensor_model) if sensor_model.enabled else None
        self._actuators = (Actuators(realism.actuator, scenario.plant.time_step)
                           if realism.actuator.enabled else None)
        self._events: dict[int, list] = {}
        for scheduled in scenario.event_schedule():
            self._events.setdefault(scheduled.period, []).append(scheduled)
        self._steps = scenario.steps_per_period
        self._periods = scenario.periods
        self._k = 0
        # the fast path (no actuator model, no events): the disturbance sampled a block of
        # periods at a time at the times Plant.advance uses ((step_index + 0..n) Δt, the same
        # values whether sampled alone or in an array) and one compiled call a step
        self._fast = self._actuators is None and not self._events
        self._block_start = self._block_end = 0
        self._last_action = np.zeros(3)
        self._frames: list[NDArray] = []
        self._done = False
        self._measure()

    def _measure(self) -> None:
        """Row k: the events of instant k, then y_k (exact and seen)."""
        plant = self._plant
        for scheduled in self._events.pop(self._k, ()):
            apply_event(plant, scheduled, self.scenario.disturbance)
        try:
            y = plant.measurement()
        except FloatingPointError:
            y = np.full(layout.MEASUREMENT_SIZE, math.inf)
        self._true = y
        self._seen = y if self._sensor is None else np.array(self._sensor.measure(y.tolist()))

    def _observation(self) -> NDArray[np.float64]:
        parts = [self._seen]
        if 'hub_error' in self.extras:
            parts.append(np.array([self._seen[layout.HUB_ANGLE] - self.hub_target]))
        if 'last_action' in self.extras:
            parts.append(self._last_action)
        frame = np.concatenate(parts) if len(parts) > 1 else self._seen.copy()
        if self.history == 1:
            return frame
        if not self._frames:
            self._frames = [frame] * self.history
        else:
            self._frames = [frame, *self._frames[:-1]]
        return np.concatenate(self._frames)

    def _info(self, reason: str = '') -> dict[str, Any]:
        info = {'t': self._k * self.scenario.control_period, 'period': self._k,
                'measurement_true': self._true}
        if reason:
            info['reason'] = reason
        return info

    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None
              ) -> tuple[NDArray[np.float64], dict[str, Any]]:
        super().reset(seed=seed)
        options = dict(options or {})
        values: dict[tuple[str, str], Any] = {}
        for section, name, draw in self.draws:
            values[(section, name)] = float(draw.sample(self.np_random, 1)[0])
        noise_seed = int(self.np_random.integers(0, 2 ** 63 - 1))
        for name, value in dict(options.pop('plant', {}) or {}).items():
            values[(PLANT_SECTION, name)] = value
        for name in ('hub_angle', 'initial_shape', 'disturbance', 'disturbance_scale'):
            if name in options:
                key = 'initial_hub_angle' if name == 'hub_angle' else name
                values[(PLANT_SECTION, key)] = options.pop(name)
        if 'noise_seed' in options:
            noise_seed = options.pop('noise_seed')
        if options:
            raise ValueError(f'reset options {sorted(options)} not known; known: plant, '
                             'hub_angle, initial_shape, disturbance, disturbance_scale, '
                             'noise_seed')
        scenario = self.base
        if values:
            try:
                scenario = with_values(self.base, values, 'reset options')
            except ScenarioError as error:
                raise ValueError(str(error)) from None
        self._build(scenario, noise_seed)
        info = self._info()
        info['parameters'] = {f'{s}.{n}': v for (s, n), v in values.items()}
        return self._observation(), info

    def step(self, action: NDArray[np.float64]
             ) -> tuple[NDArray[np.float64], float, bool, bool, dict[str, Any]]:
        a = np.asarray(action, dtype=np.float64)
        if a.shape != (3,):
            raise ActionError(f'action shape {a.shape} is wrong: must be (3,) (u, γ1, γ2 in '
                              '[-1, 1]); the env is unchanged')
        if not (math.isfinite(a[0]) and math.isfinite(a[1]) and math.isfinite(a[2])):
            raise ActionError(f'action = {a.tolist()!r} is not finite: must be 3 numbers in '
                              '[-1, 1]; the env is unchanged')
        if self._done:
            raise RuntimeError('step() after the episode ended: call reset() first')
        if not (-1.0 <= a[0] <= 1.0 and -1.0 <= a[1] <= 1.0 and -1.0 <= a[2] <= 1.0):
            a = np.clip(a, -1.0, 1.0)
        elif a is action:
            a = a.copy()
        command = a * self.bounds
        if self._fast:
            self._advance_fast(command)
        elif self._actuators is None:
            self._plant.advance(self._steps, command)
        else:
            self._actuators.advance(self._plant, self._steps, command.tolist())
        self._k += 1
        self._last_action = a
        if self._fast:
            y = self._true
            self._seen = y if self._sensor is None else np.array(
                self._sensor.measure(y.tolist()))
        else:
            self._measure()
            y = self._true
        reason = ''
        bad = first_out_of_bounds(y.tolist(), self.divergence_bound)
        if bad >= 0:
            reason = (f'diverged: |{layout.MEASUREMENT_FIELDS[bad]}| = {abs(y[bad]):.3g} '
                      f'beyond {self.divergence_bound:g}')
        elif abs(y[layout.HUB_ANGLE] - self.hub_target) > self.envelope['hub_error']:
            reason = 'left the envelope: |θ − θd| > ' f"{self.envelope['hub_error']:g} rad"
        elif abs(y[layout.TIP_DEFLECTION]) > (self.envelope['tip_deflection']
                                              * self.scenario.plant.length):
            reason = ('left the envelope: |ω(l)| > '
                      f"{self.envelope['tip_deflection']:g} l")
        terminated = bool(reason)
        truncated = not terminated and self._k >= self._periods
        self._done = terminated or truncated
        obs = self._observation()
        reward = self._reward(a) if not reason.startswith('diverged') else -self.divergence_bound
        return obs, reward, terminated, truncated, self._info(reason)

    def _advance_fast(self, command: NDArray[np.float64]) -> None:
        """One period of the plant and its measurement y (a new array) into ``_true``."""
        plant = self._plant
        p = plant.params
        steps = self._steps
        k = self._k
        if k >= self._block_end:
            count = min(DISTURBANCE_BLOCK, self._periods - k)
            times = (k * steps + np.arange(count * steps + 1)) * p.time_step
            self._dist = np.ascontiguousarray(plant.disturbance(times), dtype=np.float64)
            self._block_start, self._block_end = k, k + count
        start = (k - self._block_start) * steps
        dist = self._dist[start:start + steps + 1]
        y = np.empty(layout.MEASUREMENT_SIZE)
        advance_and_measure(plant.w, plant.phi, plant.v, plant.phid, plant.hub, plant.z,
                            plant._inv_m, plant._inv_j, plant._inv_hub, plant._dz,
                            p.bending_stiffness, p.shear_stiffness, p.hub_clamped,
                            p.time_step, command, dist, plant._acc, y)
        plant.step_index += steps
        plant.last_disturbance = dist[-1].copy()
        self._true = y

    def _reward(self, a: NDArray[np.float64]) -> float:
        value = self.reward_function(self._seen, a, self.hub_target)
        if isinstance(value, bool) or not isinstance(value, (int, float, np.floating)) \
                or not math.isfinite(value):
            raise RewardError(f'reward {self.reward_function!r} answered {value!r}: must be a '
                              'finite float')
        return float(value)

    def _check_reward(self) -> None:
        """The conformance check of the reward on y_0 with a zero action."""
        try:
            self._reward(np.zeros(3))
        except RewardError:
            raise
        except Exception as error:  # noqa: BLE001 - user code: contained and named
            raise RewardError(f'reward {self.reward_function!r} raised on y_0: '
                              f'{type(error).__name__}: {error}') from None

    # ------------------------------------------------------------------ render
    def render(self) -> NDArray[np.uint8] | None:
        if self.render_mode is None:
            return None
        height, width = RENDER_SIZE
        image = np.full((height, width, 3), 255, dtype=np.uint8)
        plant = self._plant
        z, w = plant.z, plant.w * RENDER_MAGNIFICATION
        theta = float(plant.hub[0])
        length = self.scenario.plant.length
        scale = min(0.45 * width, 0.8 * height) / length   # the link's reach on the canvas
        x = z * math.cos(theta) - w * math.sin(theta)
        y = z * math.sin(theta) + w * math.cos(theta)
        cx, cy = 0.5 * width, 0.9 * height        # the hub low in the middle: θ in [0, π] shows
        samples = np.linspace(0.0, 1.0, 400)
        xs = np.interp(samples * (z.size - 1), np.arange(z.size), x)
        ys = np.interp(samples * (z.size - 1), np.arange(z.size), y)
        px = np.round(cx + scale * xs).astype(int)
        py = np.round(cy - scale * ys).astype(int)
        inside = (px >= 0) & (px < width) & (py >= 1) & (py < height - 1)
        px, py = px[inside], py[inside]
        for d in (-1, 0, 1):
            image[py + d, px] = (20, 60, 200)
        image[int(cy) - 3:int(cy) + 4, int(cx) - 3:int(cx) + 4] = (0, 0, 0)
        return image

    def close(self) -> None:
        self._done = True
