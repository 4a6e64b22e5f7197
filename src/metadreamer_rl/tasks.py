# Over 400 lines: the task model (factors, families and their validation, task sets, splits).
"""Task families: named generative factors, task sets, and the meta-train / test splits.

A task is a point in the space of generative factors (for Navigation-2D, the goal position). A
`TaskSet` is an ordered set of tasks of one family; `make_splits` builds the meta-training set
and the interpolation and extrapolation test sets, deterministically from a seed.
"""

from __future__ import annotations

import math
import numbers
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import torch

from metadreamer_rl import registry
from metadreamer_rl.config import check_count

__all__ = [
    "GenerativeFactor",
    "TaskFamily",
    "TaskSet",
    "TaskSplits",
    "make_splits",
]

SPLIT_NAMES = ("train", "interpolation", "extrapolation")


@dataclass(frozen=True)
class GenerativeFactor:
    """One task-varying quantity, its meta-training range and its physically valid range.

    Args:
        name: identifier, used in tables, errors and serialisation.
        low: lower end of the range tasks are drawn from (inclusive).
        high: upper end of that range (inclusive).
        unit: physical unit, for display.
        description: one line saying what the factor changes.
        physical_low: values below this are meaningless even for extrapolation.
        physical_high: values above this are meaningless even for extrapolation.
        default: the value a single-task environment uses when none is given (midpoint if None).
    """

    name: str
    low: float
    high: float
    unit: str
    description: str = ""
    physical_low: float = -math.inf
    physical_high: float = math.inf
    default: float | None = None

    def __post_init__(self) -> None:
        if not (math.isfinite(self.low) and math.isfinite(self.high)) or self.low >= self.high:
            raise ValueError(
                f"factor {self.name!r}: need finite low < high, got [{self.low}, {self.high}]"
            )
        if not self.physical_low <= self.low < self.high <= self.physical_high:
            raise ValueError(
                f"factor {self.name!r}: range [{self.low}, {self.high}] must lie inside its "
                f"physical range [{self.physical_low}, {self.physical_high}]"
            )

        if self.default is not None and not self.low <= self.default <= self.high:
            raise ValueError(f"factor {self.name!r}: default {self.default} is outside its range")

    @property
    def width(self) -> float:
        """Size of the meta-training range."""
        return self.high - self.low

    @property
    def default_value(self) -> float:
        """The single-task default: `default`, or the middle of the range."""
        return (self.low + self.high) / 2 if self.default is None else self.default


