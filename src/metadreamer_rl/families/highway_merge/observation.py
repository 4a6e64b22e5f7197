"""The appendix's 20-d Highway-Merging observation of a simulator state, and its end rule.

Slots (layout.py): the ego, then the first and second front and rear vehicles on the main lane
(the lane the ego must merge into), nearest first. A missing neighbour (fewer than two vehicles
on a side) reads as far away at the range's edge (``dy = +-150`` m) at the ego's speed.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.layout import (
    RELATIVE_RANGES,
    denormalise,
    normalise,
    slot_slice,
)
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = ["neighbours", "observation_is_terminal", "observe"]

_FAR = RELATIVE_RANGES[1][1]  # 150 m, the edge of the appendix's dy range
_SLOTS_PER_SIDE = 2


def neighbours(state: torch.Tensor) -> dict[str, tuple[torch.Tensor, torch.Tensor]]:
    """Indices ``[..., 2]`` and presence of the nearest front and rear main-lane vehicles.

    Front: at or ahead of the ego's position; rear: behind it (highway-env's tie rule).
    """
    st = sim.unpack(state)
    offset = st["veh_s"] - st["ego_s"][..., None]
    front = torch.where(offset >= 0, offset, torch.inf)
    rear = torch.where(offset < 0, -offset, torch.inf)
    out = {}
    for side, distance in (("front", front), ("rear", rear)):
        best, index = distance.topk(_SLOTS_PER_SIDE, dim=-1, largest=False)
        out[side] = (index, torch.isfinite(best))
    return out


def observe(state: torch.Tensor) -> torch.Tensor:
    """Normalised observation ``[..., 20]`` of simulator states ``[..., STATE_DIM]``."""
    st = sim.unpack(state)
    ego_l, ego_v, ego_vlat = st["ego_l"], st["ego_v"], st["ego_vlat"]
    columns = [ego_l, SCENARIO["merge_end"] - st["ego_s"], ego_vlat, ego_v]
    near = neighbours(state)
    for side, sign in (("front", 1.0), ("rear", -1.0)):
        index, present = near[side]
        dy = st["veh_s"].gather(-1, index) - st["ego_s"][..., None]
        dvy = st["veh_v"].gather(-1, index) - ego_v[..., None]
        dy = torch.where(present, dy, sign * _FAR)
        dvy = torch.where(present, dvy, 0.0)
        for k in range(_SLOTS_PER_SIDE):
            columns += [SCENARIO["main_lane_lateral"] - ego_l, dy[..., k], -ego_vlat, dvy[..., k]]
    return normalise(torch.stack(columns, dim=-1))


def observation_is_terminal(observation: torch.Tensor) -> torch.Tensor:
    """Ended episodes from normalised observations ``[..., 20]``: bool ``[..., 1]``.

    The ego has passed the end of the merging area (``y <= 0``; an ego still on the merging lane
    there has crashed into its end), or it overlaps its first front or rear vehicle (a crash:
    crashed vehicles stand still, so the overlap lasts until the decision's end).
    """
    raw = denormalise(observation)
    passed = raw[..., 1:2] <= 0
    overlap = torch.zeros_like(passed)
    for slot in ("front1", "rear1"):
        dx, dy = raw[..., slot_slice(slot)][..., 0:1], raw[..., slot_slice(slot)][..., 1:2]
        overlap |= (dx.abs() <= SCENARIO["vehicle_width"]) & (
            dy.abs() <= SCENARIO["vehicle_length"]
        )
    return passed | overlap
