"""The point-robot task family, as PEARL's reference code (oyster, ``point_robot.py``) sets it.

Every point is oyster's: goals uniform in [-1, 1]^2, starts uniform in [-1, 1]^2 (a fresh draw
every episode), position control ``s' = s + a`` with actions in [-0.1, 0.1]^2 (oyster's action
box, to which its normalised actions in [-1, 1] are scaled), reward minus the distance to the
goal, no termination, 20 steps an episode; 80 training and 20 test goals. It is the family on
which PEARL is validated against its authors' results before any comparison.
"""

from __future__ import annotations

import torch

from metadreamer_rl.tasks import GenerativeFactor, TaskFamily, TaskSet, TaskSplits

__all__ = ["POINT_ROBOT", "TEST_TASKS", "TRAIN_TASKS", "oyster_splits"]

GOAL_HALF_WIDTH = 1.0
MAX_STEP = 0.1  # oyster's action box, per axis
HORIZON = 20
# Where a point can be: a start in the unit square plus at most 20 steps of 0.1 per axis.
REACH = GOAL_HALF_WIDTH + HORIZON * MAX_STEP
TRAIN_TASKS, TEST_TASKS = 80, 20
# The goals' draws are a stream of their own: drawn with the env's seed, they would be the
# env's first start states (the same uniform draws on the same square), and every training
# task's first episode would begin at its goal.
GOAL_SEED_OFFSET = 1_000_003

POINT_ROBOT = TaskFamily(
    name="point_robot",
    factors=tuple(
        GenerativeFactor(
            name,
            -GOAL_HALF_WIDTH,
            GOAL_HALF_WIDTH,
            "",
            f"goal {axis} coordinate",
            physical_low=-REACH,
            physical_high=REACH,
        )
        for name, axis in (("x_goal", "x"), ("y_goal", "y"))
    ),
    constants={"horizon": HORIZON, "max_step": MAX_STEP, "reach": REACH},
)


def oyster_splits(seed: int = 0) -> TaskSplits:
    """Goals as oyster draws them: 100 uniform ones, 80 for training and 20 for test.

    The test goals are the interpolation split (drawn like the training goals, not placed
    between them as `make_splits` places its own); there is no extrapolation split.
    """
    goals = POINT_ROBOT.sample_uniform(TRAIN_TASKS + TEST_TASKS, seed=GOAL_SEED_OFFSET + seed)
    ids = torch.arange(TRAIN_TASKS + TEST_TASKS)

    def part(rows: slice, split: str) -> TaskSet:
        return TaskSet(POINT_ROBOT, goals.factors[rows], task_ids=ids[rows], split=split, seed=seed)

    return TaskSplits(
        train=part(slice(0, TRAIN_TASKS), "train"),
        interpolation=part(slice(TRAIN_TASKS, None), "interpolation"),
        extrapolation=part(slice(0, 0), "extrapolation"),
    )
