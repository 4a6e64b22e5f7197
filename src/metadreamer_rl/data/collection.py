"""Collecting real transitions of a task set with an exploration policy.

One batched env holds every (task, rollout) pair, so a whole task set is collected in one
`rollout` call with no Python loop over tasks. Where stepping the env is expensive (MuJoCo's
Walker-2D and Pick-Place step one simulator per row), ``workers > 1`` splits the tasks over
that many processes through TorchRL's `MultiSyncCollector`.
"""

from __future__ import annotations

from functools import partial

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torchrl.collectors import MultiSyncCollector
from torchrl.envs import EnvBase, InitTracker, TransformedEnv

from metadreamer_rl.config import check_positive_int
from metadreamer_rl.data.exploration import ExplorationKind, make_exploration_policy
from metadreamer_rl.families import get_env_class
from metadreamer_rl.tasks import TaskSet

__all__ = ["collect_transitions", "seeded_worker_env", "split_tasks"]


def _collection_env(
    tasks: TaskSet, rollouts_per_task: int, seed: int, device: torch.device | str
) -> TransformedEnv:
    """The batched env of every (task, rollout) pair, rows grouped task by task."""
    env_class = get_env_class(tasks.family.name)
    base = env_class(
        tasks.factors.repeat_interleave(rollouts_per_task, dim=0),
        task_ids=tasks.task_ids.repeat_interleave(rollouts_per_task),
        allow_extrapolation=tasks.allow_extrapolation,
        device=device,
        seed=seed,
    )
    return TransformedEnv(base, InitTracker())  # marks episode starts, for stateful policies


def seeded_worker_env(
    tasks: TaskSet, rollouts_per_task: int, seed: int, device: torch.device | str
) -> EnvBase:
    """A worker process's env of ``tasks``; it seeds torch there too (the policy's noise).

    Rows as in `collect_transitions`, with TorchRL's `InitTracker`; pass it to a
    `MultiSyncCollector` as ``partial(seeded_worker_env, tasks, rollouts, seed, device)``.
    """
    torch.manual_seed(seed)  # the exploration noise the worker draws
    return _collection_env(tasks, rollouts_per_task, seed, device)


def split_tasks(tasks: TaskSet, parts: int) -> list[TaskSet]:
    """``tasks`` in at most ``parts`` contiguous, non-empty slices of near-equal size."""
    check_positive_int("parts", parts)
    slices = [tasks[index] for index in torch.arange(len(tasks)).tensor_split(parts)]
    return [part for part in slices if len(part) > 0]


def collect_transitions(
    tasks: TaskSet,
    *,
    rollouts_per_task: int = 1,
    steps: int | None = None,
    policy: TensorDictModuleBase | ExplorationKind = "random",
    seed: int = 0,
    device: torch.device | str = "cpu",
    workers: int = 1,
    family_action_weights: bool = True,
) -> TensorDictBase:
    """Steps ``rollouts_per_task`` copies of every task for ``steps`` steps.

    Episodes that end are reset in place, so every row holds exactly ``steps`` transitions.

    Args:
        tasks: the tasks to collect.
        rollouts_per_task: parallel rollouts of each task (rows of the batched env).
        steps: steps per rollout; defaults to the family's horizon.
        policy: any TorchRL policy reading ``"observation"``, or the name of an exploration
            policy (see `make_exploration_policy`; with the family's
            `MetaEnv.exploration_action_weights`).
        seed: seeds the env and torch's global generator (which exploration noise draws from).
        device: where the env runs.
        workers: processes to collect in (at most one per task). With ``workers = W > 1`` the
            tasks are split into W contiguous parts, part ``i`` collected by its own process
            (TorchRL's `MultiSyncCollector`) with its env and torch seeded by ``seed + i``.
            The data are a function of the seed and W, but not the one-process data: the
            collector's trial call of the policy shifts each worker's noise by one step.
        family_action_weights: an exploration policy draws discrete actions with the
            family's `MetaEnv.exploration_action_weights` (False: uniformly). The weights
            shape context data; data a policy learns from may want every action as often.

    Returns:
        Transitions ``[N * rollouts_per_task, steps]``, rows grouped task by task.
    """
    check_positive_int("rollouts_per_task", rollouts_per_task)
    if steps is not None:
        check_positive_int("steps", steps)
    check_positive_int("workers", workers)
    if len(tasks) == 0:
        raise ValueError("collect_transitions needs at least one task, got none")
    env_class = get_env_class(tasks.family.name)
    steps = env_class.horizon if steps is None else steps
    weights = env_class.exploration_action_weights if family_action_weights else None
    explore = partial(make_exploration_policy, action_weights=weights)
    if workers == 1:
        env = _collection_env(tasks, rollouts_per_task, seed, device)
        if isinstance(policy, str):
            policy = explore(env.base_env.action_spec, policy)
        torch.manual_seed(seed)
        return env.rollout(steps, policy=policy, break_when_any_done=False)
    parts = split_tasks(tasks, workers)
    rows = [len(part) * rollouts_per_task for part in parts]
    policies: dict[str, object] = {"policy": policy}
    if isinstance(policy, str):
        # An exploration policy draws one action per row, so each worker builds one of its
        # own batch size, from a one-row env's action spec expanded to its rows.
        spec = _collection_env(tasks[:1], 1, seed, device).base_env.action_spec[0]
        policies = {
            "policy_factory": [partial(explore, spec.expand(n, *spec.shape), policy) for n in rows]
        }
    collector = MultiSyncCollector(
        [
            partial(seeded_worker_env, part, rollouts_per_task, seed + i, device)
            for i, part in enumerate(parts)
        ],
        **policies,
        frames_per_batch=[n * steps for n in rows],
        total_frames=sum(rows) * steps,
        cat_results=0,  # the workers' rows, one after the other: [N * R, steps]
    )
    try:
        batch = next(iter(collector))
    finally:
        collector.shutdown()
    return batch.exclude("collector")
