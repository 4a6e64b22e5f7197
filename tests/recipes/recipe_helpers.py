"""What both recipe test files need: a recipe's module and its composed hydra config."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

import yaml
from hydra import compose, initialize_config_dir
from omegaconf import DictConfig

from metadreamer_rl.experiments.hydra_configs import (
    COMPARE_RECIPE,
    ENCODER_DECODER_RECIPE,
    METADREAMER_RECIPE,
    register_recipe_configs,
)


def load_recipe(recipe: Path) -> ModuleType:
    """The recipe's ``train.py`` as a module (its ``run_config`` and ``main``)."""
    spec = importlib.util.spec_from_file_location(f"{recipe.name}_recipe", recipe / "train.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def compose_recipe(recipe: Path, *overrides: str) -> DictConfig:
    """The recipe's ``config.yaml`` with hydra command-line ``overrides`` applied."""
    schema = f"{recipe.name}_recipe"
    if schema in (COMPARE_RECIPE, ENCODER_DECODER_RECIPE, METADREAMER_RECIPE):
        register_recipe_configs(schema)  # as the recipe's train.py does on import
    with initialize_config_dir(config_dir=str(recipe), version_base="1.3"):
        return compose(config_name="config", overrides=list(overrides))


def compose_own_variant(recipe: Path, folder: Path, name: str, definition: str) -> DictConfig:
    """The recipe composed with a variant of one's own: ``folder/variant/{name}.yaml``.

    ``definition`` is the YAML line after ``variant: {name}`` (e.g. ``"ablation: {beta: 2}"``);
    the folder joins the config search path, as a user's own variants folder would.
    """
    (folder / "variant").mkdir()
    (folder / "variant" / f"{name}.yaml").write_text(
        f"# @package _global_\nvariant: {name}\n{definition}\n"
    )
    return compose_recipe(recipe, f"hydra.searchpath=[file://{folder}]", f"variant={name}")


def help_sections(recipe: Path, *overrides: str) -> tuple[dict, dict, str]:
    """``train.py --help``'s config and its defaults section, each parsed, and the header
    line of the defaults (the recipe run as a user runs it, in a subprocess)."""
    result = subprocess.run(
        [sys.executable, str(recipe / "train.py"), *overrides, "--help"],
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert result.returncode == 0, result.stderr
    config = result.stdout.split("Override anything in the config (foo.bar=value)\n")[1]
    config, defaults = config.split("== The defaults: ")
    header, defaults = defaults.split("\n", 1)
    defaults = defaults.split("Powered by Hydra")[0]
    return yaml.safe_load(config), yaml.safe_load(defaults), header
