"""CartPole factor speculator: gravity and force magnitude from transitions (for SFI).

The paper reports no SFI error for CartPole; we add one. Finite differences of the velocities
give both accelerations; the cart equation then yields the signed force, and the pole equation,
linear in gravity, gives gravity by least squares over the transitions (weighted by sin(theta)
so upright states, which carry no information about gravity, count little).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.cartpole.physics import (
    LENGTH,
    MASSPOLE,
    POLEMASS_LENGTH,
    TAU,
    TOTAL_MASS,
    push_direction,
)

__all__ = ["speculate_gravity_and_force"]


def speculate_gravity_and_force(transitions: TensorDictBase) -> torch.Tensor:
    """Gravity and force magnitude ``[..., 2]`` of each task from its transitions ``[..., T]``.

    Reads ``"observation"``, ``"action"`` (one-hot) and ``("next", "observation")``. Exact (up to
    float rounding) on noise-free transitions of the Euler-integrated env.
    """
    state = transitions.get(keys.OBSERVATION).double()
    next_state = transitions.get((keys.NEXT, keys.OBSERVATION)).double()
    direction = push_direction(transitions.get(keys.ACTION)).double()  # [..., T, 1]
    x_acc = (next_state[..., 1:2] - state[..., 1:2]) / TAU
    theta_acc = (next_state[..., 3:4] - state[..., 3:4]) / TAU
    theta, theta_dot = state[..., 2:3], state[..., 3:4]
    cos, sin = torch.cos(theta), torch.sin(theta)
    # Cart equation: x_acc = temp - ml * theta_acc * cos / M  =>  temp, then the signed force.
    temp = x_acc + POLEMASS_LENGTH * theta_acc * cos / TOTAL_MASS
    force = TOTAL_MASS * temp - POLEMASS_LENGTH * theta_dot.square() * sin
    force_mag = (force * direction).mean(dim=-2)  # [..., 1]
    # Pole equation: gravity * sin = theta_acc * l (4/3 - m cos^2 / M) + cos * temp.
    rhs = theta_acc * LENGTH * (4.0 / 3.0 - MASSPOLE * cos.square() / TOTAL_MASS) + cos * temp
    gravity = (sin * rhs).sum(-2) / sin.square().sum(-2).clamp_min(1e-12)
    return torch.cat([gravity, force_mag], dim=-1).float()
