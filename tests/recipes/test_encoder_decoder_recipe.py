"""The hydra recipe recipes/encoder_decoder: end-to-end runs, resumption and refused overrides."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest
from hydra.errors import ConfigCompositionException
from omegaconf import OmegaConf
from recipe_helpers import compose_own_variant, compose_recipe, help_sections, load_recipe

from metadreamer_rl.algorithms import EncoderDecoderConfig
from metadreamer_rl.experiments import VARIANTS, EncoderDecoderRunConfig
from metadreamer_rl.reports import METRICS

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "encoder_decoder"
TIMEOUT = 180
# A tiny run: few tasks and steps, a small model and a short evaluation.
TINY = [
    "run.num_steps=10",
    "run.checkpoint_every=5",
    "run.num_train_tasks=4",
    "run.rollouts_per_task=2",
    "run.evaluation={num_train_batches:10,num_test_batches:5,pairs_per_batch:4,"
    "max_imagined_latents:8,windows_per_task:2}",
    "model.context_length=8",
    "+model.encoder_hidden_dim=16",
    "+model.decoder_hidden_dim=16",
    "+model.windows_per_task=2",
    "+model.tasks_per_batch=4",
    "logger=none",
]


def _command(run_dir: Path, *overrides: str, progress: bool = False) -> list[str]:
    return [
        sys.executable,
        str(RECIPE / "train.py"),
        *TINY,
        *overrides,
        f"run_dir={run_dir}",
        f"progress={str(progress).lower()}",
    ]


def _start(command: list[str]) -> subprocess.Popen:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    return subprocess.Popen(
        command, cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _finish(process: subprocess.Popen) -> subprocess.CompletedProcess:
    try:
        out, err = process.communicate(timeout=TIMEOUT)
    except subprocess.TimeoutExpired:
        process.kill()
        raise
    return subprocess.CompletedProcess(process.args, process.returncode, out, err)


def _check(result: subprocess.CompletedProcess) -> subprocess.CompletedProcess:
    assert result.returncode == 0, f"{result.args} failed:\n{result.stdout}\n{result.stderr}"
    return result


@pytest.fixture(scope="module")
def runs(tmp_path_factory) -> dict:
    """The recipe's processes started together (they spend most of their time importing)."""
    root = tmp_path_factory.mktemp("recipe")
    commands = {
        "navigation2d": _command(root / "navigation2d"),
        "cartpole": _command(root / "cartpole", "family=cartpole"),
        "bogus_model_field": _command(root / "bogus", "+model.bogus=1"),
    }
    processes = {name: _start(command) for name, command in commands.items()}
    results = {name: _finish(process) for name, process in processes.items()}
    return {"root": root, **results}


class TestEndToEnd:
    @pytest.mark.parametrize("family", ["navigation2d", "cartpole"])
    def test_a_run_writes_its_outputs(self, runs, family):
        result = _check(runs[family])
        run_dir = runs["root"] / family
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert set(METRICS) <= set(metrics)
        assert f"outputs in {run_dir}" in result.stdout
        assert (run_dir / "checkpoint.torchrl").is_file()
        assert (run_dir / "latents_vs_factors.png").is_file()
        assert (run_dir / "reward_sweeps.png").is_file() == (family == "navigation2d")
        config = json.loads((run_dir / "config.json").read_text())
        assert config["family"] == family
        assert config["num_steps"] == 10
        assert config["logger"] == "none"
        assert config["model"]["context_length"] == 8
        assert config["model"]["encoder_hidden_dim"] == 16
        assert config["evaluation"]["num_train_batches"] == 10
        assert config["exploration"] == "random"

    def test_rerunning_the_same_command_resumes(self, runs):
        _check(runs["navigation2d"])
        run_dir = runs["root"] / "navigation2d"
        first = json.loads((run_dir / "metrics.json").read_text())
        result = _check(_finish(_start(_command(run_dir, progress=True))))
        assert "resuming navigation2d__metadreamer__0 from step 10" in result.stdout
        again = json.loads((run_dir / "metrics.json").read_text())
        first.pop("train_seconds_this_session")
        again.pop("train_seconds_this_session")
        assert again == first

    def test_an_unknown_model_field_fails_naming_it(self, runs):
        result = runs["bogus_model_field"]
        assert result.returncode != 0
        assert "unknown encoder-decoder config fields ['bogus']" in result.stderr
        assert not (runs["root"] / "bogus" / "checkpoint.torchrl").exists()


