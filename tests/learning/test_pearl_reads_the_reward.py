"""Learning test: does PEARL's encoder read a task from its rewards or memorise trajectories?

A short PEARL run on four goals of oyster's point robot (uniform starts, the family's PEARL
defaults, small networks, 5 iterations of 500 updates; about a minute on one core). Two
probes of the trained encoder, both from issue 40's diagnosis of a memorising encoder:

* each task's stored context with its rewards recomputed for another task's goal must name
  that other task (an encoder that memorised the states keeps naming its own);
* meta-test's z from fresh episodes of a training task must name that task. PEARL does not
  do this yet, here nor at full size, and neither does oyster's own code with the same RL
  batch (`docs/oyster_reference.md`), so the probe is a strict expected failure: it starts
  failing the suite the day meta-test's inference is fixed.
"""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl import keys
from metadreamer_rl.algorithms.pearl import PEARLConfig, PEARLTrainer
from metadreamer_rl.evaluation.latent_quality import task_identification
from metadreamer_rl.experiments.runner import random_policy_result
from metadreamer_rl.families.navigation2d.physics import goal_reward
from metadreamer_rl.families.point_robot.defaults import RUN_DEFAULTS
from metadreamer_rl.families.point_robot.task import POINT_ROBOT
from metadreamer_rl.objectives.pearl import task_posterior
from metadreamer_rl.tasks import TaskSet

GOALS = torch.tensor([[-0.7, 0.7], [0.7, 0.7], [0.7, -0.7], [-0.7, -0.7]])
SMALL = PEARLConfig(
    **{
        **RUN_DEFAULTS["pearl"],
        "iterations": 5,
        "hidden_dim": 128,
        "num_layers": 2,
        "encoder_hidden_dim": 128,
        "encoder_num_layers": 2,
        "meta_batch": 4,
        "tasks_per_iteration": 4,
        "train_steps_per_iteration": 500,
        "lr": 1e-3,
    }
)


@pytest.fixture(scope="module")
def trainer():
    with torch.random.fork_rng():
        torch.set_num_threads(1)  # reproducible and no slower on 2 cores
        trainer = PEARLTrainer(TaskSet(POINT_ROBOT, GOALS), SMALL, seed=0)
        trainer.pretrain()
        while trainer.iteration < SMALL.iterations:
            trainer.train_iteration()
    return trainer


def relabelled_posteriors(trainer, shift: int) -> tuple[torch.Tensor, torch.Tensor]:
    """z of each task's stored context, and of it with the rewards of the task ``shift`` on."""
    tasks = trainer.tasks
    generator = torch.Generator().manual_seed(0)
    context = trainer.encoder_replay.sample_per_task(
        64, tasks.task_ids.tolist(), generator=generator
    )
    other_goal = tasks.factors.roll(shift, 0)[:, None]  # [N, 1, 2]
    position = context.get((keys.NEXT, keys.OBSERVATION))
    relabelled = context.clone()
    relabelled.set((keys.NEXT, keys.REWARD), goal_reward(position, other_goal))
    with torch.no_grad():
        own, _ = task_posterior(trainer.encoder, context)
        moved, _ = task_posterior(trainer.encoder, relabelled)
    return own, moved


@pytest.mark.slow
def test_z_from_the_stored_context_solves_the_training_tasks(trainer):
    # The RL and the encoder's reading of rich context work: without this the probes below
    # would test an untrained encoder.
    stored = trainer.training_task_metrics(seed=1)["train_stored_return"]
    random = random_policy_result(trainer.tasks, seed=1, device=torch.device("cpu"))
    assert stored > random.post_adaptation_return + 5, f"stored z {stored:.1f}, random {random}"


@pytest.mark.slow
@pytest.mark.parametrize("shift", [1, 2])
def test_relabelled_rewards_move_z_to_their_task(trainer, shift):
    own, moved = relabelled_posteriors(trainer, shift)
    named = task_identification(own.roll(shift, 0), moved)
    assert named == 1.0, f"relabelled contexts named their reward's task in {named:.0%}"


@pytest.mark.slow
@pytest.mark.xfail(strict=True, reason="meta-test's z from fresh episodes does not name the task")
def test_a_fresh_episode_names_its_training_task(trainer):
    identification = trainer.training_task_metrics(seed=1)["train_task_identification"]
    assert identification == 1.0, f"fresh episodes named their own task in {identification:.0%}"
