"""One MetaDreamer meta-training run, end to end: train (checkpointed), evaluate, plot.

`run_metadreamer` is what the hydra recipe ``recipes/metadreamer`` calls; rerunning it on the
same run directory resumes from the last checkpoint, and on a finished one returns its metrics.

Data variants (the paper's names: letters are the sources, numbers the real tasks):

======== ============ =========== =============================================
variant  real tasks   sources     meaning
======== ============ =========== =============================================
R8       8 = [4, 2]   R           real data only
R16      16 = [4, 4]  R           real data only, twice the tasks
R8IR8    8 = [4, 2]   R, IR       plus MDP-imagination of the real tasks
R8I8     8 = [4, 2]   R, I        plus imaginary (interpolated) tasks
R16I8    16 = [4, 4]  R, I        plus imaginary tasks, on 16 real tasks
R8I8s    8 staggered  R, I        R8I8 on rows of 3, 2, 3 tasks (an interior second factor)
R8x      8 = [4, 2]   R           R8 explore-exploit: z from a random-action episode, held
R8I8x    8 = [4, 2]   R, I        R8I8 explore-exploit: z from a random-action episode, held
oracle   8 = [4, 2]   R           SAC given the normalised true factors, not z
blind    8 = [4, 2]   R           the same SAC given zeros: task-blind, trained on every task
======== ============ =========== =============================================

``[a, b]`` is ``family.grid([a, b])``: a values of the first factor times b of the second (both
families have two factors). The held-out tasks are the same for every variant, so that the
variants compare: the interpolation and extrapolation sets of
``make_splits(family, train_grid=[4, 2], seed=seed)``, whose training set is R8's. R16's grid
holds R8's tasks and two more values of the second factor inside its range, so some
interpolation tasks lie close to an R16 training task: the advantage more real tasks give.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch

from metadreamer_rl.algorithms import (
    EncoderDecoderConfig,
    MetaDreamerConfig,
    MetaDreamerTrainer,
)
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, RunCheckpoint
from metadreamer_rl.experiments import encoder_decoder
from metadreamer_rl.experiments.family_hooks import family_run_defaults
from metadreamer_rl.experiments.runner import (
    CURVE_FIELDS,
    MetaTrainer,
    RunSettings,
    RunSpec,
    random_policy_result,
    run_meta_training,
)
from metadreamer_rl.families import get_env_class
from metadreamer_rl.tasks import TaskFamily, TaskSet, TaskSplits, make_splits

__all__ = [
    "CURVE_FIELDS",
    "HELD_OUT_TASKS",
    "MODEL_DEFAULTS",
    "VARIANTS",
    "DataVariant",
    "MetaDreamerRunConfig",
    "held_out_splits",
    "load_trainer",
    "model_defaults",
    "random_policy_result",
    "run_metadreamer",
]

CHECKPOINT_KIND = "metadreamer_run"
HELD_OUT_GRID = (4, 2)
"""The training grid whose `make_splits` gives every variant's held-out tasks."""
HELD_OUT_TASKS = 64
"""Interpolation and extrapolation tasks each: enough that the mean return over them is not
set by which few tasks were drawn."""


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

    def train_tasks(self, family: TaskFamily) -> TaskSet:
        """The real meta-training tasks of ``family``."""
        if self.layout is None:
            return family.grid(list(self.train_grid))
        unit = torch.tensor(self.layout, dtype=torch.float32)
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
}

# The encoder-decoder run's model defaults, plus two the policy needs: posteriors trained on
# short prefixes, since meta-test infers z online from the first transition on, and batches of
# 16 tasks, so that every task of R16 is in every batch as every task of R8 is.
MODEL_DEFAULTS: dict[str, Any] = {
    **encoder_decoder.MODEL_DEFAULTS,
    "tasks_per_batch": 16,
    "min_context_length": 4,
}


def model_defaults(family: str) -> dict[str, Any]:
    """`MODEL_DEFAULTS`, then the family's encoder-decoder and MetaDreamer model defaults."""
    family_model = family_run_defaults(family, "encoder_decoder").get("model", {})
    own = family_run_defaults(family, "metadreamer").get("model", {})
    return {**MODEL_DEFAULTS, **family_model, **own}


def held_out_splits(family: TaskFamily, seed: int) -> TaskSplits:
    """The splits whose interpolation and extrapolation sets every variant is tested on."""
    return make_splits(
        family,
        train_grid=list(HELD_OUT_GRID),
        num_interpolation=HELD_OUT_TASKS,
        num_extrapolation=HELD_OUT_TASKS,
        seed=seed,
    )


def _not_none(values: dict[str, Any] | None) -> dict[str, Any]:
    return {k: v for k, v in (values or {}).items() if v is not None}