@dataclass(frozen=True)
class TaskFamily:
    """A distribution of tasks: its generative factors plus the constants all tasks share.

    Args:
        name: registry name of the family (for example ``"navigation2d"``).
        factors: the generative factors, in the column order of every factor tensor.
        constants: task-invariant physical constants (masses, time step, horizon, ...).
    """

    name: str
    factors: tuple[GenerativeFactor, ...]
    constants: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        names = [f.name for f in self.factors]
        if not names or len(set(names)) != len(names):
            raise ValueError(f"family {self.name!r}: factor names must be unique, got {names}")

    @property
    def num_factors(self) -> int:
        """K, the number of generative factors."""
        return len(self.factors)

    @property
    def factor_names(self) -> tuple[str, ...]:
        """Factor names in column order."""
        return tuple(f.name for f in self.factors)

    def low(self) -> torch.Tensor:
        """Lower ends of the meta-training ranges, shape ``[K]``."""
        return torch.tensor([f.low for f in self.factors])

    def high(self) -> torch.Tensor:
        """Upper ends of the meta-training ranges, shape ``[K]``."""
        return torch.tensor([f.high for f in self.factors])

    def validate(
        self, factors: Any, *, allow_extrapolation: bool = False, batch_size: int | None = None
    ) -> torch.Tensor:
        """Checks a factor tensor and returns it as float32 ``[B, K]``.

        Raises:
            ValueError: naming the problem: a wrong shape, a batch mismatch, a non-finite value,
                or a value outside the factor's range (outside its physical range when
                ``allow_extrapolation`` is set).
        """
        factors = self._as_numbers(factors)
        K = self.num_factors
        if factors.ndim != 2 or factors.shape[-1] != K:
            raise ValueError(
                f"{self.name}: factors must have shape [B, {K}] (columns {self.factor_names}), "
                f"got {tuple(factors.shape)}"
            )
        if batch_size is not None and factors.shape[0] != batch_size:
            raise ValueError(
                f"{self.name}: got factors for {factors.shape[0]} tasks but the env batch size "
                f"is {batch_size}"
            )
        for k, factor in enumerate(self.factors):
            column = factors[:, k]
            bad = ~torch.isfinite(column)
            if bad.any():
                row = int(bad.nonzero()[0])
                raise ValueError(
                    f"{self.name}: factor {factor.name!r} is not finite in row {row}: "
                    f"{column[row].item()}"
                )
            lo, hi = (
                (factor.physical_low, factor.physical_high)
                if allow_extrapolation
                else (factor.low, factor.high)
            )
            outside = (column < lo) | (column > hi)
            if outside.any():
                row = int(outside.nonzero()[0])
                hint = (
                    "it is outside the physically valid range"
                    if allow_extrapolation
                    else "use an extrapolation task set (allow_extrapolation=True) to go "
                    "outside the meta-training range"
                )
                raise ValueError(
                    f"{self.name}: factor {factor.name!r} = {column[row].item():.6g} "
                    f"{factor.unit} (row {row}) is outside [{lo:.6g}, {hi:.6g}]; {hint}"
                )
        return factors

    def _as_numbers(self, factors: Any) -> torch.Tensor:
        """``factors`` as a float32 tensor; a ValueError names an entry that is not a number."""
        try:
            return torch.as_tensor(factors, dtype=torch.float32)
        except (TypeError, ValueError, RuntimeError) as error:
            found = _first_non_number(factors.tolist() if hasattr(factors, "tolist") else factors)
            if found is None:  # numbers all, in a ragged nesting
                raise ValueError(
                    f"{self.name}: factors must be a [B, {self.num_factors}] array of numbers "
                    f"(columns {self.factor_names}): {error}"
                ) from error
            where, value = found
            if len(where) == 2 and where[1] < self.num_factors:
                row, column = where
                raise ValueError(
                    f"{self.name}: factor {self.factor_names[column]!r} must be a number, got "
                    f"{value!r} (row {row})"
                ) from error
            raise ValueError(
                f"{self.name}: factors must be numbers, got {value!r} at index {list(where)}"
            ) from error

    def sample_uniform(self, num_tasks: int, *, seed: int, split: str = "train") -> TaskSet:
        """Draws ``num_tasks`` tasks uniformly over the factor ranges."""
        generator = torch.Generator().manual_seed(seed)
        u = torch.rand(num_tasks, self.num_factors, generator=generator)
        return TaskSet(self, self.low() + u * (self.high() - self.low()), split=split, seed=seed)

    def grid(self, points_per_factor: Sequence[int], *, split: str = "train") -> TaskSet:
        """The Cartesian grid with ``I_k`` evenly spaced values per factor (ends included).

        A factor with ``I_k = 1`` is held at the middle of its range.

        Example:
            >>> from metadreamer_rl.families.navigation2d import NAVIGATION2D
            >>> NAVIGATION2D.grid([4, 2]).factors.shape
            torch.Size([8, 2])
        """
        if len(points_per_factor) != self.num_factors or min(points_per_factor) < 1:
            raise ValueError(
                f"{self.name}: points_per_factor needs {self.num_factors} positive counts "
                f"(one per factor {self.factor_names}), got {list(points_per_factor)}"
            )
        axes = [
            torch.linspace(f.low, f.high, n) if n > 1 else torch.tensor([(f.low + f.high) / 2])
            for f, n in zip(self.factors, points_per_factor, strict=True)
        ]
        mesh = torch.meshgrid(*axes, indexing="ij")
        return TaskSet(self, torch.stack([m.reshape(-1) for m in mesh], dim=-1), split=split)


def _first_non_number(values: Any, where: tuple[int, ...] = ()) -> tuple[tuple, Any] | None:
    """The index and value of the first entry of nested sequences that is not a real number."""
    if isinstance(values, (str, bytes)) or not isinstance(values, Iterable):
        return None if isinstance(values, numbers.Real) else (where, values)
    for index, value in enumerate(values):
        found = _first_non_number(value, (*where, index))
        if found is not None:
            return found
    return None


