"""Batched Highway-Merging dynamics in torch: IDM traffic, the ego's actions, the rear models.

One simulation substep (1/15 s, highway-env's integration frequency) of every vehicle of ``B``
scenarios at once; `simulate` repeats it over one decision period (layout.DT). The laws are
highway-env's (`Vehicle.step`'s Euler kinematics and `clip_actions`, `IDMVehicle`'s IDM with its
parameters and centre-to-centre gaps, `Road.neighbour_vehicles`' on-lane margin, rectangle
overlap as collision); the ego's lane change and the interactive rear models are ours and are
written once here. `state.py` names the state columns.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import torch

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.layout import ACTION_ACCELERATION
from metadreamer_rl.families.highway_merge.task import MPH, SCENARIO

__all__ = [
    "RearModel",
    "action_commands",
    "desired_gap",
    "hidas_rear_acceleration",
    "idm_acceleration",
    "proportional_rear_acceleration",
    "simulate",
    "substep",
]

C = SCENARIO
SUBSTEPS = round(C["simulation_frequency"] / C["policy_frequency"])
SUB_DT = 1.0 / C["simulation_frequency"]
MAIN_L, MERGE_L = C["main_lane_lateral"], C["merge_lane_lateral"]
# The ego has merged once its centre crosses the lane marking (highway-env's closest lane is
# then the main lane); it counts as an occupant of the main lane for the IDM followers from
# half a lane width plus the on-lane margin away (highway-env's Road.neighbour_vehicles).
MERGED_BELOW = (MAIN_L + MERGE_L) / 2
OCCUPIES_MAIN_WITHIN = C["lane_width"] / 2 + C["on_lane_margin"]
# The ego's lane change is done within the on-lane margin of the main lane's centre; the rear
# models act until then.
LANE_CHANGE_DONE = MAIN_L + C["on_lane_margin"]
_HALF_INV_SQRT_AB = 0.5 / math.sqrt(-C["idm_comfort_acc_max"] * C["idm_comfort_acc_min"])
if C["idm_delta"] != 4.0:  # `idm_acceleration` writes the free-road term as a fourth power
    raise ValueError(f"SCENARIO['idm_delta'] must be 4 (highway-env's), got {C['idm_delta']}")

# (rear_state, ego_acc, factors) -> (rear acceleration [B], new memory (coop, v_ref)).
# ``rear_state["a_free"]`` is a zero-argument callable (the rear vehicle's IDM on its leader with
# the ego left out), so that only a model that reads it pays for it.
RearModel = Callable[..., tuple[torch.Tensor, torch.Tensor, torch.Tensor]]


@functools.cache
def _index_constants(N: int, device: torch.device) -> tuple[torch.Tensor, torch.Tensor]:
    """Vehicle indices ``[N]`` and whether a vehicle is not the last one."""
    index = torch.arange(N, device=device)
    return index, index < N - 1


# highway-env's `utils.not_zero` guard of IDM's divisions; our gaps and target speeds are never
# negative, where it is ``clamp_min(_NOT_ZERO)``.
_NOT_ZERO = 1e-2


def desired_gap(speed: torch.Tensor, speed_difference: torch.Tensor) -> torch.Tensor:
    """IDM's desired centre-to-centre gap ``s*(v, dv)`` with highway-env's parameters."""
    return (
        speed * (C["idm_time_wanted"] + speed_difference * _HALF_INV_SQRT_AB)
        + C["idm_distance_wanted"]
    )


def idm_acceleration(
    speed: torch.Tensor,
    target_speed: torch.Tensor,
    gap: torch.Tensor,
    leader_speed: torch.Tensor,
    has_leader: torch.Tensor,
) -> torch.Tensor:
    """highway-env's `IDMVehicle.acceleration`, clipped to +-ACC_MAX as its `act` does.

    Args:
        speed: follower speeds.
        target_speed: desired speeds (broadcast against ``speed``).
        gap: centre-to-centre distance (>= 0) to the leader (ignored where there is none).
        leader_speed: the leader's longitudinal speed.
        has_leader: bool, whether a leader exists.
    """
    acc_max = C["idm_comfort_acc_max"]
    # Powers as products (delta = 4, and the square): pow is several times slower per element.
    ratio = speed.clamp_min(0) / target_speed.clamp_min(_NOT_ZERO)
    ratio = ratio * ratio
    free = acc_max - acc_max * (ratio * ratio)
    crowding = desired_gap(speed, speed - leader_speed) / gap.clamp_min(_NOT_ZERO)
    acc = torch.where(has_leader, free - acc_max * (crowding * crowding), free)
    return acc.clamp(-C["idm_acc_max"], C["idm_acc_max"])


def action_commands(action: torch.Tensor, target_lateral: torch.Tensor) -> tuple[torch.Tensor, ...]:
    """The ego's commanded acceleration and target lateral position from action indices ``[B]``.

    Lane changes move the target by one lane, clipped to the main lane and the merging lane (the
    appendix's left/right actions; the far-left lane 0 holds no traffic and is not offered).
    """
    acc = torch.zeros_like(target_lateral)
    acc = torch.where(action == 3, ACTION_ACCELERATION, acc)
    acc = torch.where(action == 4, -ACTION_ACCELERATION, acc)
    step = torch.where(action == 1, -C["lane_width"], 0.0) + torch.where(
        action == 2, C["lane_width"], 0.0
    )
    target = (target_lateral + step.to(target_lateral)).clamp(MAIN_L, MERGE_L)
    return acc, target


def _clip_acceleration(acc: torch.Tensor, speed: torch.Tensor, min_speed: float) -> torch.Tensor:
    """highway-env's `Vehicle.clip_actions` speed limits (with `SCENARIO["speed_limit_slack"]`)."""
    above, below = C["max_speed"] + C["speed_limit_slack"], min_speed - C["speed_limit_slack"]
    # Speeds rarely leave the limits: two reductions (cheaper than boolean masks) then spare
    # the clipping ops, with the same result.
    if speed.amax() <= above and speed.amin() >= below:
        return acc
    acc = torch.where(speed > above, torch.minimum(acc, C["max_speed"] - speed), acc)
    return torch.where(speed < below, torch.maximum(acc, min_speed - speed), acc)


def proportional_rear_acceleration(
    rear: dict[str, torch.Tensor], ego_acc: torch.Tensor, factors: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """v0: ``a_rear = p * a_ego`` until the ego has merged (the paper's law); no memory.

    ``p = factors[:, 0]``; ``a_ego`` is the ego's realised acceleration (its held command within
    its speed limits). Once the ego has merged the rear vehicle follows IDM (``a_own``).
    """
    unmerged = rear["ego_l"] >= MERGED_BELOW
    return (
        torch.where(unmerged, factors[:, 0] * ego_acc, rear["a_own"]),
        rear["coop"],
        rear["v_ref"],
    )


def hidas_rear_acceleration(
    rear: dict[str, torch.Tensor], ego_acc: torch.Tensor, factors: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """v1: our reading of Hidas' (2005) courtesy yielding, with ``(Dv [mph], b_f)`` factors.

    Hidas' lag vehicle responds to a merging vehicle that signals: it yields when the speed it
    must give up and the deceleration it must apply are both acceptable, and otherwise ignores it
    until the merge is done. Read here, per substep:

    - The rear vehicle considers the ego once the ego signals (its lane change toward the main
      lane is under way: its target is the main lane) and is at most
      ``SCENARIO["v1_interaction_range"]`` ahead, until the ego is within the on-lane margin
      of the main lane's centre (the lane change is done; IDM takes over).
    - It must slow from its speed ``v`` to the ego's ``v_e`` before closing to IDM's jam gap
      ``s0`` from the gap ``s``: it needs the deceleration ``b = (v - v_e)^2 / (2 (s - s0))``
      (0 when it is not faster) and gives up ``v - v_e`` of speed. It accepts to yield when
      ``b <= b_f`` and ``v - v_e <= Dv``; the acceptance holds for the rest of the merge
      (memory: ``coop``, and ``v_ref``, its speed at acceptance).
    - Yielding, it brakes at ``b`` (or follows its leader where that is harder), never harder
      than ``b_f`` and never below ``v_ref - Dv``. Not yielding, it follows its own leader
      (IDM) as if the ego were not there.
    """
    max_decrease, b_f = factors[:, 0] * MPH, factors[:, 1]
    speed, gap = rear["speed"], rear["gap"]
    engaged = (
        (rear["ego_target_l"] <= MAIN_L)
        & (rear["ego_l"] > LANE_CHANGE_DONE)
        & (gap <= C["v1_interaction_range"])
    )
    closing = (speed - rear["ego_speed"]).clamp_min(0.0)
    room = gap - C["idm_distance_wanted"]
    # Unreachable without braking past the jam gap: infinite; nothing to shed: 0.
    needed = torch.where(room > 0, closing * closing / (2.0 * room), math.inf)
    needed = torch.where(closing > 0, needed, 0.0)
    accept = (needed <= b_f) & (speed - rear["ego_speed"] <= max_decrease)
    coop = engaged & (rear["coop"] | accept)
    v_ref = torch.where(rear["coop"], rear["v_ref"], speed)
    yielding = torch.minimum(-needed, rear["a_own"]).clamp_min(-b_f)
    yielding = torch.where(speed <= v_ref - max_decrease, yielding.clamp_min(0.0), yielding)
    acc = torch.where(coop, yielding, torch.where(engaged, rear["a_free"](), rear["a_own"]))
    return acc, coop, torch.where(coop, v_ref, torch.zeros_like(v_ref))


def _neighbours(
    all_s: torch.Tensor, all_v: torch.Tensor, ego_in_lane: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """Leaders of the main-lane vehicles, and the vehicle right behind the ego.

    ``all_s, all_v [B, N + 1]``: positions and speeds, the ego in column N. Returns each
    vehicle's leader's position and speed ``[B, N]`` and whether it has one, and the rear
    vehicle's index ``[B]`` and whether it exists. highway-env's leader rule: the nearest other
    occupant at or ahead of the vehicle's position.
    """
    N = all_s.shape[1] - 1
    veh_s, ego_s = all_s[:, :N], all_s[:, N:]
    index, not_last = _index_constants(N, all_s.device)
    # In index order (for finite floats ``a >= b`` exactly when ``a - b >= 0``; a reduction of
    # the differences is cheaper than a boolean mask).
    if (veh_s[:, 1:] - veh_s[:, :-1]).amin() >= 0:
        # Fast path: the traffic is in index order (IDM vehicles on one lane do not overtake),
        # so each vehicle's leader is the next index, or the ego where it sits in between, and
        # the rear vehicle is the last one behind the ego. Selecting the leaders by `where`
        # spares the general path's gathers.
        behind = veh_s < ego_s
        next_not_behind = torch.cat([~behind[:, 1:], torch.ones_like(behind[:, :1])], dim=1)
        ego_between = ego_in_lane[:, None] & (veh_s <= ego_s) & next_not_behind
        # Column i + 1 of all_s is vehicle i's next one, and the ego for the last vehicle (which
        # only has a leader where the ego is between).
        leader_s = torch.where(ego_between, ego_s, all_s[:, 1:])
        leader_v = torch.where(ego_between, all_v[:, N:], all_v[:, 1:])
        count = behind.sum(-1)
        return leader_s, leader_v, ego_between | not_last, (count - 1).clamp_min(0), count > 0
    order_s = torch.cat([veh_s, ego_s.masked_fill(~ego_in_lane[:, None], math.inf)], dim=1)
    order = order_s.argsort(dim=1, stable=True)  # [B, N + 1]
    next_in_order = torch.cat([order[:, 1:], order[:, -1:]], dim=1)
    leader = torch.empty_like(order).scatter_(1, order, next_in_order)[:, :N]
    exists = torch.isfinite(order_s.gather(1, leader)) & (leader != index)
    rear, has_rear = sim.rear_index(veh_s, ego_s[:, 0])
    return all_s.gather(1, leader), all_v.gather(1, leader), exists, rear, has_rear


def _acceleration_ignoring_ego(
    veh_s: torch.Tensor, veh_v: torch.Tensor, rear: torch.Tensor, traffic_speed: torch.Tensor
) -> torch.Tensor:
    """IDM acceleration ``[B]`` of vehicle ``rear`` on its nearest main-lane leader, not the ego."""
    index = _index_constants(veh_s.shape[1], veh_s.device)[0]
    rear_s = veh_s.gather(1, rear[:, None])
    ahead = (veh_s >= rear_s) & (index != rear[:, None])
    leader_s, leader = torch.where(ahead, veh_s, math.inf).min(-1)
    has_leader = torch.isfinite(leader_s)
    return idm_acceleration(
        veh_v.gather(1, rear[:, None])[:, 0],
        traffic_speed,
        torch.where(has_leader, leader_s - rear_s[:, 0], 0.0),
        veh_v.gather(1, leader[:, None])[:, 0],
        has_leader,
    )


def substep(
    st: dict[str, torch.Tensor],
    traffic_speed: torch.Tensor,
    factors: torch.Tensor,
    rear_model: RearModel,
) -> dict[str, torch.Tensor]:
    """One 1/15 s substep of ``B`` scenarios.

    ``st`` holds `state.unpack`'s fields, except that the vehicles and the ego share
    ``all_s``, ``all_v`` and ``all_crashed`` ``[B, N + 1]`` (the ego in column N, so one
    kinematic update serves all). All vehicles decide from the substep's start state, then all
    move (highway-env's ``road.act(); road.step(dt)``), then the ego's collisions are checked.
    ``st["ego_acc"]`` is the ego's held acceleration: highway-env's `clip_actions` overwrites the
    ego's action in place, so a speed-limited acceleration holds until the next decision.
    """
    all_s, all_v, all_crashed = st["all_s"], st["all_v"], st["all_crashed"]
    N = all_s.shape[1] - 1
    veh_s, ego_s, ego_v = all_s[:, :N], all_s[:, N], all_v[:, N]
    ego_l, ego_crashed = st["ego_l"], all_crashed[:, N]

    # Decisions. Crashed vehicles stand still (acceleration -speed = 0, highway-env's rule).
    # The ego's lateral position stays within [MAIN_L, MERGE_L] (its targets are clamped there),
    # so distances to the main lane's centre need no abs().
    in_lane = ego_l <= MAIN_L + OCCUPIES_MAIN_WITHIN
    leader_s, leader_v, has_lead, rear, has_rear = _neighbours(all_s, all_v, in_lane)
    interactive = has_rear & (ego_l > LANE_CHANGE_DONE) & ~ego_crashed
    veh_v, rear_column = all_v[:, :N], rear[:, None]
    acc = idm_acceleration(veh_v, traffic_speed[:, None], leader_s - veh_s, leader_v, has_lead)
    rear_s, rear_v = veh_s.gather(1, rear_column)[:, 0], veh_v.gather(1, rear_column)[:, 0]
    a_own = acc.gather(1, rear_column)[:, 0]

    # The ego's realised acceleration (its held command within the speed limits; a crashed
    # vehicle's is -speed = 0), the one the proportional rear vehicle responds to.
    ego_acc = _clip_acceleration(st["ego_acc"], ego_v, C["ego_min_speed"])
    ego_acc = ego_acc.masked_fill(ego_crashed, 0.0)
    same_rear = interactive & (st["rear_idx"] == rear)
    rear_state = {
        "speed": rear_v,
        "ego_speed": ego_v,
        "ego_l": ego_l,
        "ego_target_l": st["ego_target_l"],
        "gap": ego_s - rear_s,
        "a_own": a_own,
        "a_free": lambda: _acceleration_ignoring_ego(veh_s, veh_v, rear, traffic_speed),
        "coop": same_rear & st["coop"],
        "v_ref": st["v_ref"],
    }
    rear_acc, coop, v_ref = rear_model(rear_state, ego_acc, factors)
    coop &= interactive  # the memory only lives while the model acts
    v_ref = v_ref.masked_fill(~coop, 0.0)
    rear_acc = rear_acc.clamp(-C["idm_acc_max"], C["idm_acc_max"])
    # The rear model's acceleration replaces the rear vehicle's own where it acts.
    acc.scatter_(1, rear_column, torch.where(interactive, rear_acc, a_own)[:, None])
    # A crashed vehicle's speed is 0 (see below), so its acceleration -speed is 0 too.
    acc = _clip_acceleration(acc, veh_v, C["min_speed"]).masked_fill(all_crashed[:, :N], 0.0)
    # The ego joins as column N (written into place: cheaper than a concatenation).
    all_acc = torch.empty_like(all_v)
    all_acc[:, :N], all_acc[:, N] = acc, ego_acc
    lateral = ((st["ego_target_l"] - ego_l) / SUB_DT).clamp(
        -C["lane_change_speed"], C["lane_change_speed"]
    )
    lateral = lateral.masked_fill(ego_crashed, 0.0)

    # Motion: highway-env's Euler step (position with the old speed, then the speed).
    new = dict(st)
    new["all_s"] = new_s = torch.add(all_s, all_v, alpha=SUB_DT)
    new["all_v"] = torch.add(all_v, all_acc, alpha=SUB_DT)
    new["veh_acc"] = acc
    new["ego_acc"] = ego_acc
    new["ego_l"] = new_l = torch.add(ego_l, lateral, alpha=SUB_DT)
    new["ego_vlat"] = lateral

    # Collisions: axis-aligned rectangles (every heading is 0) touching or overlapping; the end
    # of the merging lane for an ego that has not merged. A crash stops both vehicles at once
    # (see reference.py's list of deviations).
    new_ego_s = new_s[:, N]
    hit = ((new_s[:, :N] - new_ego_s[:, None]).abs() <= C["vehicle_length"]) & (
        (new_l <= MAIN_L + C["vehicle_width"]) & ~ego_crashed
    )[:, None]
    road_end = (new_ego_s >= C["merge_end"]) & (new_l >= MERGED_BELOW)
    stopped = torch.empty_like(all_crashed)
    stopped[:, :N], stopped[:, N] = hit, hit.any(-1) | road_end
    new["all_crashed"] = all_crashed | stopped
    new["all_v"] = new["all_v"].masked_fill(stopped, 0.0)
    new["rear_idx"] = rear.masked_fill(~interactive, -1)
    new["coop"] = coop
    new["v_ref"] = v_ref
    return new


def simulate(
    state: torch.Tensor,
    action: torch.Tensor,
    traffic_speed: torch.Tensor,
    factors: torch.Tensor,
    rear_model: RearModel,
) -> torch.Tensor:
    """One decision period (`SUBSTEPS` substeps) under action indices ``[B]``.

    ``state`` holds `state.py`'s columns; the ego's lateral position and target must lie in
    ``[MAIN_L, MERGE_L]`` (the start states and every action keep them there).
    """
    st = sim.unpack(state)
    acc_cmd, target = action_commands(action, st["ego_target_l"])
    st["ego_target_l"] = target
    st["ego_acc"] = acc_cmd
    # Inside the loop: the ego as column N of the vehicles' positions, speeds and crash flags;
    # flags and indices as bool / long (the state row stores them as floats).
    st["all_s"] = torch.cat([st.pop("veh_s"), st.pop("ego_s")[:, None]], 1)
    st["all_v"] = torch.cat([st.pop("veh_v"), st.pop("ego_v")[:, None]], 1)
    crashed = torch.cat([st.pop("veh_crashed"), st.pop("ego_crashed")[:, None]], 1)
    st["all_crashed"] = crashed > 0.5
    st["coop"] = st["coop"] > 0.5
    st["rear_idx"] = st["rear_idx"].round().long()
    # The simulator is not differentiated through; inference mode trims the per-op overhead
    # that dominates these small tensors. The clone returns an ordinary tensor.
    with torch.inference_mode():
        for _ in range(SUBSTEPS):
            st = substep(st, traffic_speed, factors, rear_model)
        N = st["all_s"].shape[1] - 1
        for name in ("s", "v", "crashed"):
            values = st.pop(f"all_{name}").to(state.dtype)
            st[f"veh_{name}"], st[f"ego_{name}"] = values[:, :N], values[:, N]
        st["coop"] = st["coop"].to(state.dtype)
        st["rear_idx"] = st["rear_idx"].to(state.dtype)
        packed = sim.pack(st)
    return packed.clone()
