"""Checkpoint files: atomic writes, and loads that fail loudly instead of restarting silently.

A checkpoint is a dict saved with `torch.save`, tagged with its kind, a format version and the
config of the run that wrote it; `load_checkpoint` refuses a file of another kind, version or
config, and a file that cannot be read, with an error naming the file and the problem.
"""

from __future__ import annotations

import os
from collections.abc import Iterable, Mapping
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

__all__ = [
    "FORMAT_VERSION",
    "CheckpointError",
    "check_trainer_state",
    "load_checkpoint",
    "save_checkpoint",
]


class _Absent:
    """A config field one side of a comparison lacks."""

    def __repr__(self) -> str:
        return "<absent>"


_ABSENT = _Absent()

FORMAT_VERSION = 1


class CheckpointError(RuntimeError):
    """A checkpoint exists but cannot be used to resume this run."""


def save_checkpoint(
    path: str | Path, state: Mapping[str, Any], *, kind: str, config: Mapping[str, Any]
) -> Path:
    """Writes ``state`` to ``path`` atomically (a crash mid-write leaves the old file intact)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    payload = {"kind": kind, "format_version": FORMAT_VERSION, "config": dict(config), **state}
    torch.save(payload, tmp)
    os.replace(tmp, path)
    return path


def load_checkpoint(
    path: str | Path, *, kind: str, config: Mapping[str, Any] | None = None
) -> dict[str, Any]:
    """Reads a checkpoint written by `save_checkpoint` and checks that it fits this run.

    Raises:
        CheckpointError: the file is unreadable or corrupt, or holds another kind, format
            version or config (the differing fields are named).
    """
    path = Path(path)
    try:
        payload = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # any unpickling/zip error means the same thing to the user
        raise CheckpointError(
            f"checkpoint {path} is corrupt or unreadable ({type(error).__name__}: {error}); "
            "delete it to start the run from scratch"
        ) from error
    if not isinstance(payload, dict) or "kind" not in payload:
        raise CheckpointError(f"{path} is not a metadreamer_rl checkpoint")
    if payload["kind"] != kind:
        raise CheckpointError(f"{path} is a {payload['kind']!r} checkpoint, expected {kind!r}")
    if payload.get("format_version") != FORMAT_VERSION:
        raise CheckpointError(
            f"{path} has format version {payload.get('format_version')}, this library reads "
            f"{FORMAT_VERSION}"
        )
    if config is not None and payload["config"] != dict(config):
        saved = payload["config"]
        changed = sorted(k for k in set(saved) | set(config) if saved.get(k) != config.get(k))
        raise CheckpointError(
            f"{path} was written by a run with another config (fields {changed} differ); "
            "use another run directory or delete the checkpoint"
        )
    return payload


def check_trainer_state(
    state: Mapping[str, Any],
    *,
    what: str,
    keys: Iterable[str],
    family: str,
    configs: Mapping[str, Any],
) -> None:
    """Checks a trainer's ``state_dict`` before any of it is loaded.

    Raises ValueError naming what does not fit: a missing key, another family, or another
    config (the differing fields, saved and now). ``configs`` maps the state's config keys to
    the trainer's config dataclasses.
    """
    missing = sorted(set(keys) - set(state))
    if missing:
        raise ValueError(f"{what} checkpoint lacks {missing}")
    if state["family"] != family:
        raise ValueError(f"checkpoint is for family {state['family']!r}, not {family!r}")
    for name, config in configs.items():
        now = asdict(config)
        if state[name] != now:
            saved = state[name]
            # Both sides' keys: a field added (or removed) since the save differs too.
            changed = {
                k: (saved.get(k, _ABSENT), now.get(k, _ABSENT))
                for k in sorted(saved.keys() | now.keys())
                if saved.get(k, _ABSENT) != now.get(k, _ABSENT)
            }
            raise ValueError(f"checkpoint has another {name} (saved, now): {changed}")
