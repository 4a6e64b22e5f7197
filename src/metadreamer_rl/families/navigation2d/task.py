"""The Navigation-2D task family: a point agent moves to a goal that differs between tasks.

Appendix A of the paper: position in [-4, 4]^2, velocity action in [-1, 1]^2, reward minus the
distance to the goal, horizon 100; the goal is the generative factor.
"""

from __future__ import annotations

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["NAVIGATION2D"]

ARENA_HALF_WIDTH = 4.0

NAVIGATION2D = TaskFamily(
    name="navigation2d",
    factors=(
        GenerativeFactor(
            "x_goal",
            -2.0,
            2.0,
            "m",
            "goal x coordinate",
            physical_low=-ARENA_HALF_WIDTH,
            physical_high=ARENA_HALF_WIDTH,
        ),
        GenerativeFactor(
            "y_goal",
            0.0,
            2.0,
            "m",
            "goal y coordinate",
            physical_low=-ARENA_HALF_WIDTH,
            physical_high=ARENA_HALF_WIDTH,
        ),
    ),
    constants={
        # The paper gives the action as a velocity in [-1, 1] but no step length. We integrate
        # with dt = 0.1 s, which keeps MAML's absolute step (0.1 per axis) and makes the farthest
        # goal (2.8 m away) some 20-30 steps from the start, well inside the 100-step horizon.
        "dt": 0.1,
        "arena_half_width": ARENA_HALF_WIDTH,
        "horizon": 100,
    },
)
