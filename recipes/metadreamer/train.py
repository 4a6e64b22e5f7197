"""Hydra recipe: meta-train MetaDreamer on one family and data variant, then meta-test it.

    python recipes/metadreamer/train.py family=navigation2d variant=R8I8 seed=0

Writes checkpoint, logs, learning curve and metrics.json into ``run_dir``; rerun to resume.
"""

from __future__ import annotations

import json

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from metadreamer_rl.experiments import MetaDreamerRunConfig, run_metadreamer
from metadreamer_rl.experiments.hydra_configs import METADREAMER_RECIPE, register_recipe_configs
from metadreamer_rl.experiments.runner import exit_on_interrupt

register_recipe_configs(
    METADREAMER_RECIPE
)  # the schema and variants config.yaml's defaults list names


def run_config(cfg: DictConfig) -> MetaDreamerRunConfig:
    """The library's run config from the hydra config (unknown fields are rejected)."""
    return MetaDreamerRunConfig.for_family(
        cfg.family,
        variant=cfg.variant,
        data=OmegaConf.to_container(cfg, resolve=True)["data"],  # set by the variant option
        seed=cfg.seed,
        device=cfg.device,
        logger=cfg.logger,
        loop=OmegaConf.to_container(cfg.loop, resolve=True),
        model=OmegaConf.to_container(cfg.model, resolve=True),
        **OmegaConf.to_container(cfg.run, resolve=True),
    )


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Runs (or resumes) the configured MetaDreamer run and prints its metrics."""
    torch.set_num_threads(cfg.torch_threads)
    metrics = run_metadreamer(run_config(cfg), cfg.run_dir, progress=cfg.progress)
    summary = {k: v for k, v in metrics.items() if k not in ("interpolation", "extrapolation")}
    for split in ("interpolation", "extrapolation"):
        summary[split] = {k: v for k, v in metrics[split].items() if k != "per_task"}
    print(json.dumps(summary, indent=2))
    print(f"outputs in {cfg.run_dir} (per-task returns in metrics.json)")


if __name__ == "__main__":
    with exit_on_interrupt():  # Ctrl-C: a one-line stop message, rerun to resume
        main()
