"""Object start positions, and the guard that keeps Meta-World's reset from looping forever.

pick-place-v3's ``reset_model`` redraws its task vector while the object lies within 0.15 (xy)
of the goal. Our task vector is fixed (the goal is the task), so each redraw returns the same
vector and the loop never ends. `check_reset_terminates` runs Meta-World's own test on the
vector before every reset and raises instead.
"""

from __future__ import annotations

import numpy as np
import torch

from metadreamer_rl.families.pick_place.task import PICK_PLACE

__all__ = [
    "check_object_clear_of_goals",
    "check_reset_terminates",
    "checked_object_xy",
    "goal_position",
    "object_starts",
    "task_vector",
]

_C = PICK_PLACE.constants
MIN_DISTANCE = _C["min_object_goal_distance"]
DEFAULT_OBJECT_XY = (_C["object_x"], _C["object_y"])


def goal_position(x_goal: float) -> np.ndarray:
    """The goal ``(x, y, z)`` of a task, float64."""
    return np.array([x_goal, _C["goal_y"], _C["goal_z"]], dtype=np.float64)


def task_vector(object_xy: tuple[float, float] | np.ndarray, x_goal: float) -> np.ndarray:
    """Meta-World's ``rand_vec``: object start ``(x, y, z)`` then goal ``(x, y, z)``."""
    obj = np.array([object_xy[0], object_xy[1], _C["object_z"]], dtype=np.float64)
    return np.concatenate([obj, goal_position(x_goal)])


def check_reset_terminates(rand_vec: np.ndarray) -> None:
    """Raises ValueError where Meta-World's reset would loop forever on ``rand_vec``.

    The test is Meta-World's own expression, so the two cannot disagree at the boundary.
    """
    distance = np.linalg.norm(rand_vec[:2] - rand_vec[3:5])
    if distance < MIN_DISTANCE:
        raise ValueError(
            f"pick_place: the object start {rand_vec[:2].tolist()} lies {distance:.4f} from the "
            f"goal {rand_vec[3:5].tolist()} in the xy plane, under Meta-World's minimum of "
            f"{MIN_DISTANCE}; its reset would never return. Move the object or the goal."
        )


def check_object_clear_of_goals(object_xy: tuple[float, float], x_goals: torch.Tensor) -> None:
    """`check_reset_terminates` for a fixed object start and every task's goal ``[B]``."""
    for row, x_goal in enumerate(x_goals.tolist()):
        try:
            check_reset_terminates(task_vector(object_xy, x_goal))
        except ValueError as error:
            raise ValueError(f"task row {row}: {error}") from None


def checked_object_xy(object_xy: tuple[float, float] | None) -> tuple[float, float] | None:
    """A fixed object start inside Meta-World's object box, or None (random starts)."""
    if object_xy is None:
        return None
    x, y = (float(v) for v in object_xy)
    if not (_C["object_x_low"] <= x <= _C["object_x_high"]) or not (
        _C["object_y_low"] <= y <= _C["object_y_high"]
    ):
        raise ValueError(
            f"pick_place: object_xy must lie in Meta-World's object box "
            f"[{_C['object_x_low']}, {_C['object_x_high']}] x "
            f"[{_C['object_y_low']}, {_C['object_y_high']}], got {(x, y)}"
        )
    return x, y


def object_starts(
    num: int, object_xy: tuple[float, float] | None, generator: torch.Generator
) -> np.ndarray:
    """Object start positions ``[num, 2]`` (float64): the fixed one, or uniform random draws.

    Random draws cover Meta-World's object box in x and its part below ``random_object_y_high``
    in y (see task.py), drawn with ``generator`` so the env's seed governs them.
    """
    if object_xy is not None:
        return np.tile(np.asarray(object_xy, dtype=np.float64), (num, 1))
    u = torch.rand(num, 2, generator=generator, dtype=torch.float64).numpy()
    low = np.array([_C["object_x_low"], _C["object_y_low"]])
    high = np.array([_C["object_x_high"], _C["random_object_y_high"]])
    return low + u * (high - low)
