"""Highway-Merging v0/v1: the family contract (specs, errors, reward terms, rear models, factor
speculation). The two backends are compared in test_highway_merge_fidelity.py."""

from __future__ import annotations

import gymnasium
import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from tensordict import TensorDict
from torchrl.envs.utils import RandomPolicy, check_env_specs, step_mdp

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderConfig, EncoderDecoderTrainer
from metadreamer_rl.data import collect_transitions
from metadreamer_rl.families import Navigation2DEnv
from metadreamer_rl.families.highway_merge import (
    HIGHWAY_MERGE_V0,
    HIGHWAY_MERGE_V1,
    SCENARIO,
    HighwayMergeV0Env,
    HighwayMergeV1Env,
)
from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.defaults import V0_EXPLORATION_ACTION_WEIGHTS
from metadreamer_rl.families.highway_merge.dynamics import desired_gap, hidas_rear_acceleration
from metadreamer_rl.families.highway_merge.information import RULES
from metadreamer_rl.families.highway_merge.layout import ACTION_NAMES, normalise
from metadreamer_rl.families.highway_merge.observation import neighbours
from metadreamer_rl.families.highway_merge.outcomes import (
    box_points,
    merge_outcomes,
    outcome_tables,
    render_outcomes,
)
from metadreamer_rl.families.highway_merge.reference import (
    REFERENCE_ID,
    make_reference_torchrl_env,
)
from metadreamer_rl.families.highway_merge.reward import reward_terms
from metadreamer_rl.families.highway_merge.speculate import rear_samples
from metadreamer_rl.families.highway_merge.task import MPH
from metadreamer_rl.tasks import TaskSet

VERSIONS = [
    pytest.param(HighwayMergeV0Env, "v0", id="v0"),
    pytest.param(HighwayMergeV1Env, "v1", id="v1"),
]


def _step(env, action: torch.Tensor) -> TensorDict:
    return env.step(TensorDict({keys.ACTION: action}, batch_size=env.batch_size))[keys.NEXT]


def _one_hot(index: torch.Tensor) -> torch.Tensor:
    return torch.nn.functional.one_hot(index, 5)


def _state_with(env, **fields) -> None:
    """Overwrites named fields of every row of the env's simulator state."""
    st_ = sim.unpack(env._state.clone())
    for name, value in fields.items():
        st_[name] = torch.as_tensor(value, dtype=st_[name].dtype).expand_as(st_[name]).clone()
    env._state = sim.pack(st_)


def _policy(generator: torch.Generator, rows: int, t: int) -> torch.Tensor:
    """Random actions; half the rows try to merge at once, so merges and rear models occur."""
    action = torch.randint(5, (rows,), generator=generator)
    eager = torch.arange(rows) % 2 == 0
    return torch.where(eager & (t == 0), 1, action)


