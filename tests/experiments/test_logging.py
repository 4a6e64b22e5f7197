"""The experiment loggers: wandb's mode and project from its variables, CSV files on resume."""

from __future__ import annotations

import copy
import csv

import pytest

from metadreamer_rl.experiments import logging as run_logging
from metadreamer_rl.experiments.logging import log_scalars, make_logger


def _steps(tmp_path, name: str) -> list[int]:
    path = tmp_path / "logs" / "run" / "scalars" / f"{name}.csv"
    with path.open() as handle:
        return [int(row[0]) for row in csv.reader(handle)]


class TestCSVResume:
    def test_rows_logged_after_the_checkpoint_are_not_repeated(self, tmp_path):
        # A run checkpointing every 2 iterations, interrupted at iteration 3, resumes from 2:
        # its files once read 1, 2, 3, 3, 4.
        logger = make_logger("csv", tmp_path, "run")
        for step in (1, 2):
            log_scalars(logger, "train", {"loss": float(step)}, step)
        state = copy.deepcopy(logger.state_dict())  # the checkpoint, after iteration 2
        log_scalars(logger, "train", {"loss": 3.0}, 3)
        log_scalars(logger, "eval", {"return": -1.0}, 3)  # a file the checkpoint never saw

        resumed = make_logger("csv", tmp_path, "run", state)
        assert _steps(tmp_path, "train/loss") == [1, 2]
        assert not (tmp_path / "logs" / "run" / "scalars" / "eval" / "return.csv").exists()
        for step in (3, 4):
            log_scalars(resumed, "train", {"loss": float(step)}, step)
        assert _steps(tmp_path, "train/loss") == [1, 2, 3, 4]

    def test_a_fresh_logger_keeps_nothing_from_a_resumed_one(self, tmp_path):
        logger = make_logger("csv", tmp_path, "run")
        log_scalars(logger, "train", {"loss": 1.5}, 1)
        text = (tmp_path / "logs" / "run" / "scalars" / "train" / "loss.csv").read_text()
        make_logger("csv", tmp_path, "run", logger.state_dict())
        assert (tmp_path / "logs" / "run" / "scalars" / "train" / "loss.csv").read_text() == text


class TestWandb:
    @pytest.fixture
    def wandb_kwargs(self, monkeypatch):
        seen = {}

        def get_logger(kind, log_dir, name, wandb_kwargs):
            seen.update(kind=kind, **wandb_kwargs)

        monkeypatch.setattr(run_logging, "get_logger", get_logger)
        return seen

    def test_offline_into_the_projects_name_by_default(self, tmp_path, monkeypatch, wandb_kwargs):
        monkeypatch.delenv("WANDB_MODE", raising=False)
        monkeypatch.delenv("WANDB_PROJECT", raising=False)
        make_logger("wandb", tmp_path, "run")
        assert wandb_kwargs == {"kind": "wandb", "mode": "offline", "project": "metadreamer_rl"}

    def test_mode_and_project_from_wandbs_variables(self, tmp_path, monkeypatch, wandb_kwargs):
        monkeypatch.setenv("WANDB_MODE", "online")
        monkeypatch.setenv("WANDB_PROJECT", "my-study")
        make_logger("wandb", tmp_path, "run")
        assert (wandb_kwargs["mode"], wandb_kwargs["project"]) == ("online", "my-study")
