"""The value of information over merging rules: its arithmetic, the rules' actions, the rollouts."""

from __future__ import annotations

import pytest
import torch

from metadreamer_rl.families.highway_merge.env import HighwayMergeV0Env, HighwayMergeV1Env
from metadreamer_rl.families.highway_merge.information import (
    RULES,
    MergeRule,
    information_value,
    rule_actions,
    rule_returns,
    task_grid,
)
from metadreamer_rl.families.highway_merge.layout import normalise, slot_slice
from metadreamer_rl.families.highway_merge.outcomes import merge_outcomes
from metadreamer_rl.families.highway_merge.task import SCENARIO

IDLE, MERGE, ACCELERATE, BRAKE = 0, 1, 3, 4
NEVER_MERGES = MergeRule(IDLE, 1e9, 0.0, IDLE, -1)


def test_information_value_of_a_hand_table():
    # Rule 0 suits task 0, rule 1 task 1, rule 2 is the compromise a blind policy picks.
    returns = torch.tensor([[10.0, 0.0], [0.0, 10.0], [6.0, 6.0]])
    value = information_value(returns)
    assert value == {
        "blind_rule": 2,
        "blind_return": 6.0,
        "informed_return": 10.0,
        "value": 4.0,
        "largest_gain": 4.0,
    }
    # One rule best on every task: knowing the task is worth nothing.
    assert information_value(torch.tensor([[3.0, 5.0], [1.0, 2.0]]))["value"] == 0.0
    with pytest.raises(ValueError, match="rules, tasks"):
        information_value(torch.zeros(3))


def test_task_grid_spans_both_ends_of_every_range():
    grid = task_grid(HighwayMergeV1Env, 3)
    assert grid.shape == (9, 2)
    family = HighwayMergeV1Env.family
    assert torch.equal(grid.min(0).values, family.low().float())
    assert torch.equal(grid.max(0).values, family.high().float())
    with pytest.raises(ValueError, match="points"):
        task_grid(HighwayMergeV1Env, 1)


def _observation(*, ego_l: float, rear_gap: float, closing: float, front_gap: float = 40.0):
    raw = torch.zeros(1, 20)
    raw[0, slot_slice("ego")] = torch.tensor([ego_l, 120.0, 0.0, 20.0])
    raw[0, slot_slice("front1")] = torch.tensor([4.0 - ego_l, front_gap, 0.0, 0.0])
    raw[0, slot_slice("rear1")] = torch.tensor([4.0 - ego_l, -rear_gap, 0.0, closing])
    return normalise(raw)


def test_rule_actions_wait_merge_and_pulse():
    rule = torch.tensor([MergeRule(BRAKE, 10.0, 1.0, ACCELERATE, IDLE)], dtype=torch.float32)

    def act(decision, **state):
        return int(rule_actions(_observation(**state), rule, decision))

    assert act(0, ego_l=8.0, rear_gap=12.0, closing=3.0) == BRAKE  # 12 < 10 + 1 x 3
    assert act(0, ego_l=8.0, rear_gap=14.0, closing=3.0) == MERGE
    assert act(0, ego_l=8.0, rear_gap=14.0, closing=-3.0) == MERGE  # opening: no headway
    assert act(0, ego_l=8.0, rear_gap=30.0, closing=0.0, front_gap=6.0) == BRAKE  # front too close
    assert act(0, ego_l=4.0, rear_gap=5.0, closing=0.0) == ACCELERATE  # merged: after action
    assert act(1, ego_l=8.0, rear_gap=12.0, closing=3.0) == IDLE  # every second decision: pulse
    assert act(1, ego_l=4.0, rear_gap=5.0, closing=0.0) == IDLE


def test_rule_returns_equal_the_scripted_rollout_and_ignore_rule_order():
    factors = torch.tensor([[-1.0, 20.0], [1.0, 30.0]])
    merge_first = MergeRule(IDLE, -1e9, 0.0, IDLE, -1)
    returns, crashes, bonuses = rule_returns(
        HighwayMergeV0Env, factors, [NEVER_MERGES, merge_first], starts=16, seed=3
    )
    # A rule that never merges is the all-idle script of merge_outcomes (the same starts).
    idle = merge_outcomes(HighwayMergeV0Env, factors, starts=16, seed=3, script=())
    assert returns[0].tolist() == pytest.approx([row["return"] for row in idle], abs=1e-9)
    assert crashes[0].tolist() == pytest.approx([row["crash_rate"] for row in idle])
    swapped, *_ = rule_returns(
        HighwayMergeV0Env, factors, [merge_first, NEVER_MERGES], starts=16, seed=3
    )
    assert torch.equal(swapped.flip(0), returns)
    # An ego that never merges crashes into the end of its lane; merging avoids that mostly.
    assert crashes[0].min() == 1.0
    assert crashes[1].max() < 1.0
    # Bonuses: whole decisions, at most one per decision of the horizon.
    assert ((bonuses >= 0) & (bonuses <= HighwayMergeV0Env.horizon)).all()
    with pytest.raises(ValueError, match="starts"):
        rule_returns(HighwayMergeV0Env, factors, starts=0)


def test_the_rule_grid_is_the_documented_one():
    assert len(RULES) == 216 == len(set(RULES))
    assert {r.pulse_action for r in RULES} == {-1, IDLE, ACCELERATE, BRAKE}


def test_bonus_counts_are_the_give_way_terms_of_the_return(monkeypatch):
    factors = torch.tensor([[5.0, 1.0], [15.0, 3.5]])
    pulsing = [MergeRule(BRAKE, 6.0, 1.5, BRAKE, IDLE), MergeRule(ACCELERATE, 10.0, 0.0, IDLE, -1)]
    returns, _, bonuses = rule_returns(HighwayMergeV1Env, factors, pulsing, starts=8)
    assert bonuses.max() > 0
    # The same rollouts (the rules read observations only) without the bonus: the returns
    # fall by the bonus times the counted decisions.
    monkeypatch.setitem(SCENARIO, "rear_yield_bonus", 0.0)
    unpaid, *_ = rule_returns(HighwayMergeV1Env, factors, pulsing, starts=8)
    assert torch.allclose(returns - unpaid, 20.0 * bonuses, rtol=0, atol=1e-4)
