"""timo_gym: the twin as a Gymnasium env (issue 26).

The independent truths: gymnasium's own env checker; ``timo sim``'s closed loop
(:func:`timo_offline.closed_loop.run_scenario`), which the env stepped with the paper
controller's commands must reproduce bit for bit; the sweep's range rules; N single envs
against the vector env; a policy with hand-written weights computed by hand.
"""
from __future__ import annotations

import ast
import math
from pathlib import Path

import gymnasium
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from timo_gym.env import DEFAULT_BOUNDS, ActionError, FlexibleArmEnv, RewardError
from timo_gym.registration import ENV_ID, register_envs
from timo_msgs_py import layout
from timo_offline.closed_loop import run_scenario
from timo_offline.scenario import Scenario
from timo_offline.sweep import SweepError

ROOT = Path(__file__).resolve().parents[1]
SHORT = Scenario(duration=0.25)        # 500 periods


@pytest.fixture(scope='module', autouse=True)
def registered():
    register_envs()


def test_registration_by_the_module_prefix():
    """Gymnasium 1.x finds the env by the prefix: ``make('timo_gym:timo/FlexibleArm-v0')``
    imports timo_gym (which registers, checked in a fresh interpreter); setup.py declares the
    ``policy`` controller and no ``gymnasium.envs`` entry point, a group 1.x no longer reads
    (Gymnasium 1.0 removed its plug-in loading)."""
    import subprocess
    import sys

    tree = ast.parse((ROOT / 'src/timo_gym/setup.py').read_text())
    groups = {}
    for node in ast.walk(tree):
        if isinstance(node, ast.keyword) and node.arg == 'entry_points':
            groups = ast.literal_eval(node.value)
    assert groups['timo.controllers'] == ['policy = timo_gym.policy:PolicyController']
    assert 'gymnasium.envs' not in groups
    code = ('import gymnasium, sys; '
            "env = gymnasium.make('timo_gym:timo/FlexibleArm-v0'); "
            "vec = gymnasium.make_vec('timo_gym:timo/FlexibleArm-v0', num_envs=2); "
            "print(type(env.unwrapped).__name__, type(vec).__name__)")
    out = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                         timeout=120, check=False)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ['FlexibleArmEnv', 'FlexibleArmVectorEnv']
    assert gymnasium.registry[ENV_ID].vector_entry_point == \
        'timo_gym.vector:FlexibleArmVectorEnv'


def test_check_env_passes():
    """gymnasium's checker: spaces, reset/step outputs, seeding, render, close twice."""
    env = gymnasium.make(ENV_ID, scenario=SHORT, render_mode='rgb_array',
                         extras=('hub_error', 'last_action'), history=2)
    check_env(env.unwrapped, skip_render_check=False)
    obs, _ = env.reset(seed=3)
    assert obs.shape == (2 * 14,)
    image = env.render()
    assert image.shape == (240, 320, 3) and image.dtype == np.uint8
    assert (image != 255).any()           # the link is drawn
    env.close()


def _paper_through_env(scenario: Scenario, seed: int = 0):
    """The env stepped with the paper controller's commands from its own observations."""
    env = gymnasium.make(ENV_ID, scenario=scenario)
    controller = scenario.make_controller()
    bounds = env.unwrapped.bounds
    obs, _ = env.reset(seed=seed)
    rows, k = [obs], 0
    while True:
        command = np.asarray(controller.step(k * scenario.control_period, obs))
        assert np.all(np.abs(command) <= bounds)
        obs, reward, terminated, truncated, _ = env.step(command / bounds)
        assert math.isfinite(reward)
        rows.append(obs)
        k += 1
        if terminated or truncated:
            return np.array(rows), terminated, truncated


