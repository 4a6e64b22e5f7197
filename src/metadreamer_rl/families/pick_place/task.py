"""The Pick-Place task family: Meta-World's pick-place-v3 with the goal's x position as the factor.

Appendix A of the paper: "the same MDP configuration" as Meta-World, tasks differing in the goal
position x in [-0.3, 0.3], and, unlike Meta-World's MT1, the goal hidden from the observation.
The paper varies x only; the goal's y and z stay at Meta-World's un-randomised goal
``(0.1, 0.8, 0.2)``. The paper gives no horizon for this family, so Meta-World's
``max_path_length`` (500) is used.
"""

from __future__ import annotations

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily

__all__ = ["PICK_PLACE"]

# The hand's (mocap's) reach along x in pick-place-v3; a goal beyond it cannot be reached.
HAND_X_LIMIT = 0.5

PICK_PLACE = TaskFamily(
    name="pick_place",
    factors=(
        GenerativeFactor(
            "x_goal",
            -0.3,
            0.3,
            "m",
            "goal x coordinate on Meta-World's table",
            physical_low=-HAND_X_LIMIT,
            physical_high=HAND_X_LIMIT,
        ),
    ),
    constants={
        "goal_y": 0.8,
        "goal_z": 0.2,
        # Meta-World's fixed object start (its init_config) and its randomisation box.
        "object_x": 0.0,
        "object_y": 0.6,
        "object_z": 0.02,
        "object_x_low": -0.1,
        "object_x_high": 0.1,
        "object_y_low": 0.6,
        "object_y_high": 0.7,
        # Random object starts stay below this y: then no goal on the line y = 0.8 lies within
        # the minimum distance below, whatever its x, so no draw is rejected and the start
        # state carries no information about the goal.
        "random_object_y_high": 0.64,
        # Meta-World's reset loops until the object lies this far (xy) from the goal; with a
        # fixed goal that loop never ends (start.py guards it).
        "min_object_goal_distance": 0.15,
        "horizon": 500,
    },
)
