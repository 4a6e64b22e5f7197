"""One MetaDreamer run end to end: outputs, exact resumption, refusals, variants, validation."""

from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
import shutil
import signal

import pytest
import torch
from torchrl.checkpoint import Checkpoint

from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerTrainer
from metadreamer_rl.algorithms.loop import TrainingStopped
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, CheckpointError, RunCheckpoint
from metadreamer_rl.experiments import MetaDreamerRunConfig, comparison, run_metadreamer
from metadreamer_rl.experiments import metadreamer as experiment
from metadreamer_rl.experiments.metadreamer import (
    CHECKPOINT_KIND,
    CURVE_FIELDS,
    HELD_OUT_TASKS,
    POLICY_MODEL_DEFAULTS,
    VARIANTS,
    DataVariant,
    held_out_splits,
    random_policy_result,
)
from metadreamer_rl.experiments.run_dirs import check_run_dirs
from metadreamer_rl.experiments.runner import read_learning_curve
from metadreamer_rl.families import CartPoleEnv, Navigation2DEnv, get_family
from metadreamer_rl.families.point_robot.task import oyster_splits
from metadreamer_rl.reports.runs import run_or_reuse

TINY_LOOP = {
    "iterations": 2,
    "encoder_pretrain_steps": 5,
    "encoder_steps_per_iteration": 2,
    "policy_updates_per_iteration": 3,
    "batch_size": 16,
    "hidden_dim": 16,
    "initial_episodes": 1,
    "posterior_windows": 2,
    "imagined_rollouts_per_task": 1,
    "num_imaginary_tasks": 2,
    "imagination_horizon": 5,
}
TINY_MODEL = {
    "latent_dim": 2,  # Eq. 2's candidates are a product over the active latent dimensions
    "encoder_hidden_dim": 16,
    "decoder_hidden_dim": 16,
    "context_length": 8,
    "windows_per_task": 2,
    "min_context_length": 2,
}
# Eq. 2 merges task latents closer than its tolerance and skips inactive dimensions, and a few
# pretraining steps leave the task means close together: these let imaginary tasks exist anyway.
IMAGINARY_LOOP = {"active_kl_threshold": 0.0, "interpolation_tolerance": 1e-3}
TEST_KEYS = {
    "post_adaptation_return",
    "first_episode_return",
    "prior_return",
    "random_return",
    "post_adaptation_length",
    "random_length",
    "episode_returns",
    "per_task",
}
# What each variant must be, stated independently of VARIANTS: (real tasks, sources, oracle).
EXPECTED_VARIANTS = {
    "R8": (8, ("R",), False),
    "R16": (16, ("R",), False),
    "R8IR8": (8, ("R", "IR"), False),
    "R8I8": (8, ("R", "I"), False),
    "R16I8": (16, ("R", "I"), False),
    "R8I8s": (8, ("R", "I"), False),
    "R8x": (8, ("R",), False),
    "R16x": (16, ("R",), False),
    "R8IR8x": (8, ("R", "IR"), False),
    "R8I8x": (8, ("R", "I"), False),
    "oracle": (8, ("R",), True),
    "blind": (8, ("R",), True),
}
# On a family's published training tasks (the point robot's: oyster's 80 goals).
EXPECTED_REF_VARIANTS = {
    "Rref": (False, False),
    "oracle_ref": (True, False),
    "blind_ref": (True, True),
}


def _config(family: str = "navigation2d", *, variant: str = "R8", loop=None, **overrides):
    kwargs = {"eval_every": 1, "checkpoint_every": 1, "logger": "csv", **overrides}
    return MetaDreamerRunConfig.for_family(
        family,
        variant=variant,
        loop={**TINY_LOOP, **(loop or {})},
        model=TINY_MODEL,
        **kwargs,
    )


def _checkpoint(run_dir, config: MetaDreamerRunConfig) -> dict:
    """The trainer state, run progress and RNGs of a run's checkpoint (kind, config checked)."""
    path = run_dir / CHECKPOINT_FILE
    RunCheckpoint(path, kind=CHECKPOINT_KIND, config=config.to_dict()).check()
    return {
        "trainer": Checkpoint.read_component(path, "trainer"),
        "rng": Checkpoint.read_component(path, "rng"),
        **Checkpoint.read_component(path, "run"),
    }


def _curve_csv(run_dir) -> list[dict]:
    with (run_dir / "learning_curve.csv").open() as handle:
        return list(csv.DictReader(handle))


def _logged_steps(run_dir, config: MetaDreamerRunConfig, name: str) -> list[int]:
    path = run_dir / "logs" / config.run_name() / "scalars" / name
    with path.with_suffix(".csv").open() as handle:
        return [int(row[0]) for row in csv.reader(handle)]


