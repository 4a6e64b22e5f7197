"""The run loop every meta-RL method shares: train (checkpointed), learning curve, test, plot.

`run_meta_training` drives any trainer with the `MetaTrainer` interface (MetaDreamer, PEARL,
MAML) through its iterations on one run directory: it resumes from its `RunCheckpoint` (an
interruption loses at most ``checkpoint_every`` iterations), records a learning-curve point
(post-adaptation return on the held-out interpolation tasks against real transitions) after
pretraining and every ``eval_every`` iterations, and finally tests on the interpolation and
extrapolation tasks. A finished run returns its metrics without training (see
`finished_metrics`).
"""

from __future__ import annotations

import contextlib
import csv
import json
import sys
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import RandomPolicy

from metadreamer_rl.algorithms.loop import Every, train_until
from metadreamer_rl.algorithms.trainer import MetaTrainer
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, CheckpointError, RunCheckpoint
from metadreamer_rl.config import Config
from metadreamer_rl.data.exploration import constant_action_policy
from metadreamer_rl.evaluation.adaptation import AdaptationResult, evaluate_fixed_latents
from metadreamer_rl.evaluation.comparison import PEARL_DIAGNOSTIC_COLUMNS
from metadreamer_rl.experiments.family_hooks import family_episode_metrics
from metadreamer_rl.experiments.logging import LOGGERS, log_scalars, make_logger
from metadreamer_rl.experiments.run_dirs import RESOLVED_CONFIG_FILE, finished_metrics, stale_run
from metadreamer_rl.families import get_env_class, make_meta_env
from metadreamer_rl.plotting import plot_learning_curves, save_figure
from metadreamer_rl.tasks import TaskSet, TaskSplits

__all__ = [
    "CURVE_FIELDS",
    "MetaTrainer",
    "RunSettings",
    "RunSpec",
    "exit_on_interrupt",
    "fall_policy_result",
    "finished_metrics",
    "held_out_metrics",
    "random_policy_result",
    "read_learning_curve",
    "run_meta_training",
]

HELD_OUT_SPLITS = ("interpolation", "extrapolation")
"""The splits whose `held_out_metrics` a run's ``metrics.json`` holds (those with tasks)."""
CURVE_FIELDS = (
    "iteration",
    "real_frames",
    "updates",
    "interpolation_return",
    "interpolation_first_episode",
    "interpolation_length",
    "prior_return",
    "readout_error",
    "readout_error_mean",
    "latent_gap",
    *PEARL_DIAGNOSTIC_COLUMNS,
)
"""Columns of ``learning_curve.csv``. The latent-quality ones are empty for trainers without a
``latent_quality(tasks, adapted, seed=)`` method (see `evaluation.latent_quality`), PEARL's
diagnostics for trainers without ``training_task_metrics(seed=)`` and
``prior_context_return(tasks, seed=)``."""


@dataclass
class RunSettings(Config):
    """The run-loop fields every method's run config shares (a base of those configs)."""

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

    config_name: ClassVar[str] = "run config"
    positive: ClassVar[tuple[str, ...]] = ("eval_every", "checkpoint_every")
    resolved_fields: ClassVar[tuple[str, ...]] = ()
    """Fields whose every effect ``resolved_configs()`` holds (`RunSpec.resolved_fields`)."""

    def _problems(self) -> list[str]:
        if self.logger in LOGGERS:
            return []
        return [f"logger must be 'csv', 'wandb' or 'none', got {self.logger!r}"]


@dataclass(frozen=True)
class RunSpec:
    """What a run is, beyond its trainer."""

    name: str
    """Display name, e.g. ``navigation2d__R8I8__0``."""
    kind: str
    """Checkpoint kind (refuses another method's checkpoint)."""
    config: dict[str, Any]
    """The run's JSON config (written to config.json, checked against checkpoints)."""
    iterations: int
    """Iterations to train."""
    splits: TaskSplits
    """Held-out interpolation and extrapolation tasks."""
    seed: int
    """Seed of evaluation episodes."""
    eval_every: int = 5
    checkpoint_every: int = 1
    logger: str = "csv"
    resolved: dict[str, Any] = field(default_factory=dict)
    """The trainer's configs with every default filled in, keyed as its ``state_dict`` holds
    them (see `finished_metrics`)."""
    resolved_fields: tuple[str, ...] = ()
    """Fields of ``config`` whose every effect ``resolved`` holds (the run config's
    ``resolved_fields``): compared through ``resolved``, not as written."""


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


def fall_policy_result(tasks: TaskSet, *, seed: int, device: torch.device) -> AdaptationResult:
    """One episode per task of the family's `MetaEnv.fall_action`: its fastest fall."""
    env = make_meta_env(tasks, seed=seed, device=device)
    policy = constant_action_policy(env.action_spec, type(env).fall_action)
    return evaluate_fixed_latents(env, policy, torch.zeros(len(tasks), 1, device=device))


