"""The appendix's 20-d Highway-Merging observation of a simulator state, and its end rule.

Slots (layout.py): the ego, then the first and second front and rear vehicles on the main lane
(the lane the ego must merge into), nearest first. A missing neighbour (fewer than two vehicles
on a side) reads as far away at the range's edge (``dy = +-150`` m) at the ego's speed.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.layout import (
    DT,
    FIELDS_PER_SLOT,
    RELATIVE_RANGES,
    denormalise,
    normalise,
    slot_slice,
)
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = [
    "SAME_VEHICLE_TOLERANCE",
    "keeps_its_vehicle",
    "neighbours",
    "observation_is_terminal",
    "observe",
    "slot_change_weights",
]

_FAR = RELATIVE_RANGES[1][1]  # 150 m, the edge of the appendix's dy range
_SLOTS_PER_SIDE = 2
SAME_VEHICLE_TOLERANCE = 2.0
"""m: how far a slot's ``dy`` may move from what its ``dvy`` says over a decision while it holds
the same vehicle (consecutive main-lane vehicles start at least 35 m apart)."""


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


def keeps_its_vehicle(slot: torch.Tensor, next_slot: torch.Tensor) -> torch.Tensor:
    """Whether a relative slot holds the same vehicle at both ends of a decision: bool ``[...]``.

    ``slot`` and ``next_slot`` are the slot's physical fields ``[..., 4]`` (``dx, dy, dvx,
    dvy``). The same vehicle's ``dy`` moves by the trapezoid rule on ``dvy`` over ``DT``, up to
    `SAME_VEHICLE_TOLERANCE`; another vehicle (or one appearing from or leaving to beyond the
    range) jumps by tens of metres.
    """
    drift = next_slot[..., 1] - slot[..., 1] - DT * (slot[..., 3] + next_slot[..., 3]) / 2
    return drift.abs() < SAME_VEHICLE_TOLERANCE


def slot_change_weights(observation: torch.Tensor, next_observation: torch.Tensor) -> torch.Tensor:
    """Next-state error weights ``[..., 20]``: 0 on a neighbour slot whose vehicle changed.

    When a vehicle passes the ego, or the ego merges, a slot's next value belongs to another
    vehicle: a relabelling, no dynamics, that no per-vehicle kinematics can or need predict
    (the decoder's partition into vehicles, pattern (a), assumes a slot is one vehicle). The
    ego's slot and every slot that keeps its vehicle weigh 1. Inputs are normalised.
    """
    # The neighbour slots as [..., 4 slots, 4 fields]; `keeps_its_vehicle` reads the last dim.
    slots = denormalise(observation)[..., FIELDS_PER_SLOT:].unflatten(-1, (-1, FIELDS_PER_SLOT))
    next_slots = denormalise(next_observation)[..., FIELDS_PER_SLOT:].unflatten(
        -1, (-1, FIELDS_PER_SLOT)
    )
    kept = keeps_its_vehicle(slots, next_slots).to(observation)  # [..., 4]
    ego = torch.ones_like(observation[..., :FIELDS_PER_SLOT])
    return torch.cat([ego, kept.repeat_interleave(FIELDS_PER_SLOT, dim=-1)], dim=-1)