class TestSpecsAndErrors:
    @pytest.mark.parametrize("categorical", [False, True])
    @pytest.mark.parametrize(("env_cls", "version"), VERSIONS)
    def test_check_env_specs_batched(self, env_cls, version, categorical):
        env = env_cls(
            env_cls.family.sample_uniform(4, seed=0),
            seed=0,
            categorical_action_encoding=categorical,
        )
        check_env_specs(env)
        assert env.observation_spec[keys.OBSERVATION].shape == (4, env_cls.state_dim)
        assert env_cls.state_dim == 20
        assert env_cls.action_dim == 5
        assert env._state.shape == (4, sim.STATE_DIM)

    @pytest.mark.parametrize(("env_cls", "version"), VERSIONS)
    def test_check_env_specs_reference(self, env_cls, version):
        factors = [f.default_value for f in env_cls.family.factors]
        env = make_reference_torchrl_env(version, factors)
        check_env_specs(env)
        assert env.observation_spec[keys.OBSERVATION].shape == (20,)
        assert env.action_spec.shape == (5,)

    @pytest.mark.parametrize(
        ("factors", "message"),
        [
            ([[1.5, 25.0]], r"factor 'p' = 1\.5 .* outside \[-1, 1\]"),
            ([[0.0, 45.0]], r"factor 'traffic_speed' = 45"),
            ([[float("nan"), 25.0]], r"factor 'p' is not finite"),
            ([[0.0, 25.0, 1.0]], r"factors must have shape \[B, 2\]"),
        ],
    )
    def test_bad_factors(self, factors, message):
        with pytest.raises(ValueError, match=message):
            HighwayMergeV0Env(torch.tensor(factors))

    def test_bad_factors_v1_and_reference(self):
        with pytest.raises(ValueError, match=r"'acceptable_deceleration' = 4"):
            HighwayMergeV1Env(torch.tensor([[10.0, 4.0]]))
        with pytest.raises(ValueError, match=r"'max_speed_decrease' = 50 mph"):
            gymnasium.make(REFERENCE_ID, config={"version": "v1", "factors": [50.0, 2.0]})
        with pytest.raises(ValueError, match=r"version must be one of \['v0', 'v1'\]"):
            gymnasium.make(REFERENCE_ID, config={"version": "v2"})
        # Extrapolation inside the physical range is accepted.
        tasks = TaskSet(HIGHWAY_MERGE_V1, torch.tensor([[20.0, 5.0]]), allow_extrapolation=True)
        HighwayMergeV1Env(tasks).reset()

    def test_bad_actions(self):
        env = HighwayMergeV0Env(HIGHWAY_MERGE_V0.sample_uniform(2, seed=0), seed=0)
        env.reset()
        with pytest.raises(ValueError, match="action row 0 is not one-hot"):
            _step(env, torch.tensor([[1, 1, 0, 0, 0], [1, 0, 0, 0, 0]]))
        with pytest.raises(ValueError, match=r"action must have shape \(2, 5\)"):
            _step(env, torch.tensor([[1, 0], [1, 0]]))
        categorical = HighwayMergeV1Env(
            HIGHWAY_MERGE_V1.sample_uniform(2, seed=0), categorical_action_encoding=True
        )
        categorical.reset()
        with pytest.raises(ValueError, match=r"integers in \[0, 5\), got 5"):
            _step(categorical, torch.tensor([0, 5]))
        ref = gymnasium.make(REFERENCE_ID, config={"version": "v0"})
        ref.reset(seed=0)
        with pytest.raises(ValueError, match=r"action must be an integer in \[0, 5\)"):
            ref.step(7)
        with pytest.raises(ValueError, match=rf"start state must be {sim.STATE_DIM} finite values"):
            ref.reset(options={"state": np.zeros(3)})

    def test_state_layout_errors(self):
        with pytest.raises(ValueError, match=rf"must have {sim.STATE_DIM} columns"):
            sim.unpack(torch.zeros(2, 20))
        with pytest.raises(KeyError, match="missing"):
            sim.pack({"ego_s": torch.zeros(2)})
        row = torch.randn(3, sim.STATE_DIM)
        assert torch.equal(sim.pack(sim.unpack(row)), row)

    @settings(max_examples=15, deadline=None)
    @given(
        version=st.sampled_from([0, 1]),
        u=st.tuples(st.floats(0, 1), st.floats(0, 1)),
        seed=st.integers(0, 2**16),
    )
    def test_outputs_stay_finite(self, version, u, seed):
        env_cls = (HighwayMergeV0Env, HighwayMergeV1Env)[version]
        factors = torch.tensor(
            [
                [
                    f.physical_low + x * (f.physical_high - f.physical_low)
                    for f, x in zip(env_cls.family.factors, u, strict=True)
                ]
            ]
        ).expand(4, -1)
        tasks = TaskSet(env_cls.family, factors, allow_extrapolation=True)
        env = env_cls(tasks, seed=seed, categorical_action_encoding=True)
        torch.manual_seed(seed)
        td = env.rollout(int(SCENARIO["horizon"]), break_when_any_done=False)
        for key in (keys.OBSERVATION, keys.REWARD):
            assert torch.isfinite(td[keys.NEXT, key]).all()
        assert torch.isfinite(env._state).all()


