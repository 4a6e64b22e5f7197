"""Navigation-2D physics: position integration and the goal-distance reward.

The env and the physics-informed decoder both call these functions, so the law is written once.
"""

from __future__ import annotations

import torch
from torch import nn

from metadreamer_rl.families.navigation2d.task import NAVIGATION2D

__all__ = ["GoalDistanceReward", "Navigation2DPhysics", "goal_reward", "integrate_position"]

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


class GoalDistanceReward(nn.Module):
    """The physics-informed reward model: ``r = -||s' - g(z)||`` with an affine goal ``g(z)``.

    The reward's form is known; only the goal is task-dependent, and it is read from the latent
    by one linear layer. An affine read-out makes the goal a linear function of z, so a latent
    interpolated between two tasks' latents decodes to the goal between theirs.
    """

    def __init__(self, latent_dim: int, hidden_dim: int | None = None) -> None:
        super().__init__()
        del hidden_dim  # an affine map has no hidden layer
        self.goal = nn.Linear(latent_dim, 2)
        low, high = NAVIGATION2D.low(), NAVIGATION2D.high()
        with torch.no_grad():  # start at the centre of the goal range
            self.goal.bias.copy_((low + high) / 2)

    def forward(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        next_observation: torch.Tensor,
        latent: torch.Tensor,
    ) -> torch.Tensor:
        """Reward ``[..., 1]``."""
        offset = next_observation - self.goal(latent)
        # The small constant keeps the gradient finite where the goal is reached exactly.
        return -(offset.square().sum(-1, keepdim=True) + 1e-8).sqrt()
