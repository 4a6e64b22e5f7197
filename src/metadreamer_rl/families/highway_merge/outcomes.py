"""What the rear model's factors do to a merge: outcomes of a scripted merge per factor value.

`merge_outcomes` runs one fixed merging script from many drawn start states at each of a set of
factor values (the corners and the centre of the factor box by default) and reports, per
value: how often the rear vehicle accepted to yield (v1's ``coop``), how hard it braked while
the ego changed lanes, the gap to it when the ego merged, the crash rate and the script's
return. Rows that differ clearly are what makes the factors worth inferring.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict
from tqdm.auto import tqdm

from metadreamer_rl import keys
from metadreamer_rl.families.highway_merge import state as sim
from metadreamer_rl.families.highway_merge.dynamics import MERGED_BELOW
from metadreamer_rl.families.highway_merge.env import (
    HighwayMergeEnv,
    HighwayMergeV0Env,
    HighwayMergeV1Env,
)
from metadreamer_rl.families.highway_merge.information import (
    RULES,
    MergeRule,
    information_value,
    rule_returns,
    task_grid,
)
from metadreamer_rl.families.highway_merge.layout import ACTION_NAMES, DT
from metadreamer_rl.families.highway_merge.task import SCENARIO

__all__ = [
    "OUTCOME_FIELDS",
    "SCRIPT",
    "SCRIPTS",
    "box_points",
    "information_table",
    "merge_outcomes",
    "outcome_tables",
    "render_outcomes",
]

SCRIPT = (1,)
"""The merging script: lane change at the first decision, then idle (action 0) to the end."""
SCRIPTS = {
    "merge at once": (1,),
    "accelerate, then merge": (3, 1),
    "brake, then merge": (4, 1),
}
"""The scripts of `outcome_tables`: what the rear vehicle does to each decides the best one."""

OUTCOME_FIELDS = (
    "accepted",
    "rear_braking",
    "gap_at_merge",
    "crash_rate",
    "return",
)


def box_points(env_cls: type[HighwayMergeEnv]) -> torch.Tensor:
    """The corners and the centre of the family's factor box, ``[2^K + 1, K]``."""
    family = env_cls.family
    low, high = family.low().tolist(), family.high().tolist()
    corners = [list(c) for c in itertools.product(*zip(low, high, strict=True))]
    centre = [(lo + hi) / 2 for lo, hi in zip(low, high, strict=True)]
    return torch.tensor([*corners, centre])


def _rear_gap_and_speed(state: torch.Tensor) -> tuple[torch.Tensor, ...]:
    st = sim.unpack(state)
    index, present = sim.rear_index(st["veh_s"], st["ego_s"])
    rear_s = st["veh_s"].gather(-1, index[:, None])[:, 0]
    rear_v = st["veh_v"].gather(-1, index[:, None])[:, 0]
    return st["ego_s"] - rear_s, rear_v, index, present