class TestDynamics:
    def test_v0_rear_acceleration_is_p_times_ego(self):
        p = torch.tensor([-1.0, -0.4, 0.3, 1.0])
        env = HighwayMergeV0Env(torch.stack([p, torch.full((4,), 25.0)], -1), seed=1)
        env.reset()
        checked = 0
        # Three decisions on the merging lane (the rear model acts), before its end (>= 100 m).
        for action in [3, 4, 0]:
            out = _step(env, _one_hot(torch.full((4,), action)))
            st_ = sim.unpack(env._state)
            rear = st_["rear_idx"].long()
            assert (rear >= 0).all()
            a_rear = st_["veh_acc"].gather(1, rear[:, None])[:, 0]
            torch.testing.assert_close(a_rear, p * st_["ego_acc"], atol=1e-6, rtol=0)
            # The traffic ahead and behind follows IDM, not the ego.
            assert not out[keys.TERMINATED].any()
            checked += 1
        assert checked == 3

    def test_v0_rear_vehicle_follows_a_stopped_ego_not_its_command(self):
        p = torch.tensor([-1.0, 1.0])
        env = HighwayMergeV0Env(torch.stack([p, torch.full((2,), 25.0)], -1), seed=1)
        env.reset()
        # Stops within the first braking decision; the traffic 140-170 m behind passes it late.
        _state_with(env, ego_v=1.0, veh_s=sim.unpack(env._state)["veh_s"] - 80.0)
        for _ in range(3):
            _step(env, _one_hot(torch.full((2,), 4)))
            st_ = sim.unpack(env._state)
            rear = st_["rear_idx"].long()
            assert (rear >= 0).all()
            # The stopped ego's realised acceleration is ~0, not the commanded -1.5.
            assert (st_["ego_acc"].abs() < 0.2).all()
            a_rear = st_["veh_acc"].gather(1, rear[:, None])[:, 0]
            torch.testing.assert_close(a_rear, p * st_["ego_acc"], atol=1e-6, rtol=0)

    def test_v1_yielding_rear_respects_its_limits(self):
        factors = torch.tensor([[5.0, 1.0], [15.0, 3.5], [10.0, 2.0], [5.0, 3.5]])
        env = HighwayMergeV1Env(factors, seed=2)
        env.reset()
        # A slow ego signals beside the traffic: the rear vehicle must brake to let it in.
        _state_with(env, ego_v=21.0)
        b_f, dv = factors[:, 1], factors[:, 0] * MPH
        # The lane change (8 m -> 5 m at 2.2 m/s) is under way at the end of the first decision.
        _step(env, _one_hot(torch.ones(4, dtype=torch.long)))
        st_ = sim.unpack(env._state)
        rear = st_["rear_idx"].long().clamp_min(0)
        a_rear = st_["veh_acc"].gather(1, rear[:, None])[:, 0]
        coop = st_["coop"] > 0.5
        assert coop.any()
        assert (a_rear[coop] >= -b_f[coop] - 1e-5).all()
        speed = st_["veh_v"].gather(1, rear[:, None])[:, 0]
        # The speed floor v_ref - Dv may be overshot by one substep's braking, b_f / 15 s.
        floor = st_["v_ref"] - dv - b_f / SCENARIO["simulation_frequency"] - 1e-4
        assert (speed[coop] >= floor[coop]).all()
        # The lane change done, the memory is gone.
        _step(env, _one_hot(torch.zeros(4, dtype=torch.long)))
        assert (sim.unpack(env._state)["coop"] == 0).all()

    def test_v1_rear_ignores_an_ego_that_does_not_signal(self):
        env = HighwayMergeV1Env(torch.tensor([[15.0, 3.5]]).expand(8, 2), seed=3)
        env.reset()
        _state_with(env, ego_v=21.0)
        for _ in range(3):
            _step(env, _one_hot(torch.zeros(8, dtype=torch.long)))
            assert (sim.unpack(env._state)["coop"] == 0).all()

    def test_v1_acceptance_thresholds(self):
        # Rows: needed b = (v - v_e)^2 / (2 (s - 10)); speed given up v - v_e.
        speed = torch.tensor([25.0, 25.0, 25.0, 25.0, 25.0, 25.0, 20.0])
        ego_speed = torch.tensor([20.0, 20.0, 15.0, 20.0, 20.0, 20.0, 25.0])
        gap = torch.tensor([20.0, 15.0, 40.0, 20.0, 20.0, 70.0, 12.0])
        target = torch.tensor([4.0, 4.0, 4.0, 8.0, 4.0, 4.0, 4.0])
        factors = torch.tensor([[15.0, 1.3], [15.0, 3.5], [15.0, 3.5], [15.0, 3.5],
                                [10.0, 1.2], [15.0, 3.5], [5.0, 1.0]])  # fmt: skip
        rear = {
            "speed": speed,
            "ego_speed": ego_speed,
            "ego_l": torch.full((7,), 7.0),
            "ego_target_l": target,
            "gap": gap,
            "a_own": torch.full((7,), 0.5),
            "a_free": lambda: torch.full((7,), 0.7),
            "coop": torch.zeros(7, dtype=torch.bool),
            "v_ref": torch.zeros(7),
        }
        acc, coop, v_ref = hidas_rear_acceleration(rear, torch.zeros(7), factors)
        # 0: b = 1.25 <= 1.3, 5 m/s <= 6.7: yields at -1.25. 1: b = 2.5 <= 3.5: yields.
        # 2: 10 m/s > Dv = 6.7 m/s: ignores the ego. 3: no signal: plain IDM (a_own).
        # 4: b = 1.25 > 1.2: ignores. 5: beyond the interaction range: plain IDM.
        # 6: slower than the ego: needs nothing, yields (follows its leader at a_own).
        assert coop.tolist() == [True, True, False, False, False, False, True]
        torch.testing.assert_close(acc, torch.tensor([-1.25, -2.5, 0.7, 0.5, 0.7, 0.5, 0.0]))
        assert v_ref[coop].tolist() == speed[coop].tolist()

    def test_crash_into_a_car_and_into_the_lane_end(self):
        env = HighwayMergeV0Env(torch.tensor([[0.0, 25.0], [0.0, 25.0], [0.0, 25.0]]), seed=0)
        env.reset()
        st_ = sim.unpack(env._state)
        veh_s = st_["veh_s"].clone()
        ego_s = torch.tensor([200.0, 290.0, 150.0])
        veh_s[0, 3] = 210.0  # a car 10 m ahead of the merged ego, standing still
        veh_v = st_["veh_v"].clone()
        veh_v[0, 3] = 0.0
        _state_with(
            env,
            ego_s=ego_s,
            ego_l=torch.tensor([4.0, 8.0, 8.0]),
            ego_target_l=torch.tensor([4.0, 8.0, 8.0]),
            ego_v=25.0,
            veh_s=veh_s.clamp_max(1e4),
            veh_v=veh_v,
        )
        before = env._state.clone()
        out = _step(env, _one_hot(torch.tensor([0, 3, 2])))
        terms = reward_terms(before, torch.tensor([0, 3, 2]), env._state)
        # Row 0 drives into the car, row 1 into the end of the merging lane, row 2 drives on.
        assert terms["crash"].tolist() == [-50.0, -50.0, 0.0]
        assert out[keys.TERMINATED][:, 0].tolist() == [True, True, False]
        assert torch.equal(
            HighwayMergeV0Env.is_terminal(out[keys.OBSERVATION]), out[keys.TERMINATED]
        )
        assert terms["action"].tolist() == pytest.approx([0.0, -0.2, -1.0])
        # Crashed vehicles stand still; the ego's crash penalty is paid once.
        after = env._state.clone()
        _step(env, _one_hot(torch.tensor([0, 0, 0])))
        assert reward_terms(after, torch.tensor([0, 0, 0]), env._state)["crash"].tolist() == [
            0.0,
            0.0,
            0.0,
        ]

    def test_reward_terms_hand_computed(self):
        env = HighwayMergeV0Env(torch.tensor([[0.0, 25.0]]), seed=0)
        env.reset()
        before = env._state.clone()
        _step(env, _one_hot(torch.tensor([3])))
        nxt = sim.unpack(env._state)
        terms = reward_terms(before, torch.tensor([3]), env._state)
        ego_v = nxt["ego_v"][0]
        v_env = nxt["veh_v"][0].mean()
        assert terms["velocity"].item() == pytest.approx(
            -min(abs(ego_v - v_env).item() / 10, 1.0), abs=1e-6
        )
        offset = nxt["veh_s"][0] - nxt["ego_s"][0]
        front = int(torch.where(offset >= 0, offset, torch.inf).argmin())
        rear = int(torch.where(offset < 0, -offset, torch.inf).argmin())
        v_f, v_r = nxt["veh_v"][0, front], nxt["veh_v"][0, rear]
        s_f, s_r = offset[front], -offset[rear]
        want_f, want_r = desired_gap(ego_v, ego_v - v_f), desired_gap(v_r, v_r - ego_v)
        cost = max(want_f - s_f, 0) / want_f + max(want_r - s_r, 0) / want_r
        prev = sim.unpack(before)
        prev_offset = prev["veh_s"][0] - prev["ego_s"][0]
        assert int(torch.where(prev_offset < 0, -prev_offset, torch.inf).argmin()) == rear
        a_now, a_before = nxt["veh_acc"][0, rear], prev["veh_acc"][0, rear]
        bonus = 20.0 * float(a_now < a_before - 1e-3)
        assert terms["merging"].item() == pytest.approx(-cost.item() + bonus, abs=1e-5)
        assert terms["action"].item() == pytest.approx(-0.2)

    def test_give_way_bonus_reads_one_vehicle(self):
        env = HighwayMergeV0Env(torch.tensor([[0.0, 25.0]]), seed=0)
        env.reset()
        base = sim.unpack(env._state[0].clone())
        base["ego_s"] = torch.tensor(200.0)

        def state(veh_s: list[float], veh_acc: list[float]) -> torch.Tensor:
            return sim.pack(
                {**base, "veh_s": torch.tensor(veh_s), "veh_acc": torch.tensor(veh_acc)}
            )

        def bonus(before: torch.Tensor, after: torch.Tensor) -> float:
            # The gap costs depend on `after` only; (after, after) pays no bonus.
            merging = [reward_terms(b, torch.tensor(0), after)["merging"] for b in (before, after)]
            return float(merging[0] - merging[1])

        rear_is_1 = [150.0, 180.0, 230.0, 270.0, 310.0, 350.0, 390.0, 430.0]
        rear_is_2 = [150.0, 170.0, 195.0, 270.0, 310.0, 350.0, 390.0, 430.0]
        all_ahead = [210.0 + 40.0 * k for k in range(8)]
        calm, brakes_1 = [0.0] * 8, [0.0, -1.0, 0, 0, 0, 0, 0, 0]
        # Vehicle 1 is right behind the ego at both ends and brakes harder: the bonus.
        assert bonus(state(rear_is_1, calm), state(rear_is_1, brakes_1)) == pytest.approx(20.0)
        # The vehicle behind changed (vehicle 2 was, and accelerated hard): nothing.
        assert bonus(state(rear_is_2, [0, 0, 5.0, 0, 0, 0, 0, 0]), state(rear_is_1, brakes_1)) == 0
        # No vehicle behind the ego afterwards (its acceleration would read 0): nothing.
        assert bonus(state(rear_is_1, [1.0] * 8), state(all_ahead, calm)) == 0
        # None behind before: nothing.
        assert bonus(state(all_ahead, [1.0] * 8), state(rear_is_1, brakes_1)) == 0

    @pytest.mark.parametrize(("env_cls", "version"), VERSIONS)
    def test_is_terminal_matches_env(self, env_cls, version):
        env = env_cls(env_cls.family.sample_uniform(64, seed=5), seed=5)
        torch.manual_seed(5)
        td = env.rollout(int(SCENARIO["horizon"]), break_when_any_done=False)
        terminated = td[keys.NEXT, keys.TERMINATED]
        assert terminated.any()
        assert torch.equal(env_cls.is_terminal(td[keys.NEXT, keys.OBSERVATION]), terminated)

    @pytest.mark.parametrize("env_cls", [HighwayMergeV0Env, HighwayMergeV1Env])
    def test_vehicle_order_does_not_matter(self, env_cls):
        # Out-of-order traffic (a rear vehicle that drove through its leader) takes the general
        # leader search; it must agree with the in-order fast path.
        tasks = env_cls.family.sample_uniform(8, seed=2)
        ordered = env_cls(tasks, seed=2, categorical_action_encoding=True)
        shuffled = env_cls(tasks, seed=2, categorical_action_encoding=True)
        ordered.reset()
        shuffled.reset()
        perm = torch.tensor([3, 0, 7, 1, 5, 2, 6, 4])
        fields = sim.unpack(ordered._state.clone())
        for name in ("veh_s", "veh_v", "veh_crashed", "veh_acc"):
            fields[name] = fields[name][:, perm]
        shuffled._state = sim.pack(fields)
        generator = torch.Generator().manual_seed(1)
        for t in range(6):
            action = _policy(generator, 8, t)
            out_a, out_b = _step(ordered, action), _step(shuffled, action)
            a, b = sim.unpack(ordered._state), sim.unpack(shuffled._state)
            for name in ("veh_s", "veh_v", "veh_acc"):
                torch.testing.assert_close(a[name][:, perm], b[name], atol=1e-5, rtol=0)
            for name in ("ego_s", "ego_l", "ego_v", "coop"):
                torch.testing.assert_close(a[name], b[name], atol=1e-5, rtol=0)
            torch.testing.assert_close(out_a[keys.REWARD], out_b[keys.REWARD], atol=1e-5, rtol=0)
            torch.testing.assert_close(out_a[keys.OBSERVATION], out_b[keys.OBSERVATION])

    def test_categorical_and_one_hot_agree(self):
        tasks = HIGHWAY_MERGE_V1.sample_uniform(6, seed=0)
        a = HighwayMergeV1Env(tasks, seed=4)
        b = HighwayMergeV1Env(tasks, seed=4, categorical_action_encoding=True)
        assert torch.equal(a.reset()[keys.OBSERVATION], b.reset()[keys.OBSERVATION])
        generator = torch.Generator().manual_seed(0)
        for _ in range(6):
            index = torch.randint(5, (6,), generator=generator)
            out_a, out_b = _step(a, _one_hot(index)), _step(b, index)
            assert torch.equal(out_a[keys.OBSERVATION], out_b[keys.OBSERVATION])
            assert torch.equal(out_a[keys.REWARD], out_b[keys.REWARD])

    def test_observation_layout(self):
        env = HighwayMergeV0Env(torch.tensor([[0.0, 25.0]]), seed=0)
        obs = env.reset()[keys.OBSERVATION]
        st_ = sim.unpack(env._state)
        raw = torch.tensor(
            [8.0, SCENARIO["merge_end"] - st_["ego_s"][0].item(), 0.0, st_["ego_v"][0].item()]
        )
        torch.testing.assert_close(obs[0, :4], normalise(torch.cat([raw, torch.zeros(16)]))[:4])
        # Front slots ahead (dy >= 0, nearest first), rear slots behind; all on the main lane.
        dy = obs[0, [5, 9, 13, 17]]
        assert dy[0] <= dy[1]
        assert dy[2] >= dy[3]
        lateral = normalise(torch.full((20,), -4.0))[4].expand(4)
        torch.testing.assert_close(obs[0, [4, 8, 12, 16]], lateral)

    @pytest.mark.parametrize(("env_cls", "version"), VERSIONS)
    def test_observations_are_normalised(self, env_cls, version):
        # Every dimension of the observations a random policy meets lies in [-1, 1] (layout.py's
        # ranges; the longitudinal speeds used to read near 4) and spreads over part of it.
        env = env_cls(env_cls.family.sample_uniform(64, seed=6), seed=6)
        torch.manual_seed(6)
        td = env.rollout(int(SCENARIO["horizon"]), break_when_any_done=False)
        obs = td[keys.OBSERVATION].flatten(0, 1)  # states before each step: none terminal
        assert obs.abs().max() <= 1.0
        assert (obs.std(0) > 0.02).all()


