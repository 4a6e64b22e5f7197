"""One encoder-decoder run, end to end: collect, train (checkpointed), evaluate, plot.

`run_encoder_decoder` is what the hydra recipe ``recipes/encoder_decoder`` and the report
command call; rerunning it on the same run directory resumes from the last checkpoint.
"""

from __future__ import annotations

import inspect
import json
import time
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import ModuleType
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase

from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.algorithms.loop import Every
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, RunCheckpoint
from metadreamer_rl.config import Config, config_fields
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.evaluation.metrics import evaluate_encoder_decoder
from metadreamer_rl.experiments.family_hooks import family_analysis, family_run_defaults
from metadreamer_rl.experiments.logging import LOGGERS, log_scalars, make_logger
from metadreamer_rl.experiments.run_dirs import RESOLVED_CONFIG_FILE
from metadreamer_rl.experiments.variants import own_variant
from metadreamer_rl.families import get_env_class
from metadreamer_rl.imagination import active_dimensions
from metadreamer_rl.plotting import plot_latents_vs_factors, save_figure

__all__ = [
    "FAMILY_METRIC_PREFIX",
    "EncoderDecoderRunConfig",
    "load_encoder_decoder",
    "run_encoder_decoder",
]

CHECKPOINT_KIND = "encoder_decoder_run"
FAMILY_METRIC_PREFIX = "family/"
"""Prefix of the metrics a family's ``encoder_decoder_metrics`` hook adds to ``metrics.json``."""
VARIANTS: dict[str, dict[str, Any]] = {
    # The paper's ablation table, as overrides of the model config.
    "metadreamer": {},
    "beta1": {"beta": 1.0},
    "no_physics": {"physics": False},
    "mlp_encoder": {"encoder": "mlp"},
    "attention_encoder": {"encoder": "attention"},
    "no_intra": {"alpha_intra": 0.0},
    "no_inter": {"alpha_inter": 0.0},
    "no_cluster": {"alpha_intra": 0.0, "alpha_inter": 0.0},
}


def _checked_overrides(overrides: Mapping[str, Any]) -> dict[str, Any]:
    """An ablation's model-field overrides, each field checked to be one of the model's."""
    EncoderDecoderConfig.from_dict({**asdict(EncoderDecoderConfig()), **overrides})
    return dict(overrides)


