"""Run checkpoints on `torchrl.checkpoint`: one archive per run, refused loudly when unfit.

A `RunCheckpoint` is a `torchrl.checkpoint.Checkpoint` of a run's live components (a trainer, the
run's progress, the process RNGs), written atomically as one archive and tagged with the run's
kind and config in its manifest. Restoring reads the manifest first and refuses a file of another
kind, format version or config, naming what differs, before anything is loaded.

TorchRL's `RunCheckpointer` is not used: its rotation keeps step-numbered copies and its manifest
metadata holds only the step, while a run here keeps one file that must be refused by config.
"""

from __future__ import annotations

import json
from collections.abc import Collection, Iterable, Mapping
from pathlib import Path
from typing import Any

import torch
from torchrl.checkpoint import Checkpoint, GlobalRNGState, StateDictCheckpointAdapter
from torchrl.checkpoint import CheckpointError as TorchRLCheckpointError

from metadreamer_rl.config import config_fields

__all__ = [
    "CHECKPOINT_FILE",
    "FORMAT_VERSION",
    "CheckpointError",
    "RunCheckpoint",
    "check_trainer_state",
    "saved_trainer_state",
    "with_current_names",
]


class _Absent:
    """A config field one side of a comparison lacks."""

    def __repr__(self) -> str:
        return "<absent>"


_ABSENT = _Absent()

FORMAT_VERSION = 2
"""Version 1 was a single ``torch.save`` file, ``checkpoint.pt``."""
CHECKPOINT_FILE = "checkpoint.torchrl"
"""A run directory's checkpoint (a torchrl.checkpoint archive)."""
_VERSION_1_FILE = "checkpoint.pt"
_RNG = "rng"


class CheckpointError(TorchRLCheckpointError):
    """A checkpoint exists but cannot be used to resume this run."""


