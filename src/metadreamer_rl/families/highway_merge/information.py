"""What knowing the task is worth on Highway-Merging: the value of information over merging rules.

A task family rewards meta-learning only if the best policy differs between tasks. This module
measures that directly on the batched simulator, without any learning: a grid of closed-loop
merging rules (`RULES`, each reads the observation as a reactive policy does) runs from the
same drawn start states on a grid of tasks. The best single rule over all tasks is what a
task-blind policy of that class can reach; the mean over tasks of each task's own best rule is
what a policy told the task can reach. Their difference is the value of information (VOI): an
upper bound, within the class, of what inferring the task can add to a policy's return.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict

from metadreamer_rl import keys
from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.env import HighwayMergeEnv
from metadreamer_rl.families.highway_merge.layout import denormalise, slot_slice
from metadreamer_rl.families.highway_merge.reward import reward_terms
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = ["RULES", "MergeRule", "information_value", "rule_actions", "rule_returns", "task_grid"]

_IDLE, _MERGE, _ACCELERATE, _BRAKE = 0, 1, 3, 4
# The ego is still on the merging lane while its centre is beyond the lane marking.
_ON_MERGING_LANE_ABOVE = (SCENARIO["main_lane_lateral"] + SCENARIO["merge_lane_lateral"]) / 2
_MIN_FRONT_GAP = 8.0  # m, centre to centre: no rule merges into its front vehicle


class MergeRule(NamedTuple):
    """Wait with ``wait_action`` until the rear gap is ``>= min_rear_gap + headway * closing``.

    Then change lanes (also needing `_MIN_FRONT_GAP` to the front vehicle); once merged, do
    ``after_action``. ``pulse_action`` (an action index, or -1 for none) replaces the waiting
    and the after-merge action on every second decision: a rule that pulses its acceleration,
    which the reward's give-way bonus pays for.
    """

    wait_action: int
    min_rear_gap: float  # m, centre to centre
    headway: float  # s per m/s of the rear vehicle's closing speed
    after_action: int
    pulse_action: int


_NO_PULSE = -1
_LONGITUDINAL = (_IDLE, _ACCELERATE, _BRAKE)
RULES: tuple[MergeRule, ...] = tuple(
    MergeRule(*values)
    for values in itertools.product(
        _LONGITUDINAL, (6.0, 10.0, 20.0), (0.0, 1.5), _LONGITUDINAL, (_NO_PULSE, *_LONGITUDINAL)
    )
)
"""216 rules: merge at once, or wait (idle, faster, slower) for a gap to open; pulsed or not."""


def task_grid(env_cls: type[HighwayMergeEnv], points: int = 4) -> torch.Tensor:
    """``points`` evenly spaced values per factor over its range, every combination ``[P^K, K]``."""
    if points < 2:
        raise ValueError(f"points must be >= 2 (both ends of each range), got {points}")
    family = env_cls.family
    axes = [
        torch.linspace(low, high, points)
        for low, high in zip(family.low().tolist(), family.high().tolist(), strict=True)
    ]
    return torch.cartesian_prod(*axes).reshape(-1, len(axes))


def rule_actions(observation: torch.Tensor, rules: torch.Tensor, decision: int) -> torch.Tensor:
    """Action indices ``[B]`` of one rule per row (``rules [B, 5]``, `MergeRule`'s fields)."""
    raw = denormalise(observation)
    ego, front, rear = (raw[:, slot_slice(s)] for s in ("ego", "front1", "rear1"))
    wait, min_gap, headway, after, pulse = rules.unbind(-1)
    if decision % 2 == 1:
        pulsing = pulse != _NO_PULSE
        wait, after = torch.where(pulsing, pulse, wait), torch.where(pulsing, pulse, after)
    rear_gap, closing = -rear[:, 1], rear[:, 3].clamp_min(0.0)
    gap_open = (rear_gap >= min_gap + headway * closing) & (front[:, 1] >= _MIN_FRONT_GAP)
    waiting = torch.where(gap_open, _MERGE, wait)
    return torch.where(ego[:, 0] > _ON_MERGING_LANE_ABOVE, waiting, after).long()


@torch.no_grad()
def rule_returns(
    env_cls: type[HighwayMergeEnv],
    factors: torch.Tensor,
    rules: Sequence[MergeRule] = RULES,
    *,
    starts: int = 64,
    seed: int = 0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Mean return, crash rate and give-way bonuses ``[R, K]`` of every rule on every task.

    Means over the drawn starts; bonuses: the decisions of an episode that the reward's
    give-way term pays (`reward.py`), which tell how much of a return that term makes. Every
    rule meets the same ``starts`` start states of each task: one env per rule, seeded
    alike (a max over rules of returns from different starts would favour luck).
    """
    if starts < 1:
        raise ValueError(f"starts must be >= 1, got {starts}")
    tasks = torch.as_tensor(factors, dtype=torch.float32).repeat_interleave(starts, 0)
    rollouts = zip(*(_rollout(env_cls, tasks, rule, seed) for rule in rules), strict=True)
    shape = (len(rules), len(factors), starts)
    return tuple(torch.stack(values).double().view(shape).mean(-1) for values in rollouts)


def _rollout(
    env_cls: type[HighwayMergeEnv], tasks: torch.Tensor, rule: MergeRule, seed: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Return, whether the ego crashed and give-way bonuses ``[B]`` of one rule per task row."""
    env = env_cls(tasks, seed=seed, categorical_action_encoding=True)
    B = len(tasks)
    rows = torch.tensor([rule], dtype=torch.float32).expand(B, -1)
    observation = env.reset()[keys.OBSERVATION]
    alive = torch.ones(B, dtype=torch.bool)
    returns = torch.zeros(B, dtype=torch.float64)
    crashed = torch.zeros(B, dtype=torch.bool)
    bonuses = torch.zeros(B, dtype=torch.int64)
    for decision in range(env_cls.horizon):
        action = rule_actions(observation, rows, decision)
        before = env._state.clone()
        out = env.step(TensorDict({keys.ACTION: action}, batch_size=[B]))[keys.NEXT]
        returns += torch.where(alive, out[keys.REWARD][:, 0].double(), 0.0)
        crashed |= alive & (sim.unpack(env._state)["ego_crashed"] > 0.5)
        # The merging term's costs are at most 2, so it exceeds half the bonus only when paid.
        merging = reward_terms(before, action, env._state)["merging"]
        bonuses += alive & (merging > SCENARIO["rear_yield_bonus"] / 2)
        alive &= ~out[keys.DONE][:, 0]
        observation = out[keys.OBSERVATION]
        if not alive.any():
            break
    return returns, crashed, bonuses


def information_value(returns: torch.Tensor) -> dict[str, float | int]:
    """The value of information of a rule-by-task return table ``[R, K]``.

    ``blind_rule``: the rule with the best mean over tasks, ``blind_return`` that mean;
    ``informed_return``: the mean over tasks of each task's best rule; ``value``: their
    difference (>= 0); ``largest_gain``: the most one task gains over the blind rule.
    """
    if returns.ndim != 2 or 0 in returns.shape:
        raise ValueError(f"returns must be [rules, tasks], got {tuple(returns.shape)}")
    mean_over_tasks = returns.mean(1)
    blind = int(mean_over_tasks.argmax())
    best_per_task = returns.max(0).values
    return {
        "blind_rule": blind,
        "blind_return": mean_over_tasks[blind].item(),
        "informed_return": best_per_task.mean().item(),
        "value": (best_per_task - returns[blind]).mean().item(),
        "largest_gain": (best_per_task - returns[blind]).max().item(),
    }
