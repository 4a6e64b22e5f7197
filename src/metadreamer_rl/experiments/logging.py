"""The TorchRL loggers that experiment runs write their scalars through."""

from __future__ import annotations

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
        return get_logger("csv", str(run_dir / "logs"), run_name, state_dict=state)
    # wandb only ever runs offline here (no network); its files go under run_dir/logs. TorchRL's
    # own offline flag sets WANDB_MODE=dryrun, which wandb 0.31 no longer treats as offline, so
    # the mode goes to wandb.init directly. An offline run cannot be resumed by id, so a resumed
    # training logs into a new offline run (`wandb sync` uploads both).
    return get_logger(
        "wandb",
        str(run_dir / "logs"),
        run_name,
        wandb_kwargs={"mode": "offline", "project": "metadreamer_rl"},
    )


def log_scalars(
    logger: Logger | None, prefix: str, metrics: TensorDictBase | Mapping[str, Any], step: int
) -> None:
    """Logs every scalar of ``metrics`` as ``prefix/name``; skips None and non-scalar tensors."""
    if logger is None:
        return
    for name, value in metrics.items():
        if isinstance(value, torch.Tensor) and value.numel() != 1:
            continue
        if value is not None:
            logger.log_scalar(f"{prefix}/{name}", float(value), step=step)
