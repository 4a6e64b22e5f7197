"""The CartPole task family: the classic cart-pole with task-specific gravity and push force.

Appendix A of the paper: gravity in [0.1, 2] x 9.8 m/s^2 and force magnitude in [5, 15] N,
two discrete push actions, a shaped reward, horizon 100. All other constants are gymnasium's.
"""

from __future__ import annotations

import math

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["CARTPOLE", "EARTH_GRAVITY"]

EARTH_GRAVITY = 9.8

CARTPOLE = TaskFamily(
    name="cartpole",
    factors=(
        GenerativeFactor(
            "gravity",
            0.1 * EARTH_GRAVITY,
            2.0 * EARTH_GRAVITY,
            "m/s^2",
            "gravitational acceleration on the pole",
            physical_low=0.01 * EARTH_GRAVITY,
            physical_high=10 * EARTH_GRAVITY,
            default=EARTH_GRAVITY,
        ),
        GenerativeFactor(
            "force_mag",
            5.0,
            15.0,
            "N",
            "magnitude of the push on the cart",
            physical_low=0.1,
            physical_high=100.0,
            default=10.0,
        ),
    ),
    constants={
        "masscart": 1.0,
        "masspole": 0.1,
        "length": 0.5,  # half the pole's length, as in gymnasium
        "tau": 0.02,
        "theta_threshold": 12 * 2 * math.pi / 360,
        "x_threshold": 2.4,
        "horizon": 100,
    },
)
