"""The batched Walker-2D meta-environment against gymnasium's Walker2d-v5, and its contract."""

from __future__ import annotations

import itertools
import math
import pickle

import gymnasium
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs

from metadreamer_rl import keys
from metadreamer_rl.experiments.runner import fall_policy_result
from metadreamer_rl.families import get_env_class
from metadreamer_rl.families.walker2d import WALKER2D, Walker2DEnv, goal_velocity_reward
from metadreamer_rl.tasks import TaskSet

# Both ends of both factor ranges, and gymnasium's own gravity.
CORNER_FACTORS = torch.tensor(
    [[0.98, -3.0], [0.98, 3.0], [19.6, -3.0], [19.6, 3.0], [9.81, 0.5]], dtype=torch.float32
)


def _step(env: Walker2DEnv, action: torch.Tensor) -> TensorDict:
    return env.step(TensorDict({keys.ACTION: action}, batch_size=env.batch_size))[keys.NEXT]


def _random_actions(steps: int, num: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(steps, num, 6, generator=generator) * 2 - 1


# The family's health bonus, given to gymnasium as its own healthy_reward argument.
HEALTHY_REWARD = 10.0


def _gym_walker(gravity: float, qpos: np.ndarray, qvel: np.ndarray):
    """An unwrapped Walker2d-v5 reset to ``(qpos, qvel)`` under ``gravity`` (m/s^2)."""
    env = gymnasium.make("Walker2d-v5", healthy_reward=HEALTHY_REWARD).unwrapped
    env.reset(seed=0)
    env.model.opt.gravity[:] = (0.0, 0.0, -gravity)
    env.set_state(qpos, qvel)
    return env


def _paper_reward(info: dict, action: np.ndarray, v_goal: float) -> float:
    """The reward written out: the health bonus - (v - v_goal)^2 - 1e-3 ||a||^2.

    v and the health bonus come from gymnasium's own info, not from the code under test.
    """
    velocity = info["x_velocity"]
    return info["reward_survive"] - (velocity - v_goal) ** 2 - 1e-3 * float(np.sum(action**2))


def _standing_action(obs: torch.Tensor) -> torch.Tensor:
    """Holds every joint near zero (a PD law): keeps in-range walkers up for 100+ steps."""
    return (-obs[..., 2:8] - 0.1 * obs[..., 11:17]).clamp(-1, 1)


class TestMatchesGymnasium:
    @pytest.mark.parametrize("policy", ["random", "standing"])
    def test_lockstep_episodes(self, policy):
        # Exact equality: both sides make the same MuJoCo calls on the same float64 inputs
        # (qpos, qvel and the solver's warm start), so any difference is a bug, not rounding.
        num, steps = len(CORNER_FACTORS), 60
        env = Walker2DEnv(CORNER_FACTORS, seed=3)
        out = env.reset()
        start = env._state.numpy().copy()
        gravity = CORNER_FACTORS[:, 0].double().tolist()
        v_goal = CORNER_FACTORS[:, 1].double().tolist()
        gyms = [_gym_walker(gravity[n], start[n, :9], start[n, 9:18]) for n in range(num)]
        for n, gym_env in enumerate(gyms):
            assert np.array_equal(gym_env.data.qacc_warmstart, start[n, 18:])
            assert np.array_equal(gym_env._get_obs().astype(np.float32), out[keys.OBSERVATION][n])
        actions = _random_actions(steps, num, seed=4)
        obs = out[keys.OBSERVATION]
        terminated_seen = torch.zeros(num, dtype=torch.bool)
        for t in range(steps):
            action = actions[t] if policy == "random" else _standing_action(obs)
            out = _step(env, action)
            obs = out[keys.OBSERVATION]
            state = env._state.numpy()
            for n, gym_env in enumerate(gyms):
                a = action[n].double().numpy()
                gym_obs, _, gym_terminated, _, info = gym_env.step(a)
                assert np.array_equal(state[n, :9], gym_env.data.qpos), (t, n)
                assert np.array_equal(state[n, 9:18], gym_env.data.qvel), (t, n)
                assert np.array_equal(state[n, 18:], gym_env.data.qacc_warmstart), (t, n)
                assert np.array_equal(obs[n].numpy(), gym_obs.astype(np.float32))
                assert bool(out[keys.TERMINATED][n, 0]) == gym_terminated
                assert out[keys.REWARD][n, 0].item() == pytest.approx(
                    _paper_reward(info, a, v_goal[n]), rel=1e-6, abs=1e-5
                )
            terminated_seen |= out[keys.TERMINATED][:, 0]
        # Random torques topple walkers, the standing law keeps them up: between the two
        # policies both health outcomes are compared.
        assert bool(terminated_seen.any()) == (policy == "random")

    def test_gravity_changes_dynamics(self):
        env = Walker2DEnv(torch.tensor([[0.98, 0.0], [19.6, 0.0]]), seed=0)
        env.reset()
        env._state[1] = env._state[0]
        for _ in range(10):
            out = _step(env, torch.zeros(2, 6))
        z_velocity = out[keys.OBSERVATION][:, 9]
        # Both fall from the same state; the heavier one faster.
        assert z_velocity[1] < z_velocity[0] < 0

    def test_default_task_is_plain_walker2d_v5(self):
        assert WALKER2D.factors[0].default_value == 9.81
        gym_env = gymnasium.make("Walker2d-v5").unwrapped
        assert gym_env.model.opt.gravity[2] == -9.81


class TestRewardAndTermination:
    def test_reward_formula_terms(self):
        # Same start and actions, different goals: only the velocity term differs.
        factors = torch.tensor([[9.81, -2.0], [9.81, 1.0], [9.81, 3.0]])
        env = Walker2DEnv(factors, seed=0)
        env.reset()
        env._state[1:] = env._state[0]
        before = env._state[0, 0].item()
        action = torch.full((3, 6), 0.5)
        out = _step(env, action)
        velocity = (env._state[0, 0].item() - before) / 0.008
        expected = [10.0 - (velocity - g) ** 2 - 1e-3 * 6 * 0.25 for g in (-2.0, 1.0, 3.0)]
        torch.testing.assert_close(
            out[keys.REWARD][:, 0], torch.tensor(expected), rtol=1e-6, atol=1e-5
        )

    @pytest.mark.parametrize("action", [-1.0, 0.0, "random"], ids=["all-1", "zero", "random"])
    def test_standing_beats_the_fastest_fall(self, action):
        # The invariant behind the health bonus: on every corner task a 1000-step stand at
        # v = 0 (no torque) returns more than a fall: all -1 torques (the fastest, 6 steps),
        # no torque (a collapse of 77-364 steps) and random torques. With v5's bonus of 1 a
        # stand at |v_goal| = 3 returned -8,000 and these falls -4 to -181.
        corners = CORNER_FACTORS[:4]
        env = Walker2DEnv(corners, seed=1)
        env.reset()
        fall_return = torch.zeros(len(corners))
        alive = torch.ones(len(corners), dtype=torch.bool)
        generator = torch.Generator().manual_seed(0)
        for _ in range(400):
            if action == "random":
                torques = torch.rand(len(corners), 6, generator=generator) * 2 - 1
            else:
                torques = torch.full((len(corners), 6), action)
            out = _step(env, torques)
            fall_return += torch.where(alive, out[keys.REWARD][:, 0], 0.0)
            alive &= ~out[keys.TERMINATED][:, 0]
            if not alive.any():
                break
        assert not alive.any(), "every walker under these torques falls within 400 steps"
        # The family's own reward of a step at rest (v = 0, a = 0, healthy), 1000 times.
        v_goal = corners[:, 1:2]
        at_rest = torch.zeros_like(v_goal)
        stand = goal_velocity_reward(at_rest, torch.zeros(4, 6), at_rest == 0, v_goal)
        stand_return = 1000 * stand[:, 0]
        assert (stand_return > fall_return).all(), (stand_return, fall_return)

    def test_fall_action_is_the_fastest_corner_of_the_action_box(self):
        # Every corner of [-1, 1]^6 held constant on the four corner tasks: none ends the
        # episodes sooner on average than `fall_action` on every entry (6 steps).
        corners = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=6)))
        tasks = CORNER_FACTORS[:4].repeat_interleave(len(corners), 0)
        actions = corners.repeat(4, 1)
        env = Walker2DEnv(tasks, seed=0)
        env.reset()
        length = torch.zeros(len(tasks))
        alive = torch.ones(len(tasks), dtype=torch.bool)
        for _ in range(12):  # past the fastest fall; longer episodes count as 12
            length += alive
            alive &= ~_step(env, actions)[keys.TERMINATED][:, 0]
        mean_length = length.reshape(4, len(corners)).mean(0)
        fall = (corners == Walker2DEnv.fall_action).all(-1)
        assert mean_length[fall].item() == 6
        assert mean_length.min().item() == 6

    def test_fall_reference_of_the_tables(self):
        # The runs' fastest-fall reference is that action's episode, counted until it ends.
        tasks = TaskSet(WALKER2D, CORNER_FACTORS[:4], split="test")
        result = fall_policy_result(tasks, seed=2, device=torch.device("cpu"))
        env = Walker2DEnv(tasks, seed=2)
        env.reset()
        expected = torch.zeros(4)
        for _ in range(6):
            out = _step(env, torch.full((4, 6), -1.0))
            expected += out[keys.REWARD][:, 0]
        assert out[keys.TERMINATED].all()
        assert torch.equal(result.lengths, torch.full((4, 1), 6))
        torch.testing.assert_close(result.returns[:, 0], expected)

    def test_no_health_bonus_on_the_terminal_step(self):
        env = Walker2DEnv(torch.tensor([[9.81, 0.0]]), seed=0)
        env.reset()
        env._state[0, 1] = 0.7  # below the healthy height
        out = _step(env, torch.zeros(1, 6))
        assert out[keys.TERMINATED].all()
        velocity = out[keys.OBSERVATION][0, 8].item()
        assert out[keys.REWARD].item() == pytest.approx(-(velocity**2), abs=0.05)
        assert out[keys.REWARD].item() < 0.5

    @pytest.mark.parametrize(
        ("z", "angle", "terminal"),
        [
            (1.25, 0.0, False),
            (0.81, 0.99, False),
            (1.99, -0.99, False),
            (0.8, 0.0, True),
            (2.0, 0.0, True),
            (1.25, 1.0, True),
            (1.25, -1.0, True),
            (0.5, 0.0, True),
            (1.25, -1.5, True),
        ],
    )
    def test_is_terminal(self, z, angle, terminal):
        obs = torch.zeros(2, 3, 17)
        obs[..., 0], obs[..., 1] = z, angle
        assert Walker2DEnv.is_terminal(obs).shape == (2, 3, 1)
        assert bool(Walker2DEnv.is_terminal(obs).all()) == terminal
        assert bool(Walker2DEnv.is_terminal(obs).any()) == terminal


