"""docs/results.md, rendered from docs/results.json's sections and the figures beside it."""

from __future__ import annotations

from metadreamer_rl.families.highway_merge.outcomes import render_outcomes
from metadreamer_rl.reports import store
from metadreamer_rl.reports.comparison import COMPARISON_FIGURE, data_efficiency_lines
from metadreamer_rl.reports.policy import POLICY_FIGURE, policy_lines
from metadreamer_rl.reports.table1 import PROFILES_FIGURE, table1_lines

__all__ = ["render_markdown"]


def render_markdown(
    records: list[dict],
    commands: dict[str, str],
    configs: dict[str, dict] | None = None,
    curves: dict[str, list[dict]] | None = None,
    comparison: dict[str, dict] | None = None,
    outcomes: dict[str, dict] | None = None,
) -> str:
    """docs/results.md from the records, run configs, learning curves and outcome tables.

    Nothing else goes into it but the names of the figures in docs/figures.
    """
    lines = ["# Results", "", f"Generated from `{store.RESULTS_JSON}`; do not edit by hand.", ""]
    lines += table1_lines(records, commands, configs or {})
    if any(r["table"] == "policy" for r in records):
        lines += policy_lines(records, commands, configs or {}, curves or {})
    if comparison:
        lines += data_efficiency_lines(comparison, commands)
    if outcomes:
        lines += render_outcomes(outcomes, commands.get("outcomes", ""))
    figures = sorted(store.FIGURES.glob("*.png")) if store.FIGURES.exists() else []
    # The policy, comparison and profiles figures are shown in their sections.
    figures = [
        f
        for f in figures
        if not f.name.endswith((POLICY_FIGURE, COMPARISON_FIGURE)) and f.name != PROFILES_FIGURE
    ]
    if figures:
        lines += ["## Figures (seed 0)", ""]
        lines += [f"![{f.stem}](figures/{f.name})" for f in figures]
        lines.append("")
    return "\n".join(lines)