def _without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "train_seconds"}


def _interrupt_on_call(monkeypatch, call: int) -> None:
    """Makes the ``call``-th `train_iteration` raise KeyboardInterrupt (earlier ones run)."""
    original = MetaDreamerTrainer.train_iteration
    calls = []

    def train_iteration(self):
        calls.append(None)
        if len(calls) == call:
            raise KeyboardInterrupt
        return original(self)

    monkeypatch.setattr(MetaDreamerTrainer, "train_iteration", train_iteration)


def _run(config, run_dir, *, progress: bool = False) -> dict:
    """`run_metadreamer` on one thread (the module fixture runs outside function fixtures)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        return run_metadreamer(config, run_dir, progress=progress)
    finally:
        torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """An uninterrupted Navigation-2D R8 run: (config, run_dir, returned metrics)."""
    config = _config()
    run_dir = tmp_path_factory.mktemp("finished") / config.run_name()
    return config, run_dir, _run(config, run_dir)


class TestOutputs:
    def test_writes_config_checkpoint_curve_logs_and_metrics(self, finished):
        config, run_dir, _ = finished
        for name in ("config.json", CHECKPOINT_FILE, "metrics.json", "learning_curve.csv"):
            assert (run_dir / name).is_file(), name
        assert (run_dir / "learning_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
        assert json.loads((run_dir / "config.json").read_text()) == config.to_dict()
        assert not list(run_dir.glob("*.tmp"))

    def test_metrics_json_schema(self, finished):
        _, run_dir, metrics = finished
        assert json.loads((run_dir / "metrics.json").read_text()) == metrics
        assert metrics["family"] == "navigation2d"
        assert metrics["variant"] == "R8"
        assert metrics["seed"] == 0
        assert metrics["iterations"] == TINY_LOOP["iterations"]
        # pretraining's random episodes, then one policy episode per task and iteration
        episodes = TINY_LOOP["initial_episodes"] + TINY_LOOP["iterations"]
        assert metrics["real_frames"] == 8 * episodes * 100
        per_iteration = TINY_LOOP["policy_updates_per_iteration"]
        assert metrics["updates"] == TINY_LOOP["iterations"] * per_iteration
        assert metrics["train_seconds"] > 0
        splits = held_out_splits(get_family("navigation2d"), seed=0)
        for split in ("interpolation", "extrapolation"):
            result = metrics[split]
            assert set(result) == TEST_KEYS, split
            for name in TEST_KEYS - {"per_task", "episode_returns"}:
                assert isinstance(result[name], float), name
                assert math.isfinite(result[name]), name
            # The mean return of each meta-test episode, the last one the post-adaptation one.
            assert len(result["episode_returns"]) == 2
            assert result["episode_returns"][0] == pytest.approx(result["first_episode_return"])
            assert result["episode_returns"][-1] == pytest.approx(result["post_adaptation_return"])
            tasks = getattr(splits, split)
            assert [row["task_id"] for row in result["per_task"]] == tasks.task_ids.tolist()
            assert set(result["per_task"][0]["factors"]) == {"x_goal", "y_goal"}
            finals = [row["post_adaptation_return"] for row in result["per_task"]]
            assert sum(finals) / len(finals) == pytest.approx(result["post_adaptation_return"])

    def test_episode_lengths_and_no_fall_where_episodes_cannot_end_early(self, finished):
        _, run_dir, metrics = finished
        horizon = Navigation2DEnv.horizon
        for split in ("interpolation", "extrapolation"):
            assert metrics[split]["post_adaptation_length"] == horizon
            assert metrics[split]["random_length"] == horizon
            assert "fall_return" not in metrics[split]  # Navigation-2D has no fall_action
        curve = read_learning_curve(run_dir)
        assert [row["interpolation_length"] for row in curve] == [horizon] * len(curve)

    def test_random_return_is_a_random_policy_on_the_same_tasks(self, finished):
        _, _, metrics = finished
        tasks = held_out_splits(get_family("navigation2d"), seed=0).interpolation
        rng = torch.get_rng_state()
        result = random_policy_result(tasks, seed=0, device=torch.device("cpu"))
        assert torch.equal(torch.get_rng_state(), rng)  # the training's stream is untouched
        assert result.post_adaptation_return == metrics["interpolation"]["random_return"]
        again = random_policy_result(tasks, seed=0, device=torch.device("cpu"))
        assert torch.equal(again.returns, result.returns)
        other_seed = random_policy_result(tasks, seed=1, device=torch.device("cpu"))
        assert not torch.equal(other_seed.returns, result.returns)

    def test_learning_curve_has_a_row_after_pretraining_and_after_each_iteration(self, finished):
        config, run_dir, metrics = finished
        curve = _checkpoint(run_dir, config)["curve"]
        assert [row["iteration"] for row in curve] == [0, 1, 2]
        assert [row["updates"] for row in curve] == [0, 3, 6]
        assert curve[-1]["real_frames"] == metrics["real_frames"]
        assert all(set(row) == set(CURVE_FIELDS) for row in curve)
        rows = _curve_csv(run_dir)
        assert [int(row["iteration"]) for row in rows] == [0, 1, 2]
        assert [float(row["interpolation_return"]) for row in rows] == [
            row["interpolation_return"] for row in curve
        ]

    def test_csv_logs_every_iteration_and_the_test_returns(self, finished):
        config, run_dir, _ = finished
        assert _logged_steps(run_dir, config, "train/loss_qvalue") == [1, 2]
        assert _logged_steps(run_dir, config, "eval/interpolation_return") == [0, 1, 2]
        for split in ("interpolation", "extrapolation"):
            assert _logged_steps(run_dir, config, f"test/{split}/random_return") == [2]

    def test_curve_points_every_eval_every_iterations_and_at_the_end(self, tmp_path):
        config = _config(
            "cartpole", loop={"iterations": 3}, eval_every=2, checkpoint_every=2, logger="none"
        )
        metrics = _run(config, tmp_path)
        assert [int(row["iteration"]) for row in _curve_csv(tmp_path)] == [0, 2, 3]
        assert set(metrics["extrapolation"]) == TEST_KEYS
        assert set(metrics["interpolation"]["per_task"][0]["factors"]) == {"gravity", "force_mag"}
        assert not (tmp_path / "logs").exists()


class TestResume:
    @pytest.mark.parametrize(
        ("family", "variant", "loop"),
        [
            ("navigation2d", "R8", {}),
            ("navigation2d", "R8IR8", {}),
            ("navigation2d", "R8I8", IMAGINARY_LOOP),
            ("navigation2d", "R8I8x", IMAGINARY_LOOP),
            ("cartpole", "R8", {}),
        ],
        ids=[
            "navigation2d-R8",
            "navigation2d-R8IR8",
            "navigation2d-R8I8",
            "navigation2d-R8I8x",
            "cartpole-R8",
        ],
    )
    def test_interrupted_run_resumes_and_ends_as_an_uninterrupted_one(
        self, finished, tmp_path, monkeypatch, capsys, family, variant, loop
    ):
        config = _config(family, variant=variant, loop=loop, logger="none")
        if (family, variant) == ("navigation2d", "R8"):
            config = finished[0]
            expected_dir, expected_metrics = finished[1], finished[2]
        else:
            expected_dir = tmp_path / "uninterrupted"
            expected_metrics = _run(config, expected_dir)
        run_dir = tmp_path / config.run_name()
        with monkeypatch.context() as patch:
            _interrupt_on_call(patch, 2)
            with pytest.raises(KeyboardInterrupt):
                _run(config, run_dir)
        state = _checkpoint(run_dir, config)
        assert state["trainer"]["iteration"] == 1
        assert [row["iteration"] for row in state["curve"]] == [0, 1]
        assert not (run_dir / "metrics.json").exists()

        metrics = _run(config, run_dir, progress=True)
        assert f"resuming {config.run_name()} from iteration 1" in capsys.readouterr().out
        resumed, expected = _checkpoint(run_dir, config), _checkpoint(expected_dir, config)
        assert resumed["trainer"]["iteration"] == config.loop_config().iterations
        assert resumed["curve"] == expected["curve"]  # continued, no row twice
        assert _curve_csv(run_dir) == _curve_csv(expected_dir)
        actor = resumed["trainer"]["sac"]
        for name, tensor in expected["trainer"]["sac"].items():
            assert torch.equal(actor[name], tensor), name
        assert torch.equal(resumed["rng"]["torch_cpu"], expected["rng"]["torch_cpu"])
        assert _without_timing(metrics) == _without_timing(expected_metrics)

    def test_the_trainer_is_closed_whether_the_run_ends_or_is_interrupted(
        self, tmp_path, monkeypatch
    ):
        closed = []
        original = MetaDreamerTrainer.close

        def close(self):
            closed.append(self.iteration)
            original(self)

        monkeypatch.setattr(MetaDreamerTrainer, "close", close)
        config = _config(logger="none")
        with monkeypatch.context() as patch:
            _interrupt_on_call(patch, 2)
            with pytest.raises(KeyboardInterrupt):
                _run(config, tmp_path / "run")
        assert closed == [1]  # at the interruption, its workers with it
        _run(config, tmp_path / "run")
        assert closed == [1, config.loop_config().iterations]

    def test_ctrl_c_stops_after_the_iteration_with_a_checkpoint_and_the_rerun_resumes(
        self, tmp_path, monkeypatch, capsys
    ):
        # Once "RuntimeError: Converting a tensordict to boolean value is not permitted", from
        # a KeyboardInterrupt inside a SAC update, and the iterations since the last
        # checkpoint lost.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)  # as in a terminal
        config = _config(loop={"iterations": 3}, checkpoint_every=5, logger="csv")
        original, calls = MetaDreamerTrainer.train_iteration, []

        def train_iteration(self):
            calls.append(None)
            if len(calls) == 2:
                os.kill(os.getpid(), signal.SIGINT)
            return original(self)

        try:
            with monkeypatch.context() as patch:
                patch.setattr(MetaDreamerTrainer, "train_iteration", train_iteration)
                with pytest.raises(TrainingStopped, match="stopped at iteration 2 of 3; its ch"):
                    _run(config, tmp_path)
        finally:
            signal.signal(signal.SIGINT, previous)
        assert _checkpoint(tmp_path, config)["trainer"]["iteration"] == 2
        _run(config, tmp_path, progress=True)
        assert "resuming navigation2d__R8__0 from iteration 2" in capsys.readouterr().out
        assert _logged_steps(tmp_path, config, "train/loss_qvalue") == [1, 2, 3]

    def test_the_logger_resumes_its_files(self, finished, tmp_path, monkeypatch):
        config = finished[0]
        run_dir = tmp_path / config.run_name()
        with monkeypatch.context() as patch:
            _interrupt_on_call(patch, 2)
            with pytest.raises(KeyboardInterrupt):
                _run(config, run_dir)
        _run(config, run_dir)
        assert _logged_steps(run_dir, config, "train/loss_qvalue") == [1, 2]
        assert _logged_steps(run_dir, config, "eval/interpolation_return") == [0, 1, 2]

    def test_rerunning_a_finished_run_returns_its_metrics_without_training(
        self, finished, tmp_path, monkeypatch, capsys
    ):
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        checkpoint = (run_dir / CHECKPOINT_FILE).read_bytes()
        monkeypatch.setattr(experiment, "MetaDreamerTrainer", None)  # nothing may be built
        assert _run(config, run_dir, progress=True) == finished_metrics
        assert "is finished" in capsys.readouterr().out
        assert (run_dir / CHECKPOINT_FILE).read_bytes() == checkpoint

    @pytest.mark.parametrize("recorded", [True, False], ids=["recorded", "from-checkpoint"])
    def test_a_finished_run_is_not_reused_once_a_library_default_changes(
        self, finished, tmp_path, monkeypatch, recorded
    ):
        # config.json holds only the fields a run sets; a new default must not let a run
        # trained under the old one pass for finished. Runs written before
        # resolved_config.json existed are checked against their checkpoint instead.
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        if not recorded:
            (run_dir / "resolved_config.json").unlink()
        unchanged = experiment.EncoderDecoderConfig.from_dict
        assert _run(config, run_dir) == finished_metrics  # reused while the defaults hold

        def new_default(data):
            return dataclasses.replace(unchanged(data), grad_clip=123.0)

        monkeypatch.setattr(experiment.EncoderDecoderConfig, "from_dict", new_default)
        with pytest.raises(CheckpointError, match="grad_clip"):
            _run(config, run_dir)

    def test_a_default_moved_into_the_config_dataclass_keeps_a_run_finished(
        self, finished, tmp_path, monkeypatch
    ):
        # Before the library's model defaults moved into EncoderDecoderConfig, config.json
        # spelled them out; the resolved configs, not the spelling, decide.
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        written = json.loads((run_dir / "config.json").read_text())
        written["model"] = {**written["model"], "grad_clip": EncoderDecoderConfig.grad_clip}
        (run_dir / "config.json").write_text(json.dumps(written))
        monkeypatch.setattr(experiment, "MetaDreamerTrainer", None)  # nothing may be built
        assert _run(config, run_dir) == finished_metrics

    def test_a_run_stopped_after_its_last_checkpoint_only_evaluates(self, finished, tmp_path):
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        (run_dir / "metrics.json").unlink()
        metrics = _run(config, run_dir)
        assert _without_timing(metrics) == _without_timing(finished_metrics)
        assert _checkpoint(run_dir, config)["curve"] == _checkpoint(finished_dir, config)["curve"]

    def test_metrics_of_another_config_are_not_taken_for_this_runs(
        self, finished, tmp_path, monkeypatch
    ):
        config, finished_dir, _ = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        (run_dir / CHECKPOINT_FILE).unlink()
        other = _config(seed=1, logger="none")
        with monkeypatch.context() as patch:
            _interrupt_on_call(patch, 1)
            with pytest.raises(KeyboardInterrupt):
                _run(other, run_dir)
        assert json.loads((run_dir / "config.json").read_text()) == other.to_dict()
        assert not (run_dir / "metrics.json").exists()

    def test_a_corrupt_checkpoint_raises_instead_of_restarting(self, tmp_path):
        (tmp_path / CHECKPOINT_FILE).write_bytes(b"\x00half a checkpoint")
        with pytest.raises(CheckpointError, match="corrupt") as info:
            _run(_config(), tmp_path)
        assert str(tmp_path / CHECKPOINT_FILE) in str(info.value)
        assert (tmp_path / CHECKPOINT_FILE).read_bytes() == b"\x00half a checkpoint"
        assert not (tmp_path / "metrics.json").exists()
        assert not (tmp_path / "config.json").exists()

    def test_a_checkpoint_of_another_kind_raises(self, tmp_path):
        config = _config()
        RunCheckpoint(
            tmp_path / CHECKPOINT_FILE, kind="encoder_decoder_run", config=config.to_dict()
        ).save()
        with pytest.raises(CheckpointError, match="'encoder_decoder_run' checkpoint"):
            _run(config, tmp_path)

    def test_a_checkpoint_the_trainer_cannot_load_raises(self, tmp_path):
        config = _config()
        RunCheckpoint(
            tmp_path / CHECKPOINT_FILE,
            kind=CHECKPOINT_KIND,
            config=config.to_dict(),
            trainer=torch.nn.Linear(1, 1),
            run={"curve": [], "logger": None, "train_seconds": 0.0},
        ).save()
        with pytest.raises(CheckpointError, match="does not fit this run"):
            _run(config, tmp_path)

    @pytest.mark.parametrize(
        ("overrides", "changes"),
        [
            # The run's own fields as config.json holds them, loop and model fields as its
            # trainer was configured, all at once.
            ({"loop": {"iterations": 3}}, ["config.iterations (2 -> 3)"]),
            ({"variant": "R16"}, ["variant ('R8' -> 'R16')"]),
            ({"eval_every": 2}, ["eval_every (1 -> 2)"]),
            (
                {"eval_every": 2, "loop": {"iterations": 3}, "model": {"beta": 7.0}},
                ["eval_every (1 -> 2)", "config.iterations (2 -> 3)", "model_config.beta ("],
            ),
        ],
        ids=["loop_iterations", "variant", "eval_every", "run_loop_and_model_fields"],
    )
    def test_a_changed_config_raises_naming_every_field(
        self, finished, tmp_path, overrides, changes
    ):
        # A changed eval_every once hid the loop and model fields that differed too.
        config, finished_dir, _ = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        changed = _config(**{k: v for k, v in overrides.items() if k != "model"})
        if "model" in overrides:
            changed = dataclasses.replace(changed, model={**changed.model, **overrides["model"]})
        with pytest.raises(
            CheckpointError, match="was written by a run with another config"
        ) as error:
            _run(changed, run_dir)
        for change in changes:
            assert change in str(error.value)
        assert json.loads((run_dir / "config.json").read_text()) == config.to_dict()
        assert (run_dir / "metrics.json").is_file()


class TestRunDirs:
    """A batch of runs checks every run directory before it starts any run."""

    def test_this_configs_runs_and_empty_directories_pass(self, finished, tmp_path):
        config, finished_dir, _ = finished
        unfinished = tmp_path / "unfinished"
        shutil.copytree(finished_dir, unfinished)
        (unfinished / "metrics.json").unlink()
        runs = [(config, finished_dir), (config, unfinished), (config, tmp_path / "empty")]
        check_run_dirs(runs)

    @pytest.mark.parametrize("state", ["finished", "unfinished"])
    def test_a_checkpoint_under_another_default_is_named_as_the_run_would_refuse_it(
        self, finished, tmp_path, monkeypatch, state
    ):
        config, finished_dir, _ = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        if state == "unfinished":  # only the checkpoint tells the defaults it was trained with
            (run_dir / "metrics.json").unlink()
            (run_dir / "resolved_config.json").unlink()
        unchanged = experiment.EncoderDecoderConfig.from_dict

        def new_default(data):
            return dataclasses.replace(unchanged(data), grad_clip=123.0)

        monkeypatch.setattr(experiment.EncoderDecoderConfig, "from_dict", new_default)
        with pytest.raises(
            CheckpointError, match=r"model_config\.grad_clip \(.+ -> 123\.0\)"
        ) as error:
            check_run_dirs([(config, run_dir)])
        assert str(run_dir) in str(error.value)
        with pytest.raises(CheckpointError, match="grad_clip"):  # what the check brings forward
            _run(config, run_dir)

    def test_a_checkpoint_of_another_run_config_is_named(self, finished):
        _, finished_dir, _ = finished
        with pytest.raises(CheckpointError, match=r"config\.json differs in seed \(0 -> 1\)"):
            check_run_dirs([(_config(seed=1), finished_dir)])

    def test_a_report_section_runs_nothing_while_a_directory_is_stale(self, finished, tmp_path):
        # The stale directory is the last job: unchecked, the first would run before the
        # refusal, which a long report meets hours in.
        _, finished_dir, _ = finished
        other = _config(seed=1)
        stale = tmp_path / "stale"
        shutil.copytree(finished_dir, stale)
        jobs = [(other.to_dict(), str(tmp_path / "fresh")), (other.to_dict(), str(stale))]
        ran = []
        with pytest.raises(CheckpointError, match=re.escape(str(stale))):
            run_or_reuse(MetaDreamerRunConfig, jobs, ran.append, 1)
        assert ran == []

    def test_a_comparison_runs_nothing_while_a_directory_is_stale(
        self, finished, tmp_path, monkeypatch
    ):
        _, finished_dir, _ = finished
        stale = comparison.ComparisonRun("MetaDreamer-R8I8", "navigation2d", 0, tmp_path)
        shutil.copytree(finished_dir, stale.run_dir)  # the tiny run's, not this config's
        ran = []
        monkeypatch.setattr(comparison, "_run_job", ran.append)
        with pytest.raises(CheckpointError, match=r"config\.json differs"):
            comparison.run_comparison(
                ["navigation2d"],
                methods=["PEARL-R8", "MetaDreamer-R8I8"],
                seeds=[0],
                runs_dir=tmp_path,
            )
        assert ran == []


class TestVariants:
    def test_the_table_covers_every_variant(self):
        assert set(EXPECTED_VARIANTS) | set(EXPECTED_REF_VARIANTS) == set(VARIANTS)

    @pytest.mark.parametrize("variant", sorted(EXPECTED_REF_VARIANTS))
    def test_a_ref_variant_trains_on_the_published_tasks(self, variant):
        config = _config("point_robot", variant=variant, seed=2)
        oracle, blind = EXPECTED_REF_VARIANTS[variant]
        assert config.loop_config().oracle is oracle
        assert config.loop_config().blind is blind
        tasks = config.make_trainer().tasks
        assert torch.equal(tasks.factors, oyster_splits(2).train.factors)

    def test_on_a_one_factor_family_r8_is_8_values_of_its_factor(self):
        family = get_family("pick_place")
        tasks = _config("pick_place", variant="R8").make_trainer().tasks
        assert torch.equal(tasks.factors, family.grid([8]).factors)
        assert len(_config("pick_place", variant="R16").make_trainer().tasks) == 16
        held_out = held_out_splits(family, seed=0).interpolation.factors[:, 0]
        assert len(torch.unique(held_out)) == len(held_out)  # between the 8, on none of them
        assert not torch.isin(held_out, family.grid([8]).factors[:, 0]).any()

    @pytest.mark.parametrize("name", list(VARIANTS))
    def test_every_variant_round_trips_through_its_plain_form(self, name):
        assert DataVariant.from_dict(VARIANTS[name].to_dict()) == VARIANTS[name]

    def test_a_variant_of_ones_own_trains_on_its_tasks_and_is_recorded(self):
        staggered = {"train_grid": [1, 1], "sources": ["R", "I"], "layout": [[0, 0], [1, 0.5]]}
        config = _config(variant="R2I8", data=staggered)
        assert config.run_name() == "navigation2d__R2I8__0"
        assert config.loop_config().sources == ("R", "I")
        family = get_family("navigation2d")
        tasks = config.make_trainer().tasks.factors
        expected = torch.stack([family.low(), (family.low() + family.high()) / 2])
        expected[1, 0] = family.high()[0]
        assert torch.allclose(tasks, expected)
        again = MetaDreamerRunConfig.from_dict(config.to_dict())
        assert again == config
        assert again.to_dict()["data"]["layout"] == [[0.0, 0.0], [1.0, 0.5]]

    def test_a_library_variant_given_its_own_definition_keeps_only_its_name(self):
        config = _config(variant="R8I8", data=VARIANTS["R8I8"].to_dict())
        assert config.data is None
        assert config.to_dict() == _config(variant="R8I8").to_dict()

    @pytest.mark.parametrize(
        ("variant", "data", "message"),
        [
            ("R8", {"train_grid": [2, 2], "sources": ["R"]}, r"variant 'R8' is the library's"),
            ("mine", {"train_grid": [2, 2]}, r"missing fields \['sources'\]"),
            ("mine", {"train_grid": [2, 2], "sources": ["R"], "grid": 1}, r"unknown fields"),
            ("mine", {"train_grid": [2, 2, 2], "sources": ["R"]}, r"points_per_factor needs 2"),
            ("mine", {"train_grid": [2, 2], "sources": ["Q"]}, r"sources must hold 'R'"),
            ("mine", {"train_grid": "ab", "sources": ["R"]}, r"malformed values"),
            ("mine", {"train_grid": [2, 2], "sources": ["R"], "layout": [[0, 2]]}, r"\[0, 1\]"),
            ("mine", {"train_grid": [2, 2], "sources": ["R"], "layout": [[0]]}, r"2 unit coord"),
            ("mine", {"train_grid": [2, 2], "sources": ["R"], "protocol": ["a"]}, r"protocol must"),
            ("mine", None, r"unknown variant 'mine'.*or define your own"),
        ],
    )
    def test_a_bad_variant_of_ones_own_is_refused_naming_the_problem(self, variant, data, message):
        with pytest.raises(ValueError, match=message):
            _config(variant=variant, data=data)

    @pytest.mark.parametrize("family", ["navigation2d", "cartpole"])
    @pytest.mark.parametrize("variant", sorted(EXPECTED_VARIANTS))
    def test_a_run_trains_on_the_variants_tasks_and_sources(
        self, tmp_path, monkeypatch, family, variant
    ):
        built = {}

        class BuiltError(Exception):
            pass

        def record(tasks, config, model_config, **kwargs):
            built.update(tasks=tasks, config=config, model_config=model_config, **kwargs)
            raise BuiltError

        monkeypatch.setattr(experiment, "MetaDreamerTrainer", record)
        config = _config(family, variant=variant, seed=3)
        with pytest.raises(BuiltError):
            run_metadreamer(config, tmp_path, progress=False)
        num_tasks, sources, oracle = EXPECTED_VARIANTS[variant]
        assert len(built["tasks"]) == num_tasks
        assert built["tasks"].family.name == family
        assert built["config"].sources == sources
        assert built["config"].oracle is oracle
        explores = variant.endswith("x")
        assert built["config"].protocol == ("explore_exploit" if explores else "online")
        assert built["config"].exploration == ("random" if explores else "policy")
        assert built["config"].real_latent == ("task" if explores else "online")
        imagines = sources != ("R",)
        assert built["config"].fresh_imagination is (explores and imagines)
        assert built["config"].iterations == TINY_LOOP["iterations"]
        assert built["model_config"] == config.model_config()
        assert built["seed"] == 3

    @pytest.mark.parametrize("family", ["navigation2d", "cartpole"])
    def test_training_grids_and_shared_held_out_tasks(self, family):
        family_ = get_family(family)
        splits = held_out_splits(family_, seed=2)
        r8 = VARIANTS["R8"].train_tasks(family_)
        assert torch.equal(r8.factors, splits.train.factors)  # R8 trains on the split's train set
        r16 = VARIANTS["R16"].train_tasks(family_)
        assert torch.equal(r16.factors, family_.grid([4, 4]).factors)
        # R16's grid holds R8's tasks
        assert all(bool((r16.factors == task).all(-1).any()) for task in r8.factors)
        assert len(splits.interpolation) == len(splits.extrapolation) == HELD_OUT_TASKS == 64
        # The staggered layout spans R8's box with an interior value of the second factor, so
        # the held-out interpolation tasks stay inside its hull.
        staggered = VARIANTS["R8I8s"].train_tasks(family_).factors
        assert torch.equal(staggered.amin(0), r8.factors.amin(0))
        assert torch.equal(staggered.amax(0), r8.factors.amax(0))
        middle = (family_.low()[1] + family_.high()[1]) / 2
        assert int((staggered[:, 1] == middle).sum()) == 2


class TestConfig:
    def test_for_family_defaults(self):
        nav = MetaDreamerRunConfig.for_family("navigation2d")
        assert nav.variant == "R8"
        navigation = Navigation2DEnv.run_defaults["metadreamer"]
        assert nav.loop == navigation["loop"]
        assert nav.model == {**POLICY_MODEL_DEFAULTS, **navigation["model"]}
        assert nav.model_config().tasks_per_batch == 16
        assert nav.model_config().min_context_length == 4
        assert nav.loop_config().iterations == MetaDreamerRunConfig().loop_config().iterations
        cartpole = MetaDreamerRunConfig.for_family("cartpole")
        family_model = CartPoleEnv.run_defaults["encoder_decoder"]["model"]
        assert cartpole.model_config().alpha_transition == family_model["alpha_transition"]
        assert cartpole.run_name() == "cartpole__R8__0"

    def test_for_family_ignores_none_and_applies_overrides(self):
        config = MetaDreamerRunConfig.for_family(
            "navigation2d",
            variant="R16I8",
            seed=4,
            eval_every=None,
            loop={"iterations": 7, "alpha_pi": None},
            model={"beta": 2.0, "lr": None},
        )
        assert config.variant == "R16I8"
        assert config.eval_every == MetaDreamerRunConfig.eval_every
        loop = config.loop_config()
        assert (loop.iterations, loop.sources) == (7, ("R", "I"))
        assert loop.alpha_pi == MetaDreamerRunConfig().loop_config().alpha_pi
        assert config.model_config().beta == 2.0
        assert config.model_config().lr == EncoderDecoderConfig.lr
        assert config.run_name() == "navigation2d__R16I8__4"

    def test_from_dict_round_trips_to_dict(self):
        config = _config(loop={"imaginary_kinds": ("hybrid",)})
        assert MetaDreamerRunConfig.from_dict(config.to_dict()).to_dict() == config.to_dict()
        assert config.to_dict()["loop"]["imaginary_kinds"] == ["hybrid"]  # as JSON holds it

    def test_unknown_run_fields_are_named(self):
        with pytest.raises(ValueError, match=r"unknown run config fields \['bogus'\]"):
            MetaDreamerRunConfig.from_dict({"family": "navigation2d", "bogus": 1})
        with pytest.raises(ValueError, match=r"\['bogus'\]"):
            MetaDreamerRunConfig.for_family("navigation2d", bogus=1)

    def test_unknown_loop_and_model_fields_are_named(self):
        with pytest.raises(ValueError, match=r"unknown MetaDreamer config fields \['bogus'\]"):
            MetaDreamerRunConfig.for_family("navigation2d", loop={"bogus": 1})
        with pytest.raises(ValueError, match=r"unknown encoder-decoder config fields \['bogus'\]"):
            MetaDreamerRunConfig.for_family("navigation2d", model={"bogus": 1})

    @pytest.mark.parametrize("name", ["sources", "oracle"])
    def test_the_variants_loop_fields_cannot_be_set_directly(self, name):
        with pytest.raises(ValueError, match=rf"loop fields \['{name}'\] are set by the variant"):
            MetaDreamerRunConfig.for_family("navigation2d", loop={name: ("R",)})

    def test_an_exploring_variant_owns_its_protocol(self):
        with pytest.raises(ValueError, match=r"loop fields \['protocol'\] are set by the variant"):
            MetaDreamerRunConfig.for_family(
                "navigation2d", variant="R8I8x", loop={"protocol": "online"}
            )
        # The other variants leave the protocol to the loop.
        config = MetaDreamerRunConfig.for_family(
            "navigation2d",
            variant="R8",
            loop={"protocol": "explore_exploit", "exploration": "random"},
        )
        assert config.loop_config().protocol == "explore_exploit"

    def test_invalid_loop_and_model_values_are_refused_before_any_work(self):
        with pytest.raises(ValueError, match=r"invalid values iterations=0"):
            MetaDreamerRunConfig.for_family("navigation2d", loop={"iterations": 0})
        with pytest.raises(ValueError, match=r"invalid values lr=0"):
            MetaDreamerRunConfig.for_family("navigation2d", model={"lr": 0})

    def test_unknown_variant_family_and_logger_are_named(self):
        with pytest.raises(ValueError, match=r"unknown variant 'R4'.*'R8'"):
            MetaDreamerRunConfig(variant="R4")
        with pytest.raises(KeyError, match=r"unknown task family 'ant'"):
            MetaDreamerRunConfig(family="ant")
        with pytest.raises(KeyError, match=r"unknown task family 'ant'"):
            MetaDreamerRunConfig.for_family("ant")
        with pytest.raises(ValueError, match=r"logger must be .*got 'tensorboard'"):
            MetaDreamerRunConfig(logger="tensorboard")

    @pytest.mark.parametrize("name", ["eval_every", "checkpoint_every"])
    @pytest.mark.parametrize(
        ("value", "need"), [(0, "> 0"), (-1, "> 0"), (1.5, "an integer"), (True, "an integer")]
    )
    def test_bad_intervals_are_refused(self, name, value, need):
        with pytest.raises(ValueError, match=rf"{name}={value!r} \(need {need}\)"):
            MetaDreamerRunConfig(**{name: value})

    def test_a_non_integer_seed_is_refused(self):
        with pytest.raises(ValueError, match=r"seed='0' \(need an integer\)"):
            MetaDreamerRunConfig(seed="0")