class TestWalker2DEnv:
    def test_specs_and_registry(self):
        env = Walker2DEnv(WALKER2D.sample_uniform(3, seed=0), seed=0)
        check_env_specs(env, seed=0)
        assert env.observation_spec[keys.OBSERVATION].shape == (3, 17)
        assert env.action_spec.shape == (3, 6)
        assert env._state.shape == (3, 27)
        assert env._state.dtype == torch.float64
        assert get_env_class("walker2d") is Walker2DEnv
        assert Walker2DEnv.physics_prior() is None
        assert Walker2DEnv.transition_model(4, 8) is None
        assert Walker2DEnv.reward_model(4, 8) is None

    def test_start_states(self):
        env = Walker2DEnv(WALKER2D.sample_uniform(64, seed=0), seed=0)
        obs = env.reset()[keys.OBSERVATION]
        nominal = torch.zeros(17)
        nominal[0] = 1.25
        offset = (obs - nominal).abs()
        assert (offset <= 5e-3 + 1e-7).all()
        assert offset.amax() > 4e-3
        # The root x (not observed) starts near 0 too.
        assert (env._state[:, 0].abs() <= 5e-3).all()

    def test_observation_layout_and_velocity_clip(self):
        env = Walker2DEnv(torch.tensor([[9.81, 0.0]]), seed=0)
        env.reset()
        state = torch.arange(27, dtype=torch.float64)[None] / 10
        state[0, 9:18] = torch.linspace(-20, 20, 9, dtype=torch.float64)
        obs = env._observe(state)
        torch.testing.assert_close(obs[0, :8], state[0, 1:9].float())
        torch.testing.assert_close(obs[0, 8:], state[0, 9:18].clamp(-10, 10).float())

    def test_horizon(self):
        assert Walker2DEnv.horizon == 1000
        env = Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), seed=0, horizon=5)
        td = env.rollout(10, policy=lambda td: td.set(keys.ACTION, torch.zeros(2, 6)))
        assert td.shape == (2, 5)
        assert td[keys.NEXT, keys.TRUNCATED][:, -1].all()
        assert not td[keys.NEXT, keys.TRUNCATED][:, :-1].any()
        assert Walker2DEnv(WALKER2D.sample_uniform(2, seed=0)).horizon == 1000
        for bad in (0, -3, 2.5, True):
            with pytest.raises(ValueError, match=r"horizon must be a positive int"):
                Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), horizon=bad)

    def test_partial_reset_restarts_the_solver_state(self):
        env = Walker2DEnv(WALKER2D.sample_uniform(3, seed=0), seed=0)
        env.reset()
        for _ in range(20):
            _step(env, torch.full((3, 6), 0.3))
        before = env._state.clone()
        env.reset(TensorDict({keys.RESET: torch.tensor([[False], [True], [False]])}, [3]))
        assert torch.equal(env._state[[0, 2]], before[[0, 2]])
        # The reset row is a gymnasium start state, warm start included.
        row = env._state[1].numpy()
        gym_env = _gym_walker(float(env.factors[1, 0]), row[:9], row[9:18])
        assert np.array_equal(gym_env.data.qacc_warmstart, row[18:])

    def test_partial_reset_draws_as_a_full_reset(self):
        # Only the reset rows are simulated, but every row's noise is drawn: a row's start
        # state does not depend on which other rows reset with it.
        envs = [Walker2DEnv(WALKER2D.sample_uniform(3, seed=0), seed=5) for _ in range(2)]
        for env in envs:
            env.reset()
        envs[0].reset(TensorDict({keys.RESET: torch.tensor([[False], [True], [False]])}, [3]))
        envs[1].reset()
        assert torch.equal(envs[0]._state[1], envs[1]._state[1])

    def test_same_seed_same_rollout(self):
        tasks = WALKER2D.sample_uniform(4, seed=1)

        def run(seed):
            torch.manual_seed(0)
            return Walker2DEnv(tasks, seed=seed).rollout(30, break_when_any_done=False)

        a, b, c = run(2), run(2), run(3)
        assert (a == b).all()
        assert not torch.equal(a[keys.OBSERVATION], c[keys.OBSERVATION])

    @pytest.mark.parametrize("threads", [2, 3])
    def test_threads_do_not_change_the_rollout(self, threads):
        # 5 rows over 2 or 3 threads: unequal shares, resets included (random actions fall).
        def run(simulator_threads):
            env = Walker2DEnv(CORNER_FACTORS, seed=4, simulator_threads=simulator_threads)
            torch.manual_seed(0)
            return env, env.rollout(80, break_when_any_done=False)

        (_, serial), (env, threaded) = run(1), run(threads)
        assert bool(serial[keys.NEXT, keys.DONE].any())
        assert (serial == threaded).all()
        # Rows are split over their own models: each keeps its row's gravity.
        assert len(env._sim._worlds) == threads
        assert threaded.shape == (5, 80)

    def test_threaded_env_pickles(self):
        env = Walker2DEnv(WALKER2D.sample_uniform(4, seed=0), seed=0, simulator_threads=2)
        env.rollout(3)
        copy = pickle.loads(pickle.dumps(env))
        assert copy._sim.threads == 2
        assert copy.rollout(3).shape == (4, 3)


