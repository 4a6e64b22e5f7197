"""Highway-Merging factor speculators: the rear model's parameters from transitions (for SFI).

Both read ``"observation"``, ``"action"`` and ``("next", "observation")`` of transitions
``[..., T]``. The mean acceleration of a vehicle over a decision is the change of its absolute
speed (for the rear vehicle: ego speed + relative speed of the rear slot); a transition counts
when the rear model acts throughout (v0: the ego stays on the merging lane; v1: the ego's lane
change toward the main lane is under way at both ends), the episode goes on, and the rear slot
holds the same vehicle at both ends (its relative position moves as its relative speed says),
more than a vehicle length behind the ego.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.families.highway_merge.dynamics import LANE_CHANGE_DONE, MERGED_BELOW
from metadreamer_rl.families.highway_merge.layout import (
    DT,
    RELATIVE_RANGES,
    denormalise,
    slot_slice,
)
from metadreamer_rl.families.highway_merge.observation import (
    keeps_its_vehicle,
    observation_is_terminal,
)
from metadreamer_rl.families.highway_merge.task import (
    HIGHWAY_MERGE_V0,
    HIGHWAY_MERGE_V1,
    MPH,
    SCENARIO,
)

__all__ = [
    "rear_accelerations",
    "rear_samples",
    "speculate_hidas_factors",
    "speculate_proportional_factors",
]

_ALONGSIDE = SCENARIO["vehicle_length"]
_REAR = slot_slice("rear1")


def rear_samples(
    transitions: TensorDictBase, window: str = "merging_lane"
) -> dict[str, torch.Tensor]:
    """The rear vehicle's samples of each transition ``[..., T]``.

    ``valid`` (see the module docstring; ``window`` is ``"merging_lane"`` for v0's rear model,
    ``"lane_change"`` for v1's), the ego's (``ego_acc``) and the rear vehicle's (``rear_acc``)
    mean accelerations, the rear vehicle's speeds at both ends, and the first observation
    (``first_obs``).
    """
    observation = transitions.get(keys.OBSERVATION)
    next_observation = transitions.get((keys.NEXT, keys.OBSERVATION))
    samples = rear_accelerations(observation, next_observation, window)
    return {**samples, "first_obs": denormalise(observation[..., 0, :].double())}


def rear_accelerations(
    observation: torch.Tensor, next_observation: torch.Tensor, window: str = "merging_lane"
) -> dict[str, torch.Tensor]:
    """`rear_samples` of normalised observations ``[..., 20]`` and their successors, float64.

    ``valid``, ``ego_acc``, ``rear_acc``, ``rear_speed`` and ``rear_speed_next``; any leading
    dimensions.
    """
    if window not in ("merging_lane", "lane_change"):
        raise ValueError(f"window must be 'merging_lane' or 'lane_change', got {window!r}")
    obs, nxt = denormalise(observation.double()), denormalise(next_observation.double())
    if window == "merging_lane":
        acting = (obs[..., 0] >= MERGED_BELOW) & (nxt[..., 0] >= MERGED_BELOW)
    else:
        acting = (nxt[..., 0] < obs[..., 0] - 1e-6) & (nxt[..., 0] > LANE_CHANGE_DONE)
    rear, rear_next = obs[..., _REAR], nxt[..., _REAR]
    far = -RELATIVE_RANGES[1][1] + 1e-3
    valid = (
        acting
        & (rear[..., 1] > far)
        & (rear_next[..., 1] > far)
        & keeps_its_vehicle(rear, rear_next)
        # A rear vehicle alongside the ego may pass it for part of the decision, and follow
        # the IDM meanwhile.
        & (rear[..., 1] < -_ALONGSIDE)
        & (rear_next[..., 1] < -_ALONGSIDE)
        & ~observation_is_terminal(next_observation)[..., 0]
    )
    speed, speed_next = obs[..., 3] + rear[..., 3], nxt[..., 3] + rear_next[..., 3]
    return {
        "valid": valid,
        "ego_acc": (nxt[..., 3] - obs[..., 3]) / DT,
        "rear_acc": (speed_next - speed) / DT,
        "rear_speed": speed,
        "rear_speed_next": speed_next,
    }


def _neighbour_speed(obs: torch.Tensor) -> torch.Tensor:
    """Mean absolute speed of the observed (present) main-lane neighbours ``[...]``."""
    total = torch.zeros_like(obs[..., 0])
    count = torch.zeros_like(total)
    for slot in ("front1", "front2", "rear1", "rear2"):
        rel = obs[..., slot_slice(slot)]
        present = rel[..., 1].abs() < RELATIVE_RANGES[1][1] - 1e-3
        total += torch.where(present, obs[..., 3] + rel[..., 3], 0.0)
        count += present.to(total)
    return torch.where(count > 0, total / count.clamp_min(1), torch.nan)


def speculate_proportional_factors(transitions: TensorDictBase) -> torch.Tensor:
    """v0's ``(p, traffic_speed)`` ``[..., 2]`` of each task from its transitions ``[..., T]``.

    ``p``: least squares of the rear vehicle's mean acceleration on the ego's over the valid
    transitions (exact on clean data: ``a_rear = p * a_ego`` holds at every substep);
    0 (the default) where the ego never accelerated or braked beside a rear vehicle.
    ``traffic_speed``: the mean speed of the observed neighbours at the first transition (the
    start states draw them uniformly around the traffic speed, and the IDM has not yet slowed
    them), the default where none is observed. Both are clipped to the physical ranges.
    """
    s = rear_samples(transitions)
    w = s["valid"].double()
    numerator = (w * s["rear_acc"] * s["ego_acc"]).sum(-1)
    denominator = (w * s["ego_acc"].square()).sum(-1)
    p_factor, speed_factor = HIGHWAY_MERGE_V0.factors
    p = torch.where(denominator > 0, numerator / denominator.clamp_min(1e-12), 0.0)
    speed = _neighbour_speed(s["first_obs"])
    speed = torch.where(torch.isnan(speed), speed_factor.default_value, speed)
    return torch.stack(
        [
            p.clamp(p_factor.physical_low, p_factor.physical_high),
            speed.clamp(speed_factor.physical_low, speed_factor.physical_high),
        ],
        dim=-1,
    ).float()


def speculate_hidas_factors(transitions: TensorDictBase) -> torch.Tensor:
    """v1's ``(Dv [mph], b_f)`` ``[..., 2]``: rough lower bounds from the rear's braking.

    Valid decisions are those of a lane change under way (v1's rear model acts only then).
    ``b_f``: the hardest mean deceleration of the rear vehicle over a valid decision (a yielding
    rear vehicle brakes no harder than ``b_f``, so this is a lower bound, tight when it brakes at
    its limit for a whole decision). ``Dv``: the largest drop of the rear vehicle's speed seen
    over the valid decisions (a yielding vehicle gives up at most ``Dv``, up to one substep's
    braking past its floor; tight when it reaches the floor). Both bounds hold where braking
    comes from yielding only: braking for its own leader (dense traffic) also counts here, and
    the estimates can then exceed the factors. Where the rear vehicle never brakes, the
    factor's default is returned. Honest but weak: a rear vehicle that never had to yield shows
    neither parameter.
    """
    s = rear_samples(transitions, window="lane_change")
    valid = s["valid"]
    braking = torch.where(valid, -s["rear_acc"], 0.0).amax(-1)
    hi = torch.where(valid, torch.maximum(s["rear_speed"], s["rear_speed_next"]), -torch.inf)
    lo = torch.where(valid, torch.minimum(s["rear_speed"], s["rear_speed_next"]), torch.inf)
    drop = (hi.amax(-1) - lo.amin(-1)) / MPH
    dv_factor, bf_factor = HIGHWAY_MERGE_V1.factors
    b_f = torch.where(braking > 1e-3, braking, bf_factor.default_value)
    dv = torch.where(torch.isfinite(drop) & (drop > 1e-3), drop, dv_factor.default_value)
    return torch.stack(
        [
            dv.clamp(dv_factor.physical_low, dv_factor.physical_high),
            b_f.clamp(bf_factor.physical_low, bf_factor.physical_high),
        ],
        dim=-1,
    ).float()
