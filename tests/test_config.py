"""`Config`, the base of every config dataclass: dict round trips and the declared checks."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar

import pytest

from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerConfig
from metadreamer_rl.algorithms.maml import MAMLConfig
from metadreamer_rl.algorithms.pearl import PEARLConfig
from metadreamer_rl.config import Config, from_checked_dict
from metadreamer_rl.experiments import EncoderDecoderRunConfig, MetaDreamerRunConfig
from metadreamer_rl.experiments.baselines import BaselineRunConfig


@dataclass
class _Example(Config):
    width: int = 4
    rate: float = 0.5
    share: float = 1.0
    flag: bool = False
    limit: int | None = None
    name: str = "a"
    sizes: tuple[int, ...] = (1, 2)

    config_name: ClassVar[str] = "example config"
    positive: ClassVar[tuple[str, ...]] = ("width", "limit")
    non_negative: ClassVar[tuple[str, ...]] = ("rate",)
    unit_interval: ClassVar[tuple[str, ...]] = ("share",)

    def _problems(self) -> list[str]:
        return [] if self.name != "bad" else ["name='bad' (need another name)"]


def test_builds_the_dataclass():
    assert from_checked_dict(_Example, {"width": 8}, "example config") == _Example(width=8)
    assert _Example.from_dict({"width": 8, "sizes": [3]}) == _Example(width=8, sizes=[3])


def test_names_unknown_fields_and_the_known_ones():
    with pytest.raises(ValueError, match=r"unknown example config fields \['widht'\]") as error:
        _Example.from_dict({"widht": 8})
    assert "['flag', 'limit', 'name', 'rate', 'share', 'sizes', 'width']" in str(error.value)


def test_to_dict_is_what_json_holds():
    assert _Example().to_dict()["sizes"] == [1, 2]
    assert _Example.from_dict(_Example(width=3).to_dict()).to_dict() == _Example(width=3).to_dict()


@dataclass
class _Extended(_Example):
    extra: dict | None = None

    omitted_when_none: ClassVar[tuple[str, ...]] = ("extra",)


def test_a_field_omitted_when_none_leaves_the_older_json_while_unset():
    assert _Extended(width=3).to_dict() == _Example(width=3).to_dict()
    assert (
        _Extended.from_dict(_Example(width=3).to_dict()).to_dict() == _Extended(width=3).to_dict()
    )
    given = _Extended(extra={"a": (1, 2)})
    assert given.to_dict()["extra"] == {"a": [1, 2]}
    assert _Extended.from_dict(given.to_dict()).to_dict() == given.to_dict()


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"width": 2.5}, "width=2.5 (need an integer)"),
        ({"width": True}, "width=True (need an integer)"),
        ({"rate": "0.1"}, "rate='0.1' (need a number)"),
        ({"rate": False}, "rate=False (need a number)"),
        ({"rate": math.inf}, "rate=inf (need a finite number)"),
        ({"flag": 1}, "flag=1 (need a bool)"),
        ({"limit": 1.5}, "limit=1.5 (need an integer)"),
        ({"width": 0}, "width=0 (need > 0)"),
        ({"limit": 0}, "limit=0 (need > 0)"),
        ({"rate": -0.1}, "rate=-0.1 (need >= 0)"),
        ({"share": 0.0}, "share=0.0 (need in (0, 1])"),
        ({"share": 1.5}, "share=1.5 (need in (0, 1])"),
        ({"name": "bad"}, "name='bad' (need another name)"),
    ],
)
def test_each_bad_value_is_named(overrides, message):
    with pytest.raises(ValueError, match="invalid values") as error:
        _Example(**overrides)
    assert str(error.value) == f"_Example: invalid values {message}"


def test_all_problems_come_in_one_error_and_edges_pass():
    with pytest.raises(ValueError, match=r"width=0 \(need > 0\), rate=-1 \(need >= 0\)"):
        _Example(width=0, rate=-1)
    assert _Example(width=1, rate=0, share=1, limit=1).share == 1


@pytest.mark.parametrize(
    "config_class",
    [
        PEARLConfig,
        MAMLConfig,
        EncoderDecoderConfig,
        MetaDreamerConfig,
        EncoderDecoderRunConfig,
        MetaDreamerRunConfig,
        BaselineRunConfig,
    ],
)
def test_every_config_of_the_library_is_one(config_class):
    assert issubclass(config_class, Config)
    assert "from_dict" not in vars(config_class)  # one way, the base's
    assert "to_dict" not in vars(config_class)
    config = config_class()
    assert config_class.from_dict(config.to_dict()) == config
