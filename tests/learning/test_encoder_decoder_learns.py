"""Learning test: a short encoder-decoder training on Navigation-2D disentangles the goal.

About a minute on 2 cores; the full-length runs and the paper's numbers are in docs/results.md.
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.algorithms import EncoderDecoderTrainer
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.evaluation.metrics import disentanglement_score
from metadreamer_rl.experiments import EncoderDecoderRunConfig
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.imagination import active_dimensions

STEPS = 1500


@pytest.fixture(scope="module")
def trained():
    torch.manual_seed(0)
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        run = EncoderDecoderRunConfig.for_family("navigation2d", num_steps=STEPS)
        tasks = Navigation2DEnv.family.sample_uniform(run.num_train_tasks, seed=0)
        replay = TaskReplay(
            capacity_per_task=run.rollouts_per_task * Navigation2DEnv.horizon,
            context_length=run.model_config().context_length,
        )
        replay.extend(collect_transitions(tasks, rollouts_per_task=run.rollouts_per_task, seed=0))
        trainer = EncoderDecoderTrainer(Navigation2DEnv, run.model_config(), seed=0)
        trainer.train(replay, STEPS, progress=False)
        loc, scale = trainer.infer(replay.sample_context(8))  # [N, M, Z]
        score = disentanglement_score(
            Navigation2DEnv,
            trainer.encoder,
            num_train_batches=100,
            num_test_batches=50,
            context_length=run.model_config().context_length,
            seed=1,
        )
    return tasks, loc, scale, score


@pytest.mark.slow
def test_two_active_dimensions_one_per_goal_coordinate(trained):
    tasks, loc, scale, _ = trained
    active = active_dimensions(loc.flatten(0, 1), scale.flatten(0, 1))
    assert active.sum() == 2, f"active dimensions: {active.tolist()}"
    means = loc.mean(1)[:, active]  # [N, 2] task means on the active dimensions
    corr = torch.corrcoef(torch.cat([means, tasks.factors], dim=1).T)[:2, 2:].abs()
    # each goal coordinate is carried mostly by its own active dimension
    assert corr.argmax(0).tolist() in ([0, 1], [1, 0]), corr
    assert (corr.max(0).values > 0.6).all(), corr


@pytest.mark.slow
def test_disentanglement_score_is_high(trained):
    *_, score = trained
    assert score >= 0.9
