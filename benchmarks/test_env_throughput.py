"""Speed benchmark: env-transitions per second of the batched meta-environments.

Batched envs stepped as a TorchRL collector does, next to gymnasium's CartPole-v1 in the same run.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np
import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv

GROUP = "env_throughput"
BATCH_SIZES = (1, 64, 1024, 4096)
ENV_STEPS_PER_ROUND = 100  # batched env.step calls per timed round
GYM_STEPS_PER_ROUND = 1000  # single-env gymnasium steps per timed round
ROUNDS = 20
WARMUP_ROUNDS = 2


def _round_state(env: MetaEnv, steps: int, seed: int) -> dict:
    """A reset env's tensordict plus ``steps`` pre-drawn random valid actions ``[steps, B, ..]``."""
    torch.manual_seed(seed)
    return {"td": env.reset(), "actions": env.action_spec.rand(torch.Size([steps]))}


def _run_gym_round(env: gym.Env, actions: list) -> None:
    """One timed round of a single gymnasium env: ``actions`` in turn, reset at episode ends."""
    for action in actions:
        _, _, terminated, truncated, _ = env.step(action)
        if terminated or truncated:
            env.reset()


def _run_round(env: MetaEnv, state: dict) -> None:
    """``len(actions)`` batched steps, resetting the rows that are done, as a collector does."""
    td, actions = state["td"], state["actions"]
    with torch.no_grad():
        for action in actions:
            td.set(keys.ACTION, action)
            _, td = env.step_and_maybe_reset(td)
    state["td"] = td  # the next round continues the episodes where this one stopped


@pytest.mark.parametrize("batch_size", BATCH_SIZES, ids=lambda b: f"B{b}")
@pytest.mark.parametrize("env_cls", [Navigation2DEnv, CartPoleEnv], ids=lambda c: c.__name__)
def test_batched_env_throughput(benchmark, env_cls: type[MetaEnv], batch_size: int) -> None:
    tasks = env_cls.family.sample_uniform(batch_size, seed=0)
    env = env_cls(tasks, seed=0)
    state = _round_state(env, ENV_STEPS_PER_ROUND, seed=0)

    benchmark.group = GROUP
    benchmark.extra_info.update(
        env=env_cls.__name__,
        batch_size=batch_size,
        api="step_and_maybe_reset",
        env_steps_per_round=ENV_STEPS_PER_ROUND,
        transitions_per_round=ENV_STEPS_PER_ROUND * batch_size,
    )
    benchmark.pedantic(
        _run_round,
        setup=lambda: ((env, state), {}),
        rounds=ROUNDS,
        warmup_rounds=WARMUP_ROUNDS,
    )

    # Outside the timing: the rows really were reset (at termination or at the horizon).
    td = state["td"]
    assert td[keys.OBSERVATION].shape == (batch_size, env_cls.state_dim)
    assert bool((td[keys.STEP_COUNT] < env_cls.horizon).all())


def test_gymnasium_cartpole_throughput(benchmark) -> None:
    env = gym.make("CartPole-v1")
    env.reset(seed=0)
    actions = np.random.default_rng(0).integers(0, 2, GYM_STEPS_PER_ROUND).tolist()

    benchmark.group = GROUP
    benchmark.extra_info.update(
        env="gymnasium CartPole-v1",
        batch_size=1,
        api="gymnasium.make(...).step",
        env_steps_per_round=GYM_STEPS_PER_ROUND,
        transitions_per_round=GYM_STEPS_PER_ROUND,
        reference=True,
    )
    benchmark.pedantic(
        _run_gym_round, args=(env, actions), rounds=ROUNDS * 2, warmup_rounds=WARMUP_ROUNDS
    )
    env.close()
