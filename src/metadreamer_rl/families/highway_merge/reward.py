"""The appendix's Highway-Merging reward ``R_v + R_m + R_c + R_a`` of one decision.

Readings of the appendix's terms (its prose fixes what its formula leaves open):

- Signs. The appendix writes ``R_v = clip(|v - v_env| / 10, 0, 1)`` and the gap terms of
  ``R_m`` as non-negative numbers while calling them rewards that *encourage* a speed near the
  traffic's and safe gaps; we add them with a minus sign (costs). The crash and action terms
  carry their own signs and are used as written.
- ``v_env``, "the environmental average speed": the mean speed of the main-lane vehicles.
- Gap terms: ``relu(s* - s) / s*`` for the ego and its first front vehicle and for the first
  rear vehicle and the ego, with highway-env's IDM ``s*(v, dv)`` and its centre-to-centre gap
  ``s``; a missing vehicle, or ``s* <= 0`` (a fast-opening gap needs no margin), costs nothing.
- ``+20 x (da_rear/dt < 0)``: a bonus when the vehicle right behind the ego brakes more at the
  end of this decision than at its start (by more than 1e-3 m/s^2, above float rounding), i.e.
  it starts to give way, which makes room for the merge. Both readings are of one vehicle: the
  bonus needs the same vehicle right behind the ego at both ends of the decision, so a rear
  vehicle that appears, disappears or changes (the ego passes one) pays nothing.
- ``R_c = -50`` once, on the decision in which the ego crashes (into a vehicle, or into the end
  of the merging lane).
"""

from __future__ import annotations

import torch

from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.dynamics import desired_gap
from metadreamer_rl.families.highway_merge.observation import neighbours
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = ["reward_terms", "total_reward"]

C = SCENARIO


def _gap_cost(speed: torch.Tensor, difference: torch.Tensor, gap: torch.Tensor) -> torch.Tensor:
    wanted = desired_gap(speed, difference)
    cost = (wanted - gap).clamp_min(0) / wanted.clamp_min(1e-6)
    return torch.where(wanted > 0, cost, torch.zeros_like(cost))


def _rear_gives_way(
    st: dict[str, torch.Tensor],
    nx: dict[str, torch.Tensor],
    after: torch.Tensor,
    is_there: torch.Tensor,
) -> torch.Tensor:
    """Whether the same vehicle is right behind the ego at both ends and its acceleration fell.

    ``after`` / ``is_there``: the vehicle right behind the ego at the end, and whether there is one.
    """
    before, was_there = sim.rear_index(st["veh_s"], st["ego_s"])
    a_before = st["veh_acc"].gather(-1, after[..., None])[..., 0]
    a_after = nx["veh_acc"].gather(-1, after[..., None])[..., 0]
    same = was_there & is_there & (before == after)
    return same & (a_after < a_before - C["rear_jerk_threshold"])


def reward_terms(
    state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor
) -> dict[str, torch.Tensor]:
    """The four terms ``[...]`` of the decision ``state --action--> next_state``.

    Args:
        state: simulator states before the decision, ``[..., STATE_DIM]``.
        action: action indices ``[...]``.
        next_state: simulator states after it.
    """
    st, nx = sim.unpack(state), sim.unpack(next_state)
    ego_v = nx["ego_v"]
    r_v = -((ego_v - nx["veh_v"].mean(-1)).abs() / C["speed_scale"]).clamp(0, 1)

    near = neighbours(next_state)
    f_index, f_present = near["front"][0][..., 0:1], near["front"][1][..., 0]
    r_index, r_present = near["rear"][0][..., 0:1], near["rear"][1][..., 0]
    front_s, front_v = (
        nx["veh_s"].gather(-1, f_index)[..., 0],
        nx["veh_v"].gather(-1, f_index)[..., 0],
    )
    rear_s, rear_v = (
        nx["veh_s"].gather(-1, r_index)[..., 0],
        nx["veh_v"].gather(-1, r_index)[..., 0],
    )
    front_cost = _gap_cost(ego_v, ego_v - front_v, front_s - nx["ego_s"])
    rear_cost = _gap_cost(rear_v, rear_v - ego_v, nx["ego_s"] - rear_s)
    jerk_down = _rear_gives_way(st, nx, r_index[..., 0], r_present)
    r_m = (
        -torch.where(f_present, front_cost, 0.0)
        - torch.where(r_present, rear_cost, 0.0)
        + C["rear_yield_bonus"] * jerk_down.to(ego_v)
    )

    newly_crashed = (nx["ego_crashed"] > 0.5) & (st["ego_crashed"] < 0.5)
    r_c = C["crash_reward"] * newly_crashed.to(ego_v)
    lane_change = (action == 1) | (action == 2)
    longitudinal = (action == 3) | (action == 4)
    r_a = -C["lane_change_cost"] * lane_change.to(ego_v) - C["acceleration_cost"] * longitudinal.to(
        ego_v
    )
    return {"velocity": r_v, "merging": r_m, "crash": r_c, "action": r_a}


def total_reward(
    state: torch.Tensor, action: torch.Tensor, next_state: torch.Tensor
) -> torch.Tensor:
    """``R_v + R_m + R_c + R_a`` as ``[..., 1]``."""
    terms = reward_terms(state, action, next_state)
    return sum(terms.values()).unsqueeze(-1)
