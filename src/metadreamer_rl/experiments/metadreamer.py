"""One MetaDreamer meta-training run, end to end: train (checkpointed), evaluate, plot.

`run_metadreamer` is what the hydra recipe ``recipes/metadreamer`` calls; rerunning it on the
same run directory resumes from the last checkpoint, and on a finished one returns its metrics.
Its data variants (R8, R8I8, ...) are in `metadreamer_rl.experiments.variants`.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from metadreamer_rl.algorithms import (
    EncoderDecoderConfig,
    MetaDreamerConfig,
    MetaDreamerTrainer,
)
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, RunCheckpoint
from metadreamer_rl.config import config_fields
from metadreamer_rl.experiments.family_hooks import family_run_defaults
from metadreamer_rl.experiments.runner import (
    CURVE_FIELDS,
    RunSettings,
    RunSpec,
    random_policy_result,
    run_meta_training,
)
from metadreamer_rl.experiments.variants import (
    VARIANTS,
    DataVariant,
    benchmark_splits,
    family_grid,
    own_variant,
)
from metadreamer_rl.families import get_env_class
from metadreamer_rl.tasks import TaskFamily, TaskSplits, make_splits

__all__ = [
    "CURVE_FIELDS",
    "HELD_OUT_TASKS",
    "POLICY_MODEL_DEFAULTS",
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


POLICY_MODEL_DEFAULTS: dict[str, Any] = {"min_context_length": 4, "alpha_imagined": 10.0}
"""Where a MetaDreamer run's encoder-decoder differs from the encoder-decoder study's (the
paper's objective). Its posteriors train on short prefixes too, since meta-test infers z
online from the first transition on. And its encoder also learns from the decoder's
imagined context between the real tasks (``alpha_imagined``): trained on 8 tasks alone it
names those tasks but reads nothing of the tasks between, worst on a family whose tasks
differ in their rewards only (the polar-goal test family; measured in the commit message
that set it). The weight is small because a plain reward network's imagined rewards are only
roughly right between the tasks; a family with a reward model (`MetaEnv.reward_model`) can
afford more (Navigation-2D's 200).
"""


def model_defaults(family: str) -> dict[str, Any]:
    """`POLICY_MODEL_DEFAULTS`, then the family's encoder-decoder and MetaDreamer model defaults."""
    family_model = family_run_defaults(family, "encoder_decoder").get("model", {})
    own = family_run_defaults(family, "metadreamer").get("model", {})
    return {**POLICY_MODEL_DEFAULTS, **family_model, **own}


def held_out_splits(family: TaskFamily, seed: int) -> TaskSplits:
    """The splits whose interpolation and extrapolation sets every variant is tested on.

    The family's published ones where it has them (`MetaEnv.benchmark_splits`), else
    `make_splits`' around the R8 grid.
    """
    if get_env_class(family.name).benchmark_splits is not None:
        return benchmark_splits(family, seed)
    return make_splits(
        family,
        train_grid=family_grid(family, HELD_OUT_GRID),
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
    """Data variant: a name in `VARIANTS` (real tasks, sources, oracle), or a name of your own
    with ``data``."""
    loop: dict[str, Any] = field(default_factory=dict)
    """Fields of `MetaDreamerConfig` except those the variant sets (sources, oracle)."""
    model: dict[str, Any] = field(default_factory=dict)
    """Fields of `EncoderDecoderConfig`."""
    data: dict[str, Any] | None = None
    """A variant of your own: the fields of `DataVariant` (None: ``VARIANTS[variant]``). Given
    for a library variant it must equal that variant's, and is then dropped."""

    omitted_when_none: ClassVar[tuple[str, ...]] = ("data",)  # unset: a library variant
    resolved_fields: ClassVar[tuple[str, ...]] = ("loop", "model")

    def __post_init__(self) -> None:
        get_env_class(self.family)  # raises on an unknown family
        self.data = own_variant(self.variant, self.data, VARIANTS, DataVariant.from_dict)
        super().__post_init__()
        # The variant's tasks checked before any work (a layout of one's own, a benchmark
        # variant on a family without published splits).
        self.data_variant().train_tasks(get_env_class(self.family).family, self.seed)
        self.loop_config()  # validates the loop and model fields early, before any work
        self.model_config()

    def _problems(self) -> list[str]:
        problems = super()._problems()
        owned = sorted(set(self.loop) & set(self.data_variant().loop_overrides()))
        if owned:
            problems.append(f"loop fields {owned} are set by the variant; choose a variant instead")
        return problems

    def data_variant(self) -> DataVariant:
        """The variant's real tasks and sources (``VARIANTS[variant]`` or ``data``)."""
        return VARIANTS[self.variant] if self.data is None else DataVariant.from_dict(self.data)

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
        return MetaDreamerConfig.from_dict({**self.loop, **self.data_variant().loop_overrides()})

    def model_config(self) -> EncoderDecoderConfig:
        """The encoder-decoder config."""
        return EncoderDecoderConfig.from_dict(self.model)

    def resolved_configs(self) -> dict[str, Any]:
        """Both trainer configs, defaults included, as its checkpoint holds them."""
        return {
            "config": config_fields(self.loop_config()),
            "model_config": config_fields(self.model_config()),
        }

    def run_name(self) -> str:
        """``{family}__{variant}__{seed}``."""
        return f"{self.family}__{self.variant}__{self.seed}"

    def make_trainer(self) -> MetaDreamerTrainer:
        """A fresh trainer on the variant's real tasks."""
        family = get_env_class(self.family).family
        return MetaDreamerTrainer(
            self.data_variant().train_tasks(family, self.seed),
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
        unchecked=config.resolved_fields,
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
        resolved_fields=config.resolved_fields,
    )

    def extra(trainer: MetaDreamerTrainer) -> dict[str, Any]:
        between = trainer.between_task_error(seed=config.seed)  # leaves the RNG streams alone
        return {
            "family": config.family,
            "method": "metadreamer",
            "variant": config.variant,
            "seed": config.seed,
            **({"between_tasks": between} if between else {}),
        }

    return run_meta_training(
        config.make_trainer, spec, run_dir, progress=progress, extra_metrics=extra
    )