@dataclass
class EncoderDecoderRunConfig(Config):
    """Everything one encoder-decoder run depends on."""

    family: str = "navigation2d"
    """Task family name."""
    variant: str = "metadreamer"
    """Ablation variant: a name in `VARIANTS`, or a name of your own with ``ablation``; its
    overrides apply on top of ``model``."""
    seed: int = 0
    """Seeds tasks, data, initialisation and evaluation."""
    num_train_tasks: int = 32
    """Meta-training tasks, drawn uniformly over the factor ranges."""
    rollouts_per_task: int = 8
    """Exploration rollouts of a horizon each, per task."""
    exploration: str = "random"
    """Exploration policy: "random" or "ou" (temporally correlated, continuous actions)."""
    collection_workers: int = 1
    """Processes that collect the exploration data (`collect_transitions`' ``workers``): worth
    it where stepping the env is expensive (Walker-2D, Pick-Place). The data depend on it."""
    num_steps: int = 3000
    """Encoder-decoder gradient steps."""
    checkpoint_every: int = 250
    """Steps between checkpoints (an interruption loses at most this many)."""
    log_every: int = 25
    """Steps between logged training scalars."""
    logger: str = "csv"
    """"csv" (default), "wandb" (offline mode) or "none"."""
    device: str = "cpu"
    """Torch device."""
    evaluation: dict[str, Any] = field(default_factory=dict)
    """Keyword overrides for `evaluate_encoder_decoder` (e.g. num_train_batches)."""
    model: dict[str, Any] = field(default_factory=dict)
    """Fields of `EncoderDecoderConfig` (before the variant's overrides)."""
    ablation: dict[str, Any] | None = None
    """A variant of your own: the `EncoderDecoderConfig` fields it overrides (None:
    ``VARIANTS[variant]``). Given for a library variant it must equal that variant's, and is
    then dropped."""

    config_name: ClassVar[str] = "run config"
    omitted_when_none: ClassVar[tuple[str, ...]] = ("ablation",)  # unset: a library variant
    resolved_fields: ClassVar[tuple[str, ...]] = ("model",)
    """Fields whose every effect ``resolved_configs()`` holds (`RunSpec.resolved_fields`)."""
    positive: ClassVar[tuple[str, ...]] = (
        "num_train_tasks",
        "rollouts_per_task",
        "collection_workers",
        "num_steps",
        "checkpoint_every",
        "log_every",
    )

    def __post_init__(self) -> None:
        get_env_class(self.family)  # raises on an unknown family
        self.ablation = own_variant(self.variant, self.ablation, VARIANTS, _checked_overrides)
        super().__post_init__()
        self.model_config()  # validates the model fields early, before any work

    def _problems(self) -> list[str]:
        problems = []
        if self.exploration not in ("random", "ou"):
            problems.append(f"exploration must be 'random' or 'ou', got {self.exploration!r}")
        if self.logger not in LOGGERS:
            problems.append(f"logger must be 'csv', 'wandb' or 'none', got {self.logger!r}")
        settable = set(inspect.signature(evaluate_encoder_decoder).parameters) - {
            "env_class",
            "encoder",
            "decoder",
            "replay",
            "tasks",
            "context_length",
            "fit_terminal_transitions",
            "policy",
            "seed",
        }
        unknown = sorted(set(self.evaluation) - settable)
        if unknown:
            problems.append(f"unknown evaluation fields {unknown}; known: {sorted(settable)}")
        return problems

    @classmethod
    def for_family(
        cls, family: str, *, model: dict[str, Any] | None = None, **overrides: Any
    ) -> EncoderDecoderRunConfig:
        """Library defaults, then the family's (`MetaEnv.run_defaults`), then ``overrides``.

        Raises ValueError when ``model`` sets a field the variant sets to another value (the
        variant's would win): choose another variant instead.
        """
        family_fields = family_run_defaults(family, "encoder_decoder")
        family_model = family_fields.pop("model", {})
        fields_ = {**family_fields, **{k: v for k, v in overrides.items() if v is not None}}
        own_model = {k: v for k, v in (model or {}).items() if v is not None}
        config = cls.from_dict(
            {"family": family, **fields_, "model": {**family_model, **own_model}}
        )
        variant = config.variant_overrides()
        clash = sorted(k for k, v in own_model.items() if k in variant and variant[k] != v)
        if clash:
            raise ValueError(
                f"model fields {clash} are set by variant {config.variant!r} "
                f"({ {k: variant[k] for k in clash} }); drop them or choose another variant"
            )
        return config

    def variant_overrides(self) -> dict[str, Any]:
        """The model fields the variant sets (``VARIANTS[variant]`` or ``ablation``)."""
        return dict(VARIANTS[self.variant] if self.ablation is None else self.ablation)

    def model_config(self) -> EncoderDecoderConfig:
        """The model config with the variant's overrides applied."""
        return EncoderDecoderConfig.from_dict({**self.model, **self.variant_overrides()})

    def resolved_configs(self) -> dict[str, Any]:
        """The trainer's config, defaults included, as its checkpoint holds it."""
        return {"config": config_fields(self.model_config())}

    def run_name(self) -> str:
        """``{family}__{variant}__{seed}``."""
        return f"{self.family}__{self.variant}__{self.seed}"