class RunCheckpoint:
    """The checkpoint of one run: its stateful components, its kind and its config.

    Args:
        path: the archive, usually ``run_dir / CHECKPOINT_FILE``.
        kind: what wrote it (``"policy_run"``, ...); another kind is refused.
        config: the run's config as a dict; a checkpoint of another config is refused.
        unchecked: fields of ``config`` left out of that comparison because a component checks
            what they set when it loads (a trainer its own resolved configs), so that a
            default moved between layers does not refuse a checkpoint of the same run.
        **components: objects with ``state_dict`` / ``load_state_dict`` (saved with
            ``torch.save`` payloads, which keep optimiser states and replay storages as they
            are) or JSON values (a mutable dict or list is restored in place). The process
            RNGs are added as ``"rng"`` and restored last.

    Examples:
        >>> import tempfile, torch
        >>> net = torch.nn.Linear(2, 1)
        >>> with tempfile.TemporaryDirectory() as tmp:
        ...     _ = RunCheckpoint(f"{tmp}/run.torchrl", kind="demo", config={}, net=net).save()
        ...     copy = torch.nn.Linear(2, 1)
        ...     RunCheckpoint(f"{tmp}/run.torchrl", kind="demo", config={}, net=copy).restore()
        >>> torch.equal(copy.weight, net.weight)
        True
    """

    def __init__(
        self,
        path: str | Path,
        *,
        kind: str,
        config: Mapping[str, Any],
        unchecked: Collection[str] = (),
        **components: Any,
    ) -> None:
        if _RNG in components:
            raise ValueError(f"component name {_RNG!r} is reserved for the process RNGs")
        # As the JSON manifest will hold it (tuples as lists), so that equal configs compare equal.
        self.path, self.kind, self.config = Path(path), kind, json.loads(json.dumps(dict(config)))
        self.unchecked = frozenset(unchecked)
        self._checkpoint = Checkpoint(format="archive")
        torch_payload = StateDictCheckpointAdapter(payload_format="torch")
        for name, component in {**components, _RNG: GlobalRNGState()}.items():
            stateful = callable(getattr(component, "state_dict", None))
            self._checkpoint.register(name, component, adapter=torch_payload if stateful else None)

    def exists(self) -> bool:
        """Whether a checkpoint (of this or an older format) is there to resume from."""
        return self.path.exists() or self._version_1_file().exists()

    def save(self) -> Path:
        """Writes every component; a crash mid-write leaves the previous file intact."""
        metadata = {"kind": self.kind, "format_version": FORMAT_VERSION, "config": self.config}
        return self._checkpoint.save(self.path, metadata=metadata)

    def restore(self, components: Collection[str] | None = None) -> None:
        """Loads ``components`` (default: all) into the live objects, the RNGs last.

        Raises:
            CheckpointError: the file is missing, unreadable or corrupt, of an older format,
                of another kind, format version or config (the fields are named), or a
                component does not fit its object.
        """
        self.check()
        names = set(self._checkpoint.components) if components is None else set(components)
        try:
            self._checkpoint.load(self.path, components=names - {_RNG})
            if _RNG in names:
                self._checkpoint.load(self.path, components={_RNG})
        except Exception as error:  # a torchrl error or the component's own refusal
            raise CheckpointError(
                f"{self.path} does not fit this run ({type(error).__name__}: {error}); "
                "delete it to start the run from scratch"
            ) from error

    def _version_1_file(self) -> Path:
        return self.path.with_name(_VERSION_1_FILE)

    def check(self) -> None:
        """Refuses a checkpoint this run cannot resume from (see `restore`), loading nothing."""
        if not self.path.exists() and self._version_1_file().exists():
            raise CheckpointError(
                f"{self._version_1_file()} was written by an older metadreamer_rl (format "
                f"version 1); delete it to start the run from scratch"
            )
        try:
            metadata = Checkpoint.manifest(self.path)["metadata"]
        except Exception as error:  # missing, not a zip, a bad manifest: the same to the user
            raise CheckpointError(
                f"checkpoint {self.path} is missing, corrupt or unreadable "
                f"({type(error).__name__}: {error}); delete it to start the run from scratch"
            ) from error
        if not isinstance(metadata, dict) or "kind" not in metadata:
            raise CheckpointError(f"{self.path} is not a metadreamer_rl checkpoint")
        if metadata["kind"] != self.kind:
            raise CheckpointError(
                f"{self.path} is a {metadata['kind']!r} checkpoint, expected {self.kind!r}"
            )
        if metadata.get("format_version") != FORMAT_VERSION:
            raise CheckpointError(
                f"{self.path} has format version {metadata.get('format_version')}, this "
                f"library reads {FORMAT_VERSION}"
            )
        saved = metadata.get("config")
        saved = saved if isinstance(saved, dict) else {}
        changed = sorted(
            k
            for k in (saved.keys() | self.config.keys()) - self.unchecked
            if saved.get(k) != self.config.get(k)
        )
        if changed:
            raise CheckpointError(
                f"{self.path} was written by a run with another config (fields {changed} "
                "differ); use another run directory or delete the checkpoint"
            )


def saved_trainer_state(run_dir: str | Path) -> dict[str, Any] | None:
    """The trainer ``state_dict`` a run directory's checkpoint holds, this format or version 1.

    For inspecting a finished run without building its trainer; None where no checkpoint can be
    read.
    """
    run_dir = Path(run_dir)
    try:
        if (run_dir / CHECKPOINT_FILE).exists():
            return Checkpoint.read_component(run_dir / CHECKPOINT_FILE, "trainer")
        old = torch.load(run_dir / _VERSION_1_FILE, map_location="cpu", weights_only=True)
        return old["trainer"]
    except Exception:  # missing, corrupt or of another layout: nothing known
        return None


def with_current_names(state: Mapping[str, Any], renamed: Mapping[str, str]) -> dict[str, Any]:
    """``state`` with each key of ``renamed`` (old name -> new) under its new name.

    For trainer states written before a rename, so that their runs still resume.
    """
    return {renamed.get(key, key): value for key, value in state.items()}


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
        saved, now = state[name], config_fields(config)
        if saved != now:
            # Both sides' keys: a field added (or removed) since the save differs too.
            changed = {
                k: (saved.get(k, _ABSENT), now.get(k, _ABSENT))
                for k in sorted(saved.keys() | now.keys())
                if saved.get(k, _ABSENT) != now.get(k, _ABSENT)
            }
            raise ValueError(f"checkpoint has another {name} (saved, now): {changed}")
