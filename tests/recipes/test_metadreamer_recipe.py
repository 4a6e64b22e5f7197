"""The hydra recipe recipes/metadreamer: composed run configs, an end-to-end run and its rerun."""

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

from metadreamer_rl.algorithms import EncoderDecoderConfig, MetaDreamerConfig
from metadreamer_rl.experiments import MetaDreamerRunConfig
from metadreamer_rl.experiments.variants import VARIANTS, DataVariant

REPO = Path(__file__).resolve().parents[2]
RECIPE = REPO / "recipes" / "metadreamer"
TIMEOUT = 180
# A tiny run: two iterations of little work, a small model.
TINY = [
    "loop.iterations=2",
    "loop.encoder_pretrain_steps=5",
    "loop.encoder_steps_per_iteration=2",
    "loop.policy_updates_per_iteration=3",
    "loop.batch_size=16",
    "loop.hidden_dim=16",
    "loop.initial_episodes=1",
    "loop.posterior_windows=2",
    "model.latent_dim=2",
    "model.encoder_hidden_dim=16",
    "model.decoder_hidden_dim=16",
    "model.context_length=8",
    "model.windows_per_task=2",
    "model.min_context_length=2",
    "logger=none",
]


def _run_recipe(run_dir: Path, *overrides: str) -> subprocess.CompletedProcess:
    command = [sys.executable, str(RECIPE / "train.py"), *TINY, *overrides, f"run_dir={run_dir}"]
    env = {**os.environ, "OMP_NUM_THREADS": "1", "HYDRA_FULL_ERROR": "0"}
    result = subprocess.run(
        command, cwd=REPO, env=env, capture_output=True, text=True, timeout=TIMEOUT
    )
    assert result.returncode == 0, f"{command} failed:\n{result.stdout}\n{result.stderr}"
    return result


class TestRunConfig:
    def test_nulls_mean_the_library_defaults(self):
        config = load_recipe(RECIPE).run_config(compose_recipe(RECIPE))
        assert config == MetaDreamerRunConfig.for_family("navigation2d")
        assert compose_recipe(RECIPE).run_dir == "runs/metadreamer/navigation2d__R8__0"

    def test_overrides_reach_the_run_loop_and_model_configs(self):
        cfg = compose_recipe(
            RECIPE,
            "family=cartpole",
            "variant=R16I8",
            "seed=3",
            "run.eval_every=2",
            "loop.iterations=7",
            "loop.alpha_pi=0.5",
            "loop.imaginary_kinds=[hybrid]",
            "model.beta=2",
        )
        config = load_recipe(RECIPE).run_config(cfg)
        assert config == MetaDreamerRunConfig.for_family(
            "cartpole",
            variant="R16I8",
            seed=3,
            eval_every=2,
            loop={"iterations": 7, "alpha_pi": 0.5, "imaginary_kinds": ["hybrid"]},
            model={"beta": 2},
        )
        loop = config.loop_config()
        assert (loop.iterations, loop.alpha_pi, loop.imaginary_kinds) == (7, 0.5, ("hybrid",))
        assert (loop.sources, loop.oracle) == (("R", "I"), False)
        assert config.model_config().beta == 2.0
        assert cfg.run_dir == "runs/metadreamer/cartpole__R16I8__3"

    def test_the_oracle_variant_sets_the_oracle_flag(self):
        config = load_recipe(RECIPE).run_config(compose_recipe(RECIPE, "variant=oracle"))
        assert config.loop_config().oracle is True

    def test_the_schema_has_every_loop_and_model_field_and_the_yaml_none(self):
        # The schema is generated from the dataclasses (ConfigStore); config.yaml only names it.
        cfg = compose_recipe(RECIPE)
        variant_owned = {"sources", "oracle", "blind"}
        assert set(cfg.loop) == {f.name for f in fields(MetaDreamerConfig)} - variant_owned
        assert set(cfg.model) == {f.name for f in fields(EncoderDecoderConfig)}
        assert set(cfg.run) == {"eval_every", "checkpoint_every"}
        assert all(value is None for value in (*cfg.loop.values(), *cfg.model.values()))
        yaml = OmegaConf.load(RECIPE / "config.yaml")
        assert set(yaml) == {"defaults", "hydra"}

    def test_an_override_of_a_missing_key_is_refused_by_hydra(self):
        with pytest.raises(ConfigCompositionException, match="bogus"):
            compose_recipe(RECIPE, "loop.bogus=1")