class TestSlotChangeWeights:
    @staticmethod
    def _slot_vehicles(state: torch.Tensor) -> torch.Tensor:
        """The simulator's vehicle index in each neighbour slot ``[B, 4]``, -1 where empty."""
        found = neighbours(state)
        columns = []
        for side in ("front", "rear"):
            index, present = found[side]
            columns.append(torch.where(present, index, -1))
        return torch.cat(columns, dim=-1)

    @pytest.mark.parametrize(("env_cls", "version"), VERSIONS)
    def test_zero_exactly_where_the_simulator_relabels_a_slot(self, env_cls, version):
        # Ground truth from the simulator's own neighbour search, not from the observation.
        env = env_cls(env_cls.family.sample_uniform(64, seed=2), seed=2)
        torch.manual_seed(2)
        td = env.reset()
        changed, kept = 0, 0
        for _ in range(int(SCENARIO["horizon"])):
            before = self._slot_vehicles(env._state)
            td = env.rand_step(td)
            after = self._slot_vehicles(env._state)
            nxt = td[keys.NEXT]
            live = ~nxt[keys.DONE][:, 0]  # a done row's state is its reset's
            weights = env_cls.transition_error_weights(td[keys.OBSERVATION], nxt[keys.OBSERVATION])
            assert weights.shape == (64, 20)
            assert bool((weights[:, :4] == 1).all())  # the ego's slot always counts
            same = before == after
            slot_weight = weights[:, 4:].unflatten(-1, (4, 4))
            assert bool((slot_weight == slot_weight[..., :1]).all())  # whole slots
            torch.testing.assert_close(slot_weight[live, :, 0], same[live].float())
            changed += int((~same[live]).sum())
            kept += int(same[live].sum())
            td = env.maybe_reset(step_mdp(td))
        # Both cases occur under random actions.
        assert changed > 20
        assert kept > 1000

    def test_the_trainer_fits_the_family_weights(self):
        trainer = EncoderDecoderTrainer(HighwayMergeV0Env, EncoderDecoderConfig(latent_dim=3))
        assert trainer.loss.transition_weights == HighwayMergeV0Env.transition_error_weights
        nav = EncoderDecoderTrainer(Navigation2DEnv, EncoderDecoderConfig(latent_dim=3))
        obs = torch.zeros(2, 2)
        assert nav.loss.transition_weights(obs, obs) is None


