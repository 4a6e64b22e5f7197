# Over 400 lines: the highway-env backend, one class over its own objects.
"""Highway-Merging on highway-env 1.12.1: the reference backend of the batched simulator.

`HighwayMergeReferenceEnv` subclasses highway-env's `MergeEnv` and runs the scenario with
highway-env's own machinery: its `Road`, `StraightLane`s, `Vehicle.step` kinematics and
`clip_actions`, `IDMVehicle.acceleration` (IDM with highway-env's parameters) for the traffic,
its rectangle test `utils.are_polygons_intersecting` for collisions, at its 15 Hz simulation and
1 Hz policy frequency. Build it with ``gymnasium.make(REFERENCE_ID, config={...})`` (config
keys ``"version"`` ("v0" or "v1") and ``"factors"``); start it from a simulator state row
(`state.py`) with ``reset(options={"state": row})`` and read the state back with `state()`.
`make_reference_torchrl_env` wraps it for TorchRL.

Shared with the batched simulator on purpose (written once, used by both): the interactive rear
models (`dynamics.proportional_rear_acceleration`, `dynamics.hidas_rear_acceleration`), the
observation and reward of a state (`observation.py`, `reward.py`) and the start-state draw.

Deliberate differences from highway-env's own merge-v0 (in both backends alike):

- Road: straight main lanes and a straight merging lane (no converging sine section, which the
  ego never drives on); lanes have no speed limit (merge-v0's lanes cap the IDM target at
  20 m/s, which would override the traffic-speed factor); no obstacle at the merging lane's
  end: an ego that reaches it unmerged crashes by rule.
- Traffic: `SCENARIO["num_vehicles"]` vehicles, all on the main lane the ego merges into
  (lane 1); they only follow IDM (no MOBIL lane changes), as the paper asks. The ego's lane
  changes are clipped to that lane and the merging lane (lane 0 holds no traffic).
- Vehicles keep heading 0. The ego's lane change is a lateral motion at 2.2 m/s to the target
  lane's centre, not highway-env's steering controller. The ego counts as a main-lane occupant
  (a leader for the IDM) within 3 m of the lane's centre (highway-env's on-lane margin) and
  has merged once within 2 m (its closest lane); the interactive rear model acts until then.
- Collisions: only the ego's are checked (highway-env checks every pair; here the traffic
  never changes lanes, but v0's proportional rear vehicle ignores its own leader and may
  overlap it unchecked); a crash stops both vehicles at once (highway-env brakes them with
  ``a = -v`` and pushes them apart), so a crash stays visible in the observation.
- The ego does not reverse (its minimum speed is 0, highway-env's is -40 m/s).
- Speed limits bind once a speed is beyond them by more than 1e-4 m/s
  (``SCENARIO["speed_limit_slack"]``), not at once: highway-env's `clip_actions` overwrites a
  vehicle's held action in place, so an ego braking to a stop (or accelerating into 40 m/s)
  lands its speed exactly on the limit at the end of every decision, where a strict comparison
  decides on float rounding. Both backends keep the in-place overwrite.

Remaining differences between the two backends, measured by
``tests/families/test_highway_merge_fidelity.py`` (every corner and the centre of both factor
boxes; braking to a stop, accelerating into the limit, lane changes back and forth, random
merges; drawn starts and a vehicle 6-15 m behind the ego; 20 decisions):

- Rounding: both simulate in float64 but in a different order of operations; positions differ by
  at most about 5e-13 m, speeds and accelerations by 6e-14. The batched env returns float32
  observations and rewards: rewards differ by up to 2e-6 (float32 rounding), observations not
  at all.
- Ties in the leader search (two vehicles at one position) are broken differently; no tested
  scenario meets one.
"""

from __future__ import annotations

from typing import Any

