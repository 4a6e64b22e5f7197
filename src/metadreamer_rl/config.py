"""Building config dataclasses from plain dicts (hydra, JSON), rejecting unknown fields."""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import fields
from typing import Any, TypeVar

__all__ = ["from_checked_dict"]

T = TypeVar("T")


def from_checked_dict(cls: type[T], data: Mapping[str, Any], what: str) -> T:
    """``cls(**data)`` for a dataclass, after naming any field ``cls`` does not have.

    ``what`` names the config in the error, e.g. ``"run config"``.
    """
    known = {f.name for f in fields(cls)}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ValueError(f"unknown {what} fields {unknown}; known: {sorted(known)}")
    return cls(**data)
