"""The Walker-2D task family: gymnasium's MuJoCo walker with task-specific gravity and goal speed.

Appendix A of the paper: gravity in [0.1, 2] x 9.8 m/s^2 and a desired velocity v_goal in
[-3, 3] m/s (positive forward). The MDP is otherwise Walker2d-v5's (dynamics, observation,
start states, healthy conditions). The paper gives no horizon; we use gymnasium's 1000 steps.
"""

from __future__ import annotations

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["EARTH_GRAVITY", "WALKER2D"]

# The unit of the paper's gravity range. The single-task default is MuJoCo's own 9.81, so that a
# default task is exactly gymnasium's Walker2d-v5 dynamics.
EARTH_GRAVITY = 9.8

WALKER2D = TaskFamily(
    name="walker2d",
    factors=(
        GenerativeFactor(
            "gravity",
            0.1 * EARTH_GRAVITY,
            2.0 * EARTH_GRAVITY,
            "m/s^2",
            "magnitude of the downward gravitational acceleration",
            physical_low=0.01 * EARTH_GRAVITY,
            physical_high=10 * EARTH_GRAVITY,
            default=9.81,
        ),
        GenerativeFactor(
            "v_goal",
            -3.0,
            3.0,
            "m/s",
            "desired forward velocity of the torso (negative: backward)",
            physical_low=-10.0,
            physical_high=10.0,
        ),
    ),
    constants={
        # Walker2d-v5's settings.
        "frame_skip": 4,
        "healthy_z_low": 0.8,
        "healthy_z_high": 2.0,
        "healthy_angle_low": -1.0,
        "healthy_angle_high": 1.0,
        "reset_noise_scale": 5e-3,
        "velocity_clip": 10.0,
        # Reward weights: the paper names the three terms but gives no weights. Control cost:
        # Walker2d-v5's weight; velocity: a unit weight. The healthy bonus keeps alive ahead of
        # dead on every task: healthy_reward > velocity_weight * max|v_goal|^2 (= 9 here), so a
        # walker standing still earns more per step than it gives up by falling, and no policy
        # gains by dying early (v5's own bonus of 1 paid a stand 1 - v_goal^2 per step, negative
        # on two thirds of the task box, and made a 6-step fall the best return there).
        "healthy_reward": 10.0,
        "velocity_weight": 1.0,
        "ctrl_cost_weight": 1e-3,
        "horizon": 1000,
    },
)
