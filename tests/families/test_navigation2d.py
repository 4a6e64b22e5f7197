"""The batched Navigation-2D meta-environment, its physics and its factor speculator."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families.navigation2d import (
    NAVIGATION2D,
    Navigation2DEnv,
    Navigation2DPhysics,
)
from metadreamer_rl.families.navigation2d.physics import goal_reward, integrate_position
from metadreamer_rl.tasks import TaskSet


def _step(env: Navigation2DEnv, action: torch.Tensor) -> TensorDict:
    """One env step with ``action`` ``[B, 2]``; returns the ``"next"`` tensordict."""
    td = TensorDict({keys.ACTION: action}, batch_size=env.batch_size)
    return env.step(td)[keys.NEXT]


def _random_rollout(tasks: TaskSet, steps: int, *, seed: int = 0, **kwargs) -> TensorDict:
    env = Navigation2DEnv(tasks, seed=seed, **kwargs)
    torch.manual_seed(seed)
    return env.rollout(steps, break_when_any_done=False)


class TestNavigation2DEnv:
    @pytest.mark.parametrize("batch", [1, 5])
    def test_specs(self, batch):
        env = Navigation2DEnv(NAVIGATION2D.sample_uniform(batch, seed=0), seed=0)
        obs_spec = env.observation_spec[keys.OBSERVATION]
        assert obs_spec.shape == (batch, 2)
        assert (obs_spec.space.low == -4).all()
        assert (obs_spec.space.high == 4).all()
        assert env.action_spec.shape == (batch, 2)
        assert (env.action_spec.space.low == -1).all()
        assert (env.action_spec.space.high == 1).all()
        assert env.reward_spec.shape == (batch, 1)
        assert env.horizon == 100

    def test_starts_at_origin(self):
        env = Navigation2DEnv(NAVIGATION2D.grid([3, 3]), seed=0)
        assert torch.equal(env.reset()[keys.OBSERVATION], torch.zeros(9, 2))

    @pytest.mark.parametrize("noise", [0.1, 2.0])
    def test_init_noise(self, noise):
        env = Navigation2DEnv(NAVIGATION2D.sample_uniform(256, seed=0), init_noise=noise, seed=1)
        obs = env.reset()[keys.OBSERVATION]
        assert (obs.abs() <= noise).all()
        assert (obs.abs() > 0.5 * noise).any()
        assert len(torch.unique(obs[:, 0])) == 256

    @pytest.mark.parametrize("noise", [-0.1, 4.5])
    def test_bad_init_noise_raises(self, noise):
        with pytest.raises(ValueError, match=r"init_noise must lie in \[0, 4.0\]"):
            Navigation2DEnv(NAVIGATION2D.grid([2, 2]), init_noise=noise)

    def test_transition_and_reward(self):
        tasks = NAVIGATION2D.sample_uniform(6, seed=2)
        td = _random_rollout(tasks, 30, init_noise=1.0)
        obs, action = td[keys.OBSERVATION], td[keys.ACTION]
        next_obs = td[keys.NEXT, keys.OBSERVATION]
        torch.testing.assert_close(next_obs, (obs + 0.1 * action).clamp(-4, 4))
        goal = tasks.factors[:, None, :]
        expected = -((next_obs - goal) ** 2).sum(-1, keepdim=True).sqrt()
        torch.testing.assert_close(td[keys.NEXT, keys.REWARD], expected)
        assert (td[keys.NEXT, keys.REWARD] <= 0).all()

    def test_goal_enters_only_the_reward(self):
        a = Navigation2DEnv(torch.tensor([[2.0, 0.0], [-1.0, 2.0]]), init_noise=1.0, seed=4)
        b = Navigation2DEnv(torch.tensor([[0.0, 1.0], [1.5, 0.5]]), init_noise=1.0, seed=4)
        torch.testing.assert_close(a.reset()[keys.OBSERVATION], b.reset()[keys.OBSERVATION])
        for action in torch.rand(10, 2, 2, generator=torch.Generator().manual_seed(0)) * 2 - 1:
            out_a, out_b = _step(a, action), _step(b, action)
            assert torch.equal(out_a[keys.OBSERVATION], out_b[keys.OBSERVATION])
            assert not torch.equal(out_a[keys.REWARD], out_b[keys.REWARD])

    def test_reward_at_hand_computed_points(self):
        # Goals (2, 0) and (-1, 2); five unit pushes along +x reach (0.5, 0).
        env = Navigation2DEnv(torch.tensor([[2.0, 0.0], [-1.0, 2.0]]), seed=0)
        env.reset()
        for _ in range(5):
            out = _step(env, torch.tensor([[1.0, 0.0], [1.0, 0.0]]))
        torch.testing.assert_close(out[keys.OBSERVATION], torch.tensor([[0.5, 0.0], [0.5, 0.0]]))
        torch.testing.assert_close(out[keys.REWARD], torch.tensor([[-1.5], [-2.5]]))

    def test_reward_zero_at_goal(self):
        env = Navigation2DEnv(torch.tensor([[0.3, 0.2]]), seed=0)
        env.reset()
        for _ in range(2):
            out = _step(env, torch.tensor([[1.0, 1.0]]))
        out = _step(env, torch.tensor([[1.0, 0.0]]))
        assert out[keys.REWARD].abs().item() < 1e-6

    @pytest.mark.parametrize("direction", [(1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -0.5)])
    def test_position_clipped_to_arena(self, direction):
        env = Navigation2DEnv(NAVIGATION2D.grid([2, 2]), seed=0)
        env.reset()
        action = torch.tensor(direction).expand(4, 2)
        positions = []
        for _ in range(60):
            out = _step(env, action)
            positions.append(out[keys.OBSERVATION])
        positions = torch.stack(positions)
        assert (positions.abs() <= 4).all()
        assert env.observation_spec[keys.OBSERVATION].is_in(positions[-1])
        # 60 steps of 0.1 would reach 6 without the wall: the push axis sits on the wall.
        assert torch.equal(positions[-1, :, 0], torch.full((4,), 4.0 * direction[0]))
        assert (positions[45:, :, 0] == positions[-1, :, 0]).all()
        expected_y = max(-4.0, min(4.0, 6.0 * direction[1]))
        torch.testing.assert_close(positions[-1, :, 1], torch.full((4,), expected_y))

    def test_never_terminates_and_truncates_at_horizon(self):
        env = Navigation2DEnv(NAVIGATION2D.sample_uniform(4, seed=0), seed=0)
        torch.manual_seed(0)
        td = env.rollout(250, break_when_any_done=False)
        assert not td[keys.NEXT, keys.TERMINATED].any()
        truncated = td[keys.NEXT, keys.TRUNCATED][..., 0]
        steps = torch.arange(1, 251).expand(4, -1)
        assert torch.equal(truncated, steps % 100 == 0)
        assert torch.equal(td[keys.NEXT, keys.DONE], td[keys.NEXT, keys.TRUNCATED])
        # Auto-reset after the horizon: back at the origin with a fresh step count.
        assert torch.equal(td[keys.OBSERVATION][:, 100], torch.zeros(4, 2))
        assert torch.equal(td[keys.NEXT, keys.STEP_COUNT][..., 0], (steps - 1) % 100 + 1)

    def test_action_within_tolerance_is_clamped(self):
        env = Navigation2DEnv(NAVIGATION2D.grid([2, 1]), seed=0)
        env.reset()
        out = _step(env, torch.tensor([[1.0 + 5e-6, -1.0 - 5e-6], [1.0, -1.0]]))
        assert torch.equal(out[keys.OBSERVATION][0], out[keys.OBSERVATION][1])
        assert torch.equal(out[keys.OBSERVATION][0], torch.tensor([0.1, -0.1]))

    def test_float64_action_accepted(self):
        env = Navigation2DEnv(NAVIGATION2D.grid([2, 1]), seed=0)
        env.reset()
        out = _step(env, torch.full((2, 2), 0.5, dtype=torch.float64))
        assert out[keys.OBSERVATION].dtype == torch.float32
        torch.testing.assert_close(out[keys.OBSERVATION], torch.full((2, 2), 0.05))


class TestNavigation2DContract:
    @pytest.mark.parametrize(("steps", "atol"), [(3, 1e-3), (20, 2e-5)])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_speculate_recovers_goal(self, steps, atol, seed):
        tasks = NAVIGATION2D.sample_uniform(32, seed=seed)
        td = _random_rollout(tasks, steps, seed=seed)
        goal = Navigation2DEnv.speculate_factors(td)
        assert goal.shape == (32, 2)
        torch.testing.assert_close(goal, tasks.factors, atol=atol, rtol=0)

    def test_speculate_extrapolation_goals_and_leading_dims(self):
        tasks = TaskSet(
            NAVIGATION2D, torch.tensor([[3.5, -3.0], [-3.9, 3.9]]), allow_extrapolation=True
        )
        # Two rollouts of the two tasks: transitions [2, 2, T], goals [2, 2, 2].
        td = torch.stack([_random_rollout(tasks, 10, seed=s, init_noise=1.0) for s in (0, 1)])
        goal = Navigation2DEnv.speculate_factors(td)
        assert goal.shape == (2, 2, 2)
        torch.testing.assert_close(goal, tasks.factors.expand(2, -1, -1), atol=1e-4, rtol=0)

    @pytest.mark.parametrize("steps", [1, 2])
    def test_speculate_needs_three_transitions(self, steps):
        td = _random_rollout(NAVIGATION2D.grid([2, 2]), steps)
        with pytest.raises(ValueError, match=r"at least 3 transitions"):
            Navigation2DEnv.speculate_factors(td)

    def test_physics_prior_equals_env_step(self):
        prior = Navigation2DEnv.physics_prior()
        assert isinstance(prior, Navigation2DPhysics)
        assert prior.num_params == 0
        td = _random_rollout(NAVIGATION2D.sample_uniform(8, seed=0), 40, init_noise=3.9)
        predicted = prior(td[keys.OBSERVATION], td[keys.ACTION], torch.empty(8, 40, 0))
        assert torch.equal(predicted, td[keys.NEXT, keys.OBSERVATION])
        assert torch.equal(prior(td[keys.OBSERVATION], td[keys.ACTION]), predicted)

    def test_physics_functions(self):
        position = torch.tensor([[0.0, 0.0], [3.95, -3.95], [1.0, 2.0]])
        velocity = torch.tensor([[1.0, -0.5], [1.0, -1.0], [-1.0, 0.0]])
        expected = torch.tensor([[0.1, -0.05], [4.0, -4.0], [0.9, 2.0]])
        torch.testing.assert_close(integrate_position(position, velocity), expected)
        reward = goal_reward(torch.tensor([[3.0, 4.0]]), torch.tensor([[0.0, 0.0]]))
        torch.testing.assert_close(reward, torch.tensor([[-5.0]]))

    def test_is_terminal_matches_env(self):
        td = _random_rollout(NAVIGATION2D.sample_uniform(3, seed=0), 20)
        terminal = Navigation2DEnv.is_terminal(td[keys.NEXT, keys.OBSERVATION])
        assert terminal.shape == (3, 20, 1)
        assert terminal.dtype == torch.bool
        assert torch.equal(terminal, td[keys.NEXT, keys.TERMINATED])
