"""The policy section's table of the decoder between the real tasks, per data variant."""

from __future__ import annotations

from metadreamer_rl.evaluation.statistics import mean_std
from metadreamer_rl.reports.cells import number

__all__ = ["BETWEEN_COLUMNS", "BETWEEN_TASKS", "between_lines"]

BETWEEN_TASKS = "between_tasks"
_BETWEEN_TEXT = """\
The decoder between the real tasks, at the end of each run (`evaluation.between_tasks`): RMS
errors of its rewards and next states on real random-action episodes of the tasks between
every pair of training tasks (factor mixes 0.25, 0.5, 0.75), with z the same mix of the two
tasks' latents (interpolated, as meta-imagination mixes them), the task's own z inferred from
those episodes, or the nearer real task's z; real: on the training tasks, at their own z.
Policy's states: the reward error at the interpolated z on the run's policy's own episodes of
the tasks between, acting on that z (the states imagination visits; "-" for runs recorded
before it was measured).
"""
BETWEEN_COLUMNS = (
    ("reward: interpolated z", "reward_error_interpolated"),
    ("reward: interpolated z, policy's states", "reward_error_policy"),
    ("reward: own z", "reward_error_own"),
    ("reward: nearer task's z", "reward_error_nearest"),
    ("reward: real tasks", "reward_error_real"),
    ("next state: interpolated z", "transition_error_interpolated"),
    ("next state: real tasks", "transition_error_real"),
)


def between_lines(family: str, variants: dict[str, list[int]], values: dict) -> list[str]:
    """The decoder-between-tasks table of one family (none where no run measured it)."""
    rows = []
    for variant in variants:
        columns = [
            values[(family, variant, f"{BETWEEN_TASKS}/between_{key}")]
            for _, key in BETWEEN_COLUMNS
        ]
        if any(columns):
            cells = " | ".join(number(*mean_std(v), digits=3) if v else "-" for v in columns)
            rows.append(f"| {variant} | {max(map(len, columns))} | {cells} |")
    if not rows:
        return []
    header = f"| policy | seeds | {' | '.join(label for label, _ in BETWEEN_COLUMNS)} |"
    rule = "|---" * (len(BETWEEN_COLUMNS) + 2) + "|"
    return [*_BETWEEN_TEXT.splitlines(), "", header, rule, *rows, ""]
