"""Task families: one sub-package per family, and the registry that finds them by name.

Adding a family means adding its folder and one entry to `ENV_CLASSES`.
"""

from __future__ import annotations

from typing import Any

from metadreamer_rl.families.base import MetaEnv, PhysicsPrior
from metadreamer_rl.families.cartpole import CartPoleEnv
from metadreamer_rl.families.highway_merge import HighwayMergeV0Env, HighwayMergeV1Env
from metadreamer_rl.families.navigation2d import Navigation2DEnv
from metadreamer_rl.families.pick_place import PickPlaceEnv
from metadreamer_rl.families.walker2d import Walker2DEnv
from metadreamer_rl.tasks import TaskFamily, TaskSet

__all__ = [
    "ENV_CLASSES",
    "CartPoleEnv",
    "HighwayMergeV0Env",
    "HighwayMergeV1Env",
    "MetaEnv",
    "Navigation2DEnv",
    "PhysicsPrior",
    "PickPlaceEnv",
    "Walker2DEnv",
    "get_env_class",
    "get_family",
    "make_meta_env",
]

ENV_CLASSES: dict[str, type[MetaEnv]] = {
    cls.family.name: cls
    for cls in (
        Navigation2DEnv,
        CartPoleEnv,
        HighwayMergeV0Env,
        HighwayMergeV1Env,
        Walker2DEnv,
        PickPlaceEnv,
    )
}


def get_env_class(name: str) -> type[MetaEnv]:
    """The batched env class of the family called ``name``."""
    try:
        return ENV_CLASSES[name]
    except KeyError:
        raise KeyError(f"unknown task family {name!r}; known: {sorted(ENV_CLASSES)}") from None


def get_family(name: str) -> TaskFamily:
    """The `TaskFamily` called ``name``."""
    return get_env_class(name).family


def make_meta_env(tasks: TaskSet, **kwargs: Any) -> MetaEnv:
    """The batched env of ``tasks``' family, one row per task."""
    return get_env_class(tasks.family.name)(tasks, **kwargs)