class TestBadInputs:
    @pytest.mark.parametrize("bad", [0, -1, 1.5, True])
    def test_bad_simulator_threads(self, bad):
        with pytest.raises(ValueError, match=r"threads must be a positive int"):
            Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), simulator_threads=bad)

    @pytest.mark.parametrize(("row", "name"), [([0.5, 0.0], "gravity"), ([9.8, 3.5], "v_goal")])
    def test_factor_outside_range_names_it(self, row, name):
        with pytest.raises(ValueError, match=rf"'{name}' = .* is outside"):
            Walker2DEnv(torch.tensor([row]))
        Walker2DEnv(TaskSet(WALKER2D, torch.tensor([row]), allow_extrapolation=True))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_non_finite_action(self, value):
        env = Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), seed=0)
        env.reset()
        state = env._state.clone()
        action = torch.zeros(2, 6)
        action[1, 4] = value
        with pytest.raises(ValueError, match=r"non-finite"):
            _step(env, action)
        assert torch.equal(env._state, state)

    @pytest.mark.parametrize("shape", [(2, 5), (2, 7), (2, 6, 1)])
    def test_wrong_action_shape(self, shape):
        env = Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), seed=0)
        env.reset()
        with pytest.raises(ValueError, match=r"action must have shape \(2, 6\)"):
            _step(env, torch.zeros(shape))

    def test_out_of_range_action(self):
        env = Walker2DEnv(WALKER2D.sample_uniform(2, seed=0), seed=0)
        env.reset()
        with pytest.raises(ValueError, match=r"actions must lie in \[-1.0, 1.0\]"):
            _step(env, torch.full((2, 6), 1.5))


