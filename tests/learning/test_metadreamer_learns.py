"""Learning test: a short MetaDreamer run on Navigation-2D learns to adapt to its tasks.

A few minutes on one core. The test compares the policy acting on the posterior it infers
online (the meta-test protocol, which training collects under) with the same policy given each
task's own z (its mean posterior over stored context windows), the prior mean z = 0 and a
random policy, on the 8 meta-training goals; the full-length runs on held-out goals and the
other variants are in docs/results.md. The run is the family's R8 run, shortened: 15
iterations, and 2500 encoder pretraining steps instead of its 4000 (the returns each budget
gave are in the commit message that set it).
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.algorithms import MetaDreamerTrainer
from metadreamer_rl.evaluation import evaluate_fixed_latents
from metadreamer_rl.experiments.metadreamer import (
    MetaDreamerRunConfig,
    held_out_splits,
    random_policy_result,
)
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.families.navigation2d import NAVIGATION2D

ITERATIONS = 15
PRETRAIN_STEPS = 2500


@pytest.fixture(scope="module")
def returns():
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        config = MetaDreamerRunConfig.for_family(
            "navigation2d",
            variant="R8",
            loop={"iterations": ITERATIONS, "encoder_pretrain_steps": PRETRAIN_STEPS},
        )
        tasks = held_out_splits(NAVIGATION2D, seed=0).train
        trainer = MetaDreamerTrainer(tasks, config.loop_config(), config.model_config(), seed=0)
        trainer.pretrain()
        while trainer.iteration < ITERATIONS:
            trainer.train_iteration()
        adapted = trainer.evaluate(tasks).post_adaptation_return
        prior = trainer.evaluate_prior(tasks).post_adaptation_return
        random = random_policy_result(tasks, seed=0, device=trainer.device)
        own_z = trainer.task_posteriors()[0].mean(1)
        own = evaluate_fixed_latents(make_meta_env(tasks), trainer.actor, own_z)
    return adapted, prior, random.post_adaptation_return, own.post_adaptation_return


@pytest.mark.slow
def test_adapted_policy_clearly_beats_the_prior_z_policy(returns):
    adapted, prior, _, _ = returns
    assert adapted > prior + 30, f"adapted {adapted:.1f}, prior z {prior:.1f}"


@pytest.mark.slow
def test_adapted_policy_clearly_beats_a_random_policy(returns):
    adapted, _, random, _ = returns
    assert adapted > random + 50, f"adapted {adapted:.1f}, random {random:.1f}"


@pytest.mark.slow
def test_online_adaptation_comes_near_each_tasks_own_z(returns):
    """The closed loop meta-test runs is one training has seen: it costs little return."""
    adapted, _, _, own = returns
    assert adapted > own - 25, f"adapted {adapted:.1f}, own z {own:.1f}"
