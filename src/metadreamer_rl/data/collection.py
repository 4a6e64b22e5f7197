"""Collecting real transitions of a task set with an exploration policy.

One batched env holds every (task, rollout) pair, so a whole task set is collected in one
`rollout` call with no Python loop over tasks.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.envs import InitTracker, TransformedEnv

from metadreamer_rl.data.exploration import ExplorationKind, make_exploration_policy
from metadreamer_rl.families import get_env_class
from metadreamer_rl.tasks import TaskSet

__all__ = ["collect_transitions"]


def collect_transitions(
    tasks: TaskSet,
    *,
    rollouts_per_task: int = 1,
    steps: int | None = None,
    policy: TensorDictModuleBase | ExplorationKind = "random",
    seed: int = 0,
    device: torch.device | str = "cpu",
) -> TensorDictBase:
    """Steps ``rollouts_per_task`` copies of every task for ``steps`` steps.

    Episodes that end are reset in place, so every row holds exactly ``steps`` transitions.

    Args:
        tasks: the tasks to collect.
        rollouts_per_task: parallel rollouts of each task (rows of the batched env).
        steps: steps per rollout; defaults to the family's horizon.
        policy: any TorchRL policy reading ``"observation"``, or the name of an exploration
            policy (see `make_exploration_policy`).
        seed: seeds the env and torch's global generator (which exploration noise draws from).
        device: where the env runs.

    Returns:
        Transitions ``[N * rollouts_per_task, steps]``, rows grouped task by task.
    """
    for name, value in (("rollouts_per_task", rollouts_per_task), ("steps", steps)):
        positive = isinstance(value, int) and not isinstance(value, bool) and value >= 1
        if value is not None and not positive:
            raise ValueError(f"{name} must be a positive integer, got {value!r}")
    env_class = get_env_class(tasks.family.name)
    base = env_class(
        tasks.factors.repeat_interleave(rollouts_per_task, dim=0),
        task_ids=tasks.task_ids.repeat_interleave(rollouts_per_task),
        allow_extrapolation=tasks.allow_extrapolation,
        device=device,
        seed=seed,
    )
    env = TransformedEnv(base, InitTracker())  # marks episode starts, for stateful policies
    if isinstance(policy, str):
        policy = make_exploration_policy(base.action_spec, policy)
    torch.manual_seed(seed)
    steps = base.horizon if steps is None else steps
    return env.rollout(steps, policy=policy, break_when_any_done=False)
