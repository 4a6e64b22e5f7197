"""Behaviour every batched meta-environment shares, checked on each family's env."""

from __future__ import annotations

import math

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.collectors import Collector
from torchrl.envs.utils import check_env_specs, step_mdp

from metadreamer_rl import keys
from metadreamer_rl.families import (
    ENV_CLASSES,
    CartPoleEnv,
    MetaEnv,
    Navigation2DEnv,
    Walker2DEnv,
    get_env_class,
    get_family,
    make_meta_env,
    register_family,
)
from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.families.walker2d import WALKER2D
from metadreamer_rl.tasks import TaskSet, make_splits

# (env class, constructor kwargs): every test below runs on each.
ENV_CASES = [
    pytest.param(Navigation2DEnv, {}, id="navigation2d"),
    pytest.param(Navigation2DEnv, {"init_noise": 0.5}, id="navigation2d-noisy"),
    pytest.param(CartPoleEnv, {}, id="cartpole"),
    pytest.param(CartPoleEnv, {"categorical_action_encoding": True}, id="cartpole-categorical"),
    # The paper's other families end at 100 steps, the horizon these tests assume.
    pytest.param(Walker2DEnv, {"horizon": 100}, id="walker2d"),
]


def _make_env(env_class: type[MetaEnv], kwargs: dict, batch: int, seed: int = 0) -> MetaEnv:
    return env_class(env_class.family.sample_uniform(batch, seed=seed), seed=seed, **kwargs)


def _action_td(env: MetaEnv, action: torch.Tensor) -> TensorDict:
    return TensorDict({keys.ACTION: action}, batch_size=env.batch_size)


def _valid_action(env: MetaEnv) -> torch.Tensor:
    """A fixed valid action for the whole batch (push right / move to +x)."""
    B = env.batch_size[0]
    if isinstance(env, CartPoleEnv):
        if env.categorical_action_encoding:
            return torch.ones(B, dtype=torch.int64)
        return torch.tensor([[0, 1]]).expand(B, 2).clone()
    if isinstance(env, Walker2DEnv):
        return torch.tensor([[0.5, -0.25, 0.1, -0.5, 0.25, 0.0]]).expand(B, 6).clone()
    return torch.tensor([[0.5, -0.25]]).expand(B, 2).clone()


def _keep_alive_action(env: MetaEnv, obs: torch.Tensor) -> torch.Tensor:
    """An action that never ends an episode early (a balancing or standing controller)."""
    if isinstance(env, Walker2DEnv):  # holds every joint near zero: in-range walkers stay up
        return (-obs[..., 2:8] - 0.1 * obs[..., 11:17]).clamp(-1, 1)
    if not isinstance(env, CartPoleEnv):
        return torch.rand(env.action_spec.shape) * 2 - 1
    x, x_dot, theta, theta_dot = obs.unbind(-1)
    index = (10 * theta + theta_dot + 0.1 * x + 0.5 * x_dot > 0).long()
    return index if env.categorical_action_encoding else torch.nn.functional.one_hot(index, 2)


def _start_offset(env: MetaEnv, obs: torch.Tensor) -> torch.Tensor:
    """Start observations minus the family's noise-free start (the walker stands at 1.25 m)."""
    if isinstance(env, Walker2DEnv):
        return obs - torch.eye(env.state_dim)[0] * 1.25
    return obs


def _rollout(env: MetaEnv, steps: int, policy_seed: int) -> TensorDict:
    torch.manual_seed(policy_seed)
    return env.rollout(steps, break_when_any_done=False)


def _assert_in_specs(env: MetaEnv, td: TensorDict) -> None:
    """Every output of a step is finite and inside its spec."""
    nxt = td[keys.NEXT]
    for key in env.observation_spec.keys(True, True):
        assert env.observation_spec[key].is_in(nxt[key]), key
    assert torch.isfinite(nxt[keys.OBSERVATION]).all()
    assert env.reward_spec.is_in(nxt[keys.REWARD])
    assert torch.isfinite(nxt[keys.REWARD]).all()
    for key in env.done_spec.keys(True, True):
        assert env.done_spec[key].is_in(nxt[key]), key


