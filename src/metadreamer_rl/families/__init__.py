"""Task families: one sub-package per family, and the registry that finds them by name.

Adding a family means adding its folder and one `register_family` call (for the built-in
families, below; for your own, in your code before you look the family up by name).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from metadreamer_rl import registry
from metadreamer_rl.families.base import MetaEnv, PhysicsPrior
from metadreamer_rl.families.cartpole import CartPoleEnv
from metadreamer_rl.families.highway_merge import HighwayMergeV0Env, HighwayMergeV1Env
from metadreamer_rl.families.navigation2d import Navigation2DEnv
from metadreamer_rl.families.pick_place import PickPlaceEnv
from metadreamer_rl.families.point_robot import PointRobotEnv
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
    "PointRobotEnv",
    "Walker2DEnv",
    "get_env_class",
    "get_family",
    "make_meta_env",
    "register_family",
]

ENV_CLASSES: Mapping[str, type[MetaEnv]] = registry.ENV_CLASSES
"""Family name -> batched env class of every registered family (read-only)."""


def register_family(env_class: type[MetaEnv], *, replace: bool = False) -> type[MetaEnv]:
    """Makes ``env_class``'s family known by its name; returns the class (usable as decorator).

    Args:
        env_class: a `MetaEnv` subclass whose ``family`` is a `TaskFamily`.
        replace: allow replacing another class registered under the same name.
    """
    if not (isinstance(env_class, type) and issubclass(env_class, MetaEnv)):
        raise TypeError(f"register_family needs a MetaEnv subclass, got {env_class!r}")
    family = getattr(env_class, "family", None)
    if not isinstance(family, TaskFamily):
        raise TypeError(f"{env_class.__name__}.family must be a TaskFamily, got {family!r}")
    env_class.check_class()
    registry.add_env_class(family.name, env_class, replace=replace)
    return env_class


for _env_class in (
    Navigation2DEnv,
    CartPoleEnv,
    HighwayMergeV0Env,
    HighwayMergeV1Env,
    Walker2DEnv,
    PickPlaceEnv,
    PointRobotEnv,
):
    register_family(_env_class)
del _env_class


def get_env_class(name: str) -> type[MetaEnv]:
    """The batched env class of the family called ``name``."""
    return registry.env_class_named(name)


def get_family(name: str) -> TaskFamily:
    """The `TaskFamily` called ``name``."""
    return get_env_class(name).family


def make_meta_env(tasks: TaskSet, **kwargs: Any) -> MetaEnv:
    """The batched env of ``tasks``' family, one row per task."""
    return get_env_class(tasks.family.name)(tasks, **kwargs)
