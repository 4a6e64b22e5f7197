"""The batched Pick-Place meta-environment against Meta-World's own pick-place-v3."""

from __future__ import annotations

import math
import pickle
import threading
import warnings

import gymnasium
import metaworld
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from metaworld.policies import SawyerPickPlaceV3Policy
from metaworld.types import Task
from tensordict import TensorDict
from torchrl.envs.utils import check_env_specs, step_mdp

from metadreamer_rl import keys
from metadreamer_rl.families import ENV_CLASSES, get_env_class, make_meta_env
from metadreamer_rl.families.pick_place import PICK_PLACE, PickPlaceEnv
from metadreamer_rl.families.pick_place import simulator as sim
from metadreamer_rl.families.pick_place.start import check_reset_terminates, task_vector
from metadreamer_rl.families.single_task import register_gymnasium_envs
from metadreamer_rl.tasks import TaskSet

ENV_NAME = "pick-place-v3"
GOALS = torch.tensor([[-0.3], [0.0], [0.3]])
GOAL_YZ = (0.8, 0.2)
GOAL_SLOTS = slice(36, 39)


@pytest.fixture(scope="module")
def mt1():
    """Meta-World's MT1 benchmark for pick-place-v3: the public way to build its tasks."""
    return metaworld.MT1(ENV_NAME, seed=0)


def _reference(mt1, x_goal: float, object_xy=(0.0, 0.6)):
    """A separate Meta-World env with the given goal, goal hidden, built with its public API."""
    env = mt1.train_classes[ENV_NAME]()
    data = pickle.loads(mt1.train_tasks[0].data)
    data["rand_vec"] = np.array([*object_xy, 0.02, x_goal, *GOAL_YZ])
    data["partially_observable"] = True
    env.set_task(Task(env_name=ENV_NAME, data=pickle.dumps(data)))
    return env


def _scripted_actions(obs: torch.Tensor, goals: torch.Tensor) -> torch.Tensor:
    """Meta-World's scripted pick-place policy, told each row's goal (hidden from the obs)."""
    policy = SawyerPickPlaceV3Policy()
    rows = []
    for row, x_goal in zip(obs.double().numpy(), goals[:, 0].tolist(), strict=True):
        full = row.copy()
        full[GOAL_SLOTS] = [x_goal, *GOAL_YZ]
        with warnings.catch_warnings():  # it warns that its gains exceed the action range
            warnings.simplefilter("ignore", UserWarning)
            rows.append(np.clip(policy.get_action(full), -1.0, 1.0))
    return torch.tensor(np.stack(rows), dtype=torch.float32)


def _random_actions(batch: int, seed: int) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(batch, 4, generator=generator) * 2 - 1


def _step(env: PickPlaceEnv, action: torch.Tensor) -> TensorDict:
    return env.step(TensorDict({keys.ACTION: action}, batch_size=env.batch_size))[keys.NEXT]


def _scripted_rollout(env: PickPlaceEnv, steps: int) -> TensorDict:
    td = env.reset()
    out = []
    for _ in range(steps):
        td.set(keys.ACTION, _scripted_actions(td[keys.OBSERVATION], env.factors))
        td = env.step(td)
        out.append(td.clone())
        td = step_mdp(td)
    return torch.stack(out, dim=1)


