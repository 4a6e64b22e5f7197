"""Run checkpoints: round trip, atomic writes, and loud refusals of corrupt or foreign files."""

from __future__ import annotations

import re
import zipfile
from dataclasses import asdict, dataclass
from typing import ClassVar

import pytest
import torch
from torchrl.checkpoint import Checkpoint

from metadreamer_rl.checkpoint import (
    CHECKPOINT_FILE,
    FORMAT_VERSION,
    CheckpointError,
    RunCheckpoint,
    check_trainer_state,
    saved_trainer_state,
)

KIND = "test_run"
CONFIG = {"family": "navigation2d", "seed": 0, "num_steps": 20, "model": {"beta": 4.0}}


class _Counter(torch.nn.Module):
    """A stateful component: weights and a step that is not a parameter."""

    def __init__(self) -> None:
        super().__init__()
        self.net = torch.nn.Linear(3, 2)
        self.step = 0

    def state_dict(self, *args, **kwargs):
        return {"net": self.net.state_dict(), "step": self.step}

    def load_state_dict(self, state, *args, **kwargs):
        if "step" not in state:
            raise ValueError("counter state lacks 'step'")
        self.net.load_state_dict(state["net"])
        self.step = state["step"]


def _checkpoint(path, counter=None, run=None, *, kind=KIND, config=CONFIG):
    counter = counter if counter is not None else _Counter()
    run = run if run is not None else {}
    return RunCheckpoint(path, kind=kind, config=config, trainer=counter, run=run)


def _saved(path, step=10):
    counter = _Counter()
    counter.step = step
    _checkpoint(path, counter, {"curve": [{"iteration": 0, "return": -1.5}]}).save()
    return counter


