"""The batched Navigation-2D meta-environment (one goal per batch row)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec

from metadreamer_rl.families.base import MetaEnv, never_terminal
from metadreamer_rl.families.navigation2d.defaults import RUN_DEFAULTS
from metadreamer_rl.families.navigation2d.physics import (
    HALF_WIDTH,
    GoalDistanceReward,
    Navigation2DPhysics,
    goal_reward,
    integrate_position,
)
from metadreamer_rl.families.navigation2d.speculate import speculate_goal
from metadreamer_rl.families.navigation2d.task import NAVIGATION2D

__all__ = ["Navigation2DEnv"]


class Navigation2DEnv(MetaEnv):
    """Point-agent navigation to task-specific goals, batched over tasks.

    Observation: position ``[B, 2]`` in [-4, 4]^2. Action: velocity ``[B, 2]`` in [-1, 1]^2.
    Reward: ``-||p' - goal||`` at the reached position. Episodes start at the origin (as in MAML
    and PEARL), or uniformly within ``init_noise`` of it, and end only at the horizon (100).

    Example:
        >>> from metadreamer_rl.families.navigation2d import NAVIGATION2D, Navigation2DEnv
        >>> env = Navigation2DEnv(NAVIGATION2D.grid([4, 2]), seed=0)
        >>> env.rollout(5).shape
        torch.Size([8, 5])
    """

    family = NAVIGATION2D
    state_dim = 2
    action_dim = 2
    horizon = int(NAVIGATION2D.constants["horizon"])
    run_defaults = RUN_DEFAULTS
    analysis = "metadreamer_rl.families.navigation2d.analysis"

    def __init__(self, tasks, *, init_noise: float = 0.0, **kwargs) -> None:
        if not 0.0 <= init_noise <= HALF_WIDTH:
            raise ValueError(f"init_noise must lie in [0, {HALF_WIDTH}], got {init_noise}")
        self.init_noise = init_noise
        super().__init__(tasks, **kwargs)

    def _make_observation_spec(self) -> TensorSpec:
        return Bounded(-HALF_WIDTH, HALF_WIDTH, shape=(*self.batch_size, 2), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-1.0, 1.0, shape=(*self.batch_size, 2), device=self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        u = torch.rand(num, 2, generator=self._generator, device=self.device)
        return self.init_noise * (2 * u - 1)

    def _transition(self, state, action, factors) -> torch.Tensor:
        return integrate_position(state, action)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return goal_reward(next_state, factors)

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Navigation-2D never terminates early: episodes end at the horizon."""
        return never_terminal(observation)

    @classmethod
    def physics_prior(cls) -> Navigation2DPhysics:
        """Position integration, the known part of the transition."""
        return Navigation2DPhysics()

    @classmethod
    def reward_model(cls, latent_dim: int, hidden_dim: int) -> GoalDistanceReward:
        """The goal-distance reward with the goal read from z (`GoalDistanceReward`)."""
        return GoalDistanceReward(latent_dim)

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Goal ``[..., 2]`` from transitions ``[..., T]`` (see `speculate_goal`)."""
        return speculate_goal(transitions)