class TestSpecs:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("batch", [1, 3, 16])
    def test_check_env_specs(self, env_class, kwargs, batch):
        env = _make_env(env_class, kwargs, batch)
        check_env_specs(env, seed=0)
        assert env.batch_size == (batch,)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_spec_shapes(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 5)
        spec = env.observation_spec
        # The ground truth is the env's state, not an observation: a pipeline that feeds a
        # policy every observation key cannot see the task.
        assert env.observation_keys == [keys.OBSERVATION, keys.STEP_COUNT]
        assert sorted(env.state_keys) == [keys.FACTORS, keys.TASK_ID]
        assert spec[keys.OBSERVATION].shape == (5, env_class.state_dim)
        assert env.state_spec[keys.FACTORS].shape == (5, env_class.family.num_factors)
        assert env.state_spec[keys.TASK_ID].shape == (5,)
        assert spec[keys.STEP_COUNT].shape == (5, 1)
        assert env.reward_spec.shape == (5, 1)
        assert set(env.done_spec.keys()) == {keys.DONE, keys.TERMINATED, keys.TRUNCATED}

    def test_registry(self):
        # The test families of own_families.py may be registered too; these are the package's.
        built_in = {n for n, c in ENV_CLASSES.items() if c.__module__.startswith("metadreamer_rl.")}
        assert built_in == {
            "navigation2d",
            "cartpole",
            "highway_merge_v0",
            "highway_merge_v1",
            "walker2d",
            "pick_place",
            "point_robot",
        }
        assert get_env_class("navigation2d") is Navigation2DEnv
        assert get_env_class("cartpole") is CartPoleEnv
        assert get_family("cartpole") is CARTPOLE
        assert get_family("navigation2d") is NAVIGATION2D
        with pytest.raises(KeyError, match=r"unknown task family 'ant'; known: \['cartpole'"):
            get_env_class("ant")

    @pytest.mark.parametrize("family", [NAVIGATION2D, CARTPOLE, WALKER2D], ids=lambda f: f.name)
    def test_make_meta_env(self, family):
        tasks = family.grid([2, 3])
        env = make_meta_env(tasks, seed=0)
        assert type(env) is get_env_class(family.name)
        assert env.batch_size == (6,)
        assert torch.equal(env.factors, tasks.factors)


class TestOutputs:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_factors_and_task_ids_in_every_tensordict(self, env_class, kwargs):
        tasks = make_splits(env_class.family, train_grid=[2, 2], seed=0).interpolation[:5]
        env = env_class(tasks, seed=0, **kwargs)
        td = env.reset()
        for out in (td, step_mdp(env.rand_step(td))):  # reset writes it, step_mdp carries it
            assert torch.equal(out[keys.FACTORS], tasks.factors)
            assert torch.equal(out[keys.TASK_ID], tasks.task_ids)
            assert out[keys.FACTORS].shape == (5, 2)
            assert out[keys.TASK_ID].shape == (5,)
        # Interpolation ids start after the 4 training tasks.
        assert torch.equal(td[keys.TASK_ID], torch.arange(4, 9))
        rollout = _rollout(env, 12, policy_seed=0)
        assert torch.equal(rollout[keys.FACTORS], tasks.factors[:, None].expand(-1, 12, -1))
        assert torch.equal(rollout[keys.TASK_ID], tasks.task_ids[:, None].expand(-1, 12))
        assert keys.FACTORS not in rollout[keys.NEXT]
        assert torch.equal(env.factors, tasks.factors)
        assert torch.equal(env.task_ids, tasks.task_ids)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_observation_holds_no_factors(self, env_class, kwargs):
        family = env_class.family
        a = env_class(family.grid([2, 2]), seed=3, **kwargs)
        b = env_class(family.grid([2, 2])[[3, 2, 1, 0]], seed=3, **kwargs)
        obs_a, obs_b = a.reset()[keys.OBSERVATION], b.reset()[keys.OBSERVATION]
        assert obs_a.shape == (4, env_class.state_dim)
        # Same seed, different tasks: the start observations are the same.
        assert torch.equal(obs_a, obs_b)
        assert not torch.equal(a.factors, b.factors)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_raw_factor_tensor_and_task_ids(self, env_class, kwargs):
        factors = env_class.family.grid([2, 2]).factors
        env = env_class(factors, task_ids=torch.tensor([10, 20, 30, 40]), seed=0, **kwargs)
        assert torch.equal(env.reset()[keys.TASK_ID], torch.tensor([10, 20, 30, 40]))
        default = env_class(factors, seed=0, **kwargs)
        assert torch.equal(default.reset()[keys.TASK_ID], torch.arange(4))
        with pytest.raises(ValueError, match=r"task_ids must have shape \[4\]"):
            env_class(factors, task_ids=torch.arange(3), **kwargs)


