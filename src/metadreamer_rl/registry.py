"""The registry of task families: each family's batched env class, by the family's name.

`metadreamer_rl.families.register_family` fills it (and checks what it is given); name lookups
read it. It sits below `tasks` and `families` and imports neither, so that both can use it.

A family defined outside the package is found by name once the module that registers it is
imported. Commands run their runs in spawned worker processes, which import only what the
job needs, so the modules named in ``METADREAMER_RL_FAMILY_MODULES`` (dotted module names or
``.py`` paths, separated by ``os.pathsep``) are imported on the first lookup of an unknown name,
in every process: `import_family_modules` sets the variable and imports them.
"""

from __future__ import annotations

import importlib
import importlib.util
import os
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

__all__ = [
    "ENV_CLASSES",
    "FAMILY_MODULES_VARIABLE",
    "add_env_class",
    "env_class_named",
    "import_family_modules",
]

FAMILY_MODULES_VARIABLE = "METADREAMER_RL_FAMILY_MODULES"

_ENV_CLASSES: dict[str, Any] = {}
ENV_CLASSES: Mapping[str, Any] = MappingProxyType(_ENV_CLASSES)
"""Family name -> its batched env class, read-only (in registration order)."""


def add_env_class(name: str, env_class: Any, *, replace: bool = False) -> None:
    """Registers ``env_class`` under ``name``; a taken name needs ``replace=True``."""
    if name in _ENV_CLASSES and _ENV_CLASSES[name] is not env_class and not replace:
        raise ValueError(
            f"task family {name!r} is already registered ({_ENV_CLASSES[name].__name__}); "
            f"pass replace=True to replace it"
        )
    _ENV_CLASSES[name] = env_class


def env_class_named(name: str) -> Any:
    """The env class registered under ``name``; a KeyError names the known families.

    An unknown name first imports the modules of ``METADREAMER_RL_FAMILY_MODULES``.
    """
    if name in _ENV_CLASSES:  # the common case: no environment read, no import
        return _ENV_CLASSES[name]
    entries = _variable_entries()
    _import_modules(entries)
    try:
        return _ENV_CLASSES[name]
    except KeyError:
        hint = f" (and none registered by {FAMILY_MODULES_VARIABLE})" if entries else ""
        raise KeyError(
            f"unknown task family {name!r}; known: {sorted(_ENV_CLASSES)}{hint}"
        ) from None


def import_family_modules(entries: Sequence[str]) -> None:
    """Imports modules that register families, here and in the worker processes started later.

    Args:
        entries: dotted module names or paths of ``.py`` files, each calling `register_family`.

    Raises:
        ImportError: an entry cannot be imported (a missing file names its path).
    """
    entries = [str(entry) for entry in entries]
    _import_modules(entries)
    known = _variable_entries()
    os.environ[FAMILY_MODULES_VARIABLE] = os.pathsep.join(
        known + [e for e in entries if e not in known]
    )


def _variable_entries() -> list[str]:
    return [e for e in os.environ.get(FAMILY_MODULES_VARIABLE, "").split(os.pathsep) if e]


def _import_modules(entries: Sequence[str]) -> None:
    for entry in entries:
        if not entry.endswith(".py"):
            importlib.import_module(entry)
            continue
        path = Path(entry).resolve()
        name = path.stem  # the file's name, as an import from its folder would give it
        if name in sys.modules and Path(getattr(sys.modules[name], "__file__", "")) == path:
            continue
        if not path.is_file():
            raise ImportError(f"family module {entry!r}: no such file ({path})")
        spec = importlib.util.spec_from_file_location(name, path)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        try:
            spec.loader.exec_module(module)
        except BaseException:
            del sys.modules[name]
            raise