class TestSpeculation:
    def test_speculate_recovers_p_on_clean_data(self):
        tasks = HIGHWAY_MERGE_V0.sample_uniform(16, seed=3)
        env = HighwayMergeV0Env(tasks, seed=3)
        generator = torch.Generator().manual_seed(3)
        # Longitudinal actions only: the ego stays on the merging lane and the rear model acts.
        actions = torch.tensor([0, 3, 4])[torch.randint(3, (5, 16), generator=generator)]
        steps = []
        td = env.reset()
        for index in actions:
            td = env.step(td.set(keys.ACTION, _one_hot(index)))
            steps.append(td.clone())
            td = step_mdp(td)
        transitions = torch.stack(steps, dim=1)
        estimate = HighwayMergeV0Env.speculate_factors(transitions)
        assert estimate.shape == (16, 2)
        # Rows whose ego accelerated or braked beside a rear vehicle carry p; nearly all do.
        samples = rear_samples(transitions)
        informed = (samples["valid"] & (samples["ego_acc"] != 0)).any(-1)
        assert informed.sum() >= 14
        torch.testing.assert_close(
            estimate[informed, 0], tasks.factors[informed, 0], atol=1e-3, rtol=0
        )
        assert (estimate[~informed, 0] == 0).all()
        # Start speeds are the traffic speed +-1 m/s; the mean of four of them is within 1 m/s.
        assert (estimate[:, 1] - tasks.factors[:, 1]).abs().max() < 1.0

    def test_context_features_carry_p(self):
        # The encoder's v0 features, summed over a task's transitions, give p as a slope:
        # checked against the task's own factor, on clean longitudinal-only episodes.
        tasks = HIGHWAY_MERGE_V0.sample_uniform(16, seed=4)
        env = HighwayMergeV0Env(tasks, seed=4)
        generator = torch.Generator().manual_seed(4)
        actions = torch.tensor([0, 3, 4])[torch.randint(3, (5, 16), generator=generator)]
        steps, td = [], env.reset()
        for index in actions:
            td = env.step(td.set(keys.ACTION, _one_hot(index)))
            steps.append(td.clone())
            td = step_mdp(td)
        transitions = torch.stack(steps, dim=1)
        features = HighwayMergeV0Env.context_features()(
            transitions[keys.OBSERVATION],
            transitions[keys.ACTION],
            transitions[keys.NEXT, keys.REWARD],
            transitions[keys.NEXT, keys.OBSERVATION],
        )
        assert features.shape == (16, 5, 5)
        total = features.double().sum(1)
        informed = total[:, 4] > 1e-6
        assert informed.sum() >= 14
        slope = total[informed, 3] / total[informed, 4]
        torch.testing.assert_close(slope.float(), tasks.factors[informed, 0], atol=1e-3, rtol=0)
        # Outside the law's window every feature is zero.
        invalid = features[..., 0] == 0
        assert bool(invalid.any())
        assert (features[invalid] == 0).all()

    def test_context_features_need_a_family_that_has_them(self):
        trainer = EncoderDecoderTrainer(
            HighwayMergeV0Env, EncoderDecoderConfig(latent_dim=3, context_features=True)
        )
        assert trainer.encoder.context_dim == 2 * 20 + 5 + 1 + 5
        with pytest.raises(ValueError, match="Navigation2DEnv defines no context features"):
            EncoderDecoderTrainer(Navigation2DEnv, EncoderDecoderConfig(context_features=True))

    def test_speculate_v1_gives_lower_bounds_in_range(self):
        tasks = HIGHWAY_MERGE_V1.sample_uniform(16, seed=1)
        env = HighwayMergeV1Env(tasks, seed=1)
        td = env.reset()
        # Sparse traffic (120 m apart), so braking comes from yielding only; the rear vehicle
        # 25 m behind an ego 5 m/s slower needs b = 25 / 30 m/s^2 and Dv = 5 m/s to yield.
        ego_s = sim.unpack(env._state)["ego_s"]
        offsets = torch.tensor([-25.0 - 120.0 * k for k in range(sim.NUM_VEHICLES)])
        _state_with(env, ego_v=20.0, veh_s=ego_s[:, None] + offsets, veh_v=25.0)
        td.set(keys.OBSERVATION, env._observe(env._state))
        steps = []
        for action in (1, 0, 0):  # the lane change is under way through the first decision
            td = env.step(td.set(keys.ACTION, _one_hot(torch.full((16,), action))))
            steps.append(td.clone())
            td = step_mdp(td)
        estimate = HighwayMergeV1Env.speculate_factors(torch.stack(steps, dim=1))
        assert estimate.shape == (16, 2)
        for k, factor in enumerate(HIGHWAY_MERGE_V1.factors):
            assert (estimate[:, k] >= factor.physical_low).all()
            assert (estimate[:, k] <= factor.physical_high).all()
        # A yielding rear vehicle brakes no harder than b_f and gives up no more than Dv (its
        # speed floor may be overshot by one substep's braking, b_f / 15 s); rows whose rear
        # vehicle never brakes get the defaults.
        samples = rear_samples(torch.stack(steps, dim=1), window="lane_change")
        braked = (samples["valid"] & (samples["rear_acc"] < 0)).any(-1)
        assert 4 <= braked.sum() <= 12
        truth = tasks.factors[braked]
        assert (estimate[braked, 1] <= truth[:, 1] + 1e-4).all()
        overshoot = truth[:, 1] / SCENARIO["simulation_frequency"] / MPH
        assert (estimate[braked, 0] <= truth[:, 0] + overshoot).all()
        defaults = torch.tensor([f.default_value for f in HIGHWAY_MERGE_V1.factors])
        assert torch.equal(estimate[~braked], defaults.expand(int((~braked).sum()), -1))
        assert HighwayMergeV1Env.physics_prior() is None