class TestSpeculate:
    def test_recovers_both_factors(self):
        factors = torch.cat([CORNER_FACTORS, WALKER2D.sample_uniform(5, seed=2).factors])
        env = Walker2DEnv(factors, seed=0, horizon=100)
        torch.manual_seed(0)
        td = env.rollout(100, break_when_any_done=False)
        speculated = Walker2DEnv.speculate_factors(td)
        assert speculated.shape == (10, 2)
        assert speculated.dtype == torch.float32
        torch.testing.assert_close(speculated[:, 1], factors[:, 1], atol=0.05, rtol=0)
        # Random torques topple the walkers and the auto-resets start them in the air again:
        # free flight shows gravity.
        torch.testing.assert_close(speculated[:, 0], factors[:, 0], atol=0, rtol=0.01)

    def test_leading_dims_and_few_transitions(self):
        factors = WALKER2D.sample_uniform(6, seed=3).factors
        env = Walker2DEnv(factors, seed=1)
        torch.manual_seed(1)
        td = env.rollout(40, break_when_any_done=False).reshape(2, 3, 40)
        speculated = Walker2DEnv.speculate_factors(td[..., :8])
        assert speculated.shape == (2, 3, 2)
        expected = factors.reshape(2, 3, 2)
        torch.testing.assert_close(speculated[..., 1], expected[..., 1], atol=0.1, rtol=0)
        # The first steps of an episode are in the air, unless random torques spin a joint past
        # the observation's velocity clip at once: such a task shows no gravity (the default).
        gravity = speculated[..., 0]
        shown = gravity != 9.81
        assert shown.sum() >= 3
        torch.testing.assert_close(gravity[shown], expected[..., 0][shown], atol=0, rtol=0.01)

    def test_gravity_defaults_without_free_flight(self):
        env = Walker2DEnv(torch.tensor([[0.98, 1.0], [19.6, -1.0]]), seed=0)
        td = env.rollout(
            60, policy=lambda td: td.set(keys.ACTION, _standing_action(td[keys.OBSERVATION]))
        )
        assert td.shape == (2, 60)  # both stand throughout
        # Standing on the floor from step 40 on: no transition shows gravity.
        assert (Walker2DEnv.speculate_factors(td[:, 40:])[:, 0] == 9.81).all()
        assert not (Walker2DEnv.speculate_factors(td)[:, 0] == 9.81).any()


class TestGymnasiumId:
    def test_make_and_check(self):
        env = gymnasium.make("metadreamer_rl/Walker2D-v0", gravity=4.9, v_goal=-1.0)
        check_env(env.unwrapped, skip_render_check=True)
        obs, info = env.reset(seed=0)
        assert obs.shape == (17,)
        assert info == {"gravity": pytest.approx(4.9), "v_goal": -1.0}
        assert env.action_space.shape == (6,)
        _, reward, terminated, truncated, _ = env.step(np.zeros(6, dtype=np.float32))
        assert np.isfinite(reward)
        assert not terminated
        assert not truncated

    def test_defaults_and_bad_factor(self):
        env = gymnasium.make("metadreamer_rl/Walker2D-v0")
        _, info = env.reset(seed=0)
        assert info == {"gravity": pytest.approx(9.81), "v_goal": 0.0}
        with pytest.raises(ValueError, match=r"'v_goal' = .* is outside"):
            gymnasium.make("metadreamer_rl/Walker2D-v0", v_goal=4.0)
