"""Learning test: recurrent SAC, trained end to end through its GRU, learns one Navigation-2D task.

Five iterations of 250 updates on the goal (2, 1), small networks, one thread. The policy acts
on the GRU's embedding of its own history, so the test shows the whole path learning: stored
sequences, the recurrent-mode embedding, TorchRL's SACLoss and the rollout's stepping state.
It does not show adaptation between goals: on the goals (-2, 1) and (2, 1), 25 iterations of
250 updates stayed at the task-blind level (about -220 against -232 untrained).
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.algorithms import RecurrentSACConfig, RecurrentSACTrainer
from metadreamer_rl.experiments.runner import random_policy_result
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.tasks import TaskSet

SMALL = RecurrentSACConfig(iterations=5, updates_per_iteration=250)


@pytest.fixture(scope="module")
def results():
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        tasks = TaskSet(NAVIGATION2D, torch.tensor([[2.0, 1.0]]))
        trainer = RecurrentSACTrainer(tasks, SMALL, seed=0)
        trainer.pretrain()
        untrained = trainer.evaluate(tasks, seed=0).post_adaptation_return
        while trainer.iteration < SMALL.iterations:
            trainer.train_iteration()
        trained = trainer.evaluate(tasks, seed=0).post_adaptation_return
        random = random_policy_result(tasks, seed=0, device=torch.device("cpu"))
    return untrained, trained, random.post_adaptation_return


@pytest.mark.slow
def test_the_trained_policy_nears_the_goal(results):
    untrained, trained, random = results
    assert trained > untrained + 50, f"trained {trained:.1f}, untrained {untrained:.1f}"
    assert trained > random + 100, f"trained {trained:.1f}, random {random:.1f}"
