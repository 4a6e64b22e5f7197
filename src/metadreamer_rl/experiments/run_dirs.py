"""What a run directory holds: a finished run to reuse, or a run of another config to refuse.

A batch of runs (a report section, a comparison) checks every directory before it starts any
run (`check_run_dirs`), so that a directory holding another config's checkpoint stops the
batch at once instead of when its turn comes, hours in.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

from metadreamer_rl.checkpoint import CHECKPOINT_FILE, CheckpointError, saved_trainer_state

__all__ = ["RESOLVED_CONFIG_FILE", "check_run_dirs", "finished_metrics", "stale_run"]

RESOLVED_CONFIG_FILE = "resolved_config.json"
"""Where a finished run records its trainer's configs with every default filled in."""


class _Absent:
    """A field one of two configs does not have (added or removed since)."""

    def __repr__(self) -> str:
        return "<absent>"


_ABSENT = _Absent()


def _as_json(value: Any) -> Any:
    return json.loads(json.dumps(value))  # tuples as lists, as a JSON file holds them


def _without(config: dict[str, Any], fields: Sequence[str]) -> dict[str, Any]:
    return {k: v for k, v in config.items() if k not in fields}


def finished_metrics(
    run_dir: str | Path,
    config: dict[str, Any],
    resolved: dict[str, Any],
    resolved_fields: Sequence[str] = (),
) -> dict[str, Any] | None:
    """The metrics of a finished run of exactly this config, defaults included, else None.

    ``config.json`` holds only the fields a run sets, so it cannot tell a run trained before a
    library default changed. A run is finished only if its ``metrics.json`` exists, its
    ``config.json`` equals ``config`` and its trainer's resolved configs equal ``resolved``:
    those recorded in ``resolved_config.json``, or for runs older than that file, those in
    its checkpoint (of either format). Otherwise the run is trained on, and its checkpoint
    refuses to load when only a default differs, so stale results are never reused silently.
    ``resolved_fields`` (e.g. ``model``) are left out of the ``config.json`` comparison:
    ``resolved`` holds all they set, so a default moved from a run layer into a config
    dataclass keeps a finished run finished.
    """
    run_dir = Path(run_dir)
    done, saved = run_dir / "metrics.json", run_dir / "config.json"
    if not (done.exists() and saved.exists()):
        return None
    if _without(json.loads(saved.read_text()), resolved_fields) != _without(
        config, resolved_fields
    ):
        return None
    saved_resolved = _saved_resolved(run_dir, resolved)
    matches = saved_resolved is not None and saved_resolved == _as_json(resolved)
    return json.loads(done.read_text()) if matches else None


def _saved_resolved(run_dir: Path, resolved: Mapping[str, Any]) -> Any:
    """The resolved configs a run was trained with, as JSON; None where nothing says.

    From ``resolved_config.json`` (a finished run), else from its checkpoint's trainer.
    """
    recorded = run_dir / RESOLVED_CONFIG_FILE
    if recorded.exists():
        return json.loads(recorded.read_text())
    trainer = saved_trainer_state(run_dir)
    if trainer is None or not set(resolved) <= set(trainer):  # no trainer of this kind
        return None
    return _as_json({k: trainer[k] for k in resolved})


def _differing(saved: Mapping[str, Any], now: Mapping[str, Any], prefix: str = "") -> list[str]:
    """``"name (saved -> now)"`` of each entry that differs, dotted into nested configs."""
    changes = []
    for key in sorted(set(saved) | set(now)):
        old, new = saved.get(key, _ABSENT), now.get(key, _ABSENT)
        if isinstance(old, Mapping) and isinstance(new, Mapping):
            changes += _differing(old, new, f"{prefix}{key}.")
        elif old != new:
            changes.append(f"{prefix}{key} ({old!r} -> {new!r})")
    return changes


def stale_run(
    run_dir: str | Path,
    config: dict[str, Any],
    resolved: dict[str, Any],
    resolved_fields: Sequence[str] = (),
) -> str | None:
    """Why ``run_dir``'s checkpoint cannot go on as this run, or None where it can.

    None for a directory without a checkpoint (the run starts afresh), a finished run of this
    config, and a checkpoint that cannot be read (the run says why when it tries to load it).
    Otherwise the names of every field that differs: in ``config.json``, which is written only
    once a checkpoint is known to fit, and in the resolved configs the run was trained with
    (those `finished_metrics` compares).
    """
    run_dir = Path(run_dir)
    if not (run_dir / CHECKPOINT_FILE).exists():
        return None
    reasons = []
    saved = run_dir / "config.json"
    if saved.exists():
        written = _without(json.loads(saved.read_text()), resolved_fields)
        changes = _differing(written, _as_json(_without(config, resolved_fields)))
        if changes:
            reasons.append(f"config.json differs in {', '.join(changes)}")
    saved_resolved = _saved_resolved(run_dir, resolved)
    if saved_resolved is not None:
        changes = _differing(saved_resolved, _as_json(resolved))
        if changes:
            reasons.append(f"its trainer's configs differ in {', '.join(changes)}")
    return "; ".join(reasons) or None


def check_run_dirs(runs: Iterable[tuple[Any, str | Path]]) -> None:
    """Raises CheckpointError naming every directory that holds a checkpoint of another run.

    ``runs``: (run config, run directory) pairs; a run config has ``to_dict()``,
    ``resolved_configs()`` and ``resolved_fields`` (the experiments' run configs).
    """
    stale = []
    for config, run_dir in runs:
        why = stale_run(
            run_dir, config.to_dict(), config.resolved_configs(), config.resolved_fields
        )
        if why is not None:
            stale.append(f"  {run_dir}: {why}")
    if stale:
        raise CheckpointError(
            f"{len(stale)} run directories hold checkpoints of another config, which their runs "
            "would refuse; delete them to rerun those runs from scratch, or choose another "
            "runs folder:\n" + "\n".join(stale)
        )