def test_paper_controller_through_the_env_is_timo_sim_bit_for_bit(monkeypatch):
    """Every observation equals the run's measurement (boundary_state), row by row, to the
    last bit; the episode truncates at the duration (K + 1 rows), not terminates.  The
    disturbance blocks of the fast path are made 7 periods long, so that their joins are
    crossed."""
    monkeypatch.setattr('timo_gym.env.DISTURBANCE_BLOCK', 7)
    scenario = Scenario(duration=1.0)
    record = run_scenario(scenario)
    rows, terminated, truncated = _paper_through_env(scenario)
    assert truncated and not terminated
    assert rows.shape == record['measurement'].shape
    assert np.array_equal(rows, record['measurement'])


@pytest.mark.parametrize('actuators', [True, False])
def test_paper_controller_through_the_env_with_realism_bit_for_bit(actuators):
    """With the sensor model (noise from a pinned seed, quantisation, delay), with and
    without actuator limits and lag, the observations equal ``measurement`` of the run."""
    scenario = Scenario(duration=0.2, realism=_realism(actuators))
    record = run_scenario(scenario)
    env = gymnasium.make(ENV_ID, scenario=scenario, bounds=DEFAULT_BOUNDS)
    controller = scenario.make_controller()
    obs, _ = env.reset(seed=5, options={'noise_seed': scenario.realism.sensor.seed})
    rows = [obs]
    for k in range(scenario.periods):
        command = np.asarray(controller.step(k * scenario.control_period, obs))
        obs, *_ = env.step(command / env.unwrapped.bounds)
        rows.append(obs)
    assert np.array_equal(np.array(rows), record['measurement'])
    assert not np.array_equal(record['measurement'], record['measurement_true'])


def _realism(actuators=True):
    from timo_sim_node.core.realism import ActuatorModel, Realism, SensorModel
    noise = (1e-4,) * layout.MEASUREMENT_SIZE
    actuator = ActuatorModel(limits=(8.0, 32.0, 2.0), time_constants=(0.0, 0.002, 0.0)) \
        if actuators else ActuatorModel()
    return Realism(actuator=actuator,
                   sensor=SensorModel(noise=noise, quantisation=(1e-5,) * 10, delay=1, seed=7))


def _rollout(env, seed, steps=40, options=None):
    obs, info = env.reset(seed=seed, options=options)
    rows = [obs]
    actions = np.random.default_rng(99).uniform(-1, 1, (steps, 3))
    for a in actions:
        obs, reward, *_ = env.step(a)
        rows.append(np.append(obs, reward))
    return np.concatenate(rows), info


def test_seeding_determinism_and_randomisation_within_ranges():
    """The same seed gives the same episode (draws, noise, observations); another seed other
    draws; every draw within its range; pinned plant parameters win over the draws."""
    scenario = Scenario(duration=0.05, realism=_realism())
    randomise = {'timo_plant.tip_mass': {'relative': 0.5},
                 'timo_plant.hub_inertia': {'uniform': [0.5, 2.0]}}
    env = gymnasium.make(ENV_ID, scenario=scenario, randomise=randomise)
    first, info1 = _rollout(env, 123)
    again, info2 = _rollout(env, 123)
    other, info3 = _rollout(env, 456)
    assert np.array_equal(first, again) and info1['parameters'] == info2['parameters']
    assert info3['parameters'] != info1['parameters'] and not np.array_equal(first, other)
    tip_mass = scenario.plant.tip_mass
    for seed in range(20):
        _, info = env.reset(seed=seed)
        drawn = info['parameters']
        assert 0.5 * tip_mass <= drawn['timo_plant.tip_mass'] <= 1.5 * tip_mass
        assert 0.5 <= drawn['timo_plant.hub_inertia'] <= 2.0
        assert env.unwrapped.scenario.plant.tip_mass == drawn['timo_plant.tip_mass']
    _, info = env.reset(seed=1, options={'plant': {'tip_mass': 0.3}, 'hub_angle': 0.5,
                                         'disturbance': 'zero'})
    assert env.unwrapped.scenario.plant.tip_mass == 0.3
    assert env.unwrapped.scenario.disturbance == 'zero'
    assert info['measurement_true'][layout.HUB_ANGLE] == 0.5


