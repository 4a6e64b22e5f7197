"""Imagination: new task latents (meta-imagination) and decoder rollouts (MDP-imagination)."""

from metadreamer_rl.imagination.imagined_env import ImaginedMetaEnv, start_observation_pool
from metadreamer_rl.imagination.interpolation import (
    ImaginedLatents,
    active_dimensions,
    interpolate_latents,
    latent_instances,
)

__all__ = [
    "ImaginedLatents",
    "ImaginedMetaEnv",
    "active_dimensions",
    "interpolate_latents",
    "latent_instances",
    "start_observation_pool",
]
