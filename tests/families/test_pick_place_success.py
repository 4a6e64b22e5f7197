"""Pick-Place's success against Meta-World's own evaluate_state, and the ML1 episode rule."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.experiments.family_hooks import family_episode_metrics
from metadreamer_rl.families.pick_place import PICK_PLACE
from metadreamer_rl.families.pick_place import simulator as sim
from metadreamer_rl.families.pick_place.start import DEFAULT_OBJECT_XY, task_vector
from metadreamer_rl.families.pick_place.success import episode_success, step_success
from metadreamer_rl.tasks import TaskSet

GOAL_Y, GOAL_Z = 0.8, 0.2  # Meta-World's un-randomised goal, written out


@pytest.fixture(scope="module")
def metaworld_env():
    instance = sim.make_instance()
    sim.reset_state(instance, task_vector(DEFAULT_OBJECT_XY, 0.0))  # Meta-World needs a task
    return instance


# Offsets of the object from the goal: inside, at and beyond Meta-World's 0.07 m radius.
OFFSETS = [(0.0, 0.0, 0.0), (0.069, 0.0, 0.0), (0.0, -0.0701, 0.0), (0.04, 0.04, 0.04)]
OFFSETS += [(0.0, 0.0, 0.2), (-0.05, 0.0, -0.049)]


@pytest.mark.parametrize("x_goal", [-0.3, 0.0, 0.3])  # both ends of the factor range
@pytest.mark.parametrize("offset", OFFSETS)
def test_step_success_is_metaworlds(metaworld_env, x_goal, offset):
    goal = np.array([x_goal, GOAL_Y, GOAL_Z])
    observation = np.zeros(39)
    observation[4:7] = goal + np.array(offset)
    metaworld_env._target_pos = goal
    _, info = metaworld_env.evaluate_state(observation, np.zeros(4))
    ours = step_success(torch.tensor(observation, dtype=torch.float32), torch.tensor(x_goal))
    assert bool(ours) == bool(info["success"])


def _episode(object_x: list[list[float]], ends: list[int | None]) -> TensorDict:
    """Rows whose object sits at the goal's y and z and at the given x per step."""
    N, T = len(object_x), len(object_x[0])
    observation = torch.zeros(N, T, 39)
    observation[..., 4] = torch.tensor(object_x)
    observation[..., 5], observation[..., 6] = GOAL_Y, GOAL_Z
    done = torch.zeros(N, T, 1, dtype=torch.bool)
    for row, end in enumerate(ends):
        if end is not None:
            done[row, end - 1 :] = True
    return TensorDict(
        {keys.NEXT: {keys.OBSERVATION: observation, keys.DONE: done}}, batch_size=[N, T]
    )


def test_an_episode_succeeds_at_any_step_before_its_end():
    x_goal = torch.tensor([0.1, 0.1, 0.1, -0.2])
    episode = _episode(
        [
            [0.5, 0.12, 0.5, 0.5],  # placed at step 2, then moved away: a success (ML1)
            [0.5, 0.5, 0.5, 0.5],  # never near
            [0.5, 0.5, 0.5, 0.1],  # near only after its end at step 3: no success
            [-0.2, 0.5, 0.5, 0.5],  # near at the first step
        ],
        [None, None, 3, None],
    )
    assert episode_success(episode, x_goal).tolist() == [True, False, False, True]
    tasks = TaskSet(PICK_PLACE, x_goal[:, None], split="test")
    result = AdaptationResult(torch.zeros(4, 1), tasks.task_ids, last_episode=episode)
    assert family_episode_metrics(tasks, result) == {"episode/success_rate": 0.5}


def test_disagreeing_rows_are_named():
    with pytest.raises(ValueError, match=r"episode \[N, T\] and x_goal \[N\] disagree"):
        episode_success(_episode([[0.0]], [None]), torch.zeros(2))
