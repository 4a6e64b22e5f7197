"""Meta-World's success of a pick-place step, and the ML1 success of an episode.

A step succeeds when the object lies within `SUCCESS_DISTANCE` of the goal (Meta-World's
``evaluate_state``: ``success = obj_to_target <= 0.07``); an episode succeeds when any of its
steps does (the ML1 convention). The object's position is in the observation (slots 4-6); the
goal is the task's (its x, Meta-World's fixed y and z).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.base import counted_steps
from metadreamer_rl.families.pick_place.task import PICK_PLACE

__all__ = ["SUCCESS_DISTANCE", "episode_success", "step_success"]

SUCCESS_DISTANCE = 0.07
"""Meta-World pick-place-v3's success radius around the goal (m)."""
_OBJECT = slice(4, 7)  # observation slots of the object's (x, y, z)
_C = PICK_PLACE.constants


def step_success(observation: torch.Tensor, x_goal: torch.Tensor) -> torch.Tensor:
    """Whether each observation's object lies within the success radius of its goal.

    ``observation`` ``[..., 39]``, ``x_goal`` broadcastable to ``observation[..., 0]``.
    """
    obj = observation[..., _OBJECT].double()
    goal = torch.stack(
        torch.broadcast_tensors(
            x_goal.double(),
            torch.tensor(_C["goal_y"], dtype=torch.float64),
            torch.tensor(_C["goal_z"], dtype=torch.float64),
        ),
        dim=-1,
    ).to(obj.device)
    return (obj - goal).norm(dim=-1) <= SUCCESS_DISTANCE


def episode_success(episode: TensorDictBase, x_goal: torch.Tensor) -> torch.Tensor:
    """``[N]`` bool: whether each row's episode succeeded at any step up to its end.

    ``episode``: a rollout ``[N, T]`` with ``("next", "observation")`` and ``("next", "done")``
    (steps after a row's end are ignored); ``x_goal`` ``[N]``.
    """
    observation = episode.get((keys.NEXT, keys.OBSERVATION))
    done = episode.get((keys.NEXT, keys.DONE))[..., 0]
    if observation.shape[0] != len(x_goal):
        raise ValueError(
            f"episode [N, T] and x_goal [N] disagree: {tuple(observation.shape[:2])} and "
            f"{tuple(x_goal.shape)}"
        )
    return (step_success(observation, x_goal[:, None]) & counted_steps(done)).any(1)
