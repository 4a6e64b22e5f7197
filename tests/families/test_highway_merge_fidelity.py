"""Highway-Merging: the batched torch simulator against the highway-env reference backend, and
both against an observation and reward recomputed from highway-env's live objects.

The scenarios reach the edges: every corner and the centre of each factor box, an ego that
brakes to a stop, one that accelerates into the speed limit, lane changes back and forth, and
starts with a main-lane vehicle close behind the ego. The independent check reads positions,
speeds and actions from the reference's `Vehicle` objects and highway-env's own
`IDMVehicle.desired_gap`; it shares no code with the project's `observe` and `reward_terms`.
"""

from __future__ import annotations

import itertools

import gymnasium
import numpy as np
import pytest
import torch
from highway_env.vehicle.behavior import IDMVehicle
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families.highway_merge import HighwayMergeV0Env, HighwayMergeV1Env
from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.reference import REFERENCE_ID

# Tolerances: float32 (batched) against float64 (highway-env) over <= 20 decisions of 15
# substeps; positions are ~300 m, where float32's spacing alone is 3e-5 m.
POSITION_TOL = 2e-3  # m
SPEED_TOL = 2e-3  # m/s
ACCELERATION_TOL = 2e-3  # m/s^2
REWARD_TOL = 2e-3
OBSERVATION_TOL = 1e-4

# The appendix's observation ranges (x, y, vx, vy), written out here rather than imported, so
# that a wrong range in the package shows.
EGO_RANGES = ((0.0, 12.0), (0.0, 150.0), (-10.0, 10.0), (0.0, 50.0))
OTHER_RANGES = ((-10.0, 10.0), (-150.0, 150.0), (-10.0, 10.0), (-20.0, 20.0))
MERGE_END = 300.0

POLICIES = ("brake", "accelerate", "lane_changes", "merge_then_random")
STARTS = ("drawn", "close_rear")


def _corners_and_centre(family) -> list[list[float]]:
    lows, highs = family.low().tolist(), family.high().tolist()
    corners = [list(c) for c in itertools.product(*zip(lows, highs, strict=True))]
    return [*corners, [(lo + hi) / 2 for lo, hi in zip(lows, highs, strict=True)]]


def _scenarios(family) -> list[tuple[list[float], str, str]]:
    return list(itertools.product(_corners_and_centre(family), POLICIES, STARTS))


def _start_state(row: torch.Tensor, policy: str, start: str, rng: np.random.Generator):
    """A drawn start state edited for the scenario (ego speed, a vehicle close behind)."""
    st = sim.unpack(row.clone())
    if policy == "brake":
        st["ego_v"] = torch.tensor(8.0)  # stops within the merging lane
    elif policy == "accelerate":
        st["ego_v"] = torch.tensor(39.0)  # reaches the 40 m/s limit within two decisions
    if start == "close_rear":
        gaps = torch.tensor([0.0, *rng.uniform(35.0, 55.0, len(st["veh_s"]) - 1)])
        st["veh_s"] = st["ego_s"] - rng.uniform(6.0, 15.0) + gaps.cumsum(0)
    return sim.pack(st).to(row.dtype)


def _action(policy: str, t: int, rng: np.random.Generator) -> int:
    if policy == "brake":
        return 4
    if policy == "accelerate":
        return 3
    if policy == "lane_changes":
        return (1, 1, 2, 0)[t % 4] if rng.random() < 0.8 else int(rng.integers(5))
    return 1 if t == 0 else int(rng.integers(5))


# ---- the independent observation and reward, from highway-env's objects ------------------------


def _normalised(value: float, bounds: tuple[float, float]) -> float:
    low, high = bounds
    return 2.0 * (value - low) / (high - low) - 1.0


def _nearest(ego, others, side: str) -> list:
    """The two nearest main-lane vehicles at or ahead of (front) or behind (rear) the ego."""
    if side == "front":
        chosen = [v for v in others if v.position[0] >= ego.position[0]]
    else:
        chosen = [v for v in others if v.position[0] < ego.position[0]]
    return sorted(chosen, key=lambda v: abs(v.position[0] - ego.position[0]))[:2]


def _independent_observation(env) -> np.ndarray:
    ego, others = env.vehicle, env.road.vehicles[1:]
    ego_vlat = ego.lateral_speed
    values = [
        _normalised(ego.position[1], EGO_RANGES[0]),
        _normalised(MERGE_END - ego.position[0], EGO_RANGES[1]),
        _normalised(ego_vlat, EGO_RANGES[2]),
        _normalised(ego.speed, EGO_RANGES[3]),
    ]
    for side, far in (("front", 150.0), ("rear", -150.0)):
        near = _nearest(ego, others, side)
        for k in range(2):
            if k < len(near):
                v = near[k]
                rel = (
                    v.position[1] - ego.position[1],
                    v.position[0] - ego.position[0],
                    v.velocity[1] - ego_vlat,
                    v.velocity[0] - ego.speed,
                )
            else:
                rel = (others[0].position[1] - ego.position[1], far, -ego_vlat, 0.0)
            values += [_normalised(x, r) for x, r in zip(rel, OTHER_RANGES, strict=True)]
    return np.asarray(values)


def _gap_cost(follower, leader) -> float:
    """``relu(s* - s) / s*`` with highway-env's IDM desired gap (0 where ``s* <= 0``)."""
    wanted = IDMVehicle.desired_gap(IDMVehicle, follower, leader, projected=False)
    if wanted <= 0:
        return 0.0
    return max(wanted - (leader.position[0] - follower.position[0]), 0.0) / wanted


