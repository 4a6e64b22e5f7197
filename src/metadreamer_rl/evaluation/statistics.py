"""Seed statistics the reports share: mean ± std, and learning curves averaged over seeds."""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping, Sequence
from typing import Any

__all__ = ["first_reaching", "mean_curve", "mean_std"]

Curve = Sequence[Mapping[str, Any]]
"""A run's learning curve: rows with ``iteration``, ``real_frames`` and return columns."""


def mean_std(values: Iterable[float | None]) -> tuple[float, float]:
    """Mean and sample std (n - 1) of the finite values; NaN, NaN when there is none."""
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    if not finite:
        return math.nan, math.nan
    mean = sum(finite) / len(finite)
    var = sum((v - mean) ** 2 for v in finite) / max(len(finite) - 1, 1)
    return mean, math.sqrt(var)


def mean_curve(
    runs: Iterable[Curve], column: str = "interpolation_return"
) -> list[tuple[float, float, float]]:
    """``(real transitions, mean, std)`` over runs at each iteration that every run's curve has.

    Real transitions are the runs' mean at that point (the same in every run of one method).
    """
    by_iteration = [{row["iteration"]: row for row in rows} for rows in runs if rows]
    if not by_iteration:
        return []
    common = sorted(set.intersection(*(set(rows) for rows in by_iteration)))
    points = []
    for iteration in common:
        rows = [rows[iteration] for rows in by_iteration]
        frames, _ = mean_std(row["real_frames"] for row in rows)
        points.append((frames, *mean_std(row[column] for row in rows)))
    return points


def first_reaching(points: Sequence[tuple[float, float, float]], target: float) -> float | None:
    """Real transitions of the first `mean_curve` point whose mean is at least ``target``."""
    return next((x for x, mean, _ in points if mean >= target), None)
