"""Table cells of docs/results.md: numbers with their spread, "-" where there is none."""

from __future__ import annotations

import math
from collections.abc import Sequence

from metadreamer_rl.evaluation.statistics import mean_std

__all__ = ["metric_cell", "number", "table_row"]


def metric_cell(name: str, mean: float, std: float | None = None) -> str:
    """An encoder-decoder metric: the disentanglement score in percent, the rest to 3 places."""
    if math.isnan(mean):
        return "-"
    percent = name == "disentanglement_score"
    value = f"{100 * mean:.1f}" if percent else f"{mean:.3f}"
    if std is not None:
        value += f" ± {100 * std:.1f}" if percent else f" ± {std:.3f}"
    return value + ("%" if percent else "")


def number(mean: float, std: float | None = None, digits: int = 1) -> str:
    """``mean ± std`` to ``digits`` places."""
    if math.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" + ("" if std is None else f" ± {std:.{digits}f}")


def table_row(
    label: str, seeds: int, returns: Sequence[list | None], costs: Sequence[list] = ()
) -> str:
    """A row of a policy table: each return column's and cost column's values over seeds.

    A return column without values (None) is "-", and so are the cost columns (real transitions,
    train time) of a row without them.
    """
    cells = [number(*mean_std(v)) if v is not None else "-" for v in returns]
    cells += [number(*mean_std(v), digits=0) for v in costs] or ["-", "-"]
    return f"| {label} | {seeds} | " + " | ".join(cells) + " |"
