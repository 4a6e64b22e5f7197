"""The batched point-robot meta-environment (one goal per batch row)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec

from metadreamer_rl.families.base import MetaEnv, never_terminal
from metadreamer_rl.families.navigation2d.physics import goal_reward
from metadreamer_rl.families.navigation2d.speculate import speculate_goal
from metadreamer_rl.families.point_robot.defaults import RUN_DEFAULTS
from metadreamer_rl.families.point_robot.task import (
    GOAL_HALF_WIDTH,
    HORIZON,
    MAX_STEP,
    POINT_ROBOT,
    REACH,
    oyster_splits,
)

__all__ = ["PointRobotEnv", "PointRobotPhysics"]


class PointRobotPhysics:
    """The whole transition, ``s' = s + a``, is known: the goal enters only the reward."""

    num_params = 0
    param_scale = ()

    def __call__(
        self, state: torch.Tensor, action: torch.Tensor, params: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Next positions ``[..., 2]``."""
        return state + action


class PointRobotEnv(MetaEnv):
    """oyster's point robot (see `metadreamer_rl.families.point_robot.task`), batched.

    Observation: position ``[B, 2]``. Action: a displacement ``[B, 2]`` in [-0.1, 0.1]^2.
    Reward: ``-||s' - goal||``. Episodes start uniformly in [-1, 1]^2 and end at step 20.

    Example:
        >>> from metadreamer_rl.families.point_robot import POINT_ROBOT, PointRobotEnv
        >>> env = PointRobotEnv(POINT_ROBOT.sample_uniform(80, seed=0), seed=0)
        >>> env.rollout(20).shape
        torch.Size([80, 20])
    """

    family = POINT_ROBOT
    state_dim = 2
    action_dim = 2
    horizon = HORIZON
    benchmark_splits = staticmethod(oyster_splits)
    run_defaults = RUN_DEFAULTS

    def _make_observation_spec(self) -> TensorSpec:
        return Bounded(-REACH, REACH, shape=(*self.batch_size, 2), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-MAX_STEP, MAX_STEP, shape=(*self.batch_size, 2), device=self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        u = torch.rand(num, 2, generator=self._generator, device=self.device)
        return GOAL_HALF_WIDTH * (2 * u - 1)

    def _transition(self, state, action, factors) -> torch.Tensor:
        return PointRobotPhysics()(state, action)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return goal_reward(next_state, factors)

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """The point robot never terminates: episodes end at the horizon."""
        return never_terminal(observation)

    @classmethod
    def physics_prior(cls) -> PointRobotPhysics:
        """The transition, all of it known."""
        return PointRobotPhysics()

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """The goal ``[..., 2]`` by least squares on the rewarded distances, as Navigation-2D's."""
        return speculate_goal(transitions)