@pytest.mark.parametrize('randomise, message', [
    ({'timo_plant.tip_mass': {'uniform': [2.0, 1.0]}}, 'needs low < high'),
    ({'timo_plant.tip_mass': {'uniform': [-1.0, 1.0]}}, 'tip_mass'),
    ({'timo_plant.no_such': {'relative': 0.1}}, 'no_such'),
    ({'timo_plant.tip_mass': {'relative': 1.5}}, 'must be in (0, 1)'),
])
def test_bad_range_is_refused_before_anything_runs(randomise, message):
    """The sweep's rules refuse the range when the env is made (SweepError naming it)."""
    with pytest.raises(SweepError, match=message.replace('(', r'\(').replace(')', r'\)')):
        FlexibleArmEnv(scenario=SHORT, randomise=randomise)


@pytest.mark.parametrize('action, message', [
    (np.array([np.nan, 0.0, 0.0]), 'not finite'),
    (np.zeros(4), r'shape \(4,\)'),
    (np.zeros((1, 3)), r'shape \(1, 3\)'),
])
def test_bad_action_is_a_clear_error_and_the_env_is_unchanged(action, message):
    """A NaN or misshapen action raises ActionError; the next good steps give what an env
    that never saw it gives."""
    env = FlexibleArmEnv(scenario=SHORT)
    clean = FlexibleArmEnv(scenario=SHORT)
    env.reset(seed=0)
    clean.reset(seed=0)
    good = np.array([0.1, -0.2, 0.3])
    env.step(good)
    clean.step(good)
    with pytest.raises(ActionError, match=message):
        env.step(action)
    for _ in range(3):
        a, b = env.step(good), clean.step(good)
        assert np.array_equal(a[0], b[0]) and a[1] == b[1] and a[4]['period'] == b[4]['period']


def test_reward_default_pluggable_and_checked(tmp_path, monkeypatch):
    """The default reward by hand; a 'module:function' reward is used; a reward answering
    NaN is refused when the env is made."""
    env = FlexibleArmEnv(scenario=SHORT)
    env.reset(seed=0)
    a = np.array([0.5, -1.0, 0.0])
    obs, reward, *_ = env.step(a)
    tip = obs[layout.TIP_DEFLECTION] / 0.1
    hub = (obs[layout.HUB_ANGLE] - SHORT.gains.theta_desired) / 0.1
    assert reward == pytest.approx(-(tip ** 2 + hub ** 2 + 0.01 * 1.25 / 3), rel=1e-12)
    (tmp_path / 'my_reward_mod.py').write_text(
        'def reward(y, a, target):\n    return float(y[0] - target + 10 * a[1])\n')
    monkeypatch.syspath_prepend(str(tmp_path))
    for reward in ('my_reward_mod:reward', lambda y, a, t: float(y[0] - t + 10 * a[1])):
        env = FlexibleArmEnv(scenario=SHORT, reward=reward)
        env.reset(seed=0)
        obs, value, *_ = env.step(a)
        assert value == obs[0] - SHORT.gains.theta_desired - 10.0
    with pytest.raises(RewardError, match='finite float'):
        FlexibleArmEnv(scenario=SHORT, reward=lambda y, a, t: math.nan)
    with pytest.raises(RewardError, match='does not load'):
        FlexibleArmEnv(scenario=SHORT, reward='no_such_module:f')


def test_divergence_terminates_and_envelope():
    """Full hub torque drives θ out of the envelope |θ − θd| ≤ 0.5 rad: terminated (not
    truncated), with the reason; a step after it is refused."""
    env = gymnasium.make(ENV_ID, scenario=SHORT, envelope={'hub_error': 0.5})
    env.reset(seed=0)
    for _ in range(SHORT.periods):
        obs, _, terminated, truncated, info = env.step(np.array([0.0, 1.0, 0.0]))
        if terminated or truncated:
            break
    assert terminated and not truncated and 'envelope' in info['reason']
    assert abs(obs[layout.HUB_ANGLE] - SHORT.gains.theta_desired) > 0.5
    with pytest.raises(RuntimeError, match='reset'):
        env.unwrapped.step(np.zeros(3))