class _IndependentReward:
    """The appendix's reward of one decision, from the objects before and after it."""

    def __init__(self, env) -> None:
        self.env = env
        ego, others = env.vehicle, env.road.vehicles[1:]
        rear = _nearest(ego, others, "rear")
        self.rear = rear[0] if rear else None
        self.rear_acc = rear[0].action["acceleration"] if rear else None
        self.crashed = ego.crashed

    def after(self, action: int) -> float:
        ego, others = self.env.vehicle, self.env.road.vehicles[1:]
        r_v = -min(abs(ego.speed - np.mean([v.speed for v in others])) / 10.0, 1.0)
        front, rear = _nearest(ego, others, "front"), _nearest(ego, others, "rear")
        r_m = -(_gap_cost(ego, front[0]) if front else 0.0)
        r_m -= _gap_cost(rear[0], ego) if rear else 0.0
        # The same vehicle behind the ego at both ends of the decision, braking harder now.
        if rear and rear[0] is self.rear and rear[0].action["acceleration"] < self.rear_acc - 1e-3:
            r_m += 20.0
        r_c = -50.0 if ego.crashed and not self.crashed else 0.0
        r_a = {1: -1.0, 2: -1.0, 3: -0.2, 4: -0.2}.get(action, 0.0)
        return r_v + r_m + r_c + r_a


# ---- the comparison -----------------------------------------------------------------------------


def _run(env_cls, version: str) -> dict[str, int]:
    scenarios = _scenarios(env_cls.family)
    rows = len(scenarios)
    factors = torch.tensor([f for f, _, _ in scenarios])
    env = env_cls(factors, seed=11, categorical_action_encoding=True)
    env.reset()
    rng = np.random.default_rng(5)
    env._state = torch.stack(
        [_start_state(env._state[n], p, s, rng) for n, (_, p, s) in enumerate(scenarios)]
    )
    refs = []
    for n, (f, _, _) in enumerate(scenarios):
        ref = gymnasium.make(REFERENCE_ID, config={"version": version, "factors": f})
        obs, _ = ref.reset(options={"state": env._state[n].double().numpy()})
        np.testing.assert_allclose(obs, env._observe(env._state)[n].numpy(), atol=OBSERVATION_TOL)
        refs.append(ref)
    seen = dict.fromkeys(
        ("compared", "crashed", "merged", "at_limit", "stopped", "yielded", "bonus"), 0
    )
    alive = [True] * rows
    for t in range(20):
        actions = [_action(p, t, rng) for _, p, _ in scenarios]
        out = env.step(TensorDict({keys.ACTION: torch.tensor(actions)}, batch_size=env.batch_size))[
            keys.NEXT
        ]
        ours = sim.unpack(env._state.double())
        for n in [n for n in range(rows) if alive[n]]:
            live = refs[n].unwrapped
            independent = _IndependentReward(live)
            obs, reward, terminated, truncated, info = refs[n].step(actions[n])
            theirs = sim.unpack(torch.from_numpy(info["state"]))
            where = (scenarios[n], t)
            for name in ("ego_s", "ego_l", "veh_s"):
                torch.testing.assert_close(
                    ours[name][n], theirs[name], atol=POSITION_TOL, rtol=0, msg=str(where)
                )
            for name in ("ego_v", "ego_vlat", "veh_v"):
                torch.testing.assert_close(
                    ours[name][n], theirs[name], atol=SPEED_TOL, rtol=0, msg=str(where)
                )
            for name in ("veh_acc", "ego_acc"):
                torch.testing.assert_close(
                    ours[name][n], theirs[name], atol=ACCELERATION_TOL, rtol=0, msg=str(where)
                )
            for name in ("ego_crashed", "veh_crashed", "rear_idx", "coop"):
                assert torch.equal(ours[name][n], theirs[name]), (name, where)
            assert reward == pytest.approx(out[keys.REWARD][n].item(), abs=REWARD_TOL), where
            assert terminated == bool(out[keys.TERMINATED][n]), where
            assert truncated == bool(out[keys.TRUNCATED][n]), where
            np.testing.assert_allclose(
                obs, out[keys.OBSERVATION][n].numpy(), atol=OBSERVATION_TOL, err_msg=str(where)
            )
            # The independent reading of highway-env's objects agrees with both.
            np.testing.assert_allclose(
                _independent_observation(live), obs, atol=OBSERVATION_TOL, err_msg=str(where)
            )
            expected = independent.after(actions[n])
            assert reward == pytest.approx(expected, abs=REWARD_TOL), where
            seen["compared"] += 1
            seen["crashed"] += bool(info["crashed"])
            seen["merged"] += bool(live.vehicle.position[1] < 6)
            seen["at_limit"] += bool(live.vehicle.speed > 40.0 - 1e-9)
            seen["stopped"] += bool(live.vehicle.speed < 0.5)
            seen["yielded"] += bool(theirs["coop"] > 0.5)
            seen["bonus"] += bool(info["reward_terms"]["merging"] > 10)
            alive[n] = not (terminated or truncated)
        if not any(alive):
            break
    return seen


@pytest.mark.parametrize(
    ("env_cls", "version"),
    [
        pytest.param(HighwayMergeV0Env, "v0", id="v0"),
        pytest.param(HighwayMergeV1Env, "v1", id="v1"),
    ],
)
def test_edge_scenarios_match_highway_env_and_its_objects(env_cls, version):
    seen = _run(env_cls, version)
    # The scenarios reached what they are there for.
    rows = len(_scenarios(env_cls.family))
    assert seen["compared"] > 5 * rows
    for event in ("crashed", "merged", "at_limit", "stopped", "bonus"):
        assert seen[event] > 0, (event, seen)
    if version == "v1":
        assert seen["yielded"] > 0, seen
