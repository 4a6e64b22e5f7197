"""The data-efficiency section: real transitions to a threshold, MetaDreamer against PEARL/MAML."""

from __future__ import annotations

from pathlib import Path

from metadreamer_rl.evaluation.comparison import plot_comparison, render_data_efficiency
from metadreamer_rl.plotting import save_figure
from metadreamer_rl.reports import store

__all__ = ["COMPARISON_FIGURE", "data_efficiency_lines", "write_comparison_figures"]

COMPARISON_FIGURE = "__comparison.png"
"""Suffix of ``docs/figures/{family}__comparison.png``."""
_COMPARISON_TEXT = """\
MetaDreamer variants, PEARL and MAML trained on the same real tasks (R8 = the 4 x 2 grid, R16 =
4 x 4) with the same seeds, tested on the same held-out interpolation tasks. Each method runs
its library-default budget unless the command's `--set` changes it (every run's config is in
docs/results.json); below each table, the reference's own curve says whether it had stopped
improving within its budget. A run reaches
the threshold at its first learning-curve point (post-adaptation return on the interpolation
tasks) at or above it; "real transitions to threshold" is the mean over the seeds that reached
it, and the ratio is that over PEARL-R8's (< 1: fewer real transitions than PEARL); where no
PEARL-R8 seed reaches the threshold, the cell bounds the ratio from above by PEARL-R8's whole
budget ("< x": the method's transitions over PEARL-R8's real transitions at its end). The paper
reports 100-1000x fewer real transitions than PEARL on its driving task; the numbers below are
what these runs measure on these families."""


_FAMILY_TEXT = {
    "point_robot": """\
PEARL's validation where its authors' code (oyster) learns: oyster's point robot with its
settings (`families/point_robot/defaults.py`), trained on oyster's 80 uniform goals (the `Rref`
variants) and tested on its 20 test goals, 3 meta-test episodes each (the last is the
post-adaptation return). The oracle is the same SAC given the true goal, the blind one the SAC
given zeros; their last episodes start from the same draws as PEARL's. The bar for a sound
implementation: PEARL's post-adaptation return within 20% of the oracle's (the shortfall
column below).""",
}
"""A family's own paragraph under its heading, where its comparison means something else."""


def data_efficiency_lines(comparison: dict[str, dict], commands: dict[str, str]) -> list[str]:
    """The section: per family, its command, the data-efficiency tables and the figure."""
    lines = [
        "## Data efficiency: MetaDreamer against PEARL and MAML",
        "",
        *_COMPARISON_TEXT.splitlines(),
        "",
    ]
    for family, result in sorted(comparison.items()):
        command = result.get("command", commands.get("compare", ""))
        lines += [f"### {family}", ""]
        if family in _FAMILY_TEXT:
            lines += [*_FAMILY_TEXT[family].splitlines(), ""]
        lines += [f"Command: `{command}`", ""]
        lines += [*render_data_efficiency(result["efficiency"]), ""]
        for table in result.get("more_efficiency", []):
            lines += [f"With threshold fraction {table['fraction']:g}:", ""]
            lines += [*render_data_efficiency(table), ""]
        lines += [f"![{family} comparison](figures/{family}{COMPARISON_FIGURE})", ""]
    return lines


def write_comparison_figures(comparison: dict[str, dict]) -> list[Path]:
    """Writes ``docs/figures/{family}__comparison.png`` per family of the comparison."""
    return [
        save_figure(
            plot_comparison(
                result["curves"],
                result["efficiency"]["threshold"],
                title=f"{family}: mean ± std over seeds",
            ),
            store.FIGURES / f"{family}{COMPARISON_FIGURE}",
        )
        for family, result in sorted(comparison.items())
    ]
