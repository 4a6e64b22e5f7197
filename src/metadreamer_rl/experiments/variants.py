"""MetaDreamer's data variants: which real tasks a run trains on and which data it learns from.

Data variants (the paper's names: letters are the sources, numbers the real tasks):

========== ============ =========== =============================================
variant    real tasks   sources     meaning
========== ============ =========== =============================================
R8         8 = [4, 2]   R           real data only
R16        16 = [4, 4]  R           real data only, twice the tasks
R8IR8      8 = [4, 2]   R, IR       plus MDP-imagination of the real tasks
R8I8       8 = [4, 2]   R, I        plus imaginary (interpolated) tasks
R16I8      16 = [4, 4]  R, I        plus imaginary tasks, on 16 real tasks
R8I8s      8 staggered  R, I        R8I8 on rows of 3, 2, 3 tasks (an interior second factor)
R8x        8 = [4, 2]   R           R8 explore-exploit: z from a random-action episode, held
R8I8x      8 = [4, 2]   R, I        R8I8 explore-exploit: z from a random-action episode, held
oracle     8 = [4, 2]   R           SAC given the normalised true factors, not z
blind      8 = [4, 2]   R           the same SAC given zeros: task-blind, trained on every task
Rref       published    R           R8 on the family's published training tasks (see below)
oracle_ref published    R           the oracle on them
blind_ref  published    R           the blind SAC on them
========== ============ =========== =============================================

``[a, b]`` is ``family.grid([a, b])``: a values of the first factor times b of the second; on a
one-factor family (Pick-Place) it is a x b values of its factor. The held-out tasks are the
same for every variant, so that the variants compare: the interpolation and extrapolation sets of
``make_splits(family, train_grid=[4, 2], seed=seed)``, whose training set is R8's. R16's grid
holds R8's tasks and two more values of the second factor inside its range, so some
interpolation tasks lie close to an R16 training task: the advantage more real tasks give.
A family that publishes its own splits (`MetaEnv.benchmark_splits`: the point robot's are oyster's
80 training and 20 test goals) is tested on their held-out tasks by every variant, and its
``*ref`` variants train on their training tasks; the grid variants still train on their grids.
A variant of your own is a `DataVariant` given to `MetaDreamerRunConfig` as ``data`` under a
name of your own (in the recipe: a YAML file in ``recipes/metadreamer/variant/``).
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, fields
from typing import Any

import torch

from metadreamer_rl.families import ENV_CLASSES, get_env_class
from metadreamer_rl.tasks import TaskFamily, TaskSet, TaskSplits

__all__ = [
    "STAGGERED_8",
    "VARIANTS",
    "DataVariant",
    "benchmark_splits",
    "family_grid",
    "own_variant",
]


@dataclass(frozen=True)
class DataVariant:
    """Which real tasks a variant trains on and which data sources it learns from."""

    train_grid: tuple[int, int]
    """Grid points per factor of the real meta-training tasks."""
    sources: tuple[str, ...]
    """The `MetaDreamerConfig.sources` it sets."""
    oracle: bool = False
    """The `MetaDreamerConfig.oracle` it sets."""
    blind: bool = False
    """The `MetaDreamerConfig.blind` it sets (the oracle's task-blind twin)."""
    layout: tuple[tuple[float, ...], ...] | None = None
    """Explicit real tasks in unit coordinates of the factor box (0: low end, 1: high end)
    instead of ``train_grid``'s grid."""
    protocol: tuple[str, str] | None = None
    """``(protocol, exploration)`` of `MetaDreamerConfig` it sets (None: the loop's own)."""
    real_latent: str | None = None
    """The `MetaDreamerConfig.real_latent` it sets (None: the loop's own)."""
    fresh_imagination: bool | None = None
    """The `MetaDreamerConfig.fresh_imagination` it sets (None: the loop's own)."""
    benchmark: bool = False
    """Train on the training tasks of the family's own published splits
    (`MetaEnv.benchmark_splits`, e.g. oyster's 80 point-robot goals) instead of ``train_grid``'s
    grid."""

    def train_tasks(self, family: TaskFamily, seed: int = 0) -> TaskSet:
        """The real meta-training tasks of ``family`` (``seed``: of its benchmark splits).

        Raises:
            ValueError: a benchmark variant on a family that publishes no splits.
        """
        if self.benchmark:
            return benchmark_splits(family, seed).train
        if self.layout is None:
            return family.grid(family_grid(family, self.train_grid))
        unit = torch.tensor(self.layout, dtype=torch.float32)
        if unit.ndim != 2 or unit.shape[1] != len(family.factors):
            raise ValueError(
                f"layout needs points of {len(family.factors)} unit coordinates (one per factor "
                f"of {family.name}), got {list(self.layout)}"
            )
        return TaskSet(family, family.low() + unit * (family.high() - family.low()), split="train")

    def loop_overrides(self) -> dict[str, Any]:
        """The loop-config fields the variant owns."""
        owned = {"sources": self.sources, "oracle": self.oracle, "blind": self.blind}
        if self.protocol is not None:
            owned["protocol"], owned["exploration"] = self.protocol
        if self.real_latent is not None:
            owned["real_latent"] = self.real_latent
        if self.fresh_imagination is not None:
            owned["fresh_imagination"] = self.fresh_imagination
        return owned

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> DataVariant:
        """A variant from plain values (lists for tuples, as YAML and JSON hold them).

        Raises ValueError naming unknown or missing fields and values of the wrong shape; the
        loop config and the family check the rest (sources, grid sizes, factor ranges).
        """
        known = [f.name for f in fields(cls)]
        unknown = sorted(set(data) - set(known))
        missing = sorted({"train_grid", "sources"} - set(data))
        if unknown or missing:
            raise ValueError(
                f"data variant: unknown fields {unknown}, missing fields {missing} "
                f"(fields: {known})"
            )
        try:
            layout = data.get("layout")
            protocol = data.get("protocol")
            values = {
                **data,
                "train_grid": tuple(int(n) for n in data["train_grid"]),
                "sources": tuple(str(s) for s in data["sources"]),
                "layout": None if layout is None else tuple(tuple(map(float, p)) for p in layout),
                "protocol": None if protocol is None else tuple(str(p) for p in protocol),
            }
        except (TypeError, ValueError) as error:
            raise ValueError(f"data variant: malformed values in {dict(data)} ({error})") from None
        if values["protocol"] is not None and len(values["protocol"]) != 2:
            raise ValueError(f"data variant: protocol must be [protocol, exploration]: {protocol}")
        if values["layout"] is not None and not all(
            0.0 <= u <= 1.0 for point in values["layout"] for u in point
        ):
            raise ValueError(f"data variant: layout coordinates must lie in [0, 1], got {layout}")
        return cls(**values)

    def to_dict(self) -> dict[str, Any]:
        """The variant as JSON holds it (tuples as lists)."""
        return json.loads(json.dumps(asdict(self)))


STAGGERED_8 = (
    (0.0, 0.0),
    (0.5, 0.0),
    (1.0, 0.0),
    (0.25, 0.5),
    (0.75, 0.5),
    (0.0, 1.0),
    (0.5, 1.0),
    (1.0, 1.0),
)
VARIANTS: dict[str, DataVariant] = {
    "R8": DataVariant((4, 2), ("R",)),
    "R16": DataVariant((4, 4), ("R",)),
    "R8IR8": DataVariant((4, 2), ("R", "IR")),
    "R8I8": DataVariant((4, 2), ("R", "I")),
    "R16I8": DataVariant((4, 4), ("R", "I")),
    # 8 real tasks in three staggered rows (3, 2, 3) over the same box as R8's grid, so that the
    # second factor has an interior training value (R8's grid has only its two ends).
    "R8I8s": DataVariant((4, 2), ("R", "I"), layout=STAGGERED_8),
    # Explore-exploit with random-action exploration: the context is the kind of data the
    # encoder is pretrained on, and the policy acts on one held z per episode. Each iteration
    # collects the exploration episode besides the policy's: twice the real transitions. Real
    # transitions carry their task's z as the label encoder gives it before each round of
    # updates: one z per task that moves with the encoder, where the z acted on goes stale. For
    # the same reason imagined transitions are kept for one iteration only (their task latents
    # come from the label encoder of the iteration that imagined them).
    **{
        name: DataVariant(
            grid,
            sources,
            protocol=("explore_exploit", "random"),
            real_latent="task",
            fresh_imagination=True if sources != ("R",) else None,
        )
        for name, grid, sources in (
            ("R8x", (4, 2), ("R",)),
            ("R16x", (4, 4), ("R",)),
            ("R8IR8x", (4, 2), ("R", "IR")),
            ("R8I8x", (4, 2), ("R", "I")),
        )
    },
    "oracle": DataVariant((4, 2), ("R",), oracle=True),
    "blind": DataVariant((4, 2), ("R",), oracle=True, blind=True),
    # On the training tasks of a family's published splits (the point robot's: oyster's 80).
    "Rref": DataVariant((4, 2), ("R",), benchmark=True),
    "oracle_ref": DataVariant((4, 2), ("R",), oracle=True, benchmark=True),
    "blind_ref": DataVariant((4, 2), ("R",), oracle=True, blind=True, benchmark=True),
}


def family_grid(family: TaskFamily, train_grid: Sequence[int]) -> list[int]:
    """A variant's grid on ``family``.

    As written, or on a one-factor family (Pick-Place) as many values of its factor as the grid
    has points (R8: 8, R16: 16).
    """
    if family.num_factors == 1:
        return [math.prod(train_grid)]
    return list(train_grid)


def benchmark_splits(family: TaskFamily, seed: int) -> TaskSplits:
    """The family's published splits (`MetaEnv.benchmark_splits`).

    Raises:
        ValueError: the family publishes none.
    """
    make = get_env_class(family.name).benchmark_splits
    if make is None:
        publishing = sorted(n for n, env in ENV_CLASSES.items() if env.benchmark_splits)
        raise ValueError(
            f"{family.name} publishes no benchmark splits, so the *_ref variants do not apply "
            f"to it (families with them: {', '.join(publishing)})"
        )
    return make(seed)


def own_variant(
    name: str,
    definition: Mapping[str, Any] | None,
    library: Mapping[str, Any],
    parse: Callable[[Mapping[str, Any]], Any],
) -> dict[str, Any] | None:
    """What a run config keeps of a variant's ``definition``: None where ``name`` defines it.

    A name in ``library`` with no definition, or with the library's own (as ``parse`` reads
    it), is the library's variant: None. A name of one's own needs a definition, which is
    checked (``parse`` raises on a bad one) and returned as JSON holds it.

    Raises:
        ValueError: an unknown name without a definition, or a library name with another one.
    """
    if definition is None:
        if name not in library:
            raise ValueError(
                f"unknown variant {name!r}; choose one of {list(library)}, or define your own"
            )
        return None
    parsed = parse(definition)
    if name not in library:
        return json.loads(json.dumps(dict(definition)))
    if parsed == library[name]:
        return None
    raise ValueError(
        f"variant {name!r} is the library's ({library[name]}), not {dict(definition)}; "
        "give a variant of your own another name"
    )