class TestHorizon:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_truncated_at_step_100(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 6)
        torch.manual_seed(0)
        td = env.reset()
        for t in range(1, 101):
            td = env.step(td.set(keys.ACTION, _keep_alive_action(env, td[keys.OBSERVATION])))
            out = td[keys.NEXT]
            assert torch.equal(out[keys.STEP_COUNT], torch.full((6, 1), t))
            assert not out[keys.TERMINATED].any()
            assert torch.equal(out[keys.TRUNCATED], torch.full((6, 1), t == 100))
            assert torch.equal(out[keys.DONE], out[keys.TRUNCATED])
            td = step_mdp(td)
        # After a reset the count starts again.
        assert torch.equal(env.reset()[keys.STEP_COUNT], torch.zeros(6, 1, dtype=torch.int64))

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_rollout_stops_at_horizon(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 3)
        torch.manual_seed(0)
        td = env.rollout(
            300,
            policy=lambda td: td.set(keys.ACTION, _keep_alive_action(env, td[keys.OBSERVATION])),
        )
        assert td.shape == (3, 100)
        assert td[keys.NEXT, keys.TRUNCATED][:, -1].all()

    @pytest.mark.parametrize("max_steps", [0, -1, 2.5])
    def test_a_rollout_of_no_steps_is_named(self, max_steps):
        # Once "list_of_tensordicts cannot be empty", from inside TorchRL.
        env = _make_env(Navigation2DEnv, {}, 2)
        message = rf"max_steps must be a positive integer \(1 or more\), got {max_steps}"
        with pytest.raises(ValueError, match=message):
            env.rollout(max_steps)

    @pytest.mark.parametrize("horizon", [-1, 0, 2.5])
    def test_a_subclass_with_a_bad_horizon_is_refused_by_name(self, horizon):
        # horizon = -1 once ran, truncating every episode at step 1.
        bad = type("BadHorizonEnv", (Navigation2DEnv,), {"horizon": horizon})
        message = rf"BadHorizonEnv.horizon must be a positive integer \(1 or more\), got {horizon}"
        with pytest.raises(ValueError, match=message):
            bad(NAVIGATION2D.grid([2, 1]))
        with pytest.raises(ValueError, match=message):
            register_family(bad)


class TestPartialReset:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_only_masked_rows_reset(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 5, seed=1)
        td = env.reset()
        start = td[keys.OBSERVATION].clone()
        for _ in range(7):
            td = step_mdp(env.step(td.set(keys.ACTION, _valid_action(env))))
        before = td[keys.OBSERVATION].clone()
        mask = torch.tensor([True, False, True, False, False])[:, None]
        out = env.reset(td.clone().set(keys.RESET, mask))
        obs, count = out[keys.OBSERVATION], out[keys.STEP_COUNT][:, 0]
        assert torch.equal(count, torch.tensor([0, 7, 0, 7, 7]))
        keep = ~mask[:, 0]
        assert torch.equal(obs[keep], before[keep])
        assert not torch.equal(obs[~keep], before[~keep])
        # Reset rows start afresh: inside the start distribution.
        start_bound = {CartPoleEnv: 0.05, Walker2DEnv: 5e-3 + 1e-7}.get(
            env_class, kwargs.get("init_noise", 0.0)
        )
        assert (_start_offset(env, obs[~keep]).abs() <= start_bound).all()
        if start_bound > 0:
            assert not torch.equal(obs[~keep], start[~keep])
        # The env's own state agrees with what reset returned, row by row.
        assert torch.equal(env._observe(env._state), obs)
        # The kept rows go on with their own count and state, as in a twin env never reset.
        twin = _make_env(env_class, kwargs, 5, seed=1)
        twin_td = twin.reset()
        for _ in range(8):
            twin_td = step_mdp(twin.step(twin_td.set(keys.ACTION, _valid_action(twin))))
        nxt = env.step(out.set(keys.ACTION, _valid_action(env)))[keys.NEXT]
        assert torch.equal(nxt[keys.STEP_COUNT][:, 0], torch.tensor([1, 8, 1, 8, 8]))
        assert torch.equal(nxt[keys.OBSERVATION][keep], twin_td[keys.OBSERVATION][keep])
        assert not torch.equal(nxt[keys.OBSERVATION][~keep], twin_td[keys.OBSERVATION][~keep])

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_full_reset_without_mask(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 4)
        td = env.reset()
        for _ in range(3):
            td = step_mdp(env.step(td.set(keys.ACTION, _valid_action(env))))
        out = env.reset()
        assert torch.equal(out[keys.STEP_COUNT], torch.zeros(4, 1, dtype=torch.int64))
        assert not out[keys.DONE].any()


