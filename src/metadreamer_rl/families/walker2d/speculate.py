"""Walker-2D factor speculator: v_goal from the rewards of transitions (for SFI).

v_goal enters only the reward. With the health bonus read from the next observation and the
control cost from the action, each transition gives ``(v - v_goal)^2 = q``, so
``v_goal = v +/- sqrt(q)``. The forward velocity ``v`` over the step is not observed (the root
x is not in the observation); under constant acceleration over the step the RK4 integrator
moves the root by ``dt * (v_x + v_x') / 2``, so ``v`` is taken as the mean of the observed
velocities before and after. Of the ``2T`` roots, the estimate is the one with the smallest
summed distance to the nearer root of every transition (a median over transitions, robust to
the steps where the constant-acceleration guess is poor, such as foot impacts). Where the
speed never changes, ``v_goal`` and its mirror image about that speed fit equally well.

Gravity comes from free-flight transitions (`speculate_gravity`), an addition: the paper leaves
gravity out of the Walker-2D SFI error.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.walker2d.gravity import speculate_gravity
from metadreamer_rl.families.walker2d.reward import is_healthy
from metadreamer_rl.families.walker2d.task import WALKER2D

__all__ = ["speculate_goal_velocity", "speculate_walker_factors"]

_C = WALKER2D.constants
VELOCITY_INDEX = 8  # index of the torso's forward velocity in the observation
_VX = VELOCITY_INDEX


def speculate_goal_velocity(transitions: TensorDictBase) -> torch.Tensor:
    """v_goal ``[...]`` of each task from its transitions ``[..., T]``.

    Reads ``"observation"``, ``"action"``, ``("next", "observation")`` and
    ``("next", "reward")``.
    """
    obs = transitions.get(keys.OBSERVATION).double()
    next_obs = transitions.get((keys.NEXT, keys.OBSERVATION)).double()
    action = transitions.get(keys.ACTION).double()
    reward = transitions.get((keys.NEXT, keys.REWARD)).double()[..., 0]  # [..., T]
    velocity = (obs[..., _VX] + next_obs[..., _VX]) / 2
    bonus = _C["healthy_reward"] * is_healthy(next_obs)[..., 0].double()
    ctrl = _C["ctrl_cost_weight"] * action.square().sum(-1)
    # Imagined rewards can exceed the bonus; a negative square is read as a zero one.
    offset = ((bonus - ctrl - reward) / _C["velocity_weight"]).clamp_min(0).sqrt()
    roots = torch.stack([velocity - offset, velocity + offset], dim=-1)  # [..., T, 2]
    candidates = roots.flatten(-2)  # [..., 2T]
    # distance[..., c, t]: from candidate c to the nearer root of transition t.
    distance = (candidates[..., :, None, None] - roots[..., None, :, :]).abs().amin(-1)
    best = distance.sum(-1).argmin(-1, keepdim=True)
    v_goal = candidates.gather(-1, best)[..., 0]
    factor = WALKER2D.factors[1]
    return v_goal.clamp(factor.physical_low, factor.physical_high)


def speculate_walker_factors(transitions: TensorDictBase) -> torch.Tensor:
    """``(gravity, v_goal)`` ``[..., 2]`` of each task from its transitions ``[..., T]``."""
    gravity = speculate_gravity(transitions)
    v_goal = speculate_goal_velocity(transitions)
    return torch.stack([gravity.to(v_goal), v_goal], dim=-1).float()
