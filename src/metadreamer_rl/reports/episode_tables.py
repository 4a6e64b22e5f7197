"""The policy section's episode tables, per data variant.

Episode lengths beside the fastest fall, and a family's own episode metrics (its
`episode_metrics` hook).
"""

from __future__ import annotations

from collections.abc import Callable

from metadreamer_rl.evaluation.statistics import mean_std
from metadreamer_rl.experiments.family_hooks import EPISODE_METRICS_PREFIX
from metadreamer_rl.reports.cells import number

__all__ = ["SPLITS", "episode_metric_lines", "length_lines"]

SPLITS = ("interpolation", "extrapolation")
_LENGTH_TEXT = """\
Mean episode length in steps on the same held-out tasks (post-adaptation episodes; the
references' one episode): a policy that has learned to die ends near the fastest fall's.
"""
_EPISODE_METRICS_TEXT = """\
The family's own metrics of the last meta-test episode on the same held-out tasks (its
`episode_metrics` hook, e.g. Pick-Place's success rate, Walker-2D's velocity tracking).
"""


def _cells(values: list[list | None], digits: int = 1) -> str:
    return " | ".join(number(*mean_std(v), digits=digits) if v else "-" for v in values)


def length_lines(
    variants: dict[str, list[int]],
    column: Callable[[str, str], list],
    source: str,
    label: Callable[[str], str],
) -> list[str]:
    """The episode-length table of a family with a fastest-fall reference (else none).

    ``column(variant, metric)``: the values over seeds; ``source``: the variant whose runs
    give the references; ``label(variant)``: a variant's row label.
    """
    if not column(source, "interpolation/fall_length"):
        return []
    rows = [
        f"| {label(variant)} | "
        + _cells([column(variant, f"{split}/post_adaptation_length") for split in SPLITS])
        + " |"
        for variant in variants
    ]
    for name, kind in (("uniformly random actions", "random"), ("fastest fall", "fall")):
        cells = _cells([column(source, f"interpolation/{kind}_length"), None])
        rows.append(f"| {name} ({source} runs) | {cells} |")
    header = "| policy | interpolation: steps | extrapolation: steps |"
    return [*_LENGTH_TEXT.splitlines(), "", header, "|---|---|---|", *rows, ""]


def episode_metric_lines(
    family: str,
    variants: dict[str, list[int]],
    values: dict[tuple, list],
    label: Callable[[str], str],
) -> list[str]:
    """The table of a family's episode metrics per variant and split (none if unrecorded).

    ``values``: (family, variant, metric) -> the values over seeds.
    """
    names = sorted(
        {
            metric.split("/", 1)[1]
            for (f, _, metric) in values
            if f == family and f"/{EPISODE_METRICS_PREFIX}" in metric
        }
    )
    if not names:
        return []
    columns = [f"{split}/{name}" for name in names for split in SPLITS]
    header = " | ".join(c.replace(EPISODE_METRICS_PREFIX, "") for c in columns)
    rows = [
        f"| {label(variant)} | "
        + _cells([values.get((family, variant, c)) for c in columns], digits=3)
        + " |"
        for variant in variants
    ]
    return [
        *_EPISODE_METRICS_TEXT.splitlines(),
        "",
        f"| policy | {header} |",
        "|---" * (len(columns) + 1) + "|",
        *rows,
        "",
    ]