class TestHelp:
    @staticmethod
    def _null_leaves(section: dict) -> set[str]:
        return {f"{group}.{name}" for group in ("run", "loop", "model") for name in section[group]}

    def test_help_shows_the_familys_real_defaults_for_every_null(self):
        # --help once showed only nulls. Navigation-2D's own defaults (its defaults.py), the
        # variant's and the library's, stated here as numbers rather than read from the code.
        config, defaults, header = help_sections(RECIPE, "family=navigation2d", "variant=R8I8x")
        assert header.startswith("what each null above takes for family=navigation2d")
        assert self._null_leaves(defaults) == self._null_leaves(config)
        assert all(value is None for group in ("loop", "model") for value in config[group].values())
        assert defaults["loop"]["encoder_pretrain_steps"] == 4000  # the family's
        assert defaults["loop"]["label_encoder_tau"] == 0.2  # the family's
        assert defaults["model"]["alpha_imagined"] == 200.0  # the family's
        assert defaults["loop"]["protocol"] == "explore_exploit"  # the x variant's
        assert defaults["loop"]["gamma"] == 0.95  # the library's
        _, cartpole, _ = help_sections(RECIPE, "family=cartpole")
        assert cartpole["loop"]["encoder_pretrain_steps"] == 1000  # the library's
        assert cartpole["model"]["alpha_imagined"] != 200.0


class TestVariantGroup:
    @pytest.mark.parametrize("name", list(VARIANTS))
    def test_each_option_is_the_library_variant_of_its_name(self, name):
        # The *_ref variants train on a family's published tasks: the point robot's.
        family = "point_robot" if VARIANTS[name].benchmark else "navigation2d"
        cfg = compose_recipe(RECIPE, f"variant={name}", f"family={family}")
        assert cfg.variant == name
        assert DataVariant.from_dict(OmegaConf.to_container(cfg.data)) == VARIANTS[name]
        config = load_recipe(RECIPE).run_config(cfg)
        assert config == MetaDreamerRunConfig.for_family(family, variant=name)
        assert config.data is None
        assert "data" not in config.to_dict()  # its name defines it

    def test_an_unknown_option_is_refused_by_hydra_naming_the_options(self):
        with pytest.raises(ConfigCompositionException, match="R8I8x"):
            compose_recipe(RECIPE, "variant=R4")

    def test_a_variant_of_ones_own_is_a_yaml_file(self, tmp_path):
        definition = "data: {train_grid: [2, 2], sources: [R, I]}"
        cfg = compose_own_variant(RECIPE, tmp_path, "R4I8", definition)
        config = load_recipe(RECIPE).run_config(cfg)
        assert cfg.run_dir == "runs/metadreamer/navigation2d__R4I8__0"
        assert config.data_variant() == DataVariant((2, 2), ("R", "I"))
        assert config.to_dict()["data"]["train_grid"] == [2, 2]
        assert config.loop_config().sources == ("R", "I")
        assert len(config.make_trainer().tasks) == 4

    @pytest.mark.parametrize(
        ("overrides", "message"),
        [
            (["variant=R8", "data.train_grid=[2,2]"], r"variant 'R8' is the library's"),
            (["variant=R8", "+data.bogus=1"], r"unknown fields \['bogus'\]"),
            (["variant=R8", "data.train_grid=[4]"], r"variant 'R8' is the library's"),
        ],
    )
    def test_a_changed_definition_is_refused_by_the_library(self, overrides, message):
        with pytest.raises(ValueError, match=message):
            load_recipe(RECIPE).run_config(compose_recipe(RECIPE, *overrides))

    @pytest.mark.parametrize(
        ("override", "message"),
        [
            ("+run.bogus=1", r"unknown run config fields \['bogus'\]"),
            ("+loop.bogus=1", r"unknown MetaDreamer config fields \['bogus'\]"),
            ("+loop.sources=[R,I]", r"loop fields \['sources'\] are set by the variant"),
            ("+model.bogus=1", r"unknown encoder-decoder config fields \['bogus'\]"),
            ("logger=tensorboard", r"got 'tensorboard'"),
            ("run.eval_every=0", r"eval_every=0 \(need > 0\)"),
            ("loop.gamma=2", r"gamma=2"),
        ],
    )
    def test_invalid_values_are_refused_by_the_library(self, override, message):
        with pytest.raises(ValueError, match=message):
            load_recipe(RECIPE).run_config(compose_recipe(RECIPE, override))


def test_a_run_writes_its_outputs_and_rerunning_it_trains_no_further(tmp_path):
    run_dir = tmp_path / "run"
    result = _run_recipe(run_dir, "progress=false")
    metrics = json.loads((run_dir / "metrics.json").read_text())
    assert (metrics["family"], metrics["variant"], metrics["iterations"]) == (
        "navigation2d",
        "R8",
        2,
    )
    printed = json.loads(result.stdout[result.stdout.index("{") : result.stdout.rindex("}") + 1])
    assert (
        printed["interpolation"]["post_adaptation_return"]
        == (metrics["interpolation"]["post_adaptation_return"])
    )
    assert "per_task" not in printed["interpolation"]
    assert f"outputs in {run_dir}" in result.stdout
    for name in ("checkpoint.torchrl", "learning_curve.csv", "learning_curve.png"):
        assert (run_dir / name).is_file(), name
    config = json.loads((run_dir / "config.json").read_text())
    assert config["loop"]["iterations"] == 2
    assert config["model"]["encoder_hidden_dim"] == 16

    again = _run_recipe(run_dir, "progress=true")
    assert "navigation2d__R8__0 is finished" in again.stdout
    assert json.loads((run_dir / "metrics.json").read_text()) == metrics