class TestRoundTrip:
    def test_weights_steps_and_progress_come_back(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        saved = _saved(path)
        counter, run = _Counter(), {"stale": True}
        _checkpoint(path, counter, run).restore()
        assert counter.step == 10
        assert torch.equal(counter.net.weight, saved.net.weight)
        assert run == {"curve": [{"iteration": 0, "return": -1.5}]}

    def test_the_torch_rng_is_restored_last(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        torch.manual_seed(5)
        _saved(path)
        expected = torch.rand(3)
        torch.manual_seed(99)
        _checkpoint(path).restore()
        assert torch.equal(torch.rand(3), expected)

    def test_restoring_only_the_trainer_leaves_the_rest(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        _saved(path)
        counter, run = _Counter(), {"kept": 1}
        _checkpoint(path, counter, run).restore({"trainer"})
        assert counter.step == 10
        assert run == {"kept": 1}

    def test_a_file_is_written_in_missing_parents_as_one_torchrl_archive(self, tmp_path):
        path = tmp_path / "a" / "b" / CHECKPOINT_FILE
        _saved(str(path))
        assert path.is_file()
        assert zipfile.is_zipfile(path)
        manifest = Checkpoint.manifest(path)
        assert manifest["metadata"] == {
            "kind": KIND,
            "format_version": FORMAT_VERSION,
            "config": CONFIG,
        }
        assert set(manifest["components"]) == {"trainer", "run", "rng"}

    def test_a_config_with_tuples_matches_itself(self, tmp_path):
        # The manifest is JSON (tuples come back as lists): the same config must still load.
        config = {**CONFIG, "grid": (4, 2)}
        path = tmp_path / CHECKPOINT_FILE
        _checkpoint(path, config=config).save()
        _checkpoint(path, config=config).restore()

    def test_the_rng_name_is_reserved(self, tmp_path):
        with pytest.raises(ValueError, match="'rng' is reserved"):
            RunCheckpoint(tmp_path / CHECKPOINT_FILE, kind=KIND, config={}, rng={})


class TestAtomicWrite:
    def test_no_temporary_file_is_left_behind(self, tmp_path):
        _saved(tmp_path / CHECKPOINT_FILE)
        _saved(tmp_path / CHECKPOINT_FILE)
        assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE]

    def test_a_crash_mid_write_leaves_the_old_checkpoint_intact(self, tmp_path, monkeypatch):
        path = tmp_path / CHECKPOINT_FILE
        _saved(path)
        before = path.read_bytes()

        def crashing_state_dict(*args, **kwargs):
            raise KeyboardInterrupt

        counter = _Counter()
        monkeypatch.setattr(counter, "state_dict", crashing_state_dict)
        with pytest.raises(KeyboardInterrupt):
            _checkpoint(path, counter).save()
        assert path.read_bytes() == before
        restored = _Counter()
        _checkpoint(path, restored).restore()
        assert restored.step == 10
        assert sorted(p.name for p in tmp_path.iterdir()) == [CHECKPOINT_FILE]


class TestRefusals:
    @pytest.mark.parametrize("damage", ["truncated", "garbage", "empty"])
    def test_an_unreadable_file_raises_naming_the_path_and_corruption(self, tmp_path, damage):
        path = tmp_path / CHECKPOINT_FILE
        _saved(path)
        data = path.read_bytes()
        if damage == "truncated":
            path.write_bytes(data[: len(data) // 2])
        elif damage == "garbage":
            path.write_bytes(b"\x00not a checkpoint at all\xff" * 10)
        else:
            path.write_bytes(b"")
        with pytest.raises(CheckpointError, match="corrupt") as info:
            _checkpoint(path).restore()
        assert str(path) in str(info.value)
        assert "delete it" in str(info.value)

    def test_a_missing_file_raises_checkpoint_error(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        assert not _checkpoint(path).exists()
        with pytest.raises(CheckpointError, match=re.escape(str(path))):
            _checkpoint(path).restore()

    def test_a_version_1_file_is_named_and_refused(self, tmp_path):
        old = tmp_path / "checkpoint.pt"
        torch.save({"kind": KIND, "format_version": 1, "config": CONFIG}, old)
        checkpoint = _checkpoint(tmp_path / CHECKPOINT_FILE)
        assert checkpoint.exists()  # so a run does not silently start from scratch
        with pytest.raises(CheckpointError, match="older metadreamer_rl") as info:
            checkpoint.restore()
        assert str(old) in str(info.value)
        assert "delete it" in str(info.value)

    def test_a_foreign_torchrl_checkpoint_is_refused(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        Checkpoint(format="archive", value={"step": 1}).save(path)
        with pytest.raises(CheckpointError, match="not a metadreamer_rl checkpoint") as info:
            _checkpoint(path).restore()
        assert str(path) in str(info.value)

    def test_another_kind_is_refused_naming_both_kinds(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        _checkpoint(path, kind="policy_run").save()
        with pytest.raises(CheckpointError, match=r"'policy_run' checkpoint, expected 'test_run'"):
            _checkpoint(path).restore()

    @pytest.mark.parametrize("version", [1, FORMAT_VERSION + 1, None])
    def test_another_format_version_is_refused(self, tmp_path, version):
        path = tmp_path / CHECKPOINT_FILE
        metadata = {"kind": KIND, "config": CONFIG}
        if version is not None:
            metadata["format_version"] = version
        Checkpoint(format="archive", value={}).save(path, metadata=metadata)
        with pytest.raises(CheckpointError, match=f"format version {version}") as info:
            _checkpoint(path).restore()
        assert str(path) in str(info.value)
        assert f"reads {FORMAT_VERSION}" in str(info.value)

    def test_another_config_is_refused_naming_the_differing_fields(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        _saved(path)
        changed = {**CONFIG, "num_steps": 30, "model": {"beta": 1.0}, "extra": True}
        del changed["seed"]
        counter = _Counter()
        with pytest.raises(CheckpointError, match="another config") as info:
            _checkpoint(path, counter, config=changed).restore()
        message = str(info.value)
        assert str(path) in message
        assert "['extra', 'model', 'num_steps', 'seed']" in message
        assert "family" not in message
        assert counter.step == 0  # refused before anything was loaded

    def test_unchecked_fields_are_left_to_the_components(self, tmp_path):
        # A field whose effect a component checks on load (a trainer its resolved configs)
        # may be written otherwise, e.g. once a default moved into a config dataclass.
        path = tmp_path / CHECKPOINT_FILE
        _saved(path, step=7)
        moved = {**CONFIG, "model": {}}
        counter = _Counter()
        RunCheckpoint(path, kind=KIND, config=moved, unchecked=("model",), trainer=counter).restore(
            {"trainer"}
        )
        assert counter.step == 7
        with pytest.raises(CheckpointError, match=r"\['model'\]"):
            _checkpoint(path, config=moved).restore()
        with pytest.raises(CheckpointError, match=r"\['num_steps'\]"):
            RunCheckpoint(
                path, kind=KIND, config={**moved, "num_steps": 30}, unchecked=("model",)
            ).check()

    def test_a_component_that_refuses_its_state_is_named(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        linear = torch.nn.Linear(1, 1)
        RunCheckpoint(path, kind=KIND, config=CONFIG, trainer=linear, run={}).save()
        with pytest.raises(CheckpointError, match="does not fit this run") as info:
            _checkpoint(path).restore()
        assert "lacks 'step'" in str(info.value)
        assert "delete it" in str(info.value)

    def test_a_component_missing_from_the_file_is_named(self, tmp_path):
        path = tmp_path / CHECKPOINT_FILE
        RunCheckpoint(path, kind=KIND, config=CONFIG, trainer=_Counter()).save()
        with pytest.raises(CheckpointError, match=r"missing=\['run'\]"):
            _checkpoint(path).restore()


class TestSavedTrainerState:
    def test_reads_the_trainer_of_either_format_without_building_it(self, tmp_path):
        (tmp_path / "new").mkdir()
        _saved(tmp_path / "new" / CHECKPOINT_FILE, step=4)
        assert saved_trainer_state(tmp_path / "new")["step"] == 4
        (tmp_path / "old").mkdir()
        torch.save({"kind": KIND, "trainer": {"step": 3}}, tmp_path / "old" / "checkpoint.pt")
        assert saved_trainer_state(tmp_path / "old") == {"step": 3}

    def test_nothing_readable_is_none(self, tmp_path):
        assert saved_trainer_state(tmp_path) is None
        (tmp_path / CHECKPOINT_FILE).write_bytes(b"garbage")
        assert saved_trainer_state(tmp_path) is None


@dataclass
class _TrainerConfig:
    lr: float = 1e-3
    updates: int = 10


@dataclass
class _OptionalFieldConfig(_TrainerConfig):
    cap: int | None = None
    omitted_when_none: ClassVar[tuple[str, ...]] = ("cap",)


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

    def test_an_optional_field_added_since_the_save_passes_while_unset(self):
        # `Config.omitted_when_none`: unset, the config is the one saved before it existed.
        saved = {"lr": 1e-3, "updates": 10}
        self._check(self._state(saved), _OptionalFieldConfig())
        with pytest.raises(ValueError, match=r"'cap': \(<absent>, 4\)"):
            self._check(self._state(saved), _OptionalFieldConfig(cap=4))

    def test_a_field_removed_since_the_save_is_named(self):
        saved = {**asdict(_TrainerConfig()), "gone": 3}
        with pytest.raises(ValueError, match=r"'gone': \(3, <absent>\)"):
            self._check(self._state(saved), _TrainerConfig())
