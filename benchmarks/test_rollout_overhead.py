"""Speed benchmark: episodes through TorchRL's `EnvBase.rollout` against a hand loop of steps.

Meta-test (`evaluation.adaptation`) and MAML collect their episodes with
``env.rollout(horizon, policy, break_when_all_done=True)``. The reference is the kind of loop
that replaced: `EnvBase.step` and `step_mdp` called by hand, the rewards summed as they come.
Both play one episode of every row of a batched env of `NUM_TASKS` tasks under the same
deterministic policy, so the ratio is what TorchRL's rollout (its per-step copies, the stacking
of the steps and the done-masking of ``break_when_all_done``) costs on the cheap torch families.
"""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule
from torch import nn
from torchrl.data import OneHot
from torchrl.envs.utils import step_mdp

from metadreamer_rl import keys
from metadreamer_rl.families import CartPoleEnv, MetaEnv, Navigation2DEnv

# A sibling in benchmarks/: the report's group name.
from report import ROLLOUT_GROUP

NUM_TASKS = 16  # meta-test's held-out tasks per batch in the tests and the demo
ROUNDS, WARMUP_ROUNDS = 20, 2
FAMILIES = [
    pytest.param(Navigation2DEnv, id="navigation2d"),
    pytest.param(CartPoleEnv, id="cartpole"),
]


class _LinearPolicy(nn.Module):
    """A fixed linear map of the observation to an action of the env's action spec."""

    def __init__(self, env: MetaEnv) -> None:
        super().__init__()
        torch.manual_seed(0)
        spec = env.action_spec
        self.one_hot = isinstance(spec, OneHot)
        self.linear = nn.Linear(env.observation_spec[keys.OBSERVATION].shape[-1], spec.shape[-1])

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        out = self.linear(observation)
        if self.one_hot:
            return nn.functional.one_hot(out.argmax(-1), out.shape[-1]).to(torch.long)
        return torch.tanh(out)


def _policy(env: MetaEnv) -> TensorDictModule:
    return TensorDictModule(_LinearPolicy(env), [keys.OBSERVATION], [keys.ACTION])


def _masked_sum(reward: torch.Tensor, done: torch.Tensor) -> torch.Tensor:
    """Returns ``[B]`` of rewards ``[B, T]``: each row's steps up to its first done."""
    counting = torch.ones(reward.shape[0], dtype=torch.bool)
    total = torch.zeros(reward.shape[0])
    for t in range(reward.shape[1]):
        total += torch.where(counting, reward[:, t], 0.0)
        counting = counting & ~done[:, t]
    return total


def _rollout_episode(env: MetaEnv, policy: TensorDictModule) -> torch.Tensor:
    with torch.no_grad():
        rollout = env.rollout(env.horizon, policy, break_when_all_done=True)
    reward = rollout.get((keys.NEXT, keys.REWARD)).squeeze(-1)
    return _masked_sum(reward, rollout.get((keys.NEXT, keys.DONE)).squeeze(-1))


def _hand_loop_episode(env: MetaEnv, policy: TensorDictModule) -> torch.Tensor:
    total = torch.zeros(env.batch_size[0])
    counting = torch.ones(env.batch_size[0], dtype=torch.bool)
    with torch.no_grad():
        td: TensorDictBase = env.reset()
        for _ in range(env.horizon):
            td = env.step(policy(td))
            total += torch.where(counting, td.get((keys.NEXT, keys.REWARD)).squeeze(-1), 0.0)
            counting = counting & ~td.get((keys.NEXT, keys.DONE)).squeeze(-1)
            if not counting.any():
                break
            td = step_mdp(td)
    return total


EPISODES = {"hand_loop": _hand_loop_episode, "rollout": _rollout_episode}


def _env(env_cls: type[MetaEnv]) -> MetaEnv:
    return env_cls(env_cls.family.sample_uniform(NUM_TASKS, seed=0), seed=0)


@pytest.mark.parametrize("subject", list(EPISODES))
@pytest.mark.parametrize("env_cls", FAMILIES)
def test_episode_rollout(benchmark, env_cls: type[MetaEnv], subject: str) -> None:
    env = _env(env_cls)
    policy = _policy(env)
    benchmark.group = ROLLOUT_GROUP
    benchmark.extra_info.update(
        family=env_cls.family.name,
        subject=subject,
        reference=subject == "hand_loop",
        num_tasks=NUM_TASKS,
        horizon=env_cls.horizon,
    )
    benchmark.pedantic(
        EPISODES[subject], args=(env, policy), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )

    # Outside the timing: both loops give every row the same return from the same starts.
    returns = {name: episode(_env(env_cls), policy) for name, episode in EPISODES.items()}
    assert torch.allclose(returns["hand_loop"], returns["rollout"])