import gymnasium
import numpy as np
import torch
from highway_env import utils
from highway_env.envs.merge_env import MergeEnv
from highway_env.road.lane import LineType, StraightLane
from highway_env.road.road import Road, RoadNetwork
from highway_env.vehicle.behavior import IDMVehicle
from highway_env.vehicle.kinematics import Vehicle

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.dynamics import (
    LANE_CHANGE_DONE,
    MERGED_BELOW,
    OCCUPIES_MAIN_WITHIN,
    action_commands,
    hidas_rear_acceleration,
    proportional_rear_acceleration,
)
from metadreamer_rl.families.highway_merge.layout import NUM_ACTIONS, OBSERVATION_DIM
from metadreamer_rl.families.highway_merge.observation import observe
from metadreamer_rl.families.highway_merge.reward import reward_terms
from metadreamer_rl.families.highway_merge.scenario import initial_states
from metadreamer_rl.families.highway_merge.task import (
    HIGHWAY_MERGE_V0,
    HIGHWAY_MERGE_V1,
    SCENARIO,
)

__all__ = ["REFERENCE_ID", "HighwayMergeReferenceEnv", "make_reference_torchrl_env"]

REFERENCE_ID = "metadreamer_rl/HighwayMergeReference-v0"
C = SCENARIO
FAMILIES = {"v0": HIGHWAY_MERGE_V0, "v1": HIGHWAY_MERGE_V1}
REAR_MODELS = {"v0": proportional_rear_acceleration, "v1": hidas_rear_acceleration}
_ROAD_LENGTH = 5000.0


class _SpeedLimits:
    """highway-env's `Vehicle.clip_actions` with the scenario's slack in its two comparisons."""

    def clip_actions(self) -> None:
        """Overwrites the held action in place, as highway-env's does."""
        if self.crashed:
            self.action["steering"] = 0
            self.action["acceleration"] = -1.0 * self.speed
        self.action["steering"] = float(self.action["steering"])
        self.action["acceleration"] = float(self.action["acceleration"])
        if self.speed > self.MAX_SPEED + C["speed_limit_slack"]:
            self.action["acceleration"] = min(
                self.action["acceleration"], 1.0 * (self.MAX_SPEED - self.speed)
            )
        elif self.speed < self.MIN_SPEED - C["speed_limit_slack"]:
            self.action["acceleration"] = max(
                self.action["acceleration"], 1.0 * (self.MIN_SPEED - self.speed)
            )


class _Ego(_SpeedLimits, Vehicle):
    """The ego: the appendix's actions as a held acceleration (``action``) and a lateral target."""

    MIN_SPEED = C["ego_min_speed"]

    def __init__(self, road: Road, position: np.ndarray, speed: float) -> None:
        super().__init__(road, position, heading=0.0, speed=speed)
        self.target_lateral = float(position[1])
        self.lateral_speed = 0.0

    def step(self, dt: float) -> None:
        """highway-env's kinematics along the road, plus the lane change's lateral motion."""
        lateral = 0.0
        if not self.crashed:
            lateral = float(
                np.clip(
                    (self.target_lateral - self.position[1]) / dt,
                    -C["lane_change_speed"],
                    C["lane_change_speed"],
                )
            )
        super().step(dt)
        self.position[1] += lateral * dt
        self.lateral_speed = lateral


class _MainLaneVehicle(_SpeedLimits, IDMVehicle):
    """A main-lane vehicle: highway-env's IDM on the nearest occupant ahead, no lane change."""

    def act(self, action: Any = None) -> None:
        """IDM acceleration (highway-env's, clipped to +-ACC_MAX); crashed vehicles keep still."""
        if self.crashed:
            return
        acc = self.acceleration(ego_vehicle=self, front_vehicle=self.leader())
        self.action = {"steering": 0.0, "acceleration": float(np.clip(acc, -6.0, 6.0))}

    def leader(self, ignore_ego: bool = False) -> Vehicle | None:
        """The nearest other main-lane occupant at or ahead of this vehicle.

        The ego counts from within half a lane width plus highway-env's on-lane margin (never
        with ``ignore_ego``).
        """
        best, best_s = None, np.inf
        for other in self.road.vehicles:
            if other is self:
                continue
            if isinstance(other, _Ego) and (
                ignore_ego or abs(other.position[1] - C["main_lane_lateral"]) > OCCUPIES_MAIN_WITHIN
            ):
                continue
            if self.position[0] <= other.position[0] < best_s:
                best, best_s = other, other.position[0]
        return best


