"""Two families a user might write, defined here and not in the package (issue 43's test families).

Both reuse Navigation-2D's arena and start at the origin; neither sets ``run_defaults`` or gives
a reward model, so a run on them gets the library's defaults only.

* ``test_polar_goal``: Navigation-2D's dynamics, the goal given by a bearing and a distance
  instead of its coordinates. Its transition is Navigation-2D's, so it lends that physics prior.
* ``test_steer_gain``: a fixed goal, the dynamics vary: the commanded velocity is turned by a
  steering offset and scaled by a gain before it moves the point. No physics prior.

Importing the module registers them (`register_family`), so ``--family-module`` of the reports
commands, or ``METADREAMER_RL_FAMILY_MODULES``, makes them known by name.
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from torchrl.data import Bounded, TensorSpec

from metadreamer_rl import keys
from metadreamer_rl.families import MetaEnv, register_family
from metadreamer_rl.families.base import never_terminal
from metadreamer_rl.families.navigation2d.physics import (
    DT,
    HALF_WIDTH,
    Navigation2DPhysics,
    goal_reward,
    integrate_position,
)
from metadreamer_rl.families.navigation2d.speculate import speculate_goal
from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["POLAR_GOAL", "STEER_GAIN", "STEER_GOAL", "PolarGoalEnv", "SteerGainEnv"]

HORIZON = 100

POLAR_GOAL = TaskFamily(
    name="test_polar_goal",
    factors=(
        GenerativeFactor(
            "bearing",
            0.0,
            math.pi,
            "rad",
            "direction of the goal from the start",
            physical_low=-math.pi,
            physical_high=2 * math.pi,
        ),
        GenerativeFactor(
            "distance",
            1.0,
            2.5,
            "m",
            "how far the goal is from the start",
            physical_low=0.0,
            physical_high=HALF_WIDTH,
        ),
    ),
    constants={"horizon": HORIZON},
)

STEER_GAIN = TaskFamily(
    name="test_steer_gain",
    factors=(
        GenerativeFactor(
            "steer",
            -2.4,
            2.4,
            "rad",
            "angle the commanded velocity is turned by",
            physical_low=-math.pi,
            physical_high=math.pi,
        ),
        GenerativeFactor(
            "gain",
            0.5,
            1.5,
            "",
            "factor the commanded speed is scaled by",
            physical_low=0.05,
            physical_high=3.0,
        ),
    ),
    constants={"horizon": HORIZON},
)
STEER_GOAL = (1.5, 1.5)


class _ArenaEnv(MetaEnv):
    """Navigation-2D's arena: position in [-4, 4]^2, velocity action in [-1, 1]^2."""

    state_dim = 2
    action_dim = 2
    horizon = HORIZON

    def _make_observation_spec(self) -> TensorSpec:
        return Bounded(-HALF_WIDTH, HALF_WIDTH, shape=(*self.batch_size, 2), device=self.device)

    def _make_action_spec(self) -> TensorSpec:
        return Bounded(-1.0, 1.0, shape=(*self.batch_size, 2), device=self.device)

    def _initial_state(self, num: int) -> torch.Tensor:
        return torch.zeros(num, 2, device=self.device)

    @classmethod
    def is_terminal(cls, observation: torch.Tensor) -> torch.Tensor:
        """Episodes end at the horizon only."""
        return never_terminal(observation)


class PolarGoalEnv(_ArenaEnv):
    """Reach the goal at ``distance * (cos bearing, sin bearing)``: reward ``-||p' - goal||``."""

    family = POLAR_GOAL

    @staticmethod
    def goal(factors: torch.Tensor) -> torch.Tensor:
        """The goal's coordinates ``[..., 2]`` from (bearing, distance)."""
        bearing, distance = factors.unbind(-1)
        return torch.stack([distance * bearing.cos(), distance * bearing.sin()], dim=-1)

    def _transition(self, state, action, factors) -> torch.Tensor:
        return integrate_position(state, action)

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return goal_reward(next_state, self.goal(factors))

    @classmethod
    def physics_prior(cls) -> Navigation2DPhysics:
        """Navigation-2D's position integration: the transition does not depend on the task."""
        return Navigation2DPhysics()

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Navigation-2D's least-squares goal, in polar form (bearing in [-pi/2, 3pi/2))."""
        goal = speculate_goal(transitions)
        bearing = torch.atan2(goal[..., 1], goal[..., 0])
        bearing = torch.remainder(bearing + math.pi / 2, 2 * math.pi) - math.pi / 2
        return torch.stack([bearing, torch.linalg.vector_norm(goal, dim=-1)], dim=-1)


def steered_velocity(action: torch.Tensor, factors: torch.Tensor) -> torch.Tensor:
    """The velocity ``gain * R(steer) @ action`` that moves the point, ``[..., 2]``."""
    steer, gain = factors.unbind(-1)
    cos, sin = (gain * steer.cos()).unsqueeze(-1), (gain * steer.sin()).unsqueeze(-1)
    vx, vy = action.unbind(-1)
    vx, vy = vx.unsqueeze(-1), vy.unsqueeze(-1)
    return torch.cat([cos * vx - sin * vy, sin * vx + cos * vy], dim=-1)


class SteerGainEnv(_ArenaEnv):
    """Reach the fixed goal `STEER_GOAL` with a turned and scaled velocity command."""

    family = STEER_GAIN

    def _transition(self, state, action, factors) -> torch.Tensor:
        return integrate_position(state, steered_velocity(action, factors))

    def _reward(self, state, action, next_state, factors) -> torch.Tensor:
        return goal_reward(next_state, torch.tensor(STEER_GOAL, device=next_state.device))

    @classmethod
    def speculate_factors(cls, transitions: TensorDictBase) -> torch.Tensor:
        """Steer and gain from the least-squares map of actions to displacements.

        Away from the walls ``(p' - p) / dt = M a`` with ``M = gain * R(steer)``; the steps
        that touched a wall are left out.
        """
        position = transitions.get(keys.OBSERVATION).double()
        reached = transitions.get((keys.NEXT, keys.OBSERVATION)).double()
        action = transitions.get(keys.ACTION).double()
        free = (reached.abs() < HALF_WIDTH - 1e-6).all(-1, keepdim=True).double()
        velocity = (reached - position) / DT
        matrix = torch.linalg.lstsq(action * free, velocity * free).solution  # [..., 2, 2]: M^T
        steer = torch.atan2(matrix[..., 0, 1], matrix[..., 0, 0])
        gain = torch.linalg.det(matrix).abs().sqrt()
        return torch.stack([steer, gain], dim=-1).float()


register_family(PolarGoalEnv)
register_family(SteerGainEnv)
