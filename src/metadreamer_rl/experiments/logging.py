"""The TorchRL loggers that experiment runs write their scalars through."""

from __future__ import annotations

import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.record.loggers import Logger, get_logger

__all__ = ["LOGGERS", "log_scalars", "make_logger"]

LOGGERS = ("csv", "wandb", "none")


def make_logger(
    kind: str, run_dir: Path, run_name: str, state: dict | None = None
) -> Logger | None:
    """The ``kind`` logger ("csv", "wandb" or "none") writing under ``run_dir/logs``.

    ``state`` is a CSV logger's `state_dict` from a checkpoint, so a resumed run keeps logging
    into the same files.
    """
    if kind == "none":
        return None
    if kind == "csv":
        logger = get_logger("csv", str(run_dir / "logs"), run_name, state_dict=state)
        if state is not None:
            _rewind_csv_files(logger)
        return logger
    # wandb's own variables choose its mode and project, offline and "metadreamer_rl" unless
    # set; its files go under run_dir/logs. TorchRL's own offline flag sets WANDB_MODE=dryrun,
    # which wandb 0.31 no longer treats as offline, so the mode goes to wandb.init directly. An
    # offline run cannot be resumed by id, so a resumed training logs into a new offline run
    # (`wandb sync` uploads both).
    return get_logger(
        "wandb",
        str(run_dir / "logs"),
        run_name,
        wandb_kwargs={
            "mode": os.environ.get("WANDB_MODE", "offline"),
            "project": os.environ.get("WANDB_PROJECT", "metadreamer_rl"),
        },
    )


def _rewind_csv_files(logger: Logger) -> None:
    """Rewrites a resumed CSV logger's files to the rows its checkpoint holds.

    Rows written after that checkpoint go: the resumed run logs those iterations again, and
    appending would repeat their steps.
    """
    experiment = logger.experiment
    scalars = Path(experiment.log_dir) / "scalars"
    for path in scalars.rglob("*.csv"):
        rows = experiment.scalars.get(path.relative_to(scalars).with_suffix("").as_posix())
        if rows is None:
            path.unlink()
        else:  # as TorchRL's CSVExperiment writes them
            path.write_text("".join(f"{step},{float(value)}\n" for step, value in rows))


def log_scalars(
    logger: Logger | None, prefix: str, metrics: TensorDictBase | Mapping[str, Any], step: int
) -> None:
    """Logs each scalar of ``metrics`` as ``prefix/name``; skips None, lists, non-scalar tensors."""
    if logger is None:
        return
    for name, value in metrics.items():
        if isinstance(value, torch.Tensor) and value.numel() != 1:
            continue
        if value is not None and not isinstance(value, (list, tuple, Mapping)):
            logger.log_scalar(f"{prefix}/{name}", float(value), step=step)
