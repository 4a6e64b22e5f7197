"""The registry of task families: each family's batched env class, by the family's name.

`metadreamer_rl.families.register_family` fills it (and checks what it is given); name lookups
read it. It sits below `tasks` and `families` and imports neither, so that both can use it.
"""

from __future__ import annotations

from collections.abc import Mapping
from types import MappingProxyType
from typing import Any

__all__ = ["ENV_CLASSES", "add_env_class", "env_class_named"]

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
    """The env class registered under ``name``; a KeyError names the known families."""
    try:
        return _ENV_CLASSES[name]
    except KeyError:
        raise KeyError(f"unknown task family {name!r}; known: {sorted(_ENV_CLASSES)}") from None