class TestOutcomes:
    def test_v1_factors_decide_whether_the_rear_vehicle_yields(self):
        rows = merge_outcomes(HighwayMergeV1Env, starts=64, seed=0)
        assert [r["factors"] for r in rows] == box_points(HighwayMergeV1Env).tolist()
        by_corner = {tuple(r["factors"]): r for r in rows}
        # A rear vehicle that accepts more braking and more speed loss yields more often.
        assert by_corner[(15.0, 3.5)]["accepted"] > by_corner[(5.0, 1.0)]["accepted"] + 0.3
        for row in rows:
            assert 0.0 <= row["crash_rate"] <= 1.0
            assert row["gap_at_merge"] > 0

    def test_v0_rear_vehicle_answers_the_egos_acceleration_by_p(self):
        rows = merge_outcomes(HighwayMergeV0Env, starts=64, seed=0, script=(3, 1))
        by_corner = {tuple(r["factors"]): r for r in rows}
        # Accelerating before the merge: an opposing rear vehicle (p = 1) closes up behind.
        assert by_corner[(1.0, 20.0)]["gap_at_merge"] < by_corner[(-1.0, 20.0)]["gap_at_merge"]
        assert all(r["accepted"] == 0 for r in rows)  # v0 has no acceptance

    def test_outcome_tables_render_and_reject_other_families(self):
        rules = RULES[:3]  # a few rules keep the value-of-information grid quick
        tables = outcome_tables(["highway_merge_v1"], starts=4, information_starts=2, rules=rules)
        text = "\n".join(render_outcomes(tables, "cmd"))
        assert "| merge at once | 5, 1 |" in text
        assert "| highway_merge_v1 | 16 x 2 | 3 |" in text
        assert "| 5, 1 |" in text  # the first task of the value-of-information grid
        with pytest.raises(ValueError, match="navigation2d"):
            outcome_tables(["navigation2d"])
        with pytest.raises(ValueError, match="starts"):
            merge_outcomes(HighwayMergeV1Env, starts=0)


