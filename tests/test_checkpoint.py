"""Checkpoint files: round trip, atomic writes, and loud refusals of corrupt or foreign files."""

from __future__ import annotations

import re
from dataclasses import asdict, dataclass

import pytest
import torch

from metadreamer_rl import checkpoint as checkpoint_module
from metadreamer_rl.checkpoint import (
    FORMAT_VERSION,
    CheckpointError,
    check_trainer_state,
    load_checkpoint,
    save_checkpoint,
)

KIND = "test_run"
CONFIG = {"family": "navigation2d", "seed": 0, "num_steps": 20, "model": {"beta": 4.0}}


def _state() -> dict:
    return {
        "trainer": {"step": 10, "weights": torch.arange(6.0).reshape(2, 3)},
        "torch_rng": torch.get_rng_state(),
        "logger": None,
    }


def _save(path, **overrides):
    kwargs = {"kind": KIND, "config": CONFIG, **overrides}
    return save_checkpoint(path, _state(), **kwargs)


class TestRoundTrip:
    def test_load_returns_the_saved_state_tagged_with_kind_version_and_config(self, tmp_path):
        path = tmp_path / "checkpoint.pt"
        state = _state()
        assert save_checkpoint(path, state, kind=KIND, config=CONFIG) == path
        loaded = load_checkpoint(path, kind=KIND, config=CONFIG)
        assert loaded["kind"] == KIND
        assert loaded["format_version"] == FORMAT_VERSION
        assert loaded["config"] == CONFIG
        assert loaded["trainer"]["step"] == 10
        assert torch.equal(loaded["trainer"]["weights"], state["trainer"]["weights"])
        assert torch.equal(loaded["torch_rng"], state["torch_rng"])
        assert loaded["logger"] is None

    def test_accepts_a_string_path_and_creates_missing_parents(self, tmp_path):
        path = tmp_path / "a" / "b" / "checkpoint.pt"
        _save(str(path))
        assert path.is_file()
        assert load_checkpoint(str(path), kind=KIND)["trainer"]["step"] == 10

    def test_without_a_config_the_config_is_not_checked(self, tmp_path):
        path = _save(tmp_path / "checkpoint.pt")
        assert load_checkpoint(path, kind=KIND)["config"] == CONFIG

    def test_overwriting_replaces_the_old_checkpoint(self, tmp_path):
        path = _save(tmp_path / "checkpoint.pt")
        save_checkpoint(path, {"trainer": {"step": 20}}, kind=KIND, config=CONFIG)
        assert load_checkpoint(path, kind=KIND, config=CONFIG)["trainer"] == {"step": 20}


class TestAtomicWrite:
    def test_no_temporary_file_is_left_behind(self, tmp_path):
        _save(tmp_path / "checkpoint.pt")
        _save(tmp_path / "checkpoint.pt")
        assert sorted(p.name for p in tmp_path.iterdir()) == ["checkpoint.pt"]

    def test_a_crash_mid_write_leaves_the_old_checkpoint_intact(self, tmp_path, monkeypatch):
        path = _save(tmp_path / "checkpoint.pt")
        before = path.read_bytes()

        def crashing_save(obj, f, *args, **kwargs):
            with open(f, "wb") as handle:
                handle.write(b"PK\x03\x04 half a zip")
            raise KeyboardInterrupt

        monkeypatch.setattr(checkpoint_module.torch, "save", crashing_save)
        with pytest.raises(KeyboardInterrupt):
            save_checkpoint(path, {"trainer": {"step": 99}}, kind=KIND, config=CONFIG)
        monkeypatch.undo()
        assert path.read_bytes() == before
        assert load_checkpoint(path, kind=KIND, config=CONFIG)["trainer"]["step"] == 10