@dataclass(frozen=True)
class TaskSet:
    """An ordered set of tasks of one family.

    Args:
        family: the family the tasks belong to.
        factors: factor values, ``[N, K]``, validated on construction.
        split: name of the split (``"train"``, ``"interpolation"``, ``"extrapolation"``, ...).
        task_ids: unique integer id per task, ``[N]``; defaults to ``0..N-1``.
        allow_extrapolation: whether factors may leave the meta-training ranges (they must still
            stay physically valid). Extrapolation splits set it.
        seed: the seed the set was drawn with, if any (kept for provenance).
    """

    family: TaskFamily
    factors: torch.Tensor
    split: str = "custom"
    task_ids: torch.Tensor | None = None
    allow_extrapolation: bool = False
    seed: int | None = None

    def __post_init__(self) -> None:
        factors = self.family.validate(self.factors, allow_extrapolation=self.allow_extrapolation)
        ids = torch.arange(len(factors)) if self.task_ids is None else self.task_ids
        ids = torch.as_tensor(ids, dtype=torch.int64)
        if ids.shape != (len(factors),) or len(torch.unique(ids)) != len(ids):
            raise ValueError(f"task_ids must be {len(factors)} unique integers, got {ids.tolist()}")
        object.__setattr__(self, "factors", factors)
        object.__setattr__(self, "task_ids", ids)

    def __len__(self) -> int:
        return len(self.factors)

    def __getitem__(self, index: Any) -> TaskSet:
        index = torch.arange(len(self))[index].reshape(-1)
        return TaskSet(
            self.family,
            self.factors[index],
            split=self.split,
            task_ids=self.task_ids[index],
            allow_extrapolation=self.allow_extrapolation,
            seed=self.seed,
        )

    def to_dict(self) -> dict[str, Any]:
        """A plain, JSON-serialisable dict; `from_dict` inverts it."""
        return {
            "family": self.family.name,
            "split": self.split,
            "factor_names": list(self.family.factor_names),
            "factors": self.factors.tolist(),
            "task_ids": self.task_ids.tolist(),
            "allow_extrapolation": self.allow_extrapolation,
            "seed": self.seed,
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any], family: TaskFamily | None = None) -> TaskSet:
        """Rebuilds a task set written by `to_dict` (the family: the registered one of its name)."""
        missing = {"family", "factors"} - set(data)
        if missing:
            raise KeyError(f"task set dict lacks {sorted(missing)}")
        if family is None:
            family = registry.env_class_named(data["family"]).family
        names = data.get("factor_names")
        if names is not None and tuple(names) != family.factor_names:
            raise ValueError(
                f"task set was written for factors {names}, family {family.name!r} has "
                f"{list(family.factor_names)}"
            )
        return cls(
            family,
            torch.tensor(data["factors"], dtype=torch.float32).reshape(-1, family.num_factors),
            split=data.get("split", "custom"),
            task_ids=torch.tensor(data["task_ids"]) if "task_ids" in data else None,
            allow_extrapolation=bool(data.get("allow_extrapolation", False)),
            seed=data.get("seed"),
        )

    def table(self) -> str:
        """A fixed-width text table of the tasks, one row each."""
        head = ["task_id", *(f"{f.name} [{f.unit}]" for f in self.family.factors)]
        rows = [
            [str(i), *(f"{v:.3f}" for v in row)]
            for i, row in zip(self.task_ids.tolist(), self.factors.tolist(), strict=True)
        ]
        widths = [max(len(r[c]) for r in [head, *rows]) for c in range(len(head))]
        return "\n".join(
            "  ".join(cell.rjust(w) for cell, w in zip(r, widths, strict=True))
            for r in [head, *rows]
        )


@dataclass(frozen=True)
class TaskSplits:
    """The meta-training set and the two meta-test sets of one family."""

    train: TaskSet
    interpolation: TaskSet
    extrapolation: TaskSet

    def to_dict(self) -> dict[str, Any]:
        """A plain dict with one `TaskSet.to_dict` per split."""
        return {name: getattr(self, name).to_dict() for name in SPLIT_NAMES}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> TaskSplits:
        """Rebuilds splits written by `to_dict`."""
        missing = set(SPLIT_NAMES) - set(data)
        if missing:
            raise KeyError(f"splits dict lacks {sorted(missing)}")
        return cls(**{name: TaskSet.from_dict(data[name]) for name in SPLIT_NAMES})