def held_out_metrics(trainer: MetaTrainer, tasks: TaskSet, seed: int) -> dict[str, Any]:
    """Post-adaptation, first-episode, prior and random-policy returns on ``tasks``.

    Also the post-adaptation and random episodes' lengths and, for a family with a
    `MetaEnv.fall_action`, its fastest fall's return and length.
    """
    adapted = trainer.evaluate(tasks, seed=seed)
    prior = trainer.evaluate_prior(tasks, seed=seed)
    random = random_policy_result(tasks, seed=seed, device=trainer.device)
    falls = get_env_class(tasks.family.name).fall_action is not None
    fall = fall_policy_result(tasks, seed=seed, device=trainer.device) if falls else None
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
    metrics = {
        "post_adaptation_return": adapted.post_adaptation_return,
        "first_episode_return": adapted.first_episode_return,
        "prior_return": prior.post_adaptation_return,
        "random_return": random.post_adaptation_return,
        "episode_returns": adapted.returns.mean(0).tolist(),
        "post_adaptation_length": adapted.post_adaptation_length,
        "random_length": random.post_adaptation_length,
        "per_task": per_task,
    }
    if fall is not None:
        metrics |= {"fall_return": fall.post_adaptation_return}
        metrics |= {"fall_length": fall.post_adaptation_length}
    return metrics | family_episode_metrics(tasks, adapted)


def _curve_row(trainer: MetaTrainer, tasks: TaskSet, seed: int) -> dict[str, Any]:
    adapted = trainer.evaluate(tasks, seed=seed)
    prior = trainer.evaluate_prior(tasks, seed=seed)
    quality = getattr(trainer, "latent_quality", None)
    training_tasks = getattr(trainer, "training_task_metrics", None)
    prior_context = getattr(trainer, "prior_context_return", None)
    return {
        **dict.fromkeys(CURVE_FIELDS),  # None where the trainer measures no such thing
        "iteration": trainer.iteration,
        "real_frames": trainer.real_frames,
        "updates": trainer.updates,
        "interpolation_return": adapted.post_adaptation_return,
        "interpolation_first_episode": adapted.first_episode_return,
        "interpolation_length": adapted.post_adaptation_length,
        "prior_return": prior.post_adaptation_return,
        **(quality(tasks, adapted, seed=seed) if quality is not None else {}),
        **(training_tasks(seed=seed) if training_tasks is not None else {}),
        "interpolation_prior_context_return": prior_context and prior_context(tasks, seed=seed),
        **family_episode_metrics(tasks, adapted),  # logged, not in the CSV's fixed columns
    }


