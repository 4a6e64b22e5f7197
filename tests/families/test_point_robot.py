"""oyster's point robot, point by point against oyster's ``point_robot.py`` (stated here, not
read from the family's code): goals and starts uniform in [-1, 1]^2, ``s' = s + a`` with
actions in [-0.1, 0.1]^2, reward minus the distance to the goal, 20 steps, 80 + 20 goals."""

from __future__ import annotations

import math

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families import get_env_class
from metadreamer_rl.families.point_robot import POINT_ROBOT, PointRobotEnv
from metadreamer_rl.families.point_robot.task import oyster_splits


def _step(env: PointRobotEnv, td: TensorDict, action: torch.Tensor) -> TensorDict:
    return env.step(td.set(keys.ACTION, action))


def test_it_is_registered_by_name():
    assert get_env_class("point_robot") is PointRobotEnv


def test_a_step_adds_the_action_and_pays_minus_the_distance():
    goals = torch.tensor([[0.5, -0.25], [-1.0, 1.0]])
    env = PointRobotEnv(goals, seed=0)
    td = env.reset()
    start = td[keys.OBSERVATION].clone()
    action = torch.tensor([[0.1, -0.1], [-0.05, 0.0]])
    out = _step(env, td, action)[keys.NEXT]
    for row in range(2):
        x, y = (start[row] + action[row]).tolist()
        expected = -math.hypot(x - goals[row, 0].item(), y - goals[row, 1].item())
        assert out[keys.OBSERVATION][row].tolist() == pytest.approx([x, y])
        assert out[keys.REWARD][row, 0].item() == pytest.approx(expected, abs=1e-6)


def test_starts_are_uniform_in_the_unit_square_and_fresh_each_episode():
    env = PointRobotEnv(POINT_ROBOT.sample_uniform(4000, seed=0), seed=0)
    first = env.reset()[keys.OBSERVATION]
    assert bool((first.abs() <= 1.0).all())
    assert first.min().item() < -0.99  # both ends reached
    assert first.max().item() > 0.99
    assert first.mean(0).abs().max().item() < 0.05
    assert first.var(0).tolist() == pytest.approx([1 / 3, 1 / 3], abs=0.03)  # U(-1, 1)
    assert not torch.equal(env.reset()[keys.OBSERVATION], first)


@pytest.mark.parametrize("bound", [0.1, -0.1])
def test_the_largest_steps_are_accepted_and_larger_ones_refused(bound):
    env = PointRobotEnv(torch.zeros(1, 2), seed=0)
    td = env.reset()
    out = _step(env, td, torch.full((1, 2), bound))[keys.NEXT]
    torch.testing.assert_close(out[keys.OBSERVATION], td[keys.OBSERVATION] + bound)
    with pytest.raises(ValueError, match="actions must lie in"):
        _step(env, env.reset(), torch.full((1, 2), 1.5 * bound))


def test_episodes_end_at_step_20_and_never_before():
    env = PointRobotEnv(POINT_ROBOT.sample_uniform(3, seed=1), seed=1)
    rollout = env.rollout(50, break_when_any_done=False)
    truncated = rollout[keys.NEXT, keys.TRUNCATED][..., 0]
    assert not bool(rollout[keys.NEXT, keys.TERMINATED].any())
    assert truncated.nonzero()[:, 1].unique().tolist() == [19, 39]


@pytest.mark.parametrize("value", [-1.0, 1.0])
def test_goals_at_both_ends_of_the_square_are_tasks_and_beyond_are_not(value):
    PointRobotEnv(torch.tensor([[value, -value]]), seed=0)
    with pytest.raises(ValueError, match="outside"):
        PointRobotEnv(torch.tensor([[1.01 * value, 0.0]]), seed=0)


def test_the_splits_are_80_and_20_uniform_goals():
    splits = oyster_splits(seed=0)
    assert (len(splits.train), len(splits.interpolation), len(splits.extrapolation)) == (80, 20, 0)
    everything = torch.cat([splits.train.factors, splits.interpolation.factors])
    assert bool((everything.abs() <= 1.0).all())
    ids = torch.cat([splits.train.task_ids, splits.interpolation.task_ids])
    assert len(torch.unique(ids)) == 100
    assert splits.interpolation.split == "interpolation"
    assert torch.equal(oyster_splits(seed=0).train.factors, splits.train.factors)
    assert not torch.equal(oyster_splits(seed=1).train.factors, splits.train.factors)


@pytest.mark.parametrize("seed", [0, 1, 7])
def test_no_episode_of_an_env_seeded_alike_starts_at_its_goals(seed):
    """Goals and starts are uniform draws on the same square: one stream must not make both."""
    splits = oyster_splits(seed=seed)
    for tasks in (splits.train, splits.interpolation):
        env = PointRobotEnv(tasks, seed=seed)
        for _ in range(3):
            distance = (env.reset()["observation"] - tasks.factors).norm(dim=-1)
            assert distance.mean() > 0.5  # two uniform points on [-1, 1]^2: about 1.04 apart


def test_the_goal_is_recovered_from_rewards():
    goals = torch.tensor([[0.3, -0.7], [-0.9, 0.2]])
    env = PointRobotEnv(goals, seed=0)
    torch.manual_seed(0)
    rollout = env.rollout(20)
    torch.testing.assert_close(env.speculate_factors(rollout), goals, atol=1e-4, rtol=0)
