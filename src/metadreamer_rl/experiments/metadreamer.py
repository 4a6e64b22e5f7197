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
oracle   8 = [4, 2]   R           SAC given the normalised true factors, not z
======== ============ =========== =============================================

``[a, b]`` is ``family.grid([a, b])``: a values of the first factor times b of the second (both
families have two factors). The held-out tasks are the same for every variant, so that the
variants compare: the interpolation and extrapolation sets of
``make_splits(family, train_grid=[4, 2], seed=seed)``, whose training set is R8's. R16's grid
holds R8's tasks and two more values of the second factor inside its range, so some
interpolation tasks lie close to an R16 training task: the advantage more real tasks give.
"""

from __future__ import annotations

import csv
import json
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import torch
from torchrl.envs.utils import RandomPolicy
from tqdm.auto import tqdm

from metadreamer_rl.algorithms import (
    EncoderDecoderConfig,
    MetaDreamerConfig,
    MetaDreamerTrainer,
)
from metadreamer_rl.checkpoint import CheckpointError, load_checkpoint, save_checkpoint
from metadreamer_rl.config import from_checked_dict
from metadreamer_rl.evaluation.adaptation import AdaptationResult, evaluate_fixed_latents
from metadreamer_rl.experiments import encoder_decoder
from metadreamer_rl.experiments.logging import LOGGERS, log_scalars, make_logger
from metadreamer_rl.families import get_env_class, make_meta_env
from metadreamer_rl.plotting import plot_learning_curves, save_figure
from metadreamer_rl.tasks import TaskFamily, TaskSet, TaskSplits, make_splits

__all__ = [
    "LOOP_DEFAULTS",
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
CURVE_FIELDS = (
    "iteration",
    "real_frames",
    "policy_updates",
    "interpolation_return",
    "interpolation_first_episode",
    "prior_return",
)


@dataclass(frozen=True)
class DataVariant:
    """Which real tasks a variant trains on and which data sources it learns from."""

    train_grid: tuple[int, int]
    """Grid points per factor of the real meta-training tasks."""
    sources: tuple[str, ...]
    """The `MetaDreamerConfig.sources` it sets."""
    oracle: bool = False
    """The `MetaDreamerConfig.oracle` it sets."""

    def train_tasks(self, family: TaskFamily) -> TaskSet:
        """The real meta-training tasks of ``family``."""
        return family.grid(list(self.train_grid))

    def loop_overrides(self) -> dict[str, Any]:
        """The loop-config fields the variant owns."""
        return {"sources": self.sources, "oracle": self.oracle}


VARIANTS: dict[str, DataVariant] = {
    "R8": DataVariant((4, 2), ("R",)),
    "R16": DataVariant((4, 4), ("R",)),
    "R8IR8": DataVariant((4, 2), ("R", "IR")),
    "R8I8": DataVariant((4, 2), ("R", "I")),
    "R16I8": DataVariant((4, 4), ("R", "I")),
    "oracle": DataVariant((4, 2), ("R",), oracle=True),
}
_VARIANT_FIELDS = ("sources", "oracle")

# Per-family overrides of `MetaDreamerConfig` (being tuned).
LOOP_DEFAULTS: dict[str, dict[str, Any]] = {"navigation2d": {}, "cartpole": {}}
# The encoder-decoder run's model defaults, plus two the policy needs: posteriors trained on
# short prefixes, since meta-test infers z online from the first transition on, and batches of
# 16 tasks, so that every task of R16 is in every batch as every task of R8 is.
MODEL_DEFAULTS: dict[str, Any] = {
    **encoder_decoder.MODEL_DEFAULTS,
    "tasks_per_batch": 16,
    "min_context_length": 4,
}


def model_defaults(family: str) -> dict[str, Any]:
    """`MODEL_DEFAULTS` with the encoder-decoder run's defaults for ``family`` on top."""
    family_model = encoder_decoder.FAMILY_DEFAULTS.get(family, {}).get("model", {})
    return {**MODEL_DEFAULTS, **family_model}


def held_out_splits(family: TaskFamily, seed: int) -> TaskSplits:
    """The splits whose interpolation and extrapolation sets every variant is tested on."""
    return make_splits(family, train_grid=list(HELD_OUT_GRID), seed=seed)


