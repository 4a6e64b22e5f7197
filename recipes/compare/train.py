"""Hydra recipe: MetaDreamer variants, PEARL and MAML side by side; the data-efficiency table.

    python recipes/compare/train.py families=[navigation2d] seeds=[0,1,2]

Writes ``{family}__comparison.{json,md,png}`` into ``output_dir``; rerun to resume.
"""

from __future__ import annotations

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from metadreamer_rl.evaluation.comparison import render_data_efficiency
from metadreamer_rl.experiments.comparison import (
    comparison_reference,
    comparison_runs,
    run_comparison,
    save_comparison,
)
from metadreamer_rl.experiments.hydra_configs import (
    COMPARE_RECIPE,
    register_recipe_configs,
    set_fields,
)
from metadreamer_rl.experiments.jobs import check_engine
from metadreamer_rl.experiments.runner import exit_on_interrupt

register_recipe_configs(COMPARE_RECIPE)  # the group of methods, before hydra composes


def comparison_arguments(cfg: DictConfig) -> dict:
    """`run_comparison`'s arguments from the hydra config, every run config checked first."""
    methods = list(cfg.get("methods") or {})  # the selected options of the group, in order
    if not methods:
        raise ValueError("methods selects no method; choose at least one, e.g. methods=[PEARL-R8]")
    arguments = {
        "methods": methods,
        "seeds": [int(seed) for seed in cfg.seeds],
        "runs_dir": cfg.runs_dir,
        "jobs": int(cfg.jobs),
        "fractions": [float(cfg.threshold_fraction)],
        "reference": comparison_reference(methods, cfg.reference),
        "overrides": set_fields(OmegaConf.to_container(cfg.overrides, resolve=True)),
        "engine": cfg.engine,
        "address": cfg.ray_address,
    }
    check_engine(arguments["engine"], arguments["address"])
    # Builds (and so validates) every run's config before the first run starts.
    comparison_runs(
        list(cfg.families),
        arguments["methods"],
        arguments["seeds"],
        arguments["runs_dir"],
        arguments["overrides"],
    )
    return arguments


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Runs (or reuses) every run, then writes and prints each family's comparison."""
    torch.set_num_threads(cfg.torch_threads)
    results = run_comparison(list(cfg.families), **comparison_arguments(cfg))
    for family, comparison in results.items():
        paths = save_comparison(family, comparison, cfg.output_dir)
        print(f"\n{family}\n" + "\n".join(render_data_efficiency(comparison["efficiency"])))
        print("outputs: " + ", ".join(str(p) for p in paths))


if __name__ == "__main__":
    with exit_on_interrupt():  # Ctrl-C: a one-line stop message, rerun to resume
        main()
