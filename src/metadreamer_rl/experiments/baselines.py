"""One PEARL or MAML meta-training run, end to end, on the tasks MetaDreamer's runs use.

`run_baseline` trains with `run_meta_training` (checkpointed, resumable, learning curve) and
tests on the same held-out interpolation and extrapolation tasks as every MetaDreamer variant
(`held_out_splits`). The variant names the real training tasks only: ``R8`` is
``family.grid([4, 2])`` (MetaDreamer's R8 tasks), ``R16`` is ``family.grid([4, 4])``, ``Rref``
the training tasks of the family's published splits (the point robot's: oyster's 80 goals).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from metadreamer_rl.algorithms.maml import MAMLConfig, MAMLTrainer
from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.algorithms.recurrent_sac import RecurrentSACConfig, RecurrentSACTrainer
from metadreamer_rl.config import config_fields
from metadreamer_rl.experiments.family_hooks import family_run_defaults
from metadreamer_rl.experiments.metadreamer import VARIANTS, held_out_splits
from metadreamer_rl.experiments.runner import (
    MetaTrainer,
    RunSettings,
    RunSpec,
    run_meta_training,
)
from metadreamer_rl.families import get_env_class

__all__ = ["BASELINE_VARIANTS", "METHODS", "BaselineRunConfig", "run_baseline"]

METHODS: dict[str, tuple[type, type]] = {
    "pearl": (PEARLConfig, PEARLTrainer),
    "maml": (MAMLConfig, MAMLTrainer),
    "recurrent_sac": (RecurrentSACConfig, RecurrentSACTrainer),
}
BASELINE_VARIANTS = ("R8", "R16", "Rref")
"""Real training task sets (MetaDreamer's variants of the same names, real data only; "Rref":
the family's published training tasks, where it has them)."""


@dataclass
class BaselineRunConfig(RunSettings):
    """Everything one baseline run depends on (with the `RunSettings` fields)."""

    method: str = "pearl"
    """"pearl", "maml" or "recurrent_sac"."""
    family: str = "navigation2d"
    """Task family name."""
    variant: str = "R8"
    """Real training tasks: "R8" or "R16"."""
    algo: dict[str, Any] = field(default_factory=dict)
    """Fields of the method's config (`PEARLConfig` or `MAMLConfig`)."""

    config_name: ClassVar[str] = "baseline run config"
    resolved_fields: ClassVar[tuple[str, ...]] = ("algo",)

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(f"unknown method {self.method!r}; choose one of {sorted(METHODS)}")
        family = get_env_class(self.family).family  # raises on an unknown family
        super().__post_init__()
        self.algo_config()  # validates the algorithm's fields before any work
        if self.variant in BASELINE_VARIANTS:  # e.g. Rref on a family without published splits
            VARIANTS[self.variant].train_tasks(family, self.seed)

    def _problems(self) -> list[str]:
        problems = super()._problems()
        if self.variant not in BASELINE_VARIANTS:
            problems.append(f"variant must be one of {BASELINE_VARIANTS}, got {self.variant!r}")
        return problems

    @classmethod
    def for_family(
        cls, method: str, family: str, *, algo: dict[str, Any] | None = None, **overrides: Any
    ) -> BaselineRunConfig:
        """The method config's defaults, then the family's (`MetaEnv.run_defaults`), then algo."""
        defaults = family_run_defaults(family, method)
        return cls.from_dict(
            {"method": method, "family": family, **overrides, "algo": {**defaults, **(algo or {})}}
        )

    def algo_config(self) -> PEARLConfig | MAMLConfig:
        """The method's config."""
        config_class, _ = METHODS[self.method]
        return config_class.from_dict(dict(self.algo))

    def resolved_configs(self) -> dict[str, Any]:
        """The trainer's config, defaults included, as its checkpoint holds it."""
        return {"config": config_fields(self.algo_config())}

    def run_name(self) -> str:
        """``{family}__{method}-{variant}__{seed}``."""
        return f"{self.family}__{self.method}-{self.variant}__{self.seed}"

    def make_trainer(self) -> MetaTrainer:
        """A fresh trainer on the variant's real tasks."""
        _, trainer_class = METHODS[self.method]
        family = get_env_class(self.family).family
        tasks = VARIANTS[self.variant].train_tasks(family, self.seed)
        return trainer_class(tasks, self.algo_config(), device=self.device, seed=self.seed)


def run_baseline(
    config: BaselineRunConfig, run_dir: str | Path, *, progress: bool = True
) -> dict[str, Any]:
    """Meta-trains and evaluates one baseline run; resumes from its checkpoint in ``run_dir``.

    Writes what `run_meta_training` writes; returns the metrics dict.
    """
    spec = RunSpec(
        name=config.run_name(),
        kind=f"{config.method}_run",
        config=config.to_dict(),
        iterations=config.algo_config().iterations,
        splits=held_out_splits(get_env_class(config.family).family, config.seed),
        seed=config.seed,
        eval_every=config.eval_every,
        checkpoint_every=config.checkpoint_every,
        logger=config.logger,
        resolved=config.resolved_configs(),
        resolved_fields=config.resolved_fields,
    )
    extra = {
        "family": config.family,
        "method": config.method,
        "variant": config.variant,
        "seed": config.seed,
    }
    return run_meta_training(
        config.make_trainer, spec, run_dir, progress=progress, extra_metrics=lambda _: extra
    )