class TestMatchesMetaWorld:
    @pytest.mark.parametrize("policy", ["scripted", "random"])
    def test_transitions_equal_reference(self, mt1, policy):
        env = PickPlaceEnv(GOALS, seed=0)
        refs = [_reference(mt1, x) for x in env.factors[:, 0].tolist()]
        td = env.reset()
        expected = np.stack([ref.reset()[0] for ref in refs])
        np.testing.assert_array_equal(env._state[:, : sim.OBSERVATION_DIM].numpy(), expected)
        max_obs, max_reward, placed = 0.0, 0.0, 0
        for t in range(80):
            if policy == "scripted":
                action = _scripted_actions(td[keys.OBSERVATION], env.factors)
            else:
                action = _random_actions(3, seed=t)
            out = _step(env, action)
            results = [ref.step(action[n].numpy()) for n, ref in enumerate(refs)]
            obs = np.stack([r[0] for r in results])
            reward = np.array([r[1] for r in results])
            assert not any(r[2] or r[3] for r in results)  # Meta-World's own flags stay off
            # The float64 state holds Meta-World's observation exactly.
            np.testing.assert_array_equal(env._state[:, : sim.OBSERVATION_DIM].numpy(), obs)
            max_obs = max(max_obs, float(np.abs(out[keys.OBSERVATION].numpy() - obs).max()))
            max_reward = max(
                max_reward, float(np.abs(out[keys.REWARD][:, 0].numpy() - reward).max())
            )
            placed += int((reward >= 10).sum())
            td = out
        assert max_obs < 1e-6
        assert max_reward < 1e-5
        if policy == "scripted":  # the placement reward was exercised for every goal
            assert placed > 3 * 10

    def test_random_object_start_equals_reference(self, mt1):
        env = PickPlaceEnv(GOALS, object_xy=None, seed=4)
        env.reset()
        objects = env._state[:, sim.OBJECT_START][:, :2].numpy()
        refs = [
            _reference(mt1, x, tuple(objects[n])) for n, x in enumerate(env.factors[:, 0].tolist())
        ]
        expected = np.stack([ref.reset()[0] for ref in refs])
        np.testing.assert_array_equal(env._state[:, :39].numpy(), expected)
        np.testing.assert_array_equal(expected[:, 4:6], objects)
        for t in range(50):
            action = _random_actions(3, seed=100 + t)
            out = _step(env, action)
            obs = np.stack([ref.step(action[n].numpy())[0] for n, ref in enumerate(refs)])
            np.testing.assert_array_equal(env._state[:, :39].numpy(), obs)
            assert np.abs(out[keys.OBSERVATION].numpy() - obs).max() < 1e-6

    def test_transition_is_a_function_of_its_inputs(self):
        env = PickPlaceEnv(GOALS, seed=0)
        td = env.reset()
        for t in range(30):
            td = step_mdp(env.step(td.set(keys.ACTION, _random_actions(3, seed=t))))
        state, action = env._state.clone(), _random_actions(3, seed=99)
        expected = _step(env, action)
        # Another env, whose instance has another history, with the rows in another order.
        other = PickPlaceEnv(GOALS[[2, 0, 1]], seed=1)
        other.reset()
        _step(other, _random_actions(3, seed=7))
        other._state = state[[2, 0, 1]].clone()
        got = _step(other, action[[2, 0, 1]])
        assert torch.equal(got[keys.OBSERVATION], expected[keys.OBSERVATION][[2, 0, 1]])
        assert torch.equal(got[keys.REWARD], expected[keys.REWARD][[2, 0, 1]])
        assert torch.equal(other._state, env._state[[2, 0, 1]])
        # Called twice on the same inputs, the transition gives the same output.
        first = env._transition(state, action, env.factors)
        assert torch.equal(env._transition(state, action, env.factors), first)

    def test_reward_comes_with_its_transition(self):
        env = PickPlaceEnv(GOALS, seed=0)
        env.reset()
        with pytest.raises(RuntimeError, match=r"call _transition first"):
            env._reward(env._state, torch.zeros(3, 4), env._state.clone(), env.factors)


class TestGoalHidden:
    def test_observations_do_not_depend_on_the_goal(self):
        goals = torch.tensor([[-0.3], [-0.1], [0.15], [0.3]])
        env = PickPlaceEnv(goals, seed=0)
        td = env.reset()
        start = td[keys.OBSERVATION]
        assert torch.equal(start, start[:1].expand(4, -1))
        # Same actions in every row: the goal changes only the reward, never the observation.
        observations, rewards = [start], []
        for t in range(40):
            out = _step(env, _random_actions(1, seed=t).expand(4, -1).clone())
            observations.append(out[keys.OBSERVATION])
            rewards.append(out[keys.REWARD])
        observations = torch.stack(observations)
        assert torch.equal(observations, observations[:, :1].expand(-1, 4, -1))
        assert not torch.equal(torch.stack(rewards)[:, 0], torch.stack(rewards)[:, 3])
        assert (observations[..., GOAL_SLOTS] == 0).all()
        # No slot ever holds the goal's x.
        assert not (observations == goals[:, 0].view(1, 4, 1)).any()

    def test_goal_slots_zero_under_scripted_policy(self):
        td = _scripted_rollout(PickPlaceEnv(GOALS, seed=0), 60)
        assert (td[keys.NEXT, keys.OBSERVATION][..., GOAL_SLOTS] == 0).all()


def _raises_within(fn, seconds: float) -> BaseException | None:
    """Runs ``fn`` in a daemon thread; fails if it has not returned within ``seconds``."""
    outcome: list[BaseException | None] = []

    def target():
        try:
            fn()
            outcome.append(None)
        except BaseException as error:  # handed back to the test thread
            outcome.append(error)

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(seconds)
    assert not thread.is_alive(), f"still running after {seconds} s: a reset hung"
    return outcome[0]


