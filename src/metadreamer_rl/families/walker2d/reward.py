"""The walker's health rule and the paper's goal-velocity reward.

The appendix names three terms, a health bonus ``R_health``, ``R_v = (v - v_goal)^2`` and
``R_c = F_t^2 + F_l^2 + F_f^2`` (over both legs), without signs or weights. ``R_v`` and ``R_c``
are costs by their description (reach the desired speed, use little torque), so

    ``r = w_h * healthy - w_v * (v - v_goal)^2 - w_c * ||a||^2``,

with ``w_h = 10`` (paid only while healthy, as in v5), Walker2d-v5's ``w_c = 1e-3`` and
``w_v = 1``. ``w_h > w_v * max|v_goal|^2`` keeps a surviving step worth more than none on every
task, so falling early never pays (the constant's comment in `task` says why it matters).
``v`` is v5's forward velocity: the root's x displacement over the env step / dt.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.walker2d.task import WALKER2D

__all__ = ["goal_velocity_reward", "is_healthy"]

_C = WALKER2D.constants


def is_healthy(observation: torch.Tensor) -> torch.Tensor:
    """Walker2d-v5's rule: torso height and angle strictly inside their ranges, ``[..., 1]``.

    Reads the observation's first two entries, the torso height z and angle. The env judges
    its float32 observation (the rule imagined rollouts use too); gymnasium judges float64
    qpos, so the two can disagree only within float32 rounding of a limit.
    """
    z, angle = observation[..., 0:1], observation[..., 1:2]
    return (
        (z > _C["healthy_z_low"])
        & (z < _C["healthy_z_high"])
        & (angle > _C["healthy_angle_low"])
        & (angle < _C["healthy_angle_high"])
    )


def goal_velocity_reward(
    velocity: torch.Tensor, action: torch.Tensor, healthy: torch.Tensor, v_goal: torch.Tensor
) -> torch.Tensor:
    """The reward ``[..., 1]`` (see the module doc).

    ``velocity``, ``healthy`` and ``v_goal`` are ``[..., 1]``, ``action`` ``[..., 6]``.
    """
    ctrl = action.to(velocity.dtype).square().sum(-1, keepdim=True)
    return (
        _C["healthy_reward"] * healthy.to(velocity.dtype)
        - _C["velocity_weight"] * (velocity - v_goal.to(velocity.dtype)).square()
        - _C["ctrl_cost_weight"] * ctrl
    )