@dataclass
class MetaDreamerRunConfig(RunSettings):
    """Everything one MetaDreamer run depends on (with the `RunSettings` fields)."""

    family: str = "navigation2d"
    """Task family name."""
    variant: str = "R8"
    """Data variant (see VARIANTS): real tasks, sources, oracle."""
    loop: dict[str, Any] = field(default_factory=dict)
    """Fields of `MetaDreamerConfig` except those the variant sets (sources, oracle)."""
    model: dict[str, Any] = field(default_factory=dict)
    """Fields of `EncoderDecoderConfig`."""

    def __post_init__(self) -> None:
        get_env_class(self.family)  # raises on an unknown family
        if self.variant not in VARIANTS:  # the variant's loop fields are read below
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {list(VARIANTS)}")
        super().__post_init__()
        self.loop_config()  # validates the loop and model fields early, before any work
        self.model_config()

    def _problems(self) -> list[str]:
        problems = super()._problems()
        owned = sorted(set(self.loop) & set(VARIANTS[self.variant].loop_overrides()))
        if owned:
            problems.append(f"loop fields {owned} are set by the variant; choose a variant instead")
        return problems

    @classmethod
    def for_family(
        cls,
        family: str,
        *,
        variant: str | None = None,
        loop: dict[str, Any] | None = None,
        model: dict[str, Any] | None = None,
        **overrides: Any,
    ) -> MetaDreamerRunConfig:
        """Library defaults, then the family's (`MetaEnv.run_defaults`), then the arguments.

        Arguments that are None keep the defaults.
        """
        get_env_class(family)
        family_fields = dict(family_run_defaults(family, "metadreamer"))
        family_loop = family_fields.pop("loop", {})
        family_fields.pop("model", None)  # in model_defaults
        return cls.from_dict(
            {
                "family": family,
                **family_fields,
                **_not_none({"variant": variant, **overrides}),
                "loop": {**family_loop, **_not_none(loop)},
                "model": {**model_defaults(family), **_not_none(model)},
            }
        )

    def loop_config(self) -> MetaDreamerConfig:
        """The loop config with the variant's sources and oracle flag."""
        return MetaDreamerConfig.from_dict({**self.loop, **VARIANTS[self.variant].loop_overrides()})

    def model_config(self) -> EncoderDecoderConfig:
        """The encoder-decoder config."""
        return EncoderDecoderConfig.from_dict(self.model)

    def resolved_configs(self) -> dict[str, Any]:
        """Both trainer configs, defaults included, as its checkpoint holds them."""
        return {"config": asdict(self.loop_config()), "model_config": asdict(self.model_config())}

    def run_name(self) -> str:
        """``{family}__{variant}__{seed}``."""
        return f"{self.family}__{self.variant}__{self.seed}"

    def make_trainer(self) -> MetaDreamerTrainer:
        """A fresh trainer on the variant's real tasks."""
        family = get_env_class(self.family).family
        return MetaDreamerTrainer(
            VARIANTS[self.variant].train_tasks(family),
            self.loop_config(),
            self.model_config(),
            device=self.device,
            seed=self.seed,
        )


# ---- the run ------------------------------------------------------------------------------------


def load_trainer(config: MetaDreamerRunConfig, run_dir: str | Path) -> MetaDreamerTrainer:
    """The trainer of a run at its last checkpoint (e.g. to roll out its policy)."""
    trainer = config.make_trainer()
    RunCheckpoint(
        Path(run_dir) / CHECKPOINT_FILE,
        kind=CHECKPOINT_KIND,
        config=config.to_dict(),
        trainer=trainer,
    ).restore({"trainer"})
    return trainer


def run_metadreamer(
    config: MetaDreamerRunConfig, run_dir: str | Path, *, progress: bool = True
) -> dict[str, Any]:
    """Meta-trains and evaluates one variant; resumes from its checkpoint in ``run_dir``.

    Writes into ``run_dir``: ``config.json``, ``checkpoint.torchrl``, ``logs/`` (scalars),
    ``learning_curve.csv`` / ``.png`` (interpolation returns against real transitions) and
    ``metrics.json`` (returns on the interpolation and extrapolation tasks); see
    `run_meta_training`. Returns the metrics dict. A run whose ``config.json`` matches and whose
    ``metrics.json`` exists is finished: its metrics are returned without loading anything.

    Raises:
        CheckpointError: the checkpoint is corrupt or was written by another config.
    """
    family = get_env_class(config.family).family
    spec = RunSpec(
        name=config.run_name(),
        kind=CHECKPOINT_KIND,
        config=config.to_dict(),
        iterations=config.loop_config().iterations,
        splits=held_out_splits(family, config.seed),
        seed=config.seed,
        eval_every=config.eval_every,
        checkpoint_every=config.checkpoint_every,
        logger=config.logger,
        resolved=config.resolved_configs(),
    )

    def extra(trainer: MetaTrainer) -> dict[str, Any]:
        return {
            "family": config.family,
            "method": "metadreamer",
            "variant": config.variant,
            "seed": config.seed,
            "policy_updates": trainer.policy_updates,
        }

    return run_meta_training(
        config.make_trainer, spec, run_dir, progress=progress, extra_metrics=extra
    )