def make_splits(
    family: TaskFamily,
    *,
    train_grid: Sequence[int] | None = None,
    num_train: int | None = None,
    num_interpolation: int = 16,
    num_extrapolation: int = 16,
    extrapolation_margin: float = 0.25,
    seed: int = 0,
) -> TaskSplits:
    """Builds meta-training, interpolation-test and extrapolation-test task sets.

    * train: the grid ``train_grid`` (``I_k`` values per factor), or ``num_train`` uniform draws;
    * interpolation: every factor strictly between two neighbouring distinct training values
      (a random pair, at a random fraction in [0.1, 0.9]), so inside the training range but on no
      training value;
    * extrapolation: one randomly chosen factor per task lies outside the meta-training range, by
      5% to ``extrapolation_margin`` of its width (on a side the physical range allows); the
      others are uniform inside their ranges.

    Task ids are unique across the three sets. Everything is a function of ``seed``.

    Example:
        >>> from metadreamer_rl.families.navigation2d import NAVIGATION2D
        >>> splits = make_splits(NAVIGATION2D, train_grid=[4, 2], seed=0)
        >>> len(splits.train), len(splits.interpolation), len(splits.extrapolation)
        (8, 16, 16)
    """
    if (train_grid is None) == (num_train is None):
        raise ValueError("give exactly one of train_grid (I_k per factor) or num_train")
    if num_train is not None:
        check_count("num_train", num_train)
    check_count("num_interpolation", num_interpolation, minimum=0)
    check_count("num_extrapolation", num_extrapolation, minimum=0)
    if not extrapolation_margin > 0.05:
        raise ValueError(f"extrapolation_margin must exceed 0.05, got {extrapolation_margin}")
    generator = torch.Generator().manual_seed(seed)
    if train_grid is not None:
        train = family.grid(train_grid)
    else:
        train = family.sample_uniform(num_train, seed=seed)
    train_factors = train.factors
    K = family.num_factors

    interp = torch.empty(num_interpolation, K)
    for k in range(K):
        values = torch.unique(train_factors[:, k])  # sorted
        if len(values) == 1:
            interp[:, k] = values[0]
            continue
        pair = torch.randint(len(values) - 1, (num_interpolation,), generator=generator)
        lam = 0.1 + 0.8 * torch.rand(num_interpolation, generator=generator)
        interp[:, k] = values[pair] + lam * (values[pair + 1] - values[pair])

    extra = family.low() + torch.rand(num_extrapolation, K, generator=generator) * (
        family.high() - family.low()
    )
    chosen = torch.randint(K, (num_extrapolation,), generator=generator)
    above = torch.rand(num_extrapolation, generator=generator) < 0.5
    fraction = 0.05 + (extrapolation_margin - 0.05) * torch.rand(
        num_extrapolation, generator=generator
    )
    for n in range(num_extrapolation):
        factor = family.factors[int(chosen[n])]
        offset = float(fraction[n]) * factor.width
        room_above = factor.physical_high - factor.high
        room_below = factor.low - factor.physical_low
        go_above = bool(above[n]) if min(room_above, room_below) >= offset else room_above >= offset
        if max(room_above, room_below) < offset:
            offset = 0.5 * max(room_above, room_below)  # both sides tight: use half the room
            go_above = room_above >= room_below
        extra[n, chosen[n]] = factor.high + offset if go_above else factor.low - offset

    n_train = len(train)
    return TaskSplits(
        train=TaskSet(family, train_factors, split="train", seed=seed),
        interpolation=TaskSet(
            family,
            interp,
            split="interpolation",
            task_ids=torch.arange(n_train, n_train + num_interpolation),
            seed=seed,
        ),
        extrapolation=TaskSet(
            family,
            extra,
            split="extrapolation",
            task_ids=torch.arange(
                n_train + num_interpolation, n_train + num_interpolation + num_extrapolation
            ),
            allow_extrapolation=True,
            seed=seed,
        ),
    )
