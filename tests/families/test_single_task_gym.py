"""The single-task gymnasium environments registered on import."""

from __future__ import annotations

import math
import warnings

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env

import metadreamer_rl
from metadreamer_rl.families.cartpole import CARTPOLE, CartPoleEnv, shaped_reward
from metadreamer_rl.families.single_task import (
    GYM_IDS,
    CartPoleGymEnv,
    Navigation2DGymEnv,
    register_gymnasium_envs,
)

NAV_ID = "metadreamer_rl/Navigation2D-v0"
CARTPOLE_ID = "metadreamer_rl/CartPole-v0"


def _check_env(env: gymnasium.Env) -> None:
    """Gymnasium's env checker, with its warning about CartPole's unbounded observations muted."""
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any other checker warning fails the test
        warnings.filterwarnings("ignore", message=r".*Box observation space (min|max)imum value")
        check_env(env)


class TestRegistration:
    def test_ids_registered_on_import(self):
        assert metadreamer_rl.__version__
        for env_id, cls in GYM_IDS.items():
            assert env_id in gymnasium.registry
            assert gymnasium.registry[env_id].entry_point.endswith(f":{cls.__name__}")

    def test_register_is_idempotent(self):
        before = dict(gymnasium.registry)
        register_gymnasium_envs()
        register_gymnasium_envs()
        assert dict(gymnasium.registry) == before


class TestNavigation2DGym:
    def test_make_and_check_env(self):
        env = gymnasium.make(NAV_ID, goal=(1.0, 0.5))
        assert isinstance(env.unwrapped, Navigation2DGymEnv)
        _check_env(env.unwrapped)

    def test_spaces(self):
        env = gymnasium.make(NAV_ID, goal=(1.0, 0.5))
        assert env.action_space == gymnasium.spaces.Box(-1.0, 1.0, (2,), np.float32)
        assert env.observation_space == gymnasium.spaces.Box(-4.0, 4.0, (2,), np.float32)

    def test_reward_and_info(self):
        goal = np.array([1.0, 0.5])
        env = gymnasium.make(NAV_ID, goal=tuple(goal))
        obs, info = env.reset(seed=0)
        assert info == {"x_goal": 1.0, "y_goal": 0.5}
        np.testing.assert_array_equal(obs, np.zeros(2, np.float32))
        rng = np.random.default_rng(0)
        for _ in range(20):
            action = rng.uniform(-1, 1, 2).astype(np.float32)
            expected_obs = np.clip(obs + 0.1 * action, -4, 4)
            obs, reward, terminated, truncated, info = env.step(action)
            assert obs.dtype == np.float32
            np.testing.assert_allclose(obs, expected_obs, atol=1e-6)
            assert reward == pytest.approx(-np.linalg.norm(obs - goal), abs=1e-6)
            assert (terminated, truncated) == (False, False)
            assert info == {"x_goal": 1.0, "y_goal": 0.5}

    def test_truncates_at_horizon(self):
        env = gymnasium.make(NAV_ID, goal=(0.0, 1.0))
        env.reset(seed=0)
        flags = [env.step(np.zeros(2, np.float32))[3] for _ in range(100)]
        assert flags == [False] * 99 + [True]

    @pytest.mark.parametrize(
        ("goal", "name"), [((3.0, 0.5), "x_goal"), ((0.0, -0.5), "y_goal"), ((0.0, 2.5), "y_goal")]
    )
    def test_out_of_range_goal_raises(self, goal, name):
        with pytest.raises(ValueError, match=rf"'{name}' = .* is outside"):
            gymnasium.make(NAV_ID, goal=goal)
        env = gymnasium.make(NAV_ID, goal=goal, allow_extrapolation=True)
        assert env.reset(seed=0)[1] == dict(zip(("x_goal", "y_goal"), goal, strict=True))

    def test_goal_outside_arena_raises_even_for_extrapolation(self):
        with pytest.raises(ValueError, match=r"'x_goal' .* outside the physically valid"):
            gymnasium.make(NAV_ID, goal=(5.0, 0.0), allow_extrapolation=True)

    def test_bad_actions_raise(self):
        env = gymnasium.make(NAV_ID, goal=(0.0, 1.0)).unwrapped
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"actions must lie in"):
            env.step(np.array([1.5, 0.0], np.float32))
        with pytest.raises(ValueError, match=r"non-finite"):
            env.step(np.array([math.nan, 0.0], np.float32))


