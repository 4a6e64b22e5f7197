"""One encoder-decoder run end to end: outputs, exact resumption, refusals, config validation."""

from __future__ import annotations

import csv
import json
import math
import shutil
from dataclasses import asdict

import pytest
import torch
from torchrl.checkpoint import Checkpoint

from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.checkpoint import CHECKPOINT_FILE, CheckpointError, RunCheckpoint
from metadreamer_rl.data import collect_transitions
from metadreamer_rl.experiments import VARIANTS, EncoderDecoderRunConfig, run_encoder_decoder
from metadreamer_rl.experiments import encoder_decoder as experiment
from metadreamer_rl.experiments.encoder_decoder import (
    CHECKPOINT_KIND,
)
from metadreamer_rl.families import CartPoleEnv
from metadreamer_rl.reports import METRICS

TINY_MODEL = {
    "encoder_hidden_dim": 16,
    "decoder_hidden_dim": 16,
    "context_length": 8,
    "windows_per_task": 2,
    "tasks_per_batch": 4,
}
TINY_EVALUATION = {
    "num_train_batches": 10,
    "num_test_batches": 5,
    "pairs_per_batch": 4,
    "max_imagined_latents": 8,
    "windows_per_task": 2,
}


def _config(family: str = "navigation2d", model: dict | None = None, **overrides):
    kwargs = {
        "num_train_tasks": 4,
        "rollouts_per_task": 2,
        "num_steps": 20,
        "checkpoint_every": 10,
        "log_every": 5,
        "evaluation": TINY_EVALUATION,
        "logger": "csv",
        **overrides,
    }
    return EncoderDecoderRunConfig.for_family(
        family, model={**TINY_MODEL, **(model or {})}, **kwargs
    )


def _checkpoint(run_dir, config: EncoderDecoderRunConfig) -> dict:
    """The trainer state a run's checkpoint holds, after checking its kind and config."""
    path = run_dir / CHECKPOINT_FILE
    RunCheckpoint(path, kind=CHECKPOINT_KIND, config=config.to_dict()).check()
    return {"trainer": Checkpoint.read_component(path, "trainer")}


def _logged_steps(run_dir, config: EncoderDecoderRunConfig, name: str) -> list[int]:
    path = run_dir / "logs" / config.run_name() / "scalars" / "train" / f"{name}.csv"
    with path.open() as handle:
        return [int(row[0]) for row in csv.reader(handle)]


def _without_timing(metrics: dict) -> dict:
    return {k: v for k, v in metrics.items() if k != "train_seconds_this_session"}


class InterruptedTrainer(EncoderDecoderTrainer):
    """Raises KeyboardInterrupt instead of the 16th update (15 updates were done)."""

    def update(self, batch):
        if self.iteration == 15:
            raise KeyboardInterrupt
        return super().update(batch)