class TestV0Exploration:
    """v0's "random" exploration keeps the ego in front of the rear vehicle, where p shows."""

    def test_context_data_reveal_p_more_often_than_uniform_actions(self):
        tasks = HIGHWAY_MERGE_V0.sample_uniform(4, seed=0)
        rows = HighwayMergeV0Env(HIGHWAY_MERGE_V0.sample_uniform(16, seed=0))  # 4 x 4 rollouts
        uniform = RandomPolicy(rows.action_spec)
        family = collect_transitions(tasks, rollouts_per_task=4, seed=0)
        plain = collect_transitions(tasks, rollouts_per_task=4, policy=uniform, seed=0)
        shares = {
            name: rear_samples(data)["valid"].float().mean().item()
            for name, data in (("family", family), ("uniform", plain))
        }
        assert shares["family"] > 1.5 * shares["uniform"], shares
        lane_left = family[keys.ACTION][..., ACTION_NAMES.index("lane_left")].float().mean()
        assert lane_left.item() == pytest.approx(
            V0_EXPLORATION_ACTION_WEIGHTS[1] / sum(V0_EXPLORATION_ACTION_WEIGHTS), abs=0.02
        )

    def test_family_weights_can_be_turned_off(self):
        tasks = HIGHWAY_MERGE_V0.sample_uniform(2, seed=0)
        uniform = RandomPolicy(
            HighwayMergeV0Env(HIGHWAY_MERGE_V0.sample_uniform(4, seed=0)).action_spec
        )
        plain = collect_transitions(tasks, rollouts_per_task=2, policy=uniform, seed=0)
        off = collect_transitions(tasks, rollouts_per_task=2, seed=0, family_action_weights=False)
        torch.testing.assert_close(off[keys.ACTION], plain[keys.ACTION])
        family = collect_transitions(tasks, rollouts_per_task=2, seed=0)
        assert not torch.equal(family[keys.ACTION], off[keys.ACTION])

    def test_v1_explores_uniformly(self):
        assert HighwayMergeV1Env.exploration_action_weights is None