class TestSetTasks:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_set_tasks_changes_factors(self, env_class, kwargs):
        splits = make_splits(env_class.family, train_grid=[2, 2], num_interpolation=4, seed=0)
        env = env_class(splits.train, seed=0, **kwargs)
        env.reset()
        env.set_tasks(splits.interpolation)
        td = env.reset()
        assert torch.equal(td[keys.FACTORS], splits.interpolation.factors)
        assert torch.equal(td[keys.TASK_ID], splits.interpolation.task_ids)
        assert torch.equal(step_mdp(env.rand_step(td))[keys.FACTORS], splits.interpolation.factors)
        # An extrapolation TaskSet carries its permission with it.
        env.set_tasks(splits.extrapolation[:4])
        assert env.allow_extrapolation
        assert torch.equal(env.reset()[keys.FACTORS], splits.extrapolation.factors[:4])
        # Raw factors, with explicit ids.
        raw = env_class.family.grid([2, 2]).factors
        env.set_tasks(raw, task_ids=torch.tensor([5, 6, 7, 8]))
        assert not env.allow_extrapolation
        td = env.reset()
        assert torch.equal(td[keys.FACTORS], raw)
        assert torch.equal(td[keys.TASK_ID], torch.tensor([5, 6, 7, 8]))

    def test_set_tasks_changes_rewards(self):
        env = Navigation2DEnv(torch.tensor([[1.0, 0.0]]), seed=0)
        env.reset()
        before = env.step(_action_td(env, torch.zeros(1, 2)))[keys.NEXT, keys.REWARD]
        env.set_tasks(torch.tensor([[0.0, 2.0]]))
        after = env.step(_action_td(env, torch.zeros(1, 2)))[keys.NEXT, keys.REWARD]
        assert before.item() == pytest.approx(-1.0)
        assert after.item() == pytest.approx(-2.0)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("num", [3, 5])
    def test_set_tasks_batch_mismatch_raises(self, env_class, kwargs, num):
        env = _make_env(env_class, kwargs, 4)
        with pytest.raises(ValueError, match=rf"got {num} tasks for an env of batch size 4"):
            env.set_tasks(env_class.family.sample_uniform(num, seed=0))
        with pytest.raises(ValueError, match=rf"got {num} tasks for an env of batch size 4"):
            env.set_tasks(env_class.family.sample_uniform(num, seed=0).factors)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_wrong_family_raises(self, env_class, kwargs):
        other = CARTPOLE if env_class is Navigation2DEnv else NAVIGATION2D
        tasks = other.grid([2, 2])
        with pytest.raises(
            ValueError, match=rf"needs '{env_class.family.name}' tasks, got '{other.name}'"
        ):
            env_class(tasks, **kwargs)
        env = _make_env(env_class, kwargs, 4)
        with pytest.raises(ValueError, match=rf"needs '{env_class.family.name}' tasks"):
            env.set_tasks(tasks)


