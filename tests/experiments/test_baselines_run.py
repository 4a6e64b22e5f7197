"""PEARL and MAML runs: configs, outputs, and resuming an interrupted run exactly."""

from __future__ import annotations

import json

import pytest
import torch

from metadreamer_rl.algorithms import MAMLTrainer
from metadreamer_rl.algorithms.pearl import PEARLTrainer
from metadreamer_rl.algorithms.recurrent_sac import RecurrentSACTrainer
from metadreamer_rl.checkpoint import CheckpointError
from metadreamer_rl.evaluation.comparison import PEARL_DIAGNOSTIC_COLUMNS
from metadreamer_rl.experiments.baselines import BaselineRunConfig, run_baseline
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig, held_out_splits
from metadreamer_rl.experiments.runner import read_learning_curve
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.families.point_robot import POINT_ROBOT
from metadreamer_rl.families.point_robot.task import oyster_splits

TINY_ALGO = {
    "pearl": {
        "iterations": 3,
        "hidden_dim": 16,
        "num_layers": 1,
        "encoder_hidden_dim": 16,
        "encoder_num_layers": 1,
        "meta_batch": 4,
        "batch_size_per_task": 4,
        "embedding_batch_size": 8,
        "initial_episodes": 1,
        "tasks_per_iteration": 2,
        "prior_episodes": 1,
        "extra_posterior_episodes": 0,
        "train_steps_per_iteration": 2,
        "eval_context_steps": 10,
    },
    "maml": {"iterations": 3, "meta_batch_size": 2, "trajectories_per_task": 2, "hidden_dim": 8},
    "recurrent_sac": {
        "iterations": 3,
        "history_dim": 8,
        "hidden_dim": 16,
        "num_layers": 1,
        "initial_episodes": 1,
        "updates_per_iteration": 2,
        "batch_sequences": 2,
    },
}
TRAINERS = {"pearl": PEARLTrainer, "maml": MAMLTrainer, "recurrent_sac": RecurrentSACTrainer}


def _config(method: str, family: str = "navigation2d", **overrides) -> BaselineRunConfig:
    return BaselineRunConfig.for_family(
        method, family, algo=TINY_ALGO[method], logger="none", eval_every=1, **overrides
    )


def _run(config, run_dir) -> dict:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run_baseline(config, run_dir, progress=False)
    finally:
        torch.set_num_threads(threads)


class TestConfig:
    def test_family_defaults_apply_and_arguments_win(self):
        config = BaselineRunConfig.for_family("pearl", "navigation2d")
        assert config.algo == Navigation2DEnv.run_defaults["pearl"]
        config = BaselineRunConfig.for_family("pearl", "navigation2d", algo={"gamma": 0.9})
        assert config.algo_config().gamma == 0.9

    @pytest.mark.parametrize(
        ("field", "value", "match"),
        [
            ("method", "sac", "unknown method"),
            ("variant", "R8I8", "variant"),
            ("family", "walker", "unknown task family"),
            ("eval_every", 0, "eval_every"),
            ("algo", {"latent_size": 3}, "latent_size"),
        ],
    )
    def test_bad_fields_are_named(self, field, value, match):
        data = {"method": "pearl", field: value}
        with pytest.raises((ValueError, KeyError), match=match):
            BaselineRunConfig.from_dict(data)

    def test_run_names_hold_method_variant_and_seed(self):
        assert _config("maml", variant="R16", seed=2).run_name() == "navigation2d__maml-R16__2"


@pytest.mark.parametrize("method", sorted(TRAINERS))
class TestRun:
    def test_writes_curve_metrics_and_checkpoint(self, method, tmp_path):
        config = _config(method)
        metrics = _run(config, tmp_path)
        assert metrics["method"] == method
        assert metrics["iterations"] == 3
        curve = read_learning_curve(tmp_path)
        assert [row["iteration"] for row in curve] == [0, 1, 2, 3]
        assert curve[-1]["real_frames"] == metrics["real_frames"] > 0
        # PEARL's training-task diagnostics at every point; MAML leaves those columns empty.
        for name in PEARL_DIAGNOSTIC_COLUMNS:
            filled = [row[name] is not None for row in curve]
            assert filled == [method == "pearl"] * len(curve), name
        for split in ("interpolation", "extrapolation"):
            assert len(metrics[split]["per_task"]) > 0
        assert json.loads((tmp_path / "config.json").read_text()) == config.to_dict()

    def test_interrupted_run_resumes_and_ends_as_an_uninterrupted_one(
        self, method, tmp_path, monkeypatch
    ):
        config = _config(method)
        torch.manual_seed(0)
        expected = _run(config, tmp_path / "whole")
        trainer_class = TRAINERS[method]
        original = trainer_class.train_iteration
        calls = []

        def interrupted(self):
            calls.append(None)
            if len(calls) == 2:
                raise KeyboardInterrupt
            return original(self)

        torch.manual_seed(0)
        with monkeypatch.context() as patch:
            patch.setattr(trainer_class, "train_iteration", interrupted)
            with pytest.raises(KeyboardInterrupt):
                _run(config, tmp_path / "cut")
        assert not (tmp_path / "cut" / "metrics.json").exists()
        resumed = _run(config, tmp_path / "cut")
        assert read_learning_curve(tmp_path / "cut") == read_learning_curve(tmp_path / "whole")
        for key in ("real_frames", "updates", "interpolation", "extrapolation"):
            assert resumed[key] == expected[key], key

    def test_checkpoint_of_another_config_is_refused(self, method, tmp_path):
        _run(_config(method), tmp_path)
        (tmp_path / "metrics.json").unlink()
        other = _config(method, seed=1)
        with pytest.raises(CheckpointError, match="config"):
            _run(other, tmp_path)


class TestBenchmarkSplits:
    """A family's published splits: the ref variant trains on them, every run tests on them."""

    def test_pearl_ref_trains_on_oysters_80_goals_and_tests_on_its_20(self, tmp_path):
        config = _config("pearl", family="point_robot", variant="Rref")
        trainer = config.make_trainer()
        try:
            assert torch.equal(trainer.tasks.factors, oyster_splits(0).train.factors)
        finally:
            trainer.close()
        metrics = _run(config, tmp_path)
        tested = [row["task_id"] for row in metrics["interpolation"]["per_task"]]
        assert tested == oyster_splits(0).interpolation.task_ids.tolist()
        assert "extrapolation" not in metrics  # oyster's splits have none

    def test_grid_variants_on_the_point_robot_test_on_oysters_goals(self):
        splits = held_out_splits(POINT_ROBOT, seed=3)
        assert torch.equal(splits.interpolation.factors, oyster_splits(3).interpolation.factors)
        grid = BaselineRunConfig.for_family("pearl", "point_robot", variant="R8").make_trainer()
        try:
            assert len(grid.tasks) == 8
        finally:
            grid.close()

    @pytest.mark.parametrize("method", ["pearl", "maml"])
    def test_ref_variant_on_a_family_without_published_splits_is_refused(self, method):
        with pytest.raises(ValueError, match="navigation2d publishes no benchmark splits"):
            _config(method, variant="Rref")
        with pytest.raises(ValueError, match="publishes no benchmark splits"):
            MetaDreamerRunConfig.for_family("navigation2d", variant="oracle_ref")
