"""Pick-Place factor speculator: the goal's x from transitions that placed the object (for SFI).

The goal enters only the reward, and there through terms that also need the gripper pads'
positions, which the observation lacks, so the reward cannot be inverted in general. Meta-World
pays exactly 10 while the object lies within 5 cm of the goal, and at most 7 otherwise; on those
transitions the object's x is the goal's x to within 5 cm. Where a task has none, its estimate
is NaN: its transitions say nothing reliable about the goal.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys

__all__ = ["PLACED_REWARD", "speculate_goal_x"]

# Between the largest reward short of placement (7) and the placement reward (10).
PLACED_REWARD = 8.5
_OBJECT_X = 4  # observation slot of the object's x


def speculate_goal_x(transitions: TensorDictBase) -> torch.Tensor:
    """Goal x ``[..., 1]`` of each task from its transitions ``[..., T]``; NaN where none placed.

    Reads ``("next", "observation")`` and ``("next", "reward")``: the mean object x over the
    transitions rewarded as placed.
    """
    reward = transitions.get((keys.NEXT, keys.REWARD))[..., 0]
    object_x = transitions.get((keys.NEXT, keys.OBSERVATION))[..., _OBJECT_X]
    placed = (reward >= PLACED_REWARD).to(object_x.dtype)
    count = placed.sum(-1)
    mean = (object_x * placed).sum(-1) / count.clamp_min(1)
    return torch.where(count > 0, mean, math.nan).unsqueeze(-1)
