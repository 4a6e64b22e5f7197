"""The Highway-Merging simulator state: named columns of one flat ``[..., STATE_DIM]`` tensor.

Wider than the 20-d observation: it holds every main-lane vehicle, the ego's lane-change target,
the crash flags and the interactive rear model's memory. Both backends read and write it, so a
fidelity test can start them from the same row.
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = [
    "FIELDS",
    "NUM_VEHICLES",
    "STATE_DIM",
    "pack",
    "rear_index",
    "unpack",
]

NUM_VEHICLES = int(SCENARIO["num_vehicles"])

# (name, width): ego longitudinal s / lateral l position, speed, lateral speed of the last
# substep, target lateral position, crashed flag and commanded acceleration of the current
# decision; per main-lane vehicle (all on the main lane, lateral position fixed) position, speed,
# crashed flag and acceleration of the last substep; the rear model's memory: index of the rear
# vehicle it last acted on (-1: none), whether that vehicle yields, and its speed when it
# accepted. The ego's acceleration is the one it holds (highway-env's clipped action).
FIELDS: tuple[tuple[str, int], ...] = (
    ("ego_s", 1),
    ("ego_l", 1),
    ("ego_v", 1),
    ("ego_vlat", 1),
    ("ego_target_l", 1),
    ("ego_crashed", 1),
    ("ego_acc", 1),
    ("veh_s", NUM_VEHICLES),
    ("veh_v", NUM_VEHICLES),
    ("veh_crashed", NUM_VEHICLES),
    ("veh_acc", NUM_VEHICLES),
    ("rear_idx", 1),
    ("coop", 1),
    ("v_ref", 1),
)
_OFFSETS: dict[str, slice] = {}
_start = 0
for _name, _width in FIELDS:
    _OFFSETS[_name] = slice(_start, _start + _width)
    _start += _width
STATE_DIM = _start


def unpack(state: torch.Tensor) -> dict[str, torch.Tensor]:
    """Named views of ``state [..., STATE_DIM]``: scalars ``[...]``, vehicles ``[..., N]``."""
    if state.shape[-1] != STATE_DIM:
        raise ValueError(f"highway-merge state must have {STATE_DIM} columns, got {state.shape}")
    return {
        name: state[..., _OFFSETS[name]] if width > 1 else state[..., _OFFSETS[name].start]
        for name, width in FIELDS
    }


def pack(fields: dict[str, torch.Tensor]) -> torch.Tensor:
    """Inverse of `unpack`; every field of `FIELDS` must be present."""
    missing = [name for name, _ in FIELDS if name not in fields]
    if missing:
        raise KeyError(f"highway-merge state fields missing: {missing}")
    return torch.cat([fields[n] if w > 1 else fields[n].unsqueeze(-1) for n, w in FIELDS], dim=-1)


def rear_index(veh_s: torch.Tensor, ego_s: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Index ``[...]`` of the main-lane vehicle right behind the ego, and whether there is one."""
    behind = torch.where(veh_s < ego_s[..., None], veh_s, -torch.inf)
    best, index = behind.max(dim=-1)
    return index, torch.isfinite(best)
