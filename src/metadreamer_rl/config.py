"""The base of every config dataclass: plain-dict round trips and one way of checking fields.

A config subclasses `Config` and is a ``@dataclass``. On construction every field annotated
``int``, ``float`` or ``bool`` (or ``... | None``) must hold one (a bool is no number, a float
must be finite); the names in ``positive``, ``non_negative`` and ``unit_interval`` must be
> 0, >= 0 and in (0, 1]; ``_problems`` adds the config's own rules. All problems are named in
one ValueError, before any work starts.
"""

from __future__ import annotations

import json
import math
import numbers
from collections.abc import Mapping
from dataclasses import asdict, fields
from typing import Any, ClassVar, TypeVar

__all__ = [
    "Config",
    "check_count",
    "check_positive_int",
    "config_fields",
    "count_rule",
    "from_checked_dict",
]

T = TypeVar("T")
C = TypeVar("C", bound="Config")


def config_fields(config: Any) -> dict[str, Any]:
    """A config dataclass's fields as `dataclasses.asdict` gives them, as checkpoints hold them.

    Less its ``omitted_when_none`` fields while they are None (see `Config`).
    """
    values = asdict(config)
    for name in getattr(config, "omitted_when_none", ()):
        if values[name] is None:
            del values[name]
    return values


def from_checked_dict(cls: type[T], data: Mapping[str, Any], what: str) -> T:
    """``cls(**data)`` for a dataclass, after naming any field ``cls`` does not have.

    ``what`` names the config in the error, e.g. ``"run config"``.
    """
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} fields {unknown}; known: {sorted(known)}")
    return cls(**data)


class Config:
    """Base of the library's config dataclasses (see the module docstring)."""

    config_name: ClassVar[str] = "config"
    """Names the config in errors, e.g. "PEARL config"."""
    positive: ClassVar[tuple[str, ...]] = ()
    non_negative: ClassVar[tuple[str, ...]] = ()
    unit_interval: ClassVar[tuple[str, ...]] = ()
    omitted_when_none: ClassVar[tuple[str, ...]] = ()
    """Fields `to_dict` leaves out while None (optional fields that, unset, leave the config as
    JSON held it before they existed: runs recorded earlier still match)."""

    def __post_init__(self) -> None:
        self.check()

    def check(self) -> None:
        """Raises one ValueError naming every bad field (types first, then values)."""
        problems = self._type_problems()
        if not problems:
            problems = self._range_problems() + self._problems()
        if problems:
            raise ValueError(f"{type(self).__name__}: invalid values {', '.join(problems)}")

    def _problems(self) -> list[str]:
        """The config's own rules, as ``"field=value (what it needs)"`` strings."""
        return []

    def _type_problems(self) -> list[str]:
        problems = []
        for f in fields(self):  # type: ignore[arg-type]
            # A string under `from __future__ import annotations`, else the type itself.
            kind = f.type if isinstance(f.type, str) else getattr(f.type, "__name__", str(f.type))
            kind = kind.replace(" ", "")
            optional = kind.endswith("|None")
            kind = kind.removesuffix("|None")
            value = getattr(self, f.name)
            if (optional and value is None) or kind not in _KINDS:
                continue
            need = _KINDS[kind](value)
            if need:
                problems.append(f"{f.name}={value!r} (need {need})")
        return problems

    def _range_problems(self) -> list[str]:
        rules = (
            (self.positive, lambda v: v > 0, "> 0"),
            (self.non_negative, lambda v: v >= 0, ">= 0"),
            (self.unit_interval, lambda v: 0 < v <= 1, "in (0, 1]"),
        )
        return [
            f"{name}={getattr(self, name)!r} (need {need})"
            for names, holds, need in rules
            for name in names
            if getattr(self, name) is not None and not holds(getattr(self, name))
        ]

    @classmethod
    def from_dict(cls: type[C], data: Mapping[str, Any]) -> C:
        """Builds a config, rejecting unknown fields by name."""
        return from_checked_dict(cls, data, cls.config_name)

    def to_dict(self) -> dict[str, Any]:
        """The config as JSON holds it (tuples as lists), as config.json and checkpoints do."""
        values = json.loads(json.dumps(asdict(self)))  # type: ignore[call-overload]
        for name in self.omitted_when_none:
            if values[name] is None:
                del values[name]
        return values


def check_count(name: str, value: Any, *, minimum: int = 1) -> int:
    """``value`` as an int, unless it is no integer >= ``minimum`` (a bool is none).

    Raises ValueError naming ``name`` as the caller's user wrote it, the value given and what
    is allowed, e.g. ``num_train must be a positive integer (1 or more), got 0``.
    """
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < minimum:
        raise ValueError(f"{name} must be {count_rule(minimum)}, got {value!r}")
    return int(value)


def count_rule(minimum: int = 1) -> str:
    """What `check_count` allows, in words: ``"a positive integer (1 or more)"``."""
    kind = {0: "a non-negative integer", 1: "a positive integer"}.get(minimum, "an integer")
    return f"{kind} ({minimum} or more)"


def check_positive_int(name: str, value: Any) -> None:
    """Raises ValueError naming ``name`` unless ``value`` is an int >= 1 (see `check_count`)."""
    check_count(name, value)


def _int_need(value: Any) -> str | None:
    return None if isinstance(value, int) and not isinstance(value, bool) else "an integer"


def _float_need(value: Any) -> str | None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        return "a number"
    return None if math.isfinite(value) else "a finite number"


def _bool_need(value: Any) -> str | None:
    return None if isinstance(value, bool) else "a bool"


_KINDS = {"int": _int_need, "float": _float_need, "bool": _bool_need}