class TestResetCannotHang:
    def test_fixed_object_near_a_goal_rejected_at_construction(self):
        # Object at (0, 0.7), goal at (0.05, 0.8): 0.112 apart, under the 0.15 minimum.
        error = _raises_within(
            lambda: PickPlaceEnv(torch.tensor([[0.3], [0.05]]), object_xy=(0.0, 0.7)), 10
        )
        assert isinstance(error, ValueError)
        assert "task row 1" in str(error)
        assert "0.1118 from the goal" in str(error)

    def test_set_tasks_near_the_object_rejected(self):
        env = PickPlaceEnv(torch.tensor([[0.3], [-0.3]]), object_xy=(0.0, 0.7), seed=0)
        env.reset()
        error = _raises_within(lambda: env.set_tasks(torch.tensor([[0.3], [0.0]])), 10)
        assert isinstance(error, ValueError)
        assert "its reset would never return" in str(error)
        assert torch.equal(env.factors, torch.tensor([[0.3], [-0.3]]))
        env.reset()  # the old tasks still reset

    def test_simulator_reset_checks_before_metaworld_resets(self):
        instance = sim.make_instance()
        calls = []
        instance.reset = lambda *a, **k: calls.append(a)  # Meta-World's reset must not run
        bad = task_vector((0.0, 0.7), 0.0)
        error = _raises_within(lambda: sim.reset_state(instance, bad), 10)
        assert isinstance(error, ValueError)
        assert "its reset would never return" in str(error)
        assert calls == []

    def test_guard_agrees_with_metaworld_at_the_boundary(self):
        # 0.8 - 0.65 rounds to just over 0.15: Meta-World's loop ends, and the guard lets it.
        clear = task_vector((0.0, 0.65), 0.0)
        check_reset_terminates(clear)
        instance = sim.make_instance()
        assert _raises_within(lambda: sim.reset_state(instance, clear), 10) is None
        with pytest.raises(ValueError, match=r"lies 0\.1400 from the goal"):
            check_reset_terminates(task_vector((0.0, 0.66), 0.0))

    def test_random_object_starts_never_near_a_goal(self):
        goals = PICK_PLACE.sample_uniform(64, seed=0)
        env = PickPlaceEnv(goals, object_xy=None, seed=0)
        assert _raises_within(env.reset, 30) is None
        objects = env._state[:, 4:6]
        assert (objects[:, 1] <= 0.64).all()
        assert (objects[:, 0].abs() <= 0.1).all()
        assert len(torch.unique(objects[:, 0])) == 64

    def test_default_object_clear_of_every_physical_goal(self):
        for x_goal in np.linspace(-0.5, 0.5, 101):
            check_reset_terminates(task_vector((0.0, 0.6), float(x_goal)))