def _write_curve(curve: list[dict[str, Any]], run_dir: Path) -> None:
    with (run_dir / "learning_curve.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=CURVE_FIELDS, extrasaction="ignore")
        writer.writeheader()
        writer.writerows(curve)


def read_learning_curve(run_dir: str | Path) -> list[dict[str, int | float | None]]:
    """The rows of ``run_dir/learning_curve.csv``: integers, floats, None for empty cells."""

    def number(text: str) -> int | float | None:
        if text == "":
            return None
        return int(text) if text.lstrip("-").isdigit() else float(text)

    with (Path(run_dir) / "learning_curve.csv").open(newline="") as handle:
        return [{k: number(v) for k, v in row.items()} for row in csv.DictReader(handle)]


def _plot_curve(curve: list[dict[str, Any]], name: str, run_dir: Path) -> None:
    def line(column: str) -> list[tuple[float, float]]:
        return [(row["real_frames"], row[column]) for row in curve]

    fig = plot_learning_curves(
        {"post-adaptation": line("interpolation_return"), "prior": line("prior_return")},
        styles={"prior": {"ls": "--", "color": "0.5"}},
        ylabel="return on the interpolation tasks",
        title=name,
    )
    save_figure(fig, run_dir / "learning_curve.png")


@contextlib.contextmanager
def exit_on_interrupt() -> Iterator[None]:
    """For a command's entry point: Ctrl-C ends it with a one-line message and exit code 130.

    A loop that Ctrl-C stopped between iterations says where (`TrainingStopped`); rerunning
    the command resumes every run from its checkpoint.
    """
    try:
        yield
    except KeyboardInterrupt as stop:
        why = str(stop) or "interrupted; runs resume from their last checkpoints when rerun"
        print(f"\nstopped: {why}", file=sys.stderr, flush=True)
        raise SystemExit(130) from None


def run_meta_training(
    make_trainer: Callable[[], MetaTrainer],
    spec: RunSpec,
    run_dir: str | Path,
    *,
    progress: bool = True,
    extra_metrics: Callable[[MetaTrainer], dict[str, Any]] | None = None,
) -> dict[str, Any]:
    """Trains, evaluates and plots one run in ``run_dir``, resuming from its checkpoint.

    Writes ``config.json``, ``checkpoint.torchrl``, ``logs/``, ``learning_curve.csv`` / ``.png``
    and ``metrics.json``; returns the metrics (``extra_metrics(trainer)`` merged in).

    Raises:
        CheckpointError: the checkpoint is corrupt or was written by another config.
    """
    run_dir = Path(run_dir)
    finished = finished_metrics(run_dir, spec.config, spec.resolved, spec.resolved_fields)
    if finished is not None:
        if progress:
            print(f"{spec.name} is finished; metrics in {run_dir / 'metrics.json'}")
        return finished

    # Every differing field at once, the run's and its trainer's, before a trainer is built:
    # the checkpoint's own check names the first kind only.
    stale = stale_run(run_dir, spec.config, spec.resolved, spec.resolved_fields)
    if stale is not None:
        raise CheckpointError(
            f"{run_dir / CHECKPOINT_FILE} was written by a run with another config: {stale}; "
            "use another run directory or delete the checkpoint"
        )
    run_dir.mkdir(parents=True, exist_ok=True)
    trainer = make_trainer()
    try:
        return _train_and_evaluate(trainer, spec, run_dir, progress, extra_metrics)
    finally:
        trainer.close()  # its worker processes go now, not when the trainer is collected


def _train_and_evaluate(
    trainer: MetaTrainer,
    spec: RunSpec,
    run_dir: Path,
    progress: bool,
    extra_metrics: Callable[[MetaTrainer], dict[str, Any]] | None,
) -> dict[str, Any]:
    """`run_meta_training`'s work once ``run_dir`` is known unfinished."""
    config_path, metrics_path = run_dir / "config.json", run_dir / "metrics.json"
    # The run's own progress, a JSON component restored in place.
    run: dict[str, Any] = {"curve": [], "logger": None, "train_seconds": 0.0}
    checkpoint = RunCheckpoint(
        run_dir / CHECKPOINT_FILE,
        kind=spec.kind,
        config=spec.config,
        unchecked=spec.resolved_fields,  # the trainer checks its own configs
        trainer=trainer,
        run=run,
    )
    if checkpoint.exists():
        checkpoint.restore()
        if progress:
            print(f"resuming {spec.name} from iteration {trainer.iteration}")
    curve = run["curve"]
    # Written only once any checkpoint is known to match, so that a refused run leaves the
    # directory describing the run it holds. A metrics.json left by an earlier config would be
    # taken as this run's once config.json matches, so it goes.
    config_path.write_text(json.dumps(spec.config, indent=2))
    metrics_path.unlink(missing_ok=True)
    (run_dir / RESOLVED_CONFIG_FILE).unlink(missing_ok=True)
    logger = make_logger(spec.logger, run_dir, spec.name, run["logger"])

    def save_checkpoint() -> None:
        run["logger"] = logger.state_dict() if logger is not None else None
        checkpoint.save()

    def add_curve_row() -> None:
        start = time.perf_counter()
        curve.append(row := _curve_row(trainer, spec.splits.interpolation, spec.seed))
        scalars = {k: v for k, v in row.items() if k != "iteration"}  # the step already
        scalars["seconds"] = time.perf_counter() - start  # what a learning-curve point costs
        log_scalars(logger, "eval", scalars, trainer.iteration)
        _write_curve(curve, run_dir)

    if curve:  # resumed: the file ends at the checkpoint, as the curve does
        _write_curve(curve, run_dir)
    else:  # a fresh run: pretraining, then the curve's first point
        start = time.perf_counter()
        trainer.pretrain(progress=progress)
        run["train_seconds"] += time.perf_counter() - start
        add_curve_row()
        save_checkpoint()

    def timed_iteration() -> TensorDictBase:
        start = time.perf_counter()  # evaluation and checkpoints are not training time
        train_metrics = trainer.train_iteration()
        run["train_seconds"] += time.perf_counter() - start
        return train_metrics

    def log(iteration: int, train_metrics: TensorDictBase) -> None:
        log_scalars(logger, "train", train_metrics, iteration)

    train_until(
        timed_iteration,
        lambda: trainer.iteration,
        spec.iterations,
        hooks=[
            Every(1, log),
            Every(spec.eval_every, lambda *_: add_curve_row()),
            Every(spec.checkpoint_every, lambda *_: save_checkpoint(), on_stop=True),
        ],
        progress=progress,
        desc=spec.name,
        postfix=lambda *_: {"interpolation_return": f"{curve[-1]['interpolation_return']:.1f}"},
    )

    metrics = {
        "name": spec.name,
        "iterations": trainer.iteration,
        "real_frames": trainer.real_frames,
        "updates": trainer.updates,
        "train_seconds": run["train_seconds"],
        **(extra_metrics(trainer) if extra_metrics is not None else {}),
    }
    # A split without tasks (the point robot's has no extrapolation set) has no metrics.
    for split in (name for name in HELD_OUT_SPLITS if len(getattr(spec.splits, name))):
        metrics[split] = held_out_metrics(trainer, getattr(spec.splits, split), spec.seed)
        scalars = {k: v for k, v in metrics[split].items() if k != "per_task"}
        log_scalars(logger, f"test/{split}", scalars, trainer.iteration)
    _plot_curve(curve, spec.name, run_dir)
    (run_dir / RESOLVED_CONFIG_FILE).write_text(json.dumps(spec.resolved, indent=2))
    metrics_path.write_text(json.dumps(metrics, indent=2))
    return metrics
