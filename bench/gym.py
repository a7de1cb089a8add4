"""Benchmark of the Gymnasium env and the native vector env (issue 26).

Measures, in one process:

* ``env_steps_per_s``: ``gymnasium.make('timo/FlexibleArm-v0')`` (the paper's scenario, with
  make's default wrappers: PassiveEnvChecker, OrderEnforcing) stepped with a fixed action,
  reset when an episode ends; ``pendulum_steps_per_s``: gymnasium's ``Pendulum-v1`` made and
  stepped the same way (its TimeLimit of 200 steps included); median of 5 interleaved
  rounds of 20000 steps each; ``env_vs_pendulum`` their ratio (target >= 0.5);
* ``vector_env_steps_per_s``: ``gymnasium.make_vec('timo/FlexibleArm-v0', num_envs=N)``
  (N = 256) env steps per second (N per vector step), and its plant steps per second
  (× steps per period), against the compiled batch loop's plant steps per second for N
  runs of the paper's scenario (``batch_loop.run_compiled``, open loop: plant, measurement,
  energy and the record, no controller).  The batch loop runs one plant after another, so
  its rate per plant step does not depend on N except through each run's fixed cost (its
  setup and record, ~4 ms): it is measured on 8 whole 19 s runs (38000 periods each), where
  that cost is amortised as in a sweep, not on N short ones, where it would dominate and
  flatter the vector env.  Median of 5 interleaved rounds; ``vector_vs_kernel`` the ratio
  (target >= 0.5 at 256 envs).
  The closed-loop figure (the paper's controller compiled in the loop) is printed beside.

The last line is

    RESULT env_steps_per_s=<n> pendulum_steps_per_s=<n> env_vs_pendulum=<x>
    vector_env_steps_per_s=<n> num_envs=<n> vector_vs_kernel=<x>

A miss is printed as MISS; the exit status stays 0 (a measurement, not a test).  Run from the
repo on a quiet machine: ``.venv/bin/python bench/gym.py`` (``--quick``: fewer steps).
"""
from __future__ import annotations

import argparse
import statistics
import time

import gymnasium
import numpy as np

from timo_gym.registration import ENV_ID, register_envs
from timo_offline.batch_loop import run_compiled
from timo_offline.scenario import Scenario


def _single_rate(env, steps: int, action) -> float:
    env.reset(seed=0)
    start = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()
    return steps / (time.perf_counter() - start)


def _vector_rate(vec, steps: int) -> float:
    vec.reset(seed=0)
    actions = np.zeros((vec.num_envs, 3))
    start = time.perf_counter()
    for _ in range(steps):
        vec.step(actions)
    return steps * vec.num_envs / (time.perf_counter() - start)


def _kernel_rate(scenario: Scenario, runs: int, open_loop: bool) -> float:
    """Plant steps per second of the compiled batch loop over ``runs`` runs."""
    start = time.perf_counter()
    for _ in range(runs):
        run_compiled(scenario, open_loop=open_loop)
    elapsed = time.perf_counter() - start
    return runs * scenario.periods * scenario.steps_per_period / elapsed


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split('\n')[0])
    parser.add_argument('--quick', action='store_true', help='fewer steps (a smoke run)')
    parser.add_argument('--num-envs', type=int, default=256)
    args = parser.parse_args()
    register_envs()
    rounds = 3 if args.quick else 5
    steps = 4000 if args.quick else 20000
    env = gymnasium.make(ENV_ID)
    pendulum = gymnasium.make('Pendulum-v1')
    twin_action = np.array([0.0, 0.1, 0.0])
    pendulum_action = np.array([0.1], dtype=np.float32)
    _single_rate(env, 2000, twin_action)            # warm-up: numba loads, caches fill
    _single_rate(pendulum, 2000, pendulum_action)
    env_rates, pendulum_rates = [], []
    for _ in range(rounds):
        env_rates.append(_single_rate(env, steps, twin_action))
        pendulum_rates.append(_single_rate(pendulum, steps, pendulum_action))
    env_rate = statistics.median(env_rates)
    pendulum_rate = statistics.median(pendulum_rates)
    print(f'env: {env_rate:,.0f} steps/s ({1e6 / env_rate:.1f} µs a step); Pendulum-v1: '
          f'{pendulum_rate:,.0f} steps/s ({1e6 / pendulum_rate:.1f} µs)', flush=True)

    n = args.num_envs
    scenario = Scenario(duration=0.5)
    vec = gymnasium.make_vec(ENV_ID, num_envs=n, scenario=scenario)
    vector_steps = 200 if args.quick else 1000
    _vector_rate(vec, 50)
    paper = Scenario()
    run_compiled(paper, open_loop=True)
    run_compiled(paper)
    kernel_runs = 2 if args.quick else 8
    vector_rates, open_rates, closed_rates = [], [], []
    for _ in range(rounds):
        vector_rates.append(_vector_rate(vec, vector_steps))
        open_rates.append(_kernel_rate(paper, kernel_runs, True))
        closed_rates.append(_kernel_rate(paper, kernel_runs, False))
    vector_env_rate = statistics.median(vector_rates)
    plant_rate = vector_env_rate * scenario.steps_per_period
    open_rate = statistics.median(open_rates)
    closed_rate = statistics.median(closed_rates)
    print(f'vector env, {n} envs: {vector_env_rate:,.0f} env steps/s = {plant_rate:,.0f} plant '
          f'steps/s ({1e6 * n / vector_env_rate:.0f} µs a vector step); compiled batch loop, '
          f'{kernel_runs} runs of {paper.periods} periods: {open_rate:,.0f} plant steps/s '
          f'open loop, {closed_rate:,.0f} closed loop (paper); vector/closed = '
          f'{plant_rate / closed_rate:.2f}', flush=True)
    env_vs_pendulum = env_rate / pendulum_rate
    vector_vs_kernel = plant_rate / open_rate
    for name, value in (('env_vs_pendulum', env_vs_pendulum),
                        ('vector_vs_kernel', vector_vs_kernel)):
        if value < 0.5:
            print(f'MISS {name} = {value:.2f} < 0.5 (target of issue 26)')
    print(f'RESULT env_steps_per_s={env_rate:.0f} pendulum_steps_per_s={pendulum_rate:.0f} '
          f'env_vs_pendulum={env_vs_pendulum:.2f} vector_env_steps_per_s={vector_env_rate:.0f} '
          f'num_envs={n} vector_vs_kernel={vector_vs_kernel:.2f}')


if __name__ == '__main__':
    main()
