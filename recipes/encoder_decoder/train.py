"""Hydra recipe: train and evaluate the encoder-generative model of one family and variant.

    python recipes/encoder_decoder/train.py family=navigation2d variant=metadreamer seed=0

Writes checkpoint, logs, metrics.json and figures into ``run_dir``; rerun to resume.
"""

from __future__ import annotations

import json

import hydra
import torch
from omegaconf import DictConfig, OmegaConf

from metadreamer_rl.experiments import EncoderDecoderRunConfig, run_encoder_decoder
from metadreamer_rl.experiments.hydra_configs import ENCODER_DECODER_RECIPE, register_recipe_configs
from metadreamer_rl.experiments.runner import exit_on_interrupt

register_recipe_configs(
    ENCODER_DECODER_RECIPE
)  # the schema and variants config.yaml's defaults list names


def run_config(cfg: DictConfig) -> EncoderDecoderRunConfig:
    """The library's run config from the hydra config (unknown fields are rejected)."""
    return EncoderDecoderRunConfig.for_family(
        cfg.family,
        variant=cfg.variant,
        ablation=OmegaConf.to_container(cfg, resolve=True)["ablation"],  # set by the variant option
        seed=cfg.seed,
        device=cfg.device,
        logger=cfg.logger,
        model=OmegaConf.to_container(cfg.model, resolve=True),
        **OmegaConf.to_container(cfg.run, resolve=True),
    )


@hydra.main(config_path=".", config_name="config", version_base="1.3")
def main(cfg: DictConfig) -> None:
    """Runs (or resumes) the configured encoder-decoder run and prints its metrics."""
    torch.set_num_threads(cfg.torch_threads)
    metrics = run_encoder_decoder(run_config(cfg), cfg.run_dir, progress=cfg.progress)
    print(json.dumps(metrics, indent=2))
    print(f"outputs in {cfg.run_dir}")


if __name__ == "__main__":
    with exit_on_interrupt():  # Ctrl-C: a one-line stop message, rerun to resume
        main()
