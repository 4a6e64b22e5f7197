"""Navigation-2D physics: position integration and the goal-distance reward.

The env and the physics-informed decoder both call these functions, so the law is written once.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.navigation2d.task import NAVIGATION2D

__all__ = ["Navigation2DPhysics", "goal_reward", "integrate_position"]

DT = NAVIGATION2D.constants["dt"]
HALF_WIDTH = NAVIGATION2D.constants["arena_half_width"]


def integrate_position(position: torch.Tensor, velocity: torch.Tensor) -> torch.Tensor:
    """``p' = clip(p + dt * v, -4, 4)``, elementwise over ``[..., 2]``."""
    return (position + DT * velocity).clamp(-HALF_WIDTH, HALF_WIDTH)


def goal_reward(position: torch.Tensor, goal: torch.Tensor) -> torch.Tensor:
    """``-||p - goal||``, shape ``[..., 1]``."""
    return -torch.linalg.vector_norm(position - goal, dim=-1, keepdim=True)


class Navigation2DPhysics:
    """The whole Navigation-2D transition is known: the goal only enters the reward.

    It therefore needs no task-dependent parameters (``num_params = 0``).
    """

    num_params = 0
    param_scale = ()

    def __call__(
        self, state: torch.Tensor, action: torch.Tensor, params: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Next position for positions ``[..., 2]`` and velocities ``[..., 2]``."""
        return integrate_position(state, action)
