"""How well a Walker-2D policy tracks its goal velocity, from its meta-test episodes.

The targets of the oracle study: after a start-up of `SETTLE_STEPS` steps the torso's forward
velocity stays within 0.5 m/s of v_goal on average, and episodes last at least `LONG_EPISODE`
steps (of 1000) on at least 80% of the tasks. v is the observation's root x velocity
(``qvel[0]``, clipped to +/-10 m/s as v5 clips it), read at the end of each step.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.base import counted_steps
from metadreamer_rl.families.walker2d.speculate import VELOCITY_INDEX

__all__ = ["LONG_EPISODE", "SETTLE_STEPS", "velocity_tracking"]

SETTLE_STEPS = 100
"""Steps left out before the tracking error counts (getting up to speed)."""
LONG_EPISODE = 900
"""Episodes at least this long count as survived."""


def velocity_tracking(episode: TensorDictBase, v_goal: torch.Tensor) -> dict[str, float | None]:
    """Tracking error and survival of one episode per task.

    Args:
        episode: a rollout ``[N, T]`` with ``("next", "observation")`` and ``("next", "done")``;
            steps after a row's end are ignored.
        v_goal: each row's goal velocity, ``[N]``.

    Returns:
        ``velocity_error``: mean over the tasks that got past `SETTLE_STEPS` of their mean
        ``|v - v_goal|`` from then on (None if none did); ``settled_share``: the share of tasks
        that did; ``long_episode_share``: the share whose episode lasted `LONG_EPISODE` steps.
    """
    velocity = episode.get((keys.NEXT, keys.OBSERVATION))[..., VELOCITY_INDEX].double()
    done = episode.get((keys.NEXT, keys.DONE))[..., 0]
    if velocity.shape != done.shape or velocity.shape[0] != len(v_goal):
        raise ValueError(
            f"episode [N, T] and v_goal [N] disagree: {tuple(velocity.shape)} and "
            f"{tuple(v_goal.shape)}"
        )
    counting = counted_steps(done)
    length = counting.sum(1)
    steps = torch.arange(done.shape[1], device=done.device)
    settled = counting & (steps >= SETTLE_STEPS)
    error = (velocity - v_goal.double()[:, None]).abs()
    has = settled.sum(1) > 0
    per_task = (error * settled).sum(1)[has] / settled.sum(1)[has]
    return {
        "velocity_error": float(per_task.mean()) if bool(has.any()) else None,
        "settled_share": float(has.double().mean()),
        "long_episode_share": float((length >= LONG_EPISODE).double().mean()),
    }
