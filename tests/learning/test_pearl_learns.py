"""Learning test: a short PEARL run on two Navigation-2D goals learns to reach them from context.

About half a minute on one core: 3 iterations of 250 updates, small networks, goals (-1.5, 1.5)
and (1.5, 1.5), meta-test under oyster's protocol (three episodes, the last reported).
Measured with this config (one thread): seed 0 (the test's) adapted -168 (episodes -167, -165,
-168), untrained -219, prior z -187, random actions -218; seed 2 adapted -167 (-216, -167,
-167), untrained -240, prior z -197. Under the earlier explore-exploit protocol (two episodes,
the first on the prior mean) the same trainers adapted to -158 and -164. Earlier
measurements: seed 1 had not learnt yet at 3 iterations (adapted -179, untrained -178), and
longer runs of this small config are unstable (one goal's return collapses after 5+
iterations): PEARL's learning here is slow and seed-dependent, which docs/results.md shows at
full size too. The run is deterministic on one thread, so the test is reproducible.
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.experiments.runner import random_policy_result
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.tasks import TaskSet

SMALL = PEARLConfig(
    iterations=3,
    hidden_dim=64,
    num_layers=2,
    encoder_hidden_dim=64,
    encoder_num_layers=2,
    meta_batch=4,
    tasks_per_iteration=2,
    train_steps_per_iteration=250,
    lr=1e-3,
    gamma=0.95,
)


@pytest.fixture(scope="module")
def results():
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        tasks = TaskSet(NAVIGATION2D, torch.tensor([[-1.5, 1.5], [1.5, 1.5]]))
        trainer = PEARLTrainer(tasks, SMALL, seed=0)
        trainer.pretrain()
        untrained = trainer.evaluate(tasks, seed=0).post_adaptation_return
        while trainer.iteration < SMALL.iterations:
            trainer.train_iteration()
        adapted = trainer.evaluate(tasks, seed=0).post_adaptation_return
        prior = trainer.evaluate_prior(tasks, seed=0).post_adaptation_return
        random = random_policy_result(tasks, seed=0, device=torch.device("cpu"))
    return untrained, adapted, prior, random.post_adaptation_return


@pytest.mark.slow
def test_adapted_policy_beats_the_untrained_and_random_policies(results):
    untrained, adapted, _, random = results
    assert adapted > untrained + 25, f"adapted {adapted:.1f}, untrained {untrained:.1f}"
    assert adapted > random + 40, f"adapted {adapted:.1f}, random {random:.1f}"


@pytest.mark.slow
def test_inferred_z_beats_the_prior_z(results):
    _, adapted, prior, _ = results
    assert adapted > prior + 15, f"adapted {adapted:.1f}, prior z {prior:.1f}"