def merge_outcomes(
    env_cls: type[HighwayMergeEnv],
    factors: torch.Tensor | None = None,
    *,
    starts: int = 256,
    seed: int = 0,
    script: Sequence[int] = SCRIPT,
) -> list[dict[str, float | list[float]]]:
    """Outcomes of ``script`` from ``starts`` drawn start states at each factor row.

    Args:
        env_cls: `HighwayMergeV0Env` or `HighwayMergeV1Env`.
        factors: factor values ``[P, K]``; default `box_points`.
        starts: start states per factor value (drawn with ``seed``).
        seed: seed of the start states.
        script: actions of the first decisions; idle afterwards.

    Returns:
        One dict per factor value: ``factors`` and the `OUTCOME_FIELDS` (means over the
        starts; ``gap_at_merge`` [m] and ``rear_braking`` [m/s^2] over the starts with a
        vehicle behind the ego at both ends of the merging decision).
    """
    if starts < 1:
        raise ValueError(f"starts must be >= 1, got {starts}")
    factors = box_points(env_cls) if factors is None else torch.as_tensor(factors)
    points = len(factors)
    env = env_cls(factors.repeat_interleave(starts, 0), seed=seed, categorical_action_encoding=True)
    env.reset()
    B = points * starts
    alive = torch.ones(B, dtype=torch.bool)
    crashed = torch.zeros(B, dtype=torch.bool)
    accepted = torch.zeros(B, dtype=torch.bool)
    returns = torch.zeros(B, dtype=torch.float64)
    gap = torch.full((B,), torch.nan, dtype=torch.float64)
    braking = torch.full((B,), torch.nan, dtype=torch.float64)
    for t in range(int(SCENARIO["horizon"])):
        action = script[t] if t < len(script) else 0
        before = env._state.clone()
        _, speed_0, rear_0, present_0 = _rear_gap_and_speed(before)
        td = TensorDict({keys.ACTION: torch.full((B,), action)}, batch_size=[B])
        out = env.step(td)[keys.NEXT]
        after = sim.unpack(env._state)
        returns += torch.where(alive, out[keys.REWARD][:, 0].double(), 0.0)
        accepted |= alive & (after["coop"] > 0.5)
        crashed |= alive & (after["ego_crashed"] > 0.5)
        gap_1, speed_1, rear_1, present_1 = _rear_gap_and_speed(env._state)
        merging = (
            alive & (sim.unpack(before)["ego_l"] >= MERGED_BELOW) & (after["ego_l"] < MERGED_BELOW)
        )
        same = merging & present_0 & present_1 & (rear_0 == rear_1)
        gap = torch.where(same, gap_1, gap)
        braking = torch.where(same, -(speed_1 - speed_0) / DT, braking)
        alive &= ~out[keys.DONE][:, 0]
        if not alive.any():
            break
    rows = []
    for k in range(points):
        part = slice(k * starts, (k + 1) * starts)
        known = ~torch.isnan(gap[part])
        rows.append(
            {
                "factors": factors[k].tolist(),
                "accepted": accepted[part].double().mean().item(),
                "rear_braking": braking[part][known].mean().item() if known.any() else float("nan"),
                "gap_at_merge": gap[part][known].mean().item() if known.any() else float("nan"),
                "crash_rate": crashed[part].double().mean().item(),
                "return": returns[part].mean().item(),
            }
        )
    return rows


def information_table(
    env_cls: type[HighwayMergeEnv],
    *,
    rules: Sequence[MergeRule] | None = None,
    points: int = 4,
    starts: int = 64,
    seed: int = 0,
) -> dict[str, Any]:
    """`information_value` of ``rules`` (default `RULES`) on a task grid, ready to render.

    ``points`` values per factor (`task_grid`), ``starts`` drawn start states per task.
    """
    rules = RULES if rules is None else rules
    tasks = task_grid(env_cls, points)
    returns, crashes, bonuses = rule_returns(env_cls, tasks, rules, starts=starts, seed=seed)
    value = information_value(returns)
    blind = value["blind_rule"]
    return {
        "points": points,
        "starts": starts,
        "rules": len(rules),
        **value,
        "blind_rule": rules[blind]._asdict(),
        "blind_crash_rate": crashes[blind].mean().item(),
        "blind_bonuses": bonuses[blind].mean().item(),
        "tasks": [
            {
                "factors": factors,
                "best_return": returns[:, k].max().item(),
                "blind_return": returns[blind, k].item(),
            }
            for k, factors in enumerate(tasks.tolist())
        ],
    }


def outcome_tables(
    families: Sequence[str],
    *,
    starts: int = 512,
    information_starts: int = 64,
    rules: Sequence[MergeRule] | None = None,
    seed: int = 0,
    progress: bool = False,
) -> dict[str, dict[str, Any]]:
    """`merge_outcomes` of every script of `SCRIPTS`, per Highway-Merging family name.

    Returns, per family, ``factor_names``, ``starts``, ``rows`` (each row names its script)
    and ``information`` (`information_table` of ``rules`` from ``information_starts`` starts
    per task). ``progress``: a bar over the families' tables (scripts, then information).
    """
    classes = {cls.family.name: cls for cls in (HighwayMergeV0Env, HighwayMergeV1Env)}
    unknown = sorted(set(families) - set(classes))
    if unknown:
        raise ValueError(f"outcome tables are for {sorted(classes)}; got {unknown}")
    bar = tqdm(total=len(families) * (len(SCRIPTS) + 1), desc="outcomes", disable=not progress)
    tables = {}
    for family in families:
        rows = []
        for name, script in SCRIPTS.items():
            bar.set_postfix_str(f"{family}: {name}")
            outcomes = merge_outcomes(classes[family], starts=starts, seed=seed, script=script)
            rows += [{"script": name, **row} for row in outcomes]
            bar.update(1)
        bar.set_postfix_str(f"{family}: value of information")
        information = information_table(
            classes[family], rules=rules, starts=information_starts, seed=seed
        )
        bar.update(1)
        tables[family] = {
            "factor_names": list(classes[family].family.factor_names),
            "starts": starts,
            "rows": rows,
            "information": information,
        }
    bar.close()
    return tables


