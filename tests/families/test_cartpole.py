"""The batched CartPole meta-environment against gymnasium's CartPole-v1, and its contract."""

from __future__ import annotations

import math

import gymnasium
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families.cartpole import (
    CARTPOLE,
    CartPoleEnv,
    CartPolePhysics,
    cartpole_step,
    shaped_reward,
)
from metadreamer_rl.families.cartpole.physics import push_direction
from metadreamer_rl.tasks import TaskSet

THETA_LIMIT = 12 * 2 * math.pi / 360
X_LIMIT = 2.4
# Random states straddle both termination limits so one step can end an episode.
STATE_SCALE = torch.tensor([3.0, 3.0, 0.3, 3.0], dtype=torch.float64)


def _random_states(num: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    u = torch.rand(num, 4, generator=generator, dtype=torch.float64)
    return (2 * u - 1) * STATE_SCALE


def _random_indices(shape: tuple[int, ...], seed: int) -> torch.Tensor:
    return torch.randint(2, shape, generator=torch.Generator().manual_seed(seed))


def _encode(index: torch.Tensor, categorical: bool) -> torch.Tensor:
    return index if categorical else torch.nn.functional.one_hot(index, 2)


def _balancing_index(obs: torch.Tensor) -> torch.Tensor:
    """A linear controller that keeps every task in range balanced for 100 steps."""
    x, x_dot, theta, theta_dot = obs.unbind(-1)
    return (10 * theta + theta_dot + 0.1 * x + 0.5 * x_dot > 0).long()


def _step(env: CartPoleEnv, action: torch.Tensor) -> TensorDict:
    return env.step(TensorDict({keys.ACTION: action}, batch_size=env.batch_size))[keys.NEXT]


def _gym_cartpole():
    env = gymnasium.make("CartPole-v1").unwrapped
    env.reset(seed=0)
    return env


def _gym_step(gym_env, state, action: int, gravity: float, force_mag: float):
    """Gymnasium's step from ``state`` (float64) with our factors; next state and termination."""
    gym_env.gravity = float(gravity)
    gym_env.force_mag = float(force_mag)
    gym_env.state = np.asarray(state, dtype=np.float64)
    gym_env.steps_beyond_terminated = None
    _, _, terminated, _, _ = gym_env.step(int(action))
    return torch.from_numpy(np.asarray(gym_env.state, dtype=np.float64)), terminated


def _clear_of_limits(state: torch.Tensor, margin: float = 1e-4) -> torch.Tensor:
    """Rows whose x and theta are farther than ``margin`` from the termination limits.

    On those, float32 (ours) and float64 (gymnasium) rounding cannot flip the termination flag.
    """
    return ((state[:, 0].abs() - X_LIMIT).abs() > margin) & (
        (state[:, 2].abs() - THETA_LIMIT).abs() > margin
    )


def _reward_formula(state: torch.Tensor) -> torch.Tensor:
    x, x_dot, theta, theta_dot = state.double().abs().tanh().unbind(-1)
    return (2 - 0.3 * x - 0.2 * x_dot - 0.3 * theta - 0.2 * theta_dot).unsqueeze(-1)


class TestCartPoleMatchesGymnasium:
    @pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
    def test_cartpole_step_function(self, dtype):
        num = 400
        tasks = CARTPOLE.sample_uniform(num, seed=1)
        states = _random_states(num, seed=2).to(dtype)
        index = _random_indices((num,), seed=3)
        gravity, force = tasks.factors.double().unbind(-1)
        ours = cartpole_step(
            states,
            (2 * index - 1).to(dtype)[:, None],
            gravity.to(dtype)[:, None],
            force.to(dtype)[:, None],
        )
        assert ours.dtype == dtype
        gym_env = _gym_cartpole()
        expected = torch.stack(
            [
                _gym_step(gym_env, states[n].double().numpy(), index[n], gravity[n], force[n])[0]
                for n in range(num)
            ]
        )
        tol = 1e-10 if dtype == torch.float64 else 1e-5
        torch.testing.assert_close(ours.double(), expected, atol=tol, rtol=tol)

    @settings(max_examples=50, deadline=None)
    @given(
        x=st.floats(-2.4, 2.4),
        x_dot=st.floats(-5, 5),
        theta=st.floats(-0.21, 0.21),
        theta_dot=st.floats(-5, 5),
        gravity=st.floats(0.98, 19.6),
        force_mag=st.floats(5, 15),
        action=st.integers(0, 1),
    )
    def test_cartpole_step_function_property(
        self, x, x_dot, theta, theta_dot, gravity, force_mag, action
    ):
        state = torch.tensor([[x, x_dot, theta, theta_dot]], dtype=torch.float64)
        ours = cartpole_step(
            state,
            torch.tensor([[2.0 * action - 1]], dtype=torch.float64),
            torch.tensor([[gravity]], dtype=torch.float64),
            torch.tensor([[force_mag]], dtype=torch.float64),
        )
        expected, _ = _gym_step(_gym_cartpole(), state[0].numpy(), action, gravity, force_mag)
        torch.testing.assert_close(ours[0], expected, atol=1e-10, rtol=1e-10)

    @pytest.mark.parametrize("categorical", [False, True])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_env_one_step_from_random_states(self, categorical, seed):
        num = 512
        tasks = CARTPOLE.sample_uniform(num, seed=seed)
        env = CartPoleEnv(tasks, seed=seed, categorical_action_encoding=categorical)
        env.reset()
        states = _random_states(num, seed=seed + 10).float()
        env._state = states.clone()
        index = _random_indices((num,), seed=seed + 20)
        out = _step(env, _encode(index, categorical))

        gym_env = _gym_cartpole()
        expected, gym_terminated = [], []
        for n in range(num):
            state, terminated = _gym_step(
                gym_env, states[n].double().numpy(), index[n], *tasks.factors[n]
            )
            expected.append(state)
            gym_terminated.append(terminated)
        expected = torch.stack(expected)
        gym_terminated = torch.tensor(gym_terminated)

        torch.testing.assert_close(out[keys.OBSERVATION].double(), expected, atol=1e-5, rtol=1e-5)
        clear = _clear_of_limits(expected)
        assert clear.float().mean() > 0.99
        terminated = out[keys.TERMINATED][:, 0]
        assert torch.equal(terminated[clear], gym_terminated[clear])
        # The random states exercise both outcomes.
        assert 0.1 < gym_terminated.float().mean() < 0.9
        assert torch.equal(out[keys.DONE], out[keys.TERMINATED])
        assert not out[keys.TRUNCATED].any()

    @pytest.mark.parametrize("categorical", [False, True])
    @pytest.mark.parametrize("policy", ["random", "balancing"])
    def test_env_lockstep_episodes(self, categorical, policy):
        num = 8
        tasks = CARTPOLE.sample_uniform(num, seed=4)
        env = CartPoleEnv(tasks, seed=4, categorical_action_encoding=categorical)
        obs = env.reset()[keys.OBSERVATION]
        gym_env = _gym_cartpole()
        generator = torch.Generator().manual_seed(5)
        alive = torch.ones(num, dtype=torch.bool)
        compared = 0
        for t in range(1, 101):
            if policy == "random":
                index = torch.randint(2, (num,), generator=generator)
            else:
                index = _balancing_index(obs)
            out = _step(env, _encode(index, categorical))
            next_obs = out[keys.OBSERVATION]
            for n in alive.nonzero()[:, 0].tolist():
                # Re-sync gymnasium to our (float32) state each step, so float32 and float64
                # rounding cannot grow apart through the chaotic dynamics.
                expected, gym_terminated = _gym_step(
                    gym_env, obs[n].double().numpy(), index[n], *tasks.factors[n]
                )
                torch.testing.assert_close(next_obs[n].double(), expected, atol=1e-5, rtol=1e-5)
                assert _clear_of_limits(expected[None]).item()
                assert bool(out[keys.TERMINATED][n, 0]) == gym_terminated
                assert out[keys.REWARD][n].double().item() == pytest.approx(
                    _reward_formula(expected).item(), abs=1e-5
                )
                compared += 1
            assert torch.equal(out[keys.STEP_COUNT][:, 0], torch.full((num,), t))
            assert torch.equal(out[keys.TRUNCATED][:, 0], torch.full((num,), t == 100))
            alive &= ~out[keys.TERMINATED][:, 0]
            obs = next_obs
        if policy == "balancing":
            assert alive.all()
            assert compared == 100 * num
        else:
            assert not alive.any()
            assert compared > 10 * num


class TestCartPoleEnv:
    @pytest.mark.parametrize("categorical", [False, True])
    def test_specs(self, categorical):
        env = CartPoleEnv(CARTPOLE.grid([2, 2]), categorical_action_encoding=categorical)
        assert env.observation_spec[keys.OBSERVATION].shape == (4, 4)
        assert env.action_spec.shape == ((4,) if categorical else (4, 2))
        assert env.action_spec.space.n == 2
        assert env.horizon == 100

    def test_start_states(self):
        env = CartPoleEnv(CARTPOLE.sample_uniform(256, seed=0), seed=0)
        obs = env.reset()[keys.OBSERVATION]
        assert (obs.abs() <= 0.05).all()
        assert (obs.abs() > 0.04).any()
        assert len(torch.unique(obs[:, 2])) == 256

    def test_is_terminal(self):
        obs = torch.tensor(
            [
                [2.41, 0.0, 0.0, 0.0],
                [-2.41, 0.0, 0.0, 0.0],
                [2.39, 0.0, 0.0, 0.0],
                [0.0, 0.0, 0.21, 0.0],
                [0.0, 0.0, -0.21, 0.0],
                [0.0, 0.0, 0.2, 0.0],
                [-2.39, 50.0, -0.2, -50.0],
            ]
        )
        expected = torch.tensor([True, True, False, True, True, False, False])[:, None]
        assert torch.equal(CartPoleEnv.is_terminal(obs), expected)
        batched = CartPoleEnv.is_terminal(obs.expand(3, -1, -1))
        assert torch.equal(batched, expected.expand(3, -1, -1))

    def test_terminates_past_limits(self):
        env = CartPoleEnv(CARTPOLE.grid([3, 1]), seed=0)
        env.reset()
        env._state = torch.tensor(
            [[2.39, 1.0, 0.0, 0.0], [0.0, 0.0, -0.2, -1.0], [0.0, 0.0, 0.0, 0.0]]
        )
        out = _step(env, torch.tensor([[0, 1], [1, 0], [0, 1]]))
        torch.testing.assert_close(out[keys.OBSERVATION][0, 0], torch.tensor(2.41))
        torch.testing.assert_close(out[keys.OBSERVATION][1, 2], torch.tensor(-0.22))
        assert out[keys.TERMINATED][:, 0].tolist() == [True, True, False]
        assert out[keys.DONE][:, 0].tolist() == [True, True, False]
        assert not out[keys.TRUNCATED].any()

    def test_shaped_reward_hand_computed(self):
        state = torch.tensor([[0.5, -1.0, 0.1, 2.0], [0.0, 0.0, 0.0, 0.0]])
        expected = (
            2
            - 0.3 * math.tanh(0.5)
            - 0.2 * math.tanh(1.0)
            - 0.3 * math.tanh(0.1)
            - 0.2 * math.tanh(2.0)
        )
        torch.testing.assert_close(shaped_reward(state), torch.tensor([[expected], [2.0]]))
        assert shaped_reward(state.expand(2, 3, -1, -1)).shape == (2, 3, 2, 1)

    def test_env_reward_is_shaped_reward_of_next_state(self):
        env = CartPoleEnv(CARTPOLE.sample_uniform(6, seed=3), seed=3)
        torch.manual_seed(3)
        td = env.rollout(30, break_when_any_done=False)
        reward = td[keys.NEXT, keys.REWARD]
        expected = _reward_formula(td[keys.NEXT, keys.OBSERVATION]).float()
        torch.testing.assert_close(reward, expected)
        assert (reward <= 2).all()
        assert (reward > 1).all()

    def test_categorical_and_one_hot_agree(self):
        tasks = CARTPOLE.sample_uniform(5, seed=0)
        one_hot = CartPoleEnv(tasks, seed=9)
        categorical = CartPoleEnv(tasks, seed=9, categorical_action_encoding=True)
        obs_a, obs_b = one_hot.reset()[keys.OBSERVATION], categorical.reset()[keys.OBSERVATION]
        assert torch.equal(obs_a, obs_b)
        for index in _random_indices((20, 5), seed=1):
            a, b = _step(one_hot, _encode(index, False)), _step(categorical, index)
            assert torch.equal(a[keys.OBSERVATION], b[keys.OBSERVATION])
            assert torch.equal(a[keys.REWARD], b[keys.REWARD])
            assert torch.equal(a[keys.TERMINATED], b[keys.TERMINATED])

    def test_float_one_hot_accepted(self):
        tasks = CARTPOLE.grid([2, 1])
        a, b = CartPoleEnv(tasks, seed=0), CartPoleEnv(tasks, seed=0)
        a.reset()
        b.reset()
        action = torch.tensor([[0, 1], [1, 0]])
        assert torch.equal(
            _step(a, action)[keys.OBSERVATION], _step(b, action.float())[keys.OBSERVATION]
        )

    def test_push_direction(self):
        action = torch.tensor([[1, 0], [0, 1]])
        assert torch.equal(push_direction(action), torch.tensor([[-1.0], [1.0]]))

    def test_factors_change_dynamics(self):
        # Same start and push, more gravity: the pole falls faster; more force: the cart
        # accelerates more.
        factors = torch.tensor([[1.0, 10.0], [19.0, 10.0], [9.8, 5.0], [9.8, 15.0]])
        env = CartPoleEnv(factors, seed=0)
        env.reset()
        env._state = torch.tensor([[0.0, 0.0, 0.1, 0.0]]).expand(4, -1).clone()
        for _ in range(5):
            out = _step(env, torch.tensor([[1, 0]] * 4))
        theta, x_dot = out[keys.OBSERVATION][:, 2], out[keys.OBSERVATION][:, 1]
        assert theta[1] > theta[0]
        assert x_dot[3] < x_dot[2] < 0


class TestCartPoleContract:
    @pytest.mark.parametrize(("steps", "rtol"), [(3, 3e-4), (10, 1e-4)])
    @pytest.mark.parametrize("seed", [0, 1])
    def test_speculate_recovers_gravity_and_force(self, steps, rtol, seed):
        tasks = CARTPOLE.sample_uniform(32, seed=seed)
        env = CartPoleEnv(tasks, seed=seed)
        torch.manual_seed(seed)
        td = env.rollout(steps, break_when_any_done=False)
        assert td[keys.ACTION].shape == (32, steps, 2)
        estimate = CartPoleEnv.speculate_factors(td)
        assert estimate.shape == (32, 2)
        torch.testing.assert_close(estimate, tasks.factors, rtol=rtol, atol=0)

    def test_speculate_extrapolation_tasks_and_leading_dims(self):
        tasks = TaskSet(
            CARTPOLE, torch.tensor([[40.0, 30.0], [0.3, 2.0]]), allow_extrapolation=True
        )
        rollouts = []
        for seed in (0, 1):
            env = CartPoleEnv(tasks, seed=seed)
            torch.manual_seed(seed)
            rollouts.append(env.rollout(6, break_when_any_done=False))
        estimate = CartPoleEnv.speculate_factors(torch.stack(rollouts))
        assert estimate.shape == (2, 2, 2)
        torch.testing.assert_close(estimate, tasks.factors.expand(2, -1, -1), rtol=1e-3, atol=0)

    def test_physics_prior_equals_env_step(self):
        prior = CartPoleEnv.physics_prior()
        assert isinstance(prior, CartPolePhysics)
        assert prior.num_params == 2
        tasks = CARTPOLE.sample_uniform(16, seed=0)
        env = CartPoleEnv(tasks, seed=0)
        torch.manual_seed(0)
        td = env.rollout(25, break_when_any_done=False)
        params = tasks.factors[:, None, :].expand(-1, 25, -1)
        predicted = prior(td[keys.OBSERVATION], td[keys.ACTION], params)
        torch.testing.assert_close(predicted, td[keys.NEXT, keys.OBSERVATION], rtol=1e-6, atol=1e-6)
        # Wrong parameters give a different transition.
        wrong = prior(td[keys.OBSERVATION], td[keys.ACTION], params * 1.5)
        assert not torch.allclose(wrong, td[keys.NEXT, keys.OBSERVATION], rtol=1e-4, atol=1e-4)

    @pytest.mark.parametrize("categorical", [False, True])
    def test_is_terminal_matches_env(self, categorical):
        env = CartPoleEnv(
            CARTPOLE.sample_uniform(16, seed=0), seed=0, categorical_action_encoding=categorical
        )
        torch.manual_seed(0)
        td = env.rollout(100, break_when_any_done=False)
        terminated = td[keys.NEXT, keys.TERMINATED]
        assert terminated.any()
        assert torch.equal(CartPoleEnv.is_terminal(td[keys.NEXT, keys.OBSERVATION]), terminated)