class TestBadFactors:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_no_tasks_is_named(self, env_class, kwargs):
        empty = env_class.family.grid([2, 2])[:0]
        for tasks in (empty, empty.factors):
            with pytest.raises(ValueError, match="needs at least one task, got none"):
                env_class(tasks, **kwargs)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("k", [0, 1])
    @pytest.mark.parametrize("side", [-1, 1])
    def test_outside_range(self, env_class, kwargs, k, side):
        family = env_class.family
        factor = family.factors[k]
        factors = family.grid([2, 2]).factors.clone()
        # Outside the training range, halfway to the physical limit (or 10% of the width).
        if side > 0:
            factors[1, k] = factor.high + min(
                0.1 * factor.width, (factor.physical_high - factor.high) / 2
            )
        else:
            factors[1, k] = factor.low - min(
                0.1 * factor.width, (factor.low - factor.physical_low) / 2
            )
        with pytest.raises(ValueError, match=rf"'{factor.name}' = .* is outside"):
            env_class(factors, **kwargs)
        env = env_class(factors, allow_extrapolation=True, seed=0, **kwargs)
        td = _rollout(env, 10, policy_seed=0)
        assert torch.equal(td[keys.FACTORS][:, 0], factors)
        assert torch.isfinite(td[keys.NEXT, keys.OBSERVATION]).all()
        # Still bounded by the physical range.
        factors[1, k] = factor.physical_high * 1.5 + 1 if side > 0 else factor.physical_low - 1
        with pytest.raises(ValueError, match=rf"'{factor.name}' .* outside the physically valid"):
            env_class(factors, allow_extrapolation=True, **kwargs)
        with pytest.raises(ValueError, match=rf"'{factor.name}' .* outside the physically valid"):
            env.set_tasks(factors, allow_extrapolation=True)
        with pytest.raises(ValueError, match=rf"'{factor.name}' = .* is outside"):
            _make_env(env_class, kwargs, 4).set_tasks(factors)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_extrapolation_split_works(self, env_class, kwargs):
        tasks = make_splits(
            env_class.family, train_grid=[2, 2], num_extrapolation=8, seed=0
        ).extrapolation
        env = env_class(tasks, seed=0, **kwargs)
        assert env.allow_extrapolation
        check_env_specs(env, seed=0)
        td = _rollout(env, 20, policy_seed=0)
        assert torch.isfinite(td[keys.NEXT, keys.OBSERVATION]).all()
        assert torch.equal(td[keys.FACTORS][:, 0], tasks.factors)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("shape", [(2,), (4, 3), (4, 1), (1, 4, 2)])
    def test_wrong_shape(self, env_class, kwargs, shape):
        with pytest.raises(ValueError, match=r"factors must have shape \[B, 2\]"):
            env_class(torch.ones(shape), **kwargs)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("value", [math.nan, math.inf])
    def test_non_finite(self, env_class, kwargs, value):
        family = env_class.family
        factors = family.grid([2, 2]).factors.clone()
        factors[3, 1] = value
        name = family.factors[1].name
        with pytest.raises(ValueError, match=rf"'{name}' is not finite in row 3"):
            env_class(factors, **kwargs)
        with pytest.raises(ValueError, match=rf"'{name}' is not finite"):
            env_class(factors, allow_extrapolation=True, **kwargs)
        with pytest.raises(ValueError, match=rf"'{name}' is not finite"):
            _make_env(env_class, kwargs, 4).set_tasks(factors)