class TestCartPoleGym:
    def test_make_and_check_env(self):
        env = gymnasium.make(CARTPOLE_ID, gravity=5.0, force_mag=12.0)
        assert isinstance(env.unwrapped, CartPoleGymEnv)
        _check_env(env.unwrapped)

    def test_spaces_and_defaults(self):
        env = gymnasium.make(CARTPOLE_ID)
        assert env.action_space == gymnasium.spaces.Discrete(2)
        assert env.observation_space == gymnasium.spaces.Box(-np.inf, np.inf, (4,), np.float32)
        assert env.reset(seed=0)[1] == {"gravity": pytest.approx(9.8), "force_mag": 10.0}

    def test_matches_batched_env_and_reward(self):
        env = gymnasium.make(CARTPOLE_ID, gravity=5.0, force_mag=12.0)
        obs, info = env.reset(seed=3)
        assert info == {"gravity": 5.0, "force_mag": 12.0}
        batched = CartPoleEnv(torch.tensor([[5.0, 12.0]]), seed=3)
        td = batched.reset()
        np.testing.assert_array_equal(obs, td["observation"][0].numpy())
        rng = np.random.default_rng(1)
        terminated = False
        steps = 0
        while not terminated:
            action = int(rng.integers(2))
            obs, reward, terminated, truncated, _ = env.step(action)
            td["action"] = torch.nn.functional.one_hot(torch.tensor([action]), 2)
            nxt = batched.step(td)["next"]
            np.testing.assert_array_equal(obs, nxt["observation"][0].numpy())
            assert reward == pytest.approx(shaped_reward(torch.from_numpy(obs)).item(), abs=1e-6)
            assert terminated == bool(nxt["terminated"][0, 0])
            assert not truncated
            td = nxt
            steps += 1
        assert 1 < steps < 100

    def test_reset_seed_reproducible(self):
        env = gymnasium.make(CARTPOLE_ID)
        first, _ = env.reset(seed=42)
        again, _ = env.reset(seed=42)
        other, _ = env.reset(seed=43)
        np.testing.assert_array_equal(first, again)
        assert not np.array_equal(first, other)
        assert (np.abs(first) <= 0.05).all()

    @pytest.mark.parametrize(
        ("kwargs", "name"),
        [
            ({"gravity": 0.5}, "gravity"),
            ({"gravity": 25.0}, "gravity"),
            ({"force_mag": 20.0}, "force_mag"),
        ],
    )
    def test_out_of_range_factors_raise(self, kwargs, name):
        with pytest.raises(ValueError, match=rf"'{name}' = .* is outside"):
            gymnasium.make(CARTPOLE_ID, **kwargs)
        env = gymnasium.make(CARTPOLE_ID, allow_extrapolation=True, **kwargs)
        assert env.reset(seed=0)[1][name] == pytest.approx(kwargs[name])

    @pytest.mark.parametrize(
        ("kwargs", "name"), [({"gravity": "heavy"}, "gravity"), ({"force_mag": "10"}, "force_mag")]
    )
    def test_a_factor_given_as_a_string_is_named(self, kwargs, name):
        # Once "ValueError: too many dimensions 'str'", from inside torch.
        value = kwargs[name]
        with pytest.raises(ValueError, match=rf"factor '{name}' must be a number, got '{value}'"):
            gymnasium.make(CARTPOLE_ID, **kwargs)

    @pytest.mark.parametrize("action", [2, -1, 0.5, "left"])
    def test_bad_action_raises(self, action):
        env = gymnasium.make(CARTPOLE_ID).unwrapped
        env.reset(seed=0)
        with pytest.raises(ValueError, match=r"action must be an integer in \[0, 2\)"):
            env.step(action)

    def test_default_factors_are_family_defaults(self):
        env = gymnasium.make(CARTPOLE_ID).unwrapped
        defaults = [f.default_value for f in CARTPOLE.factors]
        assert list(env.reset(seed=0)[1].values()) == pytest.approx(defaults)
