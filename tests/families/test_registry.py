"""`register_family`: the public way to make a family known by name, and what it refuses."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys

import pytest

from metadreamer_rl import registry
from metadreamer_rl.families import (
    ENV_CLASSES,
    Navigation2DEnv,
    get_env_class,
    get_family,
    make_meta_env,
    register_family,
)
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.tasks import TaskSet


@pytest.fixture
def registered():
    """Names registered by a test, taken out again afterwards."""
    names: list[str] = []
    yield names
    for name in names:
        registry._ENV_CLASSES.pop(name, None)


def _renamed(name: str) -> type[Navigation2DEnv]:
    family = dataclasses.replace(NAVIGATION2D, name=name)
    return type(f"{name}Env", (Navigation2DEnv,), {"family": family})


def test_a_family_registered_from_outside_is_found_by_name(registered):
    env_class = _renamed("test_nav")
    registered.append("test_nav")
    assert register_family(env_class) is env_class
    assert get_env_class("test_nav") is env_class
    assert get_family("test_nav") is env_class.family
    assert list(ENV_CLASSES)[-1] == "test_nav"
    tasks = TaskSet(env_class.family, NAVIGATION2D.grid([2, 1]).factors)
    assert TaskSet.from_dict(tasks.to_dict()).family is env_class.family
    env = make_meta_env(tasks)
    assert type(env) is env_class
    assert env.rollout(3).shape == (2, 3)


def test_a_taken_name_needs_replace(registered):
    other = _renamed("navigation2d")
    with pytest.raises(ValueError, match="'navigation2d' is already registered"):
        register_family(other)
    assert get_env_class("navigation2d") is Navigation2DEnv
    register_family(Navigation2DEnv)  # the same class again changes nothing
    try:
        register_family(other, replace=True)
        assert get_env_class("navigation2d") is other
    finally:
        register_family(Navigation2DEnv, replace=True)
    assert get_env_class("navigation2d") is Navigation2DEnv


def test_what_is_not_a_family_env_is_refused():
    with pytest.raises(TypeError, match="MetaEnv subclass"):
        register_family(object)
    with pytest.raises(TypeError, match="MetaEnv subclass"):
        register_family(Navigation2DEnv(NAVIGATION2D.grid([1, 1])))
    without_family = type("NoFamilyEnv", (Navigation2DEnv,), {"family": "navigation2d"})
    with pytest.raises(TypeError, match="family must be a TaskFamily"):
        register_family(without_family)


def test_the_registry_view_is_read_only():
    with pytest.raises(TypeError):
        ENV_CLASSES["x"] = Navigation2DEnv  # type: ignore[index]
    with pytest.raises(KeyError, match=r"unknown task family 'ant'; known: \["):
        get_env_class("ant")


FAMILY_MODULE = """
import dataclasses
from metadreamer_rl.families import Navigation2DEnv, register_family
from metadreamer_rl.families.navigation2d import NAVIGATION2D

family = dataclasses.replace(NAVIGATION2D, name="{name}")
register_family(type("ModuleNavEnv", (Navigation2DEnv,), {{"family": family}}))
"""


def _family_module(tmp_path, name: str):
    path = tmp_path / f"{name}_module.py"
    path.write_text(FAMILY_MODULE.format(name=name))
    return path


def test_a_family_module_in_the_variable_is_imported_on_the_first_unknown_name(
    tmp_path, monkeypatch, registered
):
    path = _family_module(tmp_path, "test_lazy_nav")
    registered.append("test_lazy_nav")
    monkeypatch.setenv(registry.FAMILY_MODULES_VARIABLE, str(path))
    assert get_env_class("test_lazy_nav").family.name == "test_lazy_nav"
    with pytest.raises(KeyError, match=registry.FAMILY_MODULES_VARIABLE):
        get_env_class("test_still_unknown")


def test_imported_family_modules_reach_processes_started_later(tmp_path, monkeypatch, registered):
    path = _family_module(tmp_path, "test_spawned_nav")
    registered.append("test_spawned_nav")
    monkeypatch.setenv(registry.FAMILY_MODULES_VARIABLE, "")
    registry.import_family_modules([str(path)])
    assert "test_spawned_nav" in ENV_CLASSES  # here, at once
    assert os.environ[registry.FAMILY_MODULES_VARIABLE] == str(path)
    registry.import_family_modules([str(path)])  # again: neither re-run nor listed twice
    assert os.environ[registry.FAMILY_MODULES_VARIABLE] == str(path)
    lookup = "from metadreamer_rl.families import get_env_class; "
    lookup += "print(get_env_class('test_spawned_nav').family.name)"
    child = subprocess.run(
        [sys.executable, "-c", lookup], capture_output=True, text=True, check=True
    )  # a fresh interpreter, as a spawned run worker is
    assert child.stdout.split()[-1] == "test_spawned_nav"


def test_a_missing_family_module_is_named(tmp_path, monkeypatch):
    monkeypatch.setenv(registry.FAMILY_MODULES_VARIABLE, "")
    with pytest.raises(ImportError, match=r"no_such_families\.py"):
        registry.import_family_modules([str(tmp_path / "no_such_families.py")])
    with pytest.raises(ModuleNotFoundError, match="no_such_package"):
        registry.import_family_modules(["no_such_package.families"])
    assert os.environ[registry.FAMILY_MODULES_VARIABLE] == ""  # nothing half-registered