class TestEpisodes:
    @pytest.mark.parametrize("batch", [1, 3])
    def test_check_env_specs(self, batch):
        env = PickPlaceEnv(PICK_PLACE.sample_uniform(batch, seed=0), seed=0)
        check_env_specs(env, seed=0)
        assert env.observation_spec[keys.OBSERVATION].shape == (batch, 39)
        assert env.action_spec.shape == (batch, 4)
        assert env.state_spec[keys.FACTORS].shape == (batch, 1)
        assert env.horizon == 500

    def test_truncated_at_step_500_never_terminated(self):
        env = PickPlaceEnv(torch.tensor([[-0.2], [0.25]]), seed=0)
        torch.manual_seed(0)
        td = env.rollout(700, break_when_any_done=True)
        assert td.shape == (2, 500)
        nxt = td[keys.NEXT]
        assert not nxt[keys.TERMINATED].any()
        assert torch.equal(nxt[keys.DONE], nxt[keys.TRUNCATED])
        assert nxt[keys.TRUNCATED][:, -1].all()
        assert not nxt[keys.TRUNCATED][:, :-1].any()
        assert torch.equal(nxt[keys.STEP_COUNT][0, :, 0], torch.arange(1, 501))
        # Past Meta-World's own 500-step limit the env goes on after a reset.
        assert torch.equal(env.reset()[keys.STEP_COUNT], torch.zeros(2, 1, dtype=torch.int64))
        assert _step(env, torch.zeros(2, 4))[keys.STEP_COUNT].eq(1).all()

    def test_only_masked_rows_reset(self):
        goals = torch.tensor([[-0.3], [-0.1], [0.1], [0.3]])
        env = PickPlaceEnv(goals, object_xy=None, seed=1)
        twin = PickPlaceEnv(goals, object_xy=None, seed=1)
        start, _ = env.reset()[keys.OBSERVATION], twin.reset()
        for t in range(7):
            td = _step(env, _random_actions(4, seed=t))
            _step(twin, _random_actions(4, seed=t))
        before = env._state.clone()
        mask = torch.tensor([True, False, True, False])[:, None]
        out = env.reset(td.clone().set(keys.RESET, mask))
        assert torch.equal(out[keys.STEP_COUNT][:, 0], torch.tensor([0, 7, 0, 7]))
        keep = ~mask[:, 0]
        assert torch.equal(env._state[keep], before[keep])
        # Reset rows start afresh: resting object at a new start, the hand back at its start.
        fresh = out[keys.OBSERVATION][~keep]
        assert not torch.equal(fresh[:, 4:6], start[~keep, 4:6])
        torch.testing.assert_close(fresh[:, :3], start[~keep, :3])
        assert torch.equal(out[keys.OBSERVATION], env._observe(env._state))
        # Kept rows go on as in the twin that was never reset.
        action = _random_actions(4, seed=50)
        nxt, twin_nxt = _step(env, action), _step(twin, action)
        assert torch.equal(nxt[keys.OBSERVATION][keep], twin_nxt[keys.OBSERVATION][keep])
        assert torch.equal(nxt[keys.REWARD][keep], twin_nxt[keys.REWARD][keep])
        assert torch.equal(nxt[keys.STEP_COUNT][:, 0], torch.tensor([1, 8, 1, 8]))

    def test_step_before_reset_raises(self):
        env = PickPlaceEnv(GOALS, seed=0)
        with pytest.raises(RuntimeError, match=r"call reset\(\) before step\(\)"):
            _step(env, torch.zeros(3, 4))


class TestSeeds:
    def test_random_starts_follow_the_seed(self):
        a = PickPlaceEnv(GOALS, object_xy=None, seed=1).reset()[keys.OBSERVATION]
        b = PickPlaceEnv(GOALS, object_xy=None, seed=1).reset()[keys.OBSERVATION]
        c = PickPlaceEnv(GOALS, object_xy=None, seed=2).reset()[keys.OBSERVATION]
        assert torch.equal(a, b)
        assert not torch.equal(a[:, 4:6], c[:, 4:6])
        env = PickPlaceEnv(GOALS, object_xy=None, seed=5)
        env.set_seed(1)
        assert torch.equal(env.reset()[keys.OBSERVATION], a)
        assert not torch.equal(env.reset()[keys.OBSERVATION], a)

    def test_fixed_start_is_the_same_for_every_seed(self):
        a = PickPlaceEnv(GOALS, seed=1).reset()[keys.OBSERVATION]
        b = PickPlaceEnv(GOALS, seed=2).reset()[keys.OBSERVATION]
        assert torch.equal(a, b)
        torch.testing.assert_close(a[:, 4:7], torch.tensor([[0.0, 0.6, 0.02]]).expand(3, -1))

    def test_same_seeds_same_trajectories(self):
        def run(seed):
            torch.manual_seed(seed)
            return PickPlaceEnv(GOALS, object_xy=None, seed=3).rollout(20)

        assert (run(7) == run(7)).all()
        assert not torch.equal(
            run(7)[keys.NEXT, keys.OBSERVATION], run(8)[keys.NEXT, keys.OBSERVATION]
        )