VECTOR_KWARGS = {'scenario': Scenario(duration=0.01),        # 20 periods an episode
                 'randomise': {'timo_plant.tip_mass': {'relative': 0.5},
                               'timo_plant.disturbance_scale': {'uniform': [0.0, 2.0]}},
                 'extras': ('hub_error', 'last_action'),
                 'envelope': {'hub_error': 0.1005}}    # θ(0) − θd = 0.1


@pytest.mark.parametrize('realism', ['none', 'sensor', 'sensor+actuators'])
def test_vector_env_equals_single_envs_on_the_same_seeds(realism):
    """make_vec gives the native vector env; over 70 steps (3 episodes and a half of each of
    4 envs, some ending early by the envelope under full torque) its observations, rewards and
    flags equal 4 single envs seeded s + i, reset by hand as NEXT_STEP says: the step after an
    episode ended is the reset (action ignored, reward 0, no flags).  With the sensor model
    (noise drawn from each env's stream, quantisation, delay) and the actuators (saturation,
    lag: the compiled port in the vector env, the Python Actuators in the single env)."""
    num = 4
    kwargs = dict(VECTOR_KWARGS)
    if realism != 'none':
        kwargs['scenario'] = Scenario(duration=0.01,
                                      realism=_realism(actuators='actuators' in realism))
        kwargs['bounds'] = (16.0, 64.0, 4.0)     # twice the limits: the actuators saturate
    vec = gymnasium.make_vec(ENV_ID, num_envs=num, **kwargs)
    from timo_gym.vector import FlexibleArmVectorEnv
    assert isinstance(vec, FlexibleArmVectorEnv)
    assert vec.metadata['autoreset_mode'] == gymnasium.vector.AutoresetMode.NEXT_STEP
    singles = [FlexibleArmEnv(**kwargs) for _ in range(num)]
    obs, _ = vec.reset(seed=11)
    expected = np.array([env.reset(seed=11 + i)[0] for i, env in enumerate(singles)])
    assert np.array_equal(obs, expected)
    rng = np.random.default_rng(0)
    done = np.zeros(num, dtype=bool)
    ended = resets = 0
    for _ in range(70):
        actions = rng.uniform(-1, 1, (num, 3))
        actions[1, 1] = 1.0                 # env 1 leaves the envelope before the duration
        obs, reward, terminated, truncated, _ = vec.step(actions)
        for i, env in enumerate(singles):
            if done[i]:
                single = env.reset()[0], 0.0, False, False
                resets += 1
            else:
                single = env.step(actions[i])[:4]
            assert np.array_equal(obs[i], single[0])
            assert reward[i] == single[1]
            assert (terminated[i], truncated[i]) == single[2:4]
        done = terminated | truncated
        ended += terminated.sum()
    assert ended >= 1 and resets >= 8       # both endings and the autoreset were exercised
    masses = {env.scenario.plant.tip_mass for env in singles}
    assert len(masses) == num               # each env its own draws
    from timo_gym.vector import advance_batch
    assert advance_batch.targetoptions['nogil']     # one compiled call, the GIL let go
    if 'actuators' in realism:
        assert vec._saturated[:, 3].sum() > 0       # saturation was exercised


