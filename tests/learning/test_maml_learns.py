"""Learning test: a short MAML run on Navigation-2D learns an inner step that adapts to new goals.

About a minute on one core: 20 outer updates with 8 tasks of 10 episodes, on the 8 grid goals.
Returns are measured on the 16 held-out interpolation goals. Measured with this config (seeds 0
and 1, evaluation seeds 0-2): post-update -83 to -65, pre-update -118, the untrained policy
-183 to -153 before and -169 to -136 after its inner step. The margins below sit well inside
those gaps.
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.algorithms import MAMLConfig, MAMLTrainer
from metadreamer_rl.experiments.metadreamer import held_out_splits
from metadreamer_rl.families.navigation2d import NAVIGATION2D

ITERATIONS = 20


@pytest.fixture(scope="module")
def results():
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        splits = held_out_splits(NAVIGATION2D, seed=0)
        config = MAMLConfig(meta_batch_size=8, trajectories_per_task=10, iterations=ITERATIONS)
        trainer = MAMLTrainer(splits.train, config, seed=0)
        initial = trainer.evaluate(splits.interpolation, seed=0)
        while trainer.iteration < ITERATIONS:
            trainer.train_iteration()
        final = trainer.evaluate(splits.interpolation, seed=0)
    return initial, final


@pytest.mark.slow
def test_post_update_return_clearly_beats_pre_update_on_held_out_goals(results):
    _, final = results
    pre, post = final.first_episode_return, final.post_adaptation_return
    assert post > pre + 20, f"post-update {post:.1f}, pre-update {pre:.1f}"


@pytest.mark.slow
def test_post_update_return_clearly_beats_the_untrained_policy(results):
    initial, final = results
    post, untrained = final.post_adaptation_return, initial.post_adaptation_return
    assert post > untrained + 40, f"post-update {post:.1f}, untrained policy {untrained:.1f}"
    assert post > initial.first_episode_return + 40
