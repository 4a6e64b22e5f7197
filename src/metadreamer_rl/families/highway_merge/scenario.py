"""Random Highway-Merging start states: the ego on the merging lane beside a platoon of traffic."""

from __future__ import annotations

import torch

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.dynamics import idm_acceleration
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = ["initial_states"]

C = SCENARIO


def initial_states(traffic_speed: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """Start states ``[B, STATE_DIM]`` for per-row traffic speeds ``[B]``.

    The ego starts on the merging lane 100-140 m before its end, 3-9 m/s slower than the
    traffic; `NUM_VEHICLES` main-lane vehicles follow one another 35-55 m apart (centre to
    centre) at the traffic speed +-1 m/s, the one right behind the ego 12-30 m behind it with
    two more behind that one. Their accelerations are IDM's on their leaders, so the reward's
    give-way term has a value to compare with at the first decision.
    """
    B, N = len(traffic_speed), sim.NUM_VEHICLES
    device, dtype = traffic_speed.device, traffic_speed.dtype

    def uniform(low: float, high: float, *shape: int) -> torch.Tensor:
        u = torch.rand(*shape, generator=generator, device=device, dtype=dtype)
        return low + (high - low) * u

    ego_s = C["merge_end"] - uniform(C["ego_distance_low"], C["ego_distance_high"], B)
    ego_v = (
        traffic_speed - uniform(C["ego_speed_deficit_low"], C["ego_speed_deficit_high"], B)
    ).clamp_min(0)
    rear_s = ego_s - uniform(C["rear_gap_low"], C["rear_gap_high"], B)
    spacing = uniform(C["vehicle_spacing_low"], C["vehicle_spacing_high"], B, N)
    spacing[:, 0] = 0.0
    offsets = spacing.cumsum(-1)
    rear = int(C["vehicles_behind_rear"])
    spread = C["vehicle_speed_spread"]
    veh_s = rear_s[:, None] + offsets - offsets[:, rear : rear + 1]
    veh_v = traffic_speed[:, None] + uniform(-spread, spread, B, N)
    has_leader = (torch.arange(N, device=device) < N - 1).expand(B, N)
    veh_acc = idm_acceleration(
        veh_v,
        traffic_speed[:, None],
        torch.cat([veh_s[:, 1:], veh_s[:, -1:]], 1) - veh_s,
        torch.cat([veh_v[:, 1:], veh_v[:, -1:]], 1),
        has_leader,
    )
    zeros, zeros_n = torch.zeros_like(ego_s), torch.zeros(B, N, device=device, dtype=dtype)
    merge_l = torch.full_like(ego_s, C["merge_lane_lateral"])
    return sim.pack(
        {
            "ego_s": ego_s,
            "ego_l": merge_l,
            "ego_v": ego_v,
            "ego_vlat": zeros,
            "ego_target_l": merge_l.clone(),
            "ego_crashed": zeros,
            "ego_acc": zeros,
            "veh_s": veh_s,
            "veh_v": veh_v,
            "veh_crashed": zeros_n,
            "veh_acc": veh_acc,
            "rear_idx": torch.full_like(ego_s, -1.0),
            "coop": zeros,
            "v_ref": zeros,
        }
    )