def test_vector_env_refuses_bad_actions_and_unsupported_options():
    """The wrong shape or a NaN: ActionError, the envs unchanged; events refused."""
    vec = gymnasium.make_vec(ENV_ID, num_envs=2, scenario=SHORT)
    clean = gymnasium.make_vec(ENV_ID, num_envs=2, scenario=SHORT)
    vec.reset(seed=0)
    clean.reset(seed=0)
    with pytest.raises(ActionError, match=r'shape \(3,\)'):
        vec.step(np.zeros(3))
    with pytest.raises(ActionError, match=r'envs \[1\]'):
        vec.step(np.array([[0.0, 0.0, 0.0], [0.0, math.nan, 0.0]]))
    a = np.full((2, 3), 0.25)
    assert np.array_equal(vec.step(a)[0], clean.step(a)[0])
    from timo_sim_node.core.realism import Realism, parse_events
    events = Realism(events=parse_events('t=0.05 tip_mass=3.0'))
    with pytest.raises(ValueError, match='events'):
        gymnasium.make_vec(ENV_ID, num_envs=2, scenario=Scenario(duration=0.1, realism=events))


def _hand_policy(tmp_path, extras=('hub_error',)):
    """A 2-layer policy by hand: h = tanh(W0 o + b0), a = clip(W1 h + b1)."""
    from timo_gym.policy import save_policy
    size = 10 + len(extras) + 2 * ('last_action' in extras)
    w0 = np.zeros((2, size))
    w0[0, 10] = -3.0                           # the hub error (extras[0])
    w0[1, layout.HUB_ANGLE_RATE] = -2.0
    b0 = np.array([0.0, 0.1])
    w1 = np.array([[0.0, 0.0], [4.0, 2.0], [0.5, -0.5]])
    b1 = np.array([0.0, 0.0, 0.01])
    path = save_policy(tmp_path / 'hand.npz', [w0, w1], [b0, b1], bounds=DEFAULT_BOUNDS,
                       extras=extras,
                       hub_target=SHORT.gains.theta_desired)
    return path, (w0, b0, w1, b1)


def test_policy_plugin_against_hand_written_weights(tmp_path, monkeypatch):
    """The plug-in (short name's class, file from TIMO_POLICY_FILE) answers
    clip(W1 tanh(W0 o + b0) + b1) ⊙ bounds, computed here by hand for a measurement."""
    from timo_controller_node.plugins import Controller
    path, (w0, b0, w1, b1) = _hand_policy(tmp_path)
    monkeypatch.setenv('TIMO_POLICY_FILE', str(path))
    controller = Controller('timo_gym.policy:PolicyController', {}, SHORT.control_period)
    y = np.linspace(0.1, 1.0, 10)
    y[layout.HUB_ANGLE] = 1.5
    hub_error = 1.5 - SHORT.gains.theta_desired
    h = [math.tanh(-3.0 * hub_error), math.tanh(-2.0 * y[layout.HUB_ANGLE_RATE] + 0.1)]
    a = [0.0, 4.0 * h[0] + 2.0 * h[1], 0.5 * h[0] - 0.5 * h[1] + 0.01]
    a = [min(1.0, max(-1.0, x)) for x in a]
    expected = [a[i] * DEFAULT_BOUNDS[i] for i in range(3)]
    assert np.allclose(controller.step(0.0, y), expected, rtol=1e-14, atol=0)


def test_policy_in_timo_sim_equals_the_policy_in_the_env(tmp_path):
    """A policy file bound by policy_class runs as a scenario's controller in timo sim's loop
    (run_scenario); the env stepped with the same policy's actions from its own observations
    gives the run's measurements bit for bit (extras: hub error and last action)."""
    from timo_gym.policy import load_policy
    path, _ = _hand_policy(tmp_path, extras=('hub_error', 'last_action'))
    plugin = tmp_path / 'my_policy.py'
    plugin.write_text(f'from timo_gym.policy import policy_class\n'
                      f'Policy = policy_class({str(path)!r})\n')
    scenario = Scenario(duration=0.1, controller=f'{plugin}:Policy')
    record = run_scenario(scenario)
    policy = load_policy(path)
    env = FlexibleArmEnv(scenario=Scenario(duration=0.1), extras=('hub_error', 'last_action'))
    obs, _ = env.reset(seed=0)
    rows = [obs[:10]]
    for _ in range(scenario.periods):
        obs, *_ = env.step(policy.action(obs))
        rows.append(obs[:10])
    assert np.array_equal(np.array(rows), record['measurement'])
    assert np.abs(record['gamma1']).max() > 1.0      # the policy acted