def _not_none(values: dict[str, Any] | None) -> dict[str, Any]:
    return {k: v for k, v in (values or {}).items() if v is not None}


@dataclass
class MetaDreamerRunConfig:
    """Everything one MetaDreamer run depends on."""

    family: str = "navigation2d"
    """Task family name."""
    variant: str = "R8"
    """Data variant (see VARIANTS): real tasks, sources, oracle."""
    seed: int = 0
    """Seeds the held-out tasks, training and evaluation."""
    eval_every: int = 5
    """Iterations between learning-curve points (also after pretraining and at the end)."""
    checkpoint_every: int = 1
    """Iterations between checkpoints (an interruption loses at most this many)."""
    logger: str = "csv"
    """"csv" (default), "wandb" (offline mode) or "none"."""
    device: str = "cpu"
    """Torch device."""
    loop: dict[str, Any] = field(default_factory=dict)
    """Fields of `MetaDreamerConfig` except those the variant sets (sources, oracle)."""
    model: dict[str, Any] = field(default_factory=dict)
    """Fields of `EncoderDecoderConfig`."""

    def __post_init__(self) -> None:
        get_env_class(self.family)  # raises on an unknown family
        if self.variant not in VARIANTS:
            raise ValueError(f"unknown variant {self.variant!r}; choose one of {list(VARIANTS)}")
        if self.logger not in LOGGERS:
            raise ValueError(f"logger must be 'csv', 'wandb' or 'none', got {self.logger!r}")
        if isinstance(self.seed, bool) or not isinstance(self.seed, int):
            raise ValueError(f"seed must be an integer, got {self.seed!r}")
        for name in ("eval_every", "checkpoint_every"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        owned = sorted(set(self.loop) & set(_VARIANT_FIELDS))
        if owned:
            raise ValueError(
                f"loop fields {owned} are set by the variant; choose a variant instead"
            )
        self.loop_config()  # validates the loop and model fields early, before any work
        self.model_config()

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
        """The library's defaults for ``family``, updated by the non-None arguments."""
        get_env_class(family)
        return cls.from_dict(
            {
                "family": family,
                **_not_none({"variant": variant, **overrides}),
                "loop": {**LOOP_DEFAULTS.get(family, {}), **_not_none(loop)},
                "model": {**model_defaults(family), **_not_none(model)},
            }
        )

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> MetaDreamerRunConfig:
        """Builds a config, rejecting unknown fields by name."""
        return from_checked_dict(cls, data, "run config")

    def to_dict(self) -> dict[str, Any]:
        """The config as JSON holds it (tuples as lists), as config.json and checkpoints do."""
        return json.loads(json.dumps(asdict(self)))

    def loop_config(self) -> MetaDreamerConfig:
        """The loop config with the variant's sources and oracle flag."""
        return MetaDreamerConfig.from_dict({**self.loop, **VARIANTS[self.variant].loop_overrides()})

    def model_config(self) -> EncoderDecoderConfig:
        """The encoder-decoder config."""
        return EncoderDecoderConfig.from_dict(self.model)

    def run_name(self) -> str:
        """``{family}__{variant}__{seed}``."""
        return f"{self.family}__{self.variant}__{self.seed}"


# ---- evaluation ---------------------------------------------------------------------------------
def _curve_row(trainer: MetaDreamerTrainer, tasks: TaskSet, seed: int) -> dict[str, Any]:
    """A learning-curve point: returns on the interpolation tasks after this much training."""
    adapted = trainer.evaluate(tasks, seed=seed)
    prior = trainer.evaluate_prior(tasks, seed=seed)
    return {
        "iteration": trainer.iteration,
        "real_frames": trainer.real_frames,
        "policy_updates": trainer.policy_updates,
        "interpolation_return": adapted.post_adaptation_return,
        "interpolation_first_episode": adapted.first_episode_return,
        "prior_return": prior.post_adaptation_return,
    }


def random_policy_result(tasks: TaskSet, *, seed: int, device: torch.device) -> AdaptationResult:
    """One episode per task of uniformly random actions, with `evaluate_fixed_latents`' masking.

    The actions come from torch's global RNG, seeded with ``seed`` inside a fork so that the
    training's random stream is untouched and the result depends on the seed alone.
    """
    env = make_meta_env(tasks, seed=seed, device=device)
    devices = [] if device.type == "cpu" else [device]
    with torch.random.fork_rng(devices=devices, device_type=device.type):
        torch.manual_seed(seed)
        # RandomPolicy ignores its input, so the latent is a placeholder of any width.
        return evaluate_fixed_latents(
            env, RandomPolicy(env.action_spec), torch.zeros(len(tasks), 1, device=device)
        )


def _test_metrics(trainer: MetaDreamerTrainer, tasks: TaskSet, seed: int) -> dict[str, Any]:
    """Post-adaptation, first-episode, prior-z and random-policy returns on ``tasks``."""
    adapted = trainer.evaluate(tasks, seed=seed)
    prior = trainer.evaluate_prior(tasks, seed=seed)
    random = random_policy_result(tasks, seed=seed, device=trainer.device)
    names = tasks.family.factor_names
    per_task = [
        {
            "task_id": task_id,
            "factors": dict(zip(names, factors, strict=True)),
            "post_adaptation_return": final,
            "first_episode_return": first,
            "prior_return": prior_final,
            "random_return": random_final,
        }
        for task_id, factors, final, first, prior_final, random_final in zip(
            tasks.task_ids.tolist(),
            tasks.factors.tolist(),
            adapted.per_task_final.tolist(),
            adapted.returns[:, 0].tolist(),
            prior.per_task_final.tolist(),
            random.per_task_final.tolist(),
            strict=True,
        )
    ]
    return {
        "post_adaptation_return": adapted.post_adaptation_return,
        "first_episode_return": adapted.first_episode_return,
        "prior_return": prior.post_adaptation_return,
        "random_return": random.post_adaptation_return,
        "per_task": per_task,
    }


# ---- outputs ------------------------------------------------------------------------------------
def _write_curve(curve: list[dict[str, Any]], run_dir: Path) -> None:
    with (run_dir / "learning_curve.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CURVE_FIELDS)
        writer.writeheader()
        writer.writerows(curve)


def _plot_curve(curve: list[dict[str, Any]], config: MetaDreamerRunConfig, run_dir: Path) -> None:
    def line(name: str) -> list[tuple[float, float]]:
        return [(row["real_frames"], row[name]) for row in curve]

    fig = plot_learning_curves(
        {
            "post-adaptation (inferred z)": line("interpolation_return"),
            "prior z": line("prior_return"),
        },
        styles={"prior z": {"ls": "--", "color": "0.5"}},
        ylabel="return on the interpolation tasks",
        title=config.run_name(),
    )
    save_figure(fig, run_dir / "learning_curve.png")


# ---- the run ------------------------------------------------------------------------------------
def _new_trainer(config: MetaDreamerRunConfig) -> MetaDreamerTrainer:
    family = get_env_class(config.family).family
    return MetaDreamerTrainer(
        VARIANTS[config.variant].train_tasks(family),
        config.loop_config(),
        config.model_config(),
        device=config.device,
        seed=config.seed,
    )


def load_trainer(config: MetaDreamerRunConfig, run_dir: str | Path) -> MetaDreamerTrainer:
    """The trainer of a run at its last checkpoint (e.g. to roll out its policy)."""
    state = load_checkpoint(
        Path(run_dir) / "checkpoint.pt", kind=CHECKPOINT_KIND, config=config.to_dict()
    )
    trainer = _new_trainer(config)
    trainer.load_state_dict(state["trainer"])
    return trainer


def run_metadreamer(
    config: MetaDreamerRunConfig, run_dir: str | Path, *, progress: bool = True
) -> dict[str, Any]:
    """Meta-trains and evaluates one variant; resumes from ``run_dir/checkpoint.pt``.

    Writes into ``run_dir``: ``config.json``, ``checkpoint.pt``, ``logs/`` (training scalars),
    ``learning_curve.csv`` / ``.png`` (interpolation returns against real transitions) and
    ``metrics.json`` (returns on the interpolation and extrapolation tasks). Returns the metrics
    dict. A run whose ``config.json`` matches and whose ``metrics.json`` exists is finished: its
    metrics are returned without loading anything.

    Raises:
        CheckpointError: ``checkpoint.pt`` is corrupt or was written by another config.
    """
    run_dir = Path(run_dir)
    config_dict = config.to_dict()
    config_path, metrics_path = run_dir / "config.json", run_dir / "metrics.json"
    checkpoint_path = run_dir / "checkpoint.pt"
    if (
        metrics_path.exists()
        and config_path.exists()
        and json.loads(config_path.read_text()) == config_dict
    ):
        if progress:
            print(f"{config.run_name()} is finished; metrics in {metrics_path}")
        return json.loads(metrics_path.read_text())

    run_dir.mkdir(parents=True, exist_ok=True)
    env_class = get_env_class(config.family)
    splits = held_out_splits(env_class.family, config.seed)
    trainer = _new_trainer(config)
    iterations = trainer.config.iterations
    curve: list[dict[str, Any]] = []
    logger_state, train_seconds = None, 0.0
    if checkpoint_path.exists():
        state = load_checkpoint(checkpoint_path, kind=CHECKPOINT_KIND, config=config_dict)
        try:
            trainer.load_state_dict(state["trainer"])
            curve, logger_state = list(state["curve"]), state["logger"]
            train_seconds = float(state["train_seconds"])
            torch.set_rng_state(state["torch_rng"])
        except (KeyError, ValueError, RuntimeError) as error:
            raise CheckpointError(
                f"{checkpoint_path} does not fit this trainer ({type(error).__name__}: {error}); "
                "delete it to start the run from scratch"
            ) from error
        if progress:
            print(f"resuming {config.run_name()} from iteration {trainer.iteration}")
    # Written only once any checkpoint is known to match, so that a refused run leaves the
    # directory describing the run it holds. A metrics.json left by an earlier config would be
    # taken as this run's once config.json matches, so it goes.
    config_path.write_text(json.dumps(config_dict, indent=2))
    metrics_path.unlink(missing_ok=True)
    logger = make_logger(config.logger, run_dir, config.run_name(), logger_state)

    def checkpoint() -> None:
        save_checkpoint(
            checkpoint_path,
            {
                "trainer": trainer.state_dict(),
                "curve": curve,
                "logger": logger.state_dict() if logger is not None else None,
                "torch_rng": torch.get_rng_state(),
                "train_seconds": train_seconds,
            },
            kind=CHECKPOINT_KIND,
            config=config_dict,
        )

    def add_curve_row() -> None:
        row = _curve_row(trainer, splits.interpolation, config.seed)
        curve.append(row)
        scalars = {k: v for k, v in row.items() if k != "iteration"}  # the step already
        log_scalars(logger, "eval", scalars, trainer.iteration)
        _write_curve(curve, run_dir)

    if curve:  # resumed: the file ends at the checkpoint, as the curve does
        _write_curve(curve, run_dir)
    else:  # a fresh run: pretraining, then the curve's first point
        start = time.perf_counter()
        trainer.pretrain(progress=progress)
        train_seconds += time.perf_counter() - start
        add_curve_row()
        checkpoint()

    bar = tqdm(
        total=iterations,
        initial=trainer.iteration,
        desc=config.run_name(),
        disable=not progress,
    )
    bar.set_postfix(interpolation_return=f"{curve[-1]['interpolation_return']:.1f}")
    while trainer.iteration < iterations:
        start = time.perf_counter()
        train_metrics = trainer.train_iteration()
        train_seconds += time.perf_counter() - start
        log_scalars(logger, "train", train_metrics, trainer.iteration)
        done = trainer.iteration == iterations
        if done or trainer.iteration % config.eval_every == 0:
            add_curve_row()
            bar.set_postfix(interpolation_return=f"{curve[-1]['interpolation_return']:.1f}")
        if done or trainer.iteration % config.checkpoint_every == 0:
            checkpoint()
        bar.update(1)
    bar.close()

    metrics = {
        "family": config.family,
        "variant": config.variant,
        "seed": config.seed,
        "iterations": trainer.iteration,
        "real_frames": trainer.real_frames,
        "policy_updates": trainer.policy_updates,
        "train_seconds": train_seconds,
        "interpolation": _test_metrics(trainer, splits.interpolation, config.seed),
        "extrapolation": _test_metrics(trainer, splits.extrapolation, config.seed),
    }
    for split in ("interpolation", "extrapolation"):
        scalars = {k: v for k, v in metrics[split].items() if k != "per_task"}
        log_scalars(logger, f"test/{split}", scalars, trainer.iteration)
    _plot_curve(curve, config, run_dir)
    metrics_path.write_text(json.dumps(metrics, indent=2))
    return metrics