def run_encoder_decoder(
    config: EncoderDecoderRunConfig, run_dir: str | Path, *, progress: bool = True
) -> dict[str, Any]:
    """Trains and evaluates one encoder-decoder; resumes from its checkpoint in ``run_dir``.

    Writes into ``run_dir``: ``config.json``, ``checkpoint.torchrl``, ``logs/`` (training curves),
    ``metrics.json`` (the five metrics, and under `FAMILY_METRIC_PREFIX` those of the family's
    ``encoder_decoder_metrics`` hook), the figure ``latents_vs_factors.png`` and those of the
    family's ``encoder_decoder_figures`` hook (`MetaEnv.analysis`: Navigation-2D's reward
    sweeps, Walker-2D's reward over velocity, Highway-Merging-v0's rear acceleration
    profiles). Returns the metrics.
    """
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    config_dict = config.to_dict()
    env_class = get_env_class(config.family)
    device = torch.device(config.device)

    # Data are a deterministic function of the seed, so a resumed run recollects them.
    tasks = env_class.family.sample_uniform(config.num_train_tasks, seed=config.seed)
    model_config = config.model_config()
    data = collect_transitions(
        tasks,
        rollouts_per_task=config.rollouts_per_task,
        policy=config.exploration,
        seed=config.seed,
        device=device,
        workers=config.collection_workers,
    )
    replay = TaskReplay(
        capacity_per_task=config.rollouts_per_task * env_class.horizon,
        context_length=model_config.context_length,
        device=device,
    )
    replay.extend(data)

    trainer = EncoderDecoderTrainer(env_class, model_config, device=device, seed=config.seed)
    progress_state: dict[str, Any] = {"logger": None}  # a JSON component, restored in place
    checkpoint = RunCheckpoint(
        run_dir / CHECKPOINT_FILE,
        kind=CHECKPOINT_KIND,
        config=config_dict,
        unchecked=config.resolved_fields,  # the trainer checks its own config
        trainer=trainer,
        run=progress_state,
    )
    if checkpoint.exists():
        checkpoint.restore()
        if progress:
            print(f"resuming {config.run_name()} from step {trainer.iteration}")
    # Written only once any checkpoint is known to match, so that a refused run leaves the
    # directory describing the run it holds.
    (run_dir / "config.json").write_text(json.dumps(config_dict, indent=2))
    logger = make_logger(config.logger, run_dir, config.run_name(), progress_state["logger"])

    def save_checkpoint() -> None:
        progress_state["logger"] = logger.state_dict() if logger is not None else None
        checkpoint.save()

    def log(step: int, metrics: TensorDictBase) -> None:
        log_scalars(logger, "train", metrics, step)

    start = time.perf_counter()
    trainer.train(
        replay,
        config.num_steps,
        progress=progress,
        hooks=[
            Every(config.log_every, log, at_end=False),
            Every(
                config.checkpoint_every, lambda *_: save_checkpoint(), at_end=False, on_stop=True
            ),
        ],
    )
    save_checkpoint()  # the end, also where the last interval is partial
    train_seconds = time.perf_counter() - start

    evaluation = {"policy": config.exploration, "seed": config.seed, **config.evaluation}
    metrics = evaluate_encoder_decoder(
        trainer.env_class,
        trainer.encoder,
        trainer.decoder,
        replay,
        tasks,
        context_length=trainer.config.context_length,
        fit_terminal_transitions=trainer.config.fit_terminal_transitions,
        **evaluation,
    )
    analysis = family_analysis(config.family)
    if analysis is not None and hasattr(analysis, "encoder_decoder_metrics"):
        family_metrics = analysis.encoder_decoder_metrics(trainer, config.seed)
        metrics |= {f"{FAMILY_METRIC_PREFIX}{name}": v for name, v in family_metrics.items()}
    metrics["train_seconds_this_session"] = train_seconds
    log_scalars(
        logger,
        "eval",
        {k: v for k, v in metrics.items() if isinstance(v, float)},
        trainer.iteration,
    )
    (run_dir / RESOLVED_CONFIG_FILE).write_text(json.dumps(config.resolved_configs(), indent=2))
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=2))
    _write_figures(trainer, replay, tasks, run_dir, config.seed, analysis)
    return metrics


def load_encoder_decoder(
    run_dir: str | Path, *, device: str | torch.device = "cpu"
) -> EncoderDecoderTrainer:
    """The trainer of a run directory written by `run_encoder_decoder`, as last checkpointed."""
    run_dir = Path(run_dir)
    saved = run_dir / "config.json"
    if not saved.exists():
        raise FileNotFoundError(f"{run_dir} holds no encoder-decoder run (no config.json)")
    config_dict = json.loads(saved.read_text())
    config = EncoderDecoderRunConfig.from_dict(config_dict)
    trainer = EncoderDecoderTrainer(
        get_env_class(config.family), config.model_config(), device=device, seed=config.seed
    )
    RunCheckpoint(
        run_dir / CHECKPOINT_FILE,
        kind=CHECKPOINT_KIND,
        config=config_dict,
        unchecked=config.resolved_fields,
        trainer=trainer,
    ).restore({"trainer"})
    return trainer


def _write_figures(
    trainer: EncoderDecoderTrainer,
    replay: TaskReplay,
    tasks,
    run_dir: Path,
    seed: int,
    analysis: ModuleType | None,
) -> None:
    """The latents-vs-factors figure, and those of the family's analysis module (if any)."""
    context = replay.sample_context(8, tasks.task_ids.tolist())
    loc, scale = trainer.infer(context)  # [N, M, Z]
    active = active_dimensions(loc.flatten(0, 1), scale.flatten(0, 1))
    factors = tasks.factors[:, None].expand(-1, loc.shape[1], -1)
    fig = plot_latents_vs_factors(
        loc.flatten(0, 1).cpu(),
        factors.flatten(0, 1),
        tasks.family.factor_names,
        active=active.cpu(),
        title=f"{tasks.family.name}: latent context per window",
    )
    save_figure(fig, run_dir / "latents_vs_factors.png")
    if analysis is not None and hasattr(analysis, "encoder_decoder_figures"):
        analysis.encoder_decoder_figures(trainer, context, run_dir, seed)
