"""from_checked_dict: dataclass configs from plain dicts."""

from __future__ import annotations

from dataclasses import dataclass

import pytest

from metadreamer_rl.config import from_checked_dict


@dataclass
class _Example:
    width: int = 4
    name: str = "a"


def test_builds_the_dataclass():
    assert from_checked_dict(_Example, {"width": 8}, "example config") == _Example(width=8)


def test_names_unknown_fields_and_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown example config fields \['widht'\]") as error:
        from_checked_dict(_Example, {"widht": 8}, "example config")
    assert "['name', 'width']" in str(error.value)
