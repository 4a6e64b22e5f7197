"""Navigation-2D factor speculator: the goal recovered from rewarded transitions (for SFI).

Each transition says the goal lies at distance ``-r`` from the reached position, a circle.
Expanding ``||p - g||^2 = r^2`` gives ``-2 p.g + ||g||^2 = r^2 - ||p||^2``, linear in
``(g, ||g||^2)``, so three or more non-collinear positions determine the goal by least squares.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys

__all__ = ["speculate_goal"]


def speculate_goal(transitions: TensorDictBase) -> torch.Tensor:
    """Least-squares goal of each task from its transitions.

    Args:
        transitions: batch ``[..., T]`` (T transitions per task) with ``("next", "observation")``
            and ``("next", "reward")``.

    Returns:
        The goal ``[..., 2]``.
    """
    position = transitions.get((keys.NEXT, keys.OBSERVATION)).double()  # [..., T, 2]
    reward = transitions.get((keys.NEXT, keys.REWARD)).double()  # [..., T, 1]
    if position.shape[-2] < 3:
        raise ValueError(f"need at least 3 transitions per task, got {position.shape[-2]}")
    design = torch.cat([-2 * position, torch.ones_like(reward)], dim=-1)  # [..., T, 3]
    target = reward.square() - position.square().sum(-1, keepdim=True)  # [..., T, 1]
    solution = torch.linalg.lstsq(design, target).solution  # [..., 3, 1]
    return solution[..., :2, 0].float()