def render_outcomes(tables: dict[str, dict[str, Any]], command: str) -> list[str]:
    """Markdown lines of `outcome_tables`' results: one table per family."""
    lines = [
        "## Highway-Merging: what the factors do to a merge",
        "",
        f"Command: `{command}`",
        "",
        "Each row: one scripted policy from the same drawn start states at one factor value (the",
        "corners and the centre of the factor box), idle after the script. Accepted: the rear",
        "vehicle accepted to yield (v1's model); rear braking: its mean deceleration [m/s^2] over",
        "the decision in which the ego merges, and gap: ego to rear vehicle [m, centre to centre]",
        "at its end, both over the starts with the same vehicle behind the ego at both ends of",
        "that decision; crash rate and mean return over the episode.",
        "",
    ]
    for family, table in tables.items():
        lines += [
            f"### {family} ({table['starts']} starts per row)",
            "",
            f"| script | {', '.join(table['factor_names'])} | accepted | rear braking | gap "
            "| crash rate | return |",
            "|---|---|---:|---:|---:|---:|---:|",
        ]
        for row in table["rows"]:
            factors = ", ".join(f"{v:g}" for v in row["factors"])
            lines.append(
                f"| {row['script']} | {factors} | {row['accepted']:.2f} | "
                f"{row['rear_braking']:.2f} | {row['gap_at_merge']:.1f} | "
                f"{row['crash_rate']:.2f} | {row['return']:.1f} |"
            )
        lines.append("")
    informed = {f: t["information"] for f, t in tables.items() if "information" in t}
    if informed:
        lines += _render_information(informed, {f: t["factor_names"] for f, t in tables.items()})
    return lines


def _rule_text(rule: dict[str, Any]) -> str:
    pulse = rule["pulse_action"]
    return (
        f"{ACTION_NAMES[rule['wait_action']]} until the rear gap >= {rule['min_rear_gap']:g} m "
        f"+ {rule['headway']:g} s x closing speed, then {ACTION_NAMES[rule['after_action']]}"
        + (f"; {ACTION_NAMES[pulse]} every second decision" if pulse >= 0 else "")
    )


def _render_information(
    information: dict[str, dict[str, Any]], factor_names: dict[str, list[str]]
) -> list[str]:
    """Markdown lines of `information_table` per family: the summary, then each task's gain."""
    lines = [
        "### Value of knowing the task",
        "",
        "Closed-loop merging rules (`families/highway_merge/information.py`: wait idle, faster",
        "or slower until the gap to the rear vehicle, plus a headway on its closing speed, is",
        "open; then merge; pulsed or not) from the same drawn starts on a grid of tasks (both",
        "ends of every factor range included). Blind: the one rule with the best mean return",
        "over the tasks, what a task-blind policy of this class reaches. Informed: the mean over",
        "tasks of each task's best rule, what the same class reaches when told the task. Their",
        "difference is the value of information within the class: the most that inferring the",
        "task can add to a policy's return there. Give-way bonuses: the decisions per episode",
        "in which the reward's give-way term pays its bonus.",
        "",
        "| family | tasks x starts | rules | blind return | informed return | value of information "
        "| largest gain on one task | blind rule's crash rate | its give-way bonuses per episode |",
        "|---|---|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for family, info in information.items():
        lines.append(
            f"| {family} | {len(info['tasks'])} x {info['starts']} | {info['rules']} | "
            f"{info['blind_return']:.1f} | {info['informed_return']:.1f} | {info['value']:.1f} | "
            f"{info['largest_gain']:.1f} | {info['blind_crash_rate']:.2f} | "
            f"{info['blind_bonuses']:.1f} |"
        )
    lines.append("")
    for family, info in information.items():
        lines += [
            f"{family}'s blind rule: {_rule_text(info['blind_rule'])}.",
            "",
            f"| {', '.join(factor_names[family])} | best rule's return | blind rule's return "
            "| gain |",
            "|---|---:|---:|---:|",
        ]
        for task in info["tasks"]:
            factors = ", ".join(f"{v:.3g}" for v in task["factors"])
            best, blind = task["best_return"], task["blind_return"]
            lines.append(f"| {factors} | {best:.1f} | {blind:.1f} | {best - blind:.1f} |")
        lines.append("")
    return lines