class TestBadInputs:
    @pytest.mark.parametrize("x_goal", [-0.31, 0.4])
    def test_factor_outside_range_names_it(self, x_goal):
        with pytest.raises(ValueError, match=r"'x_goal' = .* is outside"):
            PickPlaceEnv(torch.tensor([[0.0], [x_goal]]))
        env = PickPlaceEnv(torch.tensor([[0.0], [x_goal]]), allow_extrapolation=True, seed=0)
        assert torch.isfinite(env.rollout(5)[keys.NEXT, keys.OBSERVATION]).all()
        with pytest.raises(ValueError, match=r"'x_goal' .* outside the physically valid"):
            PickPlaceEnv(torch.tensor([[0.6]]), allow_extrapolation=True)

    @pytest.mark.parametrize("value", [math.nan, math.inf])
    def test_non_finite_factor(self, value):
        with pytest.raises(ValueError, match=r"'x_goal' is not finite in row 1"):
            PickPlaceEnv(torch.tensor([[0.0], [value]]))

    @pytest.mark.parametrize("shape", [(2,), (2, 2), (1, 2, 1)])
    def test_wrong_factor_shape(self, shape):
        with pytest.raises(ValueError, match=r"factors must have shape \[B, 1\]"):
            PickPlaceEnv(torch.zeros(shape))

    def test_bad_object_start(self):
        with pytest.raises(ValueError, match=r"object_xy must lie in Meta-World's object box"):
            PickPlaceEnv(GOALS, object_xy=(0.0, 0.5))

    @pytest.mark.parametrize("shape", [(3,), (3, 3), (3, 4, 1), (2, 4)])
    def test_wrong_action_shape(self, shape):
        env = PickPlaceEnv(GOALS, seed=0)
        env.reset()
        with pytest.raises((ValueError, RuntimeError), match=r"action must have shape|batch_size"):
            env.step(TensorDict({keys.ACTION: torch.zeros(shape)}, batch_size=shape[:1]))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_non_finite_action_leaves_state_unchanged(self, value):
        env = PickPlaceEnv(GOALS, seed=0)
        env.reset()
        state = env._state.clone()
        action = torch.zeros(3, 4)
        action[1, 3] = value
        with pytest.raises(ValueError, match=r"non-finite"):
            _step(env, action)
        assert torch.equal(env._state, state)

    def test_out_of_range_action(self):
        env = PickPlaceEnv(GOALS, seed=0)
        env.reset()
        with pytest.raises(ValueError, match=r"actions must lie in \[-1.0, 1.0\]"):
            _step(env, torch.full((3, 4), 1.5))

    def test_missing_action(self):
        env = PickPlaceEnv(GOALS, seed=0)
        td = env.reset()
        with pytest.raises(KeyError, match=r"needs 'action'"):
            env.step(td)


class TestContract:
    def test_speculate_reads_the_goal_from_placements(self):
        env = PickPlaceEnv(GOALS, seed=0)
        td = _scripted_rollout(env, 70)
        estimate = PickPlaceEnv.speculate_factors(td)
        assert estimate.shape == (3, 1)
        assert ((estimate - env.factors).abs() < 0.05).all()
        # Leading dims, and NaN where nothing was placed (the first steps never place).
        stacked = PickPlaceEnv.speculate_factors(torch.stack([td[:, 50:], td[:, :20]]))
        assert stacked.shape == (2, 3, 1)
        assert torch.isnan(stacked[1]).all()
        torch.testing.assert_close(stacked[0], PickPlaceEnv.speculate_factors(td[:, 50:]))
        assert ((stacked[0] - env.factors).abs() < 0.05).all()

    def test_is_terminal_never(self):
        obs = torch.randn(2, 5, 39)
        assert PickPlaceEnv.is_terminal(obs).shape == (2, 5, 1)
        assert not PickPlaceEnv.is_terminal(obs).any()

    def test_no_physics_hooks(self):
        assert PickPlaceEnv.physics_prior() is None
        assert PickPlaceEnv.transition_model(4, 8) is None
        assert PickPlaceEnv.reward_model(4, 8) is None

    def test_registry_and_task_sets(self):
        assert get_env_class("pick_place") is PickPlaceEnv
        assert ENV_CLASSES["pick_place"].family is PICK_PLACE
        tasks = PICK_PLACE.grid([4])
        env = make_meta_env(tasks, seed=0)
        assert type(env) is PickPlaceEnv
        td = env.reset()
        assert torch.equal(td[keys.FACTORS], tasks.factors)
        assert torch.equal(td[keys.TASK_ID], tasks.task_ids)
        extrapolation = TaskSet(PICK_PLACE, torch.tensor([[0.45]]), allow_extrapolation=True)
        assert PickPlaceEnv(extrapolation, seed=0).allow_extrapolation

    def test_gymnasium_id(self):
        register_gymnasium_envs()
        env = gymnasium.make("metadreamer_rl/PickPlace-v0", x_goal=0.2)
        obs, info = env.reset(seed=0)
        assert obs.shape == (39,)
        assert info == {"x_goal": pytest.approx(0.2)}
        obs, reward, terminated, truncated, _ = env.step(np.zeros(4, dtype=np.float32))
        assert obs.shape == (39,)
        assert np.isfinite(reward)
        assert not terminated
        assert not truncated
        with warnings.catch_warnings():  # it warns that the observation box is unbounded
            warnings.simplefilter("ignore", UserWarning)
            check_env(env.unwrapped, skip_render_check=True)