@pytest.fixture(autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    """An uninterrupted Navigation-2D run: (config, run_dir, returned metrics)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    config = _config()
    run_dir = tmp_path_factory.mktemp("finished") / config.run_name()
    metrics = run_encoder_decoder(config, run_dir, progress=False)
    torch.set_num_threads(threads)
    return config, run_dir, metrics


class TestOutputs:
    def test_writes_config_checkpoint_metrics_and_figures(self, finished):
        config, run_dir, _ = finished
        for name in ("config.json", CHECKPOINT_FILE, "metrics.json"):
            assert (run_dir / name).is_file(), name
        for name in ("latents_vs_factors.png", "reward_sweeps.png"):
            assert (run_dir / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", name
        assert json.loads((run_dir / "config.json").read_text()) == config.to_dict()
        assert not list(run_dir.glob("*.tmp"))

    def test_load_encoder_decoder_returns_the_checkpointed_trainer(self, finished, tmp_path):
        config, run_dir, _ = finished
        trainer = experiment.load_encoder_decoder(run_dir)
        assert trainer.iteration == config.num_steps
        saved = _checkpoint(run_dir, config)["trainer"]
        for name, value in trainer.loss.state_dict().items():
            torch.testing.assert_close(value, saved["networks"][name])
        with pytest.raises(FileNotFoundError, match=r"config\.json"):
            experiment.load_encoder_decoder(tmp_path)

    def test_metrics_json_holds_the_five_metrics(self, finished):
        _, run_dir, metrics = finished
        saved = json.loads((run_dir / "metrics.json").read_text())
        assert saved == metrics
        assert set(METRICS) <= set(saved)
        for name in METRICS[:4]:
            assert isinstance(saved[name], float), name
            assert math.isfinite(saved[name]), name
        assert 0.0 <= saved["disentanglement_score"] <= 1.0
        assert saved["sci_error"] is None or math.isfinite(saved["sci_error"])
        assert saved["train_seconds_this_session"] > 0

    def test_final_checkpoint_is_at_num_steps(self, finished):
        config, run_dir, _ = finished
        state = _checkpoint(run_dir, config)
        assert state["trainer"]["iteration"] == config.num_steps
        assert state["trainer"]["family"] == "navigation2d"
        assert state["trainer"]["config"] == asdict(config.model_config())

    def test_csv_logs_every_log_every_steps_and_the_evaluation(self, finished):
        config, run_dir, _ = finished
        assert _logged_steps(run_dir, config, "loss") == [5, 10, 15, 20]
        scalars = run_dir / "logs" / config.run_name() / "scalars"
        for name in METRICS[:4]:
            assert (scalars / "eval" / f"{name}.csv").is_file(), name

    def test_cartpole_run_has_no_reward_sweeps(self, tmp_path):
        config = _config("cartpole", num_steps=5, checkpoint_every=5, logger="none")
        metrics = run_encoder_decoder(config, tmp_path, progress=False)
        assert set(METRICS) <= set(metrics)
        assert (tmp_path / "latents_vs_factors.png").is_file()
        assert not (tmp_path / "reward_sweeps.png").exists()
        assert not (tmp_path / "logs").exists()


def test_collection_workers_collect_the_exploration_data_in_that_many_processes(
    tmp_path, monkeypatch
):
    calls = []

    def spy(tasks, **kwargs):
        calls.append(kwargs["workers"])
        return collect_transitions(tasks, **kwargs)

    monkeypatch.setattr(experiment, "collect_transitions", spy)
    config = _config("cartpole", num_steps=5, checkpoint_every=5, logger="none")
    two = _config("cartpole", num_steps=5, checkpoint_every=5, logger="none", collection_workers=2)
    run_encoder_decoder(config, tmp_path / "one", progress=False)
    metrics = run_encoder_decoder(two, tmp_path / "two", progress=False)
    assert calls == [1, 2]
    assert set(METRICS) <= set(metrics)


class TestResume:
    def test_interrupted_run_resumes_from_its_checkpoint_and_matches_an_uninterrupted_one(
        self, finished, tmp_path, monkeypatch, capsys
    ):
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        with monkeypatch.context() as patch:
            patch.setattr(experiment, "EncoderDecoderTrainer", InterruptedTrainer)
            with pytest.raises(KeyboardInterrupt):
                run_encoder_decoder(config, run_dir, progress=False)
        assert _checkpoint(run_dir, config)["trainer"]["iteration"] == 10
        assert not (run_dir / "metrics.json").exists()

        metrics = run_encoder_decoder(config, run_dir, progress=True)
        assert f"resuming {config.run_name()} from step 10" in capsys.readouterr().out
        resumed = _checkpoint(run_dir, config)["trainer"]
        assert resumed["iteration"] == 20

        expected = _checkpoint(finished_dir, config)["trainer"]
        assert resumed["networks"].keys() == expected["networks"].keys()
        for name, tensor in expected["networks"].items():
            assert torch.equal(resumed["networks"][name], tensor), name
        assert torch.equal(resumed["generator"], expected["generator"])
        assert _without_timing(metrics) == _without_timing(finished_metrics)
        # The logger resumed too, its files rewound to the checkpoint: each step once (the
        # step logged after the checkpoint, 15, was once logged twice).
        assert _logged_steps(run_dir, config, "loss") == [5, 10, 15, 20]

    def test_rerunning_a_finished_run_trains_no_further(self, finished, tmp_path, capsys):
        config, finished_dir, finished_metrics = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        metrics = run_encoder_decoder(config, run_dir, progress=True)
        assert f"from step {config.num_steps}" in capsys.readouterr().out
        assert _checkpoint(run_dir, config)["trainer"]["iteration"] == config.num_steps
        assert _without_timing(metrics) == _without_timing(finished_metrics)
        assert _logged_steps(run_dir, config, "loss") == [5, 10, 15, 20]

    def test_a_corrupt_checkpoint_raises_instead_of_restarting(self, tmp_path):
        config = _config()
        (tmp_path / CHECKPOINT_FILE).write_bytes(b"\x00half a checkpoint")
        with pytest.raises(CheckpointError, match="corrupt") as info:
            run_encoder_decoder(config, tmp_path, progress=False)
        assert str(tmp_path / CHECKPOINT_FILE) in str(info.value)
        assert (tmp_path / CHECKPOINT_FILE).read_bytes() == b"\x00half a checkpoint"
        assert not (tmp_path / "metrics.json").exists()

    @pytest.mark.parametrize(
        ("overrides", "match"),
        [
            # The run names its own changed fields, the trainer a changed model field.
            ({"num_steps": 30}, r"fields \['num_steps'\] differ"),
            ({"model": {"lr": 1e-4}}, r"another config .*'lr': \(0.002, 0.0001\)"),
        ],
        ids=["num_steps", "model_lr"],
    )
    def test_a_changed_config_raises_naming_the_field(self, finished, tmp_path, overrides, match):
        config, finished_dir, _ = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        changed = _config(**overrides)
        with pytest.raises(CheckpointError, match=match):
            run_encoder_decoder(changed, run_dir, progress=False)
        assert _checkpoint(run_dir, config)["trainer"]["iteration"] == config.num_steps

    def test_a_refused_config_change_leaves_the_run_directory_as_it_was(self, finished, tmp_path):
        # config.json must keep describing the checkpoint and metrics.json: the report reuses a
        # run whose config.json equals its config and whose metrics.json exists.
        config, finished_dir, _ = finished
        run_dir = tmp_path / config.run_name()
        shutil.copytree(finished_dir, run_dir)
        with pytest.raises(CheckpointError):
            run_encoder_decoder(_config(num_steps=30), run_dir, progress=False)
        assert json.loads((run_dir / "config.json").read_text()) == config.to_dict()


class TestConfig:
    @pytest.mark.parametrize("variant", sorted(VARIANTS))
    def test_every_variant_builds_and_its_overrides_land_in_the_model_config(self, variant):
        config = EncoderDecoderRunConfig.for_family("navigation2d", variant=variant, seed=2)
        model = config.model_config()
        assert isinstance(model, EncoderDecoderConfig)
        expected = {**asdict(EncoderDecoderConfig()), **VARIANTS[variant]}
        assert asdict(model) == expected
        assert config.run_name() == f"navigation2d__{variant}__2"

    def test_a_model_field_the_variant_sets_otherwise_is_refused(self):
        with pytest.raises(ValueError, match=r"\['beta'\] are set by variant 'beta1'"):
            EncoderDecoderRunConfig.for_family(
                "navigation2d", variant="beta1", model={"beta": 8.0, "lr": 1e-4}
            )
        config = EncoderDecoderRunConfig.for_family(
            "navigation2d", variant="beta1", model={"beta": 1.0, "lr": 1e-4}
        )
        assert config.model_config().beta == 1.0
        assert config.model_config().lr == 1e-4

    def test_for_family_applies_family_defaults_and_ignores_none(self):
        nav = EncoderDecoderRunConfig.for_family(
            "navigation2d", num_steps=None, model={"beta": None}
        )
        assert nav.exploration == "random"
        assert nav.num_steps == EncoderDecoderRunConfig.num_steps
        assert nav.model == {}  # Navigation-2D keeps the library's defaults
        assert nav.model_config() == EncoderDecoderConfig()
        cartpole = EncoderDecoderRunConfig.for_family("cartpole", exploration=None)
        assert cartpole.exploration == "random"
        # the family's model defaults sit between the library's and the caller's
        family_model = CartPoleEnv.run_defaults["encoder_decoder"]["model"]
        assert cartpole.model_config().alpha_transition == family_model["alpha_transition"]
        override = EncoderDecoderRunConfig.for_family("cartpole", model={"alpha_transition": 5.0})
        assert override.model_config().alpha_transition == 5.0

    def test_from_dict_round_trips_to_dict(self):
        config = _config()
        assert EncoderDecoderRunConfig.from_dict(config.to_dict()) == config
        assert "ablation" not in config.to_dict()  # a library variant: its name defines it

    def test_an_ablation_of_ones_own_lands_in_the_model_config_and_is_recorded(self):
        config = EncoderDecoderRunConfig.for_family(
            "navigation2d", variant="beta2_flat", ablation={"beta": 2.0, "alpha_inter": 0.0}
        )
        model = config.model_config()
        assert (model.beta, model.alpha_inter) == (2.0, 0.0)
        assert config.run_name() == "navigation2d__beta2_flat__0"
        assert config.to_dict()["ablation"] == {"beta": 2.0, "alpha_inter": 0.0}
        assert EncoderDecoderRunConfig.from_dict(config.to_dict()) == config
        with pytest.raises(ValueError, match=r"\['beta'\] are set by variant 'beta2_flat'"):
            EncoderDecoderRunConfig.for_family(
                "navigation2d", variant="beta2_flat", ablation={"beta": 2.0}, model={"beta": 3.0}
            )

    @pytest.mark.parametrize(
        ("variant", "ablation", "message"),
        [
            ("beta1", {"beta": 2.0}, r"variant 'beta1' is the library's"),
            ("mine", {"betta": 2.0}, r"unknown encoder-decoder config fields \['betta'\]"),
            ("mine", {"beta": -1.0}, r"beta=-1.0 \(need >= 0\)"),
        ],
    )
    def test_a_bad_ablation_of_ones_own_is_refused_naming_the_problem(
        self, variant, ablation, message
    ):
        with pytest.raises(ValueError, match=message):
            EncoderDecoderRunConfig.for_family("navigation2d", variant=variant, ablation=ablation)

    def test_a_library_ablation_given_its_own_overrides_keeps_only_its_name(self):
        config = EncoderDecoderRunConfig.for_family(
            "navigation2d", variant="beta1", ablation={"beta": 1.0}
        )
        assert config.ablation is None

    def test_unknown_run_fields_are_named(self):
        with pytest.raises(ValueError, match=r"unknown run config fields \['bogus', 'steps'\]"):
            EncoderDecoderRunConfig.from_dict({"family": "navigation2d", "bogus": 1, "steps": 2})
        with pytest.raises(ValueError, match=r"\['bogus'\]"):
            EncoderDecoderRunConfig.for_family("navigation2d", bogus=1)

    def test_unknown_model_fields_are_named(self):
        with pytest.raises(ValueError, match=r"unknown encoder-decoder config fields \['bogus'\]"):
            EncoderDecoderRunConfig.for_family("navigation2d", model={"bogus": 1})

    def test_unknown_variant_is_named(self):
        with pytest.raises(ValueError, match=r"unknown variant 'nope'.*'beta1'"):
            EncoderDecoderRunConfig(variant="nope")

    def test_unknown_family_is_named(self):
        # get_env_class's contract (tests/test_tasks.py) is a KeyError
        with pytest.raises(KeyError, match=r"unknown task family 'ant'"):
            EncoderDecoderRunConfig(family="ant")
        with pytest.raises(KeyError, match=r"unknown task family 'ant'"):
            EncoderDecoderRunConfig.for_family("ant")

    def test_unknown_logger_is_named(self):
        with pytest.raises(ValueError, match=r"logger must be .*got 'tensorboard'"):
            EncoderDecoderRunConfig(logger="tensorboard")

    @pytest.mark.parametrize(
        "name",
        [
            "num_train_tasks",
            "rollouts_per_task",
            "collection_workers",
            "num_steps",
            "checkpoint_every",
            "log_every",
        ],
    )
    @pytest.mark.parametrize("value", [0, -1])
    def test_non_positive_counts_are_refused(self, name, value):
        with pytest.raises(ValueError, match=rf"{name}={value} \(need > 0\)"):
            EncoderDecoderRunConfig(**{name: value})

    def test_invalid_model_values_are_refused_before_any_work(self):
        with pytest.raises(ValueError, match=r"invalid values lr=0"):
            EncoderDecoderRunConfig.for_family("navigation2d", model={"lr": 0})


def test_wandb_logger_runs_offline(tmp_path, monkeypatch):
    monkeypatch.setenv("WANDB_SILENT", "true")
    monkeypatch.delenv("WANDB_API_KEY", raising=False)
    run_encoder_decoder(_config(logger="wandb", num_steps=10), tmp_path, progress=False)
    offline_runs = list((tmp_path / "logs" / "wandb").glob("offline-run-*"))
    assert len(offline_runs) == 1
    assert list(offline_runs[0].glob("*.wandb"))