class _MergeRoad(Road):
    """highway-env's Road stepping, with the ego-only crash rule of this scenario."""

    def step(self, dt: float) -> None:
        """Moves every vehicle, then checks the ego against the traffic and the lane's end."""
        for vehicle in self.vehicles:
            vehicle.step(dt)
        ego = self.vehicles[0]
        if ego.crashed:
            return
        zero = np.zeros(2)
        hits = [
            other
            for other in self.vehicles[1:]
            if utils.are_polygons_intersecting(ego.polygon(), other.polygon(), zero, zero)[0]
        ]
        road_end = ego.position[0] >= C["merge_end"] and ego.position[1] >= MERGED_BELOW
        if hits or road_end:
            for vehicle in [ego, *hits]:
                vehicle.crashed = True
                vehicle.speed = 0.0


class HighwayMergeReferenceEnv(MergeEnv):
    """The v0 / v1 merging task on highway-env; 20-d normalised observation, 5 actions."""

    @classmethod
    def default_config(cls) -> dict:
        """highway-env's merge config plus ``version`` and ``factors`` (None: the defaults)."""
        config = super().default_config()
        config.update(
            {
                "version": "v0",
                "factors": None,
                "simulation_frequency": int(C["simulation_frequency"]),
                "policy_frequency": int(C["policy_frequency"]),
            }
        )
        return config

    def configure(self, config: dict | None) -> None:
        """highway-env's configure, then validation of ``version`` and ``factors``."""
        super().configure(config)
        version = self.config["version"]
        if version not in FAMILIES:
            raise ValueError(f"version must be one of {sorted(FAMILIES)}, got {version!r}")
        family = FAMILIES[version]
        factors = self.config["factors"]
        if factors is None:
            factors = [f.default_value for f in family.factors]
        # The family's checks: shape, finiteness, physical range (extrapolation allowed).
        self.factors = family.validate(
            torch.as_tensor(factors, dtype=torch.float64).reshape(1, -1),
            allow_extrapolation=True,
        ).double()
        self.rear_model = REAR_MODELS[version]
        self.traffic_speed = float(self.factors[0, 1]) if version == "v0" else C["v1_traffic_speed"]

    def define_spaces(self) -> None:
        """The appendix's spaces instead of highway-env's observation and action types."""
        self.observation_space = gymnasium.spaces.Box(
            -np.inf, np.inf, (OBSERVATION_DIM,), np.float32
        )
        self.action_space = gymnasium.spaces.Discrete(NUM_ACTIONS)

    # ---- scene --------------------------------------------------------------------------------
    def _make_road(self) -> None:
        net = RoadNetwork()
        c, s = LineType.CONTINUOUS_LINE, LineType.STRIPED
        for lateral, lines in ((0.0, (c, s)), (C["main_lane_lateral"], (s, s))):
            net.add_lane(
                "a",
                "b",
                StraightLane(
                    [0, lateral], [_ROAD_LENGTH, lateral], line_types=lines, speed_limit=None
                ),
            )
        merge = C["merge_lane_lateral"]
        net.add_lane(
            "j",
            "k",
            StraightLane([0, merge], [C["merge_end"], merge], line_types=(s, c), speed_limit=None),
        )
        self.road = _MergeRoad(network=net, np_random=self.np_random)

    def _make_vehicles_from(self, row: np.ndarray) -> None:
        fields = sim.unpack(torch.as_tensor(row, dtype=torch.float64))
        st = {k: v.numpy() for k, v in fields.items()}
        ego = _Ego(self.road, np.array([st["ego_s"], st["ego_l"]]), float(st["ego_v"]))
        ego.target_lateral = float(st["ego_target_l"])
        ego.lateral_speed = float(st["ego_vlat"])
        ego.crashed = bool(st["ego_crashed"] > 0.5)
        ego.action = {"steering": 0.0, "acceleration": float(st["ego_acc"])}
        self.road.vehicles = [ego]
        for s_, v_, crashed, acc in zip(
            st["veh_s"], st["veh_v"], st["veh_crashed"], st["veh_acc"], strict=True
        ):
            vehicle = _MainLaneVehicle(
                self.road,
                np.array([s_, C["main_lane_lateral"]]),
                speed=float(v_),
                target_speed=self.traffic_speed,
                enable_lane_change=False,
            )
            vehicle.crashed = bool(crashed > 0.5)
            vehicle.action = {"steering": 0.0, "acceleration": float(acc)}
            self.road.vehicles.append(vehicle)
        self.vehicle = ego
        self._rear_memory = (float(st["rear_idx"]), float(st["coop"]), float(st["v_ref"]))

    def state(self) -> np.ndarray:
        """The simulator state row (`state.py`'s columns), float64."""
        ego, others = self.vehicle, self.road.vehicles[1:]
        rear_idx, coop, v_ref = self._rear_memory
        fields = {
            "ego_s": ego.position[0],
            "ego_l": ego.position[1],
            "ego_v": ego.speed,
            "ego_vlat": ego.lateral_speed,
            "ego_target_l": ego.target_lateral,
            "ego_crashed": float(ego.crashed),
            "ego_acc": ego.action["acceleration"],
            "veh_s": [v.position[0] for v in others],
            "veh_v": [v.speed for v in others],
            "veh_crashed": [float(v.crashed) for v in others],
            "veh_acc": [v.action["acceleration"] for v in others],
            "rear_idx": rear_idx,
            "coop": coop,
            "v_ref": v_ref,
        }
        return sim.pack(
            {k: torch.as_tensor(v, dtype=torch.float64) for k, v in fields.items()}
        ).numpy()

    # ---- gymnasium API ------------------------------------------------------------------------
    def reset(
        self, *, seed: int | None = None, options: dict | None = None
    ) -> tuple[np.ndarray, dict]:
        """A new episode from ``options["state"]`` (a state row), else a random start state."""
        gymnasium.Env.reset(self, seed=seed)
        self.time = self.steps = 0
        self.decisions = 0
        row = None if options is None else options.get("state")
        if row is None:
            generator = torch.Generator().manual_seed(int(self.np_random.integers(2**31)))
            speed = torch.tensor([self.traffic_speed], dtype=torch.float64)
            row = initial_states(speed, generator)[0].numpy()
        row = np.asarray(row, dtype=np.float64)
        if row.shape != (sim.STATE_DIM,) or not np.isfinite(row).all():
            raise ValueError(
                f"start state must be {sim.STATE_DIM} finite values (state.py), "
                f"got shape {row.shape}"
            )
        self._make_road()
        self._make_vehicles_from(row)
        return self._observation(), {"state": self.state()}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        """One decision: the ego's action held for 15 substeps of highway-env's simulation."""
        if not self.action_space.contains(action):
            raise ValueError(f"action must be an integer in [0, {NUM_ACTIONS}), got {action!r}")
        before = torch.as_tensor(self.state())
        ego = self.vehicle
        acc, target = action_commands(
            torch.tensor(int(action)), torch.tensor(ego.target_lateral, dtype=torch.float64)
        )
        ego.target_lateral = float(target)
        # Held for the whole decision; highway-env's `clip_actions` may overwrite it in place.
        ego.action = {"steering": 0.0, "acceleration": float(acc)}
        self._simulate()
        self.decisions += 1
        after = torch.as_tensor(self.state())
        terms = {
            k: float(v) for k, v in reward_terms(before, torch.tensor(int(action)), after).items()
        }
        terminated = bool(ego.crashed or ego.position[0] >= C["merge_end"])
        truncated = self.decisions >= C["horizon"]
        info = {"state": after.numpy(), "reward_terms": terms, "crashed": ego.crashed}
        return self._observation(), sum(terms.values()), terminated, truncated, info

    def _simulate(self, action: Any = None) -> None:
        """highway-env's frame loop (``road.act(); road.step(dt)``).

        The rear model takes its turn between the traffic's decisions and the motion.
        """
        frames = int(self.config["simulation_frequency"] // self.config["policy_frequency"])
        dt = 1 / self.config["simulation_frequency"]
        for _ in range(frames):
            self.road.act()
            self._interactive_rear()
            self.road.step(dt)
            self.steps += 1

    def _interactive_rear(self) -> None:
        """Overrides the IDM decision of the vehicle right behind the unmerged ego."""
        ego, others = self.vehicle, self.road.vehicles[1:]
        behind = [
            (v.position[0], i) for i, v in enumerate(others) if v.position[0] < ego.position[0]
        ]
        if not behind or ego.position[1] <= LANE_CHANGE_DONE or ego.crashed:
            self._rear_memory = (-1.0, 0.0, 0.0)
            return
        _, index = max(behind)
        rear = others[index]
        rear_idx, coop, v_ref = self._rear_memory

        def t(x: float) -> torch.Tensor:
            return torch.tensor([x], dtype=torch.float64)

        rear_state = {
            "speed": t(rear.speed),
            "ego_speed": t(ego.speed),
            "ego_l": t(ego.position[1]),
            "ego_target_l": t(ego.target_lateral),
            "gap": t(ego.position[0] - rear.position[0]),
            "a_own": t(rear.action["acceleration"]),
            "a_free": lambda: t(float(np.clip(self._acceleration_ignoring_ego(rear), -6.0, 6.0))),
            "coop": torch.tensor([rear_idx == index and coop > 0.5]),
            "v_ref": t(v_ref),
        }
        # highway-env's own speed-limit clipping gives the ego's realised acceleration (it also
        # runs in the ego's step; clipping twice changes nothing).
        ego.clip_actions()
        ego_acc = ego.action["acceleration"]
        acc, new_coop, new_v_ref = self.rear_model(rear_state, t(ego_acc), self.factors)
        rear.action = {"steering": 0.0, "acceleration": float(np.clip(float(acc), -6.0, 6.0))}
        self._rear_memory = (float(index), float(new_coop), float(new_v_ref))

    @staticmethod
    def _acceleration_ignoring_ego(rear: _MainLaneVehicle) -> float:
        """highway-env's IDM of ``rear`` on its nearest main-lane leader, the ego left out."""
        return rear.acceleration(ego_vehicle=rear, front_vehicle=rear.leader(ignore_ego=True))

    def _observation(self) -> np.ndarray:
        return observe(torch.as_tensor(self.state())).numpy().astype(np.float32)


def register_reference_env() -> None:
    """Registers `REFERENCE_ID` with gymnasium (idempotent; done on import)."""
    if REFERENCE_ID not in gymnasium.registry:
        gymnasium.register(id=REFERENCE_ID, entry_point=f"{__name__}:HighwayMergeReferenceEnv")


def make_reference_torchrl_env(version: str, factors: Any = None, **kwargs: Any):
    """The reference backend as a TorchRL `GymWrapper` (one-hot actions, ``"observation"``)."""
    from torchrl.envs import GymWrapper

    env = gymnasium.make(REFERENCE_ID, config={"version": version, "factors": factors})
    return GymWrapper(env, **kwargs)


register_reference_env()