class TestBadActions:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_missing_action_key(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 3)
        td = env.reset()
        with pytest.raises(KeyError, match=r"needs 'action' in the input tensordict"):
            env.step(td)

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    @pytest.mark.parametrize("batch", [2, 4])
    def test_action_batch_mismatch(self, env_class, kwargs, batch):
        env = _make_env(env_class, kwargs, 3)
        env.reset()
        action = _make_env(env_class, kwargs, batch).action_spec.rand()
        with pytest.raises(RuntimeError, match=r"shape==env.batch_size"):
            env.step(TensorDict({keys.ACTION: action}, batch_size=[batch]))

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_action_wrong_shape(self, env_class, kwargs):
        env = _make_env(env_class, kwargs, 3)
        env.reset()
        good = env.action_spec.rand()
        for bad in (good[..., None], torch.cat([good[:, None], good[:, None]], -1)):
            with pytest.raises(ValueError, match=r"action must have shape"):
                env.step(_action_td(env, bad))

    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_non_finite_continuous_action(self, value):
        env = _make_env(Navigation2DEnv, {}, 3)
        env.reset()
        action = torch.zeros(3, 2)
        action[1, 0] = value
        with pytest.raises(ValueError, match=r"non-finite"):
            env.step(_action_td(env, action))

    @pytest.mark.parametrize("value", [1.5, -1.5, 1 + 2e-5, -3.0])
    def test_out_of_range_continuous_action(self, value):
        env = _make_env(Navigation2DEnv, {}, 3)
        env.reset()
        action = torch.zeros(3, 2)
        action[2, 1] = value
        with pytest.raises(ValueError, match=r"actions must lie in \[-1.0, 1.0\]"):
            env.step(_action_td(env, action))

    @pytest.mark.parametrize(
        "row", [[1, 1], [0, 0], [2, -1], [0.5, 0.5], [math.nan, 1.0], [1.0, 1e-3]]
    )
    def test_not_one_hot(self, row):
        env = _make_env(CartPoleEnv, {}, 3)
        env.reset()
        action = torch.tensor([[1.0, 0.0], row, [0.0, 1.0]])
        with pytest.raises(ValueError, match=r"action row 1 is not one-hot"):
            env.step(_action_td(env, action))
        if all(float(v).is_integer() for v in row):
            with pytest.raises(ValueError, match=r"action row 1 is not one-hot"):
                env.step(_action_td(env, action.long()))

    @pytest.mark.parametrize("value", [2, -1, 0.5, math.nan])
    def test_categorical_out_of_range(self, value):
        env = _make_env(CartPoleEnv, {"categorical_action_encoding": True}, 3)
        env.reset()
        action = torch.tensor([0.0, value, 1.0])
        if float(value).is_integer():
            action = action.long()
        with pytest.raises(ValueError, match=r"actions must be integers in \[0, 2\)"):
            env.step(_action_td(env, action))

    def test_bad_action_leaves_state_unchanged(self):
        env = _make_env(Navigation2DEnv, {"init_noise": 1.0}, 3)
        td = env.reset()
        with pytest.raises(ValueError, match=r"actions must lie in"):
            env.step(_action_td(env, torch.full((3, 2), 2.0)))
        assert torch.equal(env._state, td[keys.OBSERVATION])
        nxt = env.step(_action_td(env, torch.zeros(3, 2)))[keys.NEXT]
        assert torch.equal(nxt[keys.STEP_COUNT], torch.ones(3, 1, dtype=torch.int64))


class TestSeeding:
    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_same_seeds_same_trajectories(self, env_class, kwargs):
        a = _rollout(_make_env(env_class, kwargs, 4, seed=3), 30, policy_seed=7)
        b = _rollout(_make_env(env_class, kwargs, 4, seed=3), 30, policy_seed=7)
        assert (a == b).all()

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_different_policy_seed_different_trajectories(self, env_class, kwargs):
        a = _rollout(_make_env(env_class, kwargs, 4, seed=3), 30, policy_seed=7)
        b = _rollout(_make_env(env_class, kwargs, 4, seed=3), 30, policy_seed=8)
        assert not torch.equal(a[keys.ACTION], b[keys.ACTION])
        assert not torch.equal(a[keys.NEXT, keys.OBSERVATION], b[keys.NEXT, keys.OBSERVATION])

    @pytest.mark.parametrize(
        ("env_class", "kwargs"),
        [case for case in ENV_CASES if case.id != "navigation2d"],
    )
    def test_env_seed_sets_start_states(self, env_class, kwargs):
        tasks = env_class.family.sample_uniform(4, seed=0)
        a = env_class(tasks, seed=1, **kwargs).reset()[keys.OBSERVATION]
        b = env_class(tasks, seed=1, **kwargs).reset()[keys.OBSERVATION]
        c = env_class(tasks, seed=2, **kwargs).reset()[keys.OBSERVATION]
        assert torch.equal(a, b)
        assert not torch.equal(a, c)
        # set_seed restarts the start-state stream.
        env = env_class(tasks, seed=5, **kwargs)
        env.set_seed(1)
        assert torch.equal(env.reset()[keys.OBSERVATION], a)
        # Successive resets draw new start states.
        assert not torch.equal(env.reset()[keys.OBSERVATION], a)

    def test_navigation_starts_at_origin_for_any_seed(self):
        tasks = NAVIGATION2D.sample_uniform(4, seed=0)
        for seed in (0, 1):
            assert torch.equal(
                Navigation2DEnv(tasks, seed=seed).reset()[keys.OBSERVATION], torch.zeros(4, 2)
            )

    @pytest.mark.parametrize(("env_class", "kwargs"), ENV_CASES)
    def test_unseeded_env_follows_global_seed(self, env_class, kwargs):
        tasks = env_class.family.sample_uniform(4, seed=0)

        def run():
            torch.manual_seed(11)
            env = env_class(tasks, **kwargs)
            td = env.rollout(10, break_when_any_done=False)
            return td, torch.rand(3)

        (a, after_a), (b, after_b) = run(), run()
        # Building an env must not re-seed torch's global RNG non-deterministically.
        assert torch.equal(after_a, after_b)
        assert (a == b).all()


