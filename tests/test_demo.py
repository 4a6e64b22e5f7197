"""The demo's adapted paths follow the z of the run's own meta-test protocol."""

from __future__ import annotations

import pytest
import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.collectors import LatentContext
from metadreamer_rl.demo import adapted_paths
from metadreamer_rl.experiments.metadreamer import (
    MetaDreamerRunConfig,
    held_out_splits,
    load_trainer,
    run_metadreamer,
)
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.navigation2d import NAVIGATION2D

TINY_LOOP = {
    "iterations": 1,
    "encoder_pretrain_steps": 3,
    "encoder_steps_per_iteration": 1,
    "policy_updates_per_iteration": 2,
    "batch_size": 16,
    "hidden_dim": 16,
    "initial_episodes": 1,
    "posterior_windows": 2,
}
TINY_MODEL = {
    "latent_dim": 2,
    "encoder_hidden_dim": 16,
    "decoder_hidden_dim": 16,
    "context_length": 8,
    "windows_per_task": 2,
    "min_context_length": 2,
    "alpha_imagined": 0.0,
}


@pytest.mark.parametrize("variant", ["R8", "R8x"])
def test_adapted_paths_start_at_the_start_and_follow_the_protocols_z(tmp_path, variant):
    config = MetaDreamerRunConfig.for_family(
        "navigation2d",
        variant=variant,
        loop=TINY_LOOP,
        model=TINY_MODEL,
        eval_every=1,
        checkpoint_every=1,
        logger="csv",
    )
    run_metadreamer(config, tmp_path, progress=False)
    paths = adapted_paths(config, tmp_path)
    tasks = held_out_splits(NAVIGATION2D, config.seed).interpolation
    horizon = NAVIGATION2D.constants["horizon"]
    assert paths.shape == (len(tasks), horizon + 1, 2)
    assert torch.equal(paths[:, 0], torch.zeros(len(tasks), 2))  # Navigation-2D starts at 0
    if variant == "R8x":  # explore-exploit: the episode acts on meta-test's revealed z
        trainer = load_trainer(config, tmp_path)
        latents = trainer.evaluate(tasks, seed=config.seed).latents
        env = TransformedEnv(make_meta_env(tasks, seed=config.seed), LatentContext(latents))
        with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
            rollout = env.rollout(horizon, trainer.actor)
        assert torch.equal(paths[:, 1:], rollout[keys.NEXT, keys.OBSERVATION])