class TestRunConfig:
    def test_nulls_mean_the_library_defaults(self):
        config = load_recipe(RECIPE).run_config(compose_recipe(RECIPE))
        assert config == EncoderDecoderRunConfig.for_family("navigation2d")

    def test_overrides_reach_the_run_config(self):
        cfg = compose_recipe(
            RECIPE, "family=cartpole", "variant=no_physics", "seed=3", "run.num_steps=7"
        )
        config = load_recipe(RECIPE).run_config(cfg)
        assert config == EncoderDecoderRunConfig.for_family(
            "cartpole", variant="no_physics", seed=3, num_steps=7
        )
        assert config.model_config().physics is False

    def test_the_schema_has_every_run_and_model_field_and_the_yaml_none(self):
        cfg = compose_recipe(RECIPE)
        top_level = {"family", "variant", "ablation", "seed", "device", "logger", "model"}
        assert set(cfg.run) == {f.name for f in fields(EncoderDecoderRunConfig)} - top_level
        assert set(cfg.model) == {f.name for f in fields(EncoderDecoderConfig)}
        assert set(OmegaConf.load(RECIPE / "config.yaml")) == {"defaults", "hydra"}

    def test_a_value_of_the_wrong_type_is_refused_by_hydra(self):
        with pytest.raises(ConfigCompositionException, match="num_steps"):
            compose_recipe(RECIPE, "run.num_steps=many")

    def test_an_override_of_a_missing_key_is_refused_by_hydra(self):
        with pytest.raises(ConfigCompositionException, match="bogus"):
            compose_recipe(RECIPE, "model.bogus=1")

    @pytest.mark.parametrize(
        ("override", "message"),
        [
            ("+run.bogus=1", r"unknown run config fields \['bogus'\]"),
            ("+model.bogus=1", r"unknown encoder-decoder config fields \['bogus'\]"),
            ("logger=tensorboard", r"got 'tensorboard'"),
            ("run.num_steps=0", r"num_steps=0 \(need > 0\)"),
        ],
    )
    def test_invalid_values_are_refused_by_the_library(self, override, message):
        cfg = compose_recipe(RECIPE, override)
        with pytest.raises(ValueError, match=message):
            load_recipe(RECIPE).run_config(cfg)

    def test_a_model_field_the_variant_sets_is_refused_unless_equal(self):
        """The variant's value would win silently over the command line's."""
        recipe = load_recipe(RECIPE)
        cfg = compose_recipe(RECIPE, "variant=no_cluster", "model.alpha_intra=5")
        with pytest.raises(ValueError, match=r"\['alpha_intra'\] are set by variant 'no_cluster'"):
            recipe.run_config(cfg)
        agreeing = compose_recipe(RECIPE, "variant=beta1", "model.beta=1")
        assert recipe.run_config(agreeing).model_config().beta == 1.0
        # Without the variant the library default for the field is not a clash.
        assert (
            recipe.run_config(compose_recipe(RECIPE, "variant=no_intra")).model_config().alpha_intra
            == 0
        )


class TestHelp:
    def test_help_shows_the_familys_real_defaults_for_every_null(self):
        # --help once showed only nulls; CartPole's own defaults (its defaults.py) as numbers.
        config, defaults, header = help_sections(RECIPE, "family=cartpole")
        assert header.startswith("what each null above takes for family=cartpole")
        assert set(defaults["model"]) == set(config["model"])
        assert set(defaults["run"]) == set(config["run"])
        assert defaults["model"]["alpha_transition"] == 1e4  # the family's
        assert defaults["model"]["alpha_inter"] == 1.0  # the family's
        assert defaults["run"]["num_steps"] == 3000  # the library's


class TestVariantGroup:
    @pytest.mark.parametrize("name", list(VARIANTS))
    def test_each_option_is_the_library_ablation_of_its_name(self, name):
        cfg = compose_recipe(RECIPE, f"variant={name}")
        assert (cfg.variant, OmegaConf.to_container(cfg.ablation)) == (name, VARIANTS[name])
        config = load_recipe(RECIPE).run_config(cfg)
        assert config == EncoderDecoderRunConfig.for_family("navigation2d", variant=name)
        assert config.ablation is None
        assert "ablation" not in config.to_dict()

    def test_an_unknown_option_is_refused_by_hydra_naming_the_options(self):
        with pytest.raises(ConfigCompositionException, match="no_cluster"):
            compose_recipe(RECIPE, "variant=nope")

    def test_an_ablation_of_ones_own_is_a_yaml_file(self, tmp_path):
        cfg = compose_own_variant(RECIPE, tmp_path, "beta2", "ablation: {beta: 2.0}")
        config = load_recipe(RECIPE).run_config(cfg)
        assert cfg.run_dir == "runs/encoder_decoder/navigation2d__beta2__0"
        assert config.model_config().beta == 2.0
        assert config.to_dict()["ablation"] == {"beta": 2.0}

    @pytest.mark.parametrize(
        ("overrides", "message"),
        [
            (["variant=beta1", "ablation.beta=2"], r"variant 'beta1' is the library's"),
            (["variant=beta1", "+ablation.bogus=1"], r"config fields \['bogus'\]"),
        ],
    )
    def test_a_changed_definition_is_refused_by_the_library(self, overrides, message):
        with pytest.raises(ValueError, match=message):
            load_recipe(RECIPE).run_config(compose_recipe(RECIPE, *overrides))