class TestProperties:
    @settings(max_examples=40, deadline=None)
    @given(data=st.data())
    def test_navigation_outputs_finite_and_in_spec(self, data):
        goal = [data.draw(st.floats(f.low, f.high)) for f in NAVIGATION2D.factors]
        noise = data.draw(st.floats(0.0, 4.0))
        env = Navigation2DEnv(torch.tensor([goal, goal]), init_noise=noise, seed=0)
        td = env.reset()
        unit = st.floats(-1.0, 1.0)
        for _ in range(data.draw(st.integers(1, 8))):
            action = torch.tensor([[data.draw(unit), data.draw(unit)] for _ in range(2)])
            td = env.step(td.set(keys.ACTION, action))
            _assert_in_specs(env, td)
            position = td[keys.NEXT, keys.OBSERVATION]
            expected = -torch.linalg.vector_norm(
                position - torch.tensor(goal), dim=-1, keepdim=True
            )
            torch.testing.assert_close(td[keys.NEXT, keys.REWARD], expected)
            td = step_mdp(td)

    @settings(max_examples=40, deadline=None)
    @given(data=st.data())
    def test_cartpole_outputs_finite_and_in_spec(self, data):
        factors = [
            [data.draw(st.floats(f.low, f.high)) for f in CARTPOLE.factors] for _ in range(3)
        ]
        categorical = data.draw(st.booleans())
        env = CartPoleEnv(
            torch.tensor(factors),
            seed=data.draw(st.integers(0, 2**31 - 1)),
            categorical_action_encoding=categorical,
        )
        td = env.reset()
        for _ in range(data.draw(st.integers(1, 30))):
            index = torch.tensor(data.draw(st.lists(st.integers(0, 1), min_size=3, max_size=3)))
            action = index if categorical else torch.nn.functional.one_hot(index, 2)
            td = env.step(td.set(keys.ACTION, action))
            _assert_in_specs(env, td)
            reward = td[keys.NEXT, keys.REWARD]
            assert ((reward > 1) & (reward <= 2)).all()
            td = step_mdp(td)

    @settings(max_examples=30, deadline=None)
    @given(data=st.data())
    def test_extrapolation_factors_outputs_finite(self, data):
        env_class = data.draw(st.sampled_from([Navigation2DEnv, CartPoleEnv]))
        family = env_class.family
        factors = [[data.draw(st.floats(f.physical_low, f.physical_high)) for f in family.factors]]
        env = env_class(TaskSet(family, torch.tensor(factors), allow_extrapolation=True), seed=0)
        td = env.reset()
        for _ in range(10):
            td = env.rand_step(td)
            _assert_in_specs(env, td)
            td = step_mdp(td)


@pytest.mark.parametrize("family", ["navigation2d", "cartpole"])
def test_a_torchrl_collector_leaves_the_tasks_alone(family):
    # Regression: Collector.reset() zeroes its buffers in place; the env once handed out its own
    # factor tensor, so a reset collector overwrote every task (and the TaskSet) with zeros.
    tasks = get_family(family).grid([2, 2])
    before = tasks.factors.clone()
    env = make_meta_env(tasks, seed=0)
    collector = Collector(env, None, frames_per_batch=4 * 10, total_frames=4 * 30)
    for batch in collector:
        torch.testing.assert_close(batch["factors"][:, 0], before)
        collector.reset()
    collector.shutdown()
    torch.testing.assert_close(env.factors, before)
    torch.testing.assert_close(tasks.factors, before)