def test_bad_policy_file_is_refused(tmp_path, monkeypatch):
    """Wrong input size, no file: PolicyError naming the file and the reason."""
    from timo_gym.policy import PolicyError, load_policy
    np.savez(tmp_path / 'bad.npz', w0=np.zeros((3, 7)), b0=np.zeros(3), activation='tanh',
             squash='clip', bounds=np.ones(3), extras=np.array([], dtype=str),
             hub_target=1.0)
    with pytest.raises(PolicyError, match=r"bad.npz.*layer 0 is w \(3, 7\).*10 inputs"):
        load_policy(tmp_path / 'bad.npz')
    with pytest.raises(PolicyError, match='does not load'):
        load_policy(tmp_path / 'missing.npz')


def test_export_from_sb3(tmp_path):
    """An SB3 PPO model exported to .npz gives the model's deterministic actions."""
    sb3 = pytest.importorskip('stable_baselines3', reason='stable-baselines3 is not installed '
                              '(not a dependency of the twin): the export is untested here')
    from timo_gym.policy import export_sb3, load_policy
    env = FlexibleArmEnv(scenario=SHORT)
    model = sb3.PPO('MlpPolicy', env, n_steps=64, batch_size=64, seed=0)
    model.save(tmp_path / 'ppo.zip')
    export_sb3(tmp_path / 'ppo.zip', tmp_path / 'ppo.npz', bounds=env.bounds)
    policy = load_policy(tmp_path / 'ppo.npz')
    obs, _ = env.reset(seed=0)
    expected, _ = model.predict(obs, deterministic=True)
    assert np.allclose(policy.action(obs), expected, atol=1e-6)


def test_sb3_check_env():
    """SB3's own checker (symmetric [-1, 1] actions, no nested spaces) where SB3 is there."""
    pytest.importorskip('stable_baselines3', reason='stable-baselines3 is not installed '
                        '(not a dependency of the twin): its check_env is not run here')
    from stable_baselines3.common.env_checker import check_env as sb3_check_env
    sb3_check_env(FlexibleArmEnv(scenario=SHORT), warn=True)


def test_scenario_file_with_overrides_and_bad_arguments():
    """A scenario file with --set style overrides: the duration sets the truncation (20
    periods); a bad extra, history or bounds is refused naming it."""
    from timo_offline.scenario import PAPER_SCENARIO
    env = gymnasium.make(ENV_ID, scenario=str(PAPER_SCENARIO),
                         overrides=['timo_plant.duration=0.01'])
    env.reset(seed=0)
    flags = [env.step(np.zeros(3))[3] for _ in range(20)]
    assert flags == [False] * 19 + [True]
    for kwargs, message in (({'extras': ('nope',)}, 'extras'), ({'history': 0}, 'history'),
                            ({'bounds': (1.0, -1.0, 1.0)}, 'bounds'),
                            ({'render_mode': 'human'}, 'render_mode')):
        with pytest.raises(ValueError, match=message):
            FlexibleArmEnv(scenario=SHORT, **kwargs)


def test_bad_reset_options_are_refused_and_the_env_still_resets():
    """A pinned parameter out of its range, an unknown option: ValueError naming it; the next
    good reset is the same as on a fresh env."""
    env = FlexibleArmEnv(scenario=SHORT)
    with pytest.raises(ValueError, match='tip_mass'):
        env.reset(seed=0, options={'plant': {'tip_mass': -1.0}})
    with pytest.raises(ValueError, match=r"\['initial_speed'\] not known"):
        env.reset(seed=0, options={'initial_speed': 1.0})
    fresh = FlexibleArmEnv(scenario=SHORT)
    assert np.array_equal(env.reset(seed=4)[0], fresh.reset(seed=4)[0])
    assert np.array_equal(env.step(np.ones(3))[0], fresh.step(np.ones(3))[0])