class TestRefusals:
    @pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
    def test_an_unreadable_file_raises_naming_the_path_and_corruption(self, tmp_path, damage):
        path = _save(tmp_path / "checkpoint.pt")
        data = path.read_bytes()
        if damage == "truncated":
            path.write_bytes(data[: len(data) // 2])
        elif damage == "garbage":
            path.write_bytes(b"\x00not a checkpoint at all\xff" * 10)
        else:
            path.write_bytes(b"")
        with pytest.raises(CheckpointError, match="corrupt") as info:
            load_checkpoint(path, kind=KIND, config=CONFIG)
        assert str(path) in str(info.value)
        assert "delete it" in str(info.value)

    def test_a_missing_file_raises_checkpoint_error(self, tmp_path):
        path = tmp_path / "nothing.pt"
        with pytest.raises(CheckpointError, match=re.escape(str(path))):
            load_checkpoint(path, kind=KIND)

    @pytest.mark.parametrize("payload", [[1, 2, 3], {"step": 10}], ids=["list", "untagged_dict"])
    def test_a_foreign_torch_file_is_refused(self, tmp_path, payload):
        path = tmp_path / "checkpoint.pt"
        torch.save(payload, path)
        with pytest.raises(CheckpointError, match="not a metadreamer_rl checkpoint") as info:
            load_checkpoint(path, kind=KIND)
        assert str(path) in str(info.value)

    def test_another_kind_is_refused_naming_both_kinds(self, tmp_path):
        path = _save(tmp_path / "checkpoint.pt", kind="policy_run")
        with pytest.raises(CheckpointError, match=r"'policy_run' checkpoint, expected 'test_run'"):
            load_checkpoint(path, kind=KIND, config=CONFIG)

    @pytest.mark.parametrize("version", [0, FORMAT_VERSION + 1, None])
    def test_another_format_version_is_refused(self, tmp_path, version):
        path = tmp_path / "checkpoint.pt"
        payload = {"kind": KIND, "config": CONFIG, **_state()}
        if version is not None:
            payload["format_version"] = version
        torch.save(payload, path)
        with pytest.raises(CheckpointError, match=f"format version {version}") as info:
            load_checkpoint(path, kind=KIND, config=CONFIG)
        assert str(path) in str(info.value)
        assert f"reads {FORMAT_VERSION}" in str(info.value)

    def test_another_config_is_refused_naming_the_differing_fields(self, tmp_path):
        path = _save(tmp_path / "checkpoint.pt")
        changed = {**CONFIG, "num_steps": 30, "model": {"beta": 1.0}, "extra": True}
        del changed["seed"]
        with pytest.raises(CheckpointError, match="another config") as info:
            load_checkpoint(path, kind=KIND, config=changed)
        message = str(info.value)
        assert str(path) in message
        assert "['extra', 'model', 'num_steps', 'seed']" in message
        assert "family" not in message


@dataclass
class _TrainerConfig:
    lr: float = 1e-3
    updates: int = 10


class TestCheckTrainerState:
    def _state(self, config: dict) -> dict:
        return {"family": "navigation2d", "config": config}

    def _check(self, state: dict, config: _TrainerConfig) -> None:
        check_trainer_state(
            state,
            what="test",
            keys=("family", "config"),
            family="navigation2d",
            configs={"config": config},
        )

    def test_the_same_config_passes(self):
        self._check(self._state(asdict(_TrainerConfig())), _TrainerConfig())

    def test_a_changed_field_is_named_with_both_values(self):
        with pytest.raises(ValueError, match=r"another config.*'lr': \(0\.01, 0\.001\)"):
            self._check(self._state({"lr": 0.01, "updates": 10}), _TrainerConfig())

    def test_a_field_added_since_the_save_is_named(self):
        # A checkpoint from before a field existed: the diff must not come out empty.
        with pytest.raises(ValueError, match=r"'updates': \(<absent>, 10\)"):
            self._check(self._state({"lr": 1e-3}), _TrainerConfig())

    def test_a_field_removed_since_the_save_is_named(self):
        saved = {**asdict(_TrainerConfig()), "gone": 3}
        with pytest.raises(ValueError, match=r"'gone': \(3, <absent>\)"):
            self._check(self._state(saved), _TrainerConfig())
