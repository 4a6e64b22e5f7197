"""Data efficiency: the real transitions each method needs to reach a threshold return.

The paper's dashed-line metric. Every method's learning curve is its post-adaptation return on
the held-out interpolation tasks against the real transitions it has consumed; a run reaches
the threshold at the first curve point at or above it. The threshold is a fixed fraction of
the best baseline's final return, read for returns of either sign as the fraction of the way
from the random policy's return to that final return:
``threshold = random + fraction * (best_baseline_final - random)``. With a random return of 0
this is ``fraction * best_baseline_final``; for the negative returns of Navigation-2D it is the
point that fraction of the baseline's improvement over random away. Each method's transitions
are the mean over the seeds that reached the threshold, and its ratio is that over the
reference method's (PEARL on 8 real tasks by default).
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib.pyplot as plt

from metadreamer_rl.evaluation.statistics import Curve, mean_curve, mean_std
from metadreamer_rl.plotting import plot_learning_curves

__all__ = [
    "PEARL_DIAGNOSTIC_COLUMNS",
    "data_efficiency",
    "first_crossing",
    "plateau",
    "plot_comparison",
    "render_data_efficiency",
    "threshold_return",
]


def first_crossing(curve: Curve, threshold: float) -> float | None:
    """Real transitions at the first point whose post-adaptation return is >= ``threshold``."""
    for row in curve:
        if row["interpolation_return"] >= threshold:
            return float(row["real_frames"])
    return None


PEARL_DIAGNOSTIC_COLUMNS = (
    "train_stored_return",
    "train_adapted_return",
    "train_task_identification",
    "interpolation_prior_context_return",
)
"""Curve columns of PEARL's inference diagnostics (empty for other methods): its training-task
metrics and the held-out return with z from a prior-z context (`PEARLTrainer`)."""


def _final_returns(runs: Mapping[int, Curve]) -> list[float]:
    return [float(curve[-1]["interpolation_return"]) for curve in runs.values() if curve]


def threshold_return(
    curves: Mapping[str, Mapping[int, Curve]],
    random_return: float,
    *,
    fraction: float,
    baselines: Sequence[str],
) -> tuple[float, str]:
    """The threshold and the baseline it comes from (the one with the best mean final return)."""
    if not 0 < fraction <= 1:
        raise ValueError(f"threshold fraction must lie in (0, 1], got {fraction}")
    finals = {
        name: mean_std(_final_returns(curves[name]))[0]
        for name in baselines
        if name in curves and _final_returns(curves[name])
    }
    if not finals:
        raise ValueError(f"no baseline among {list(baselines)} has a learning curve")
    best = max(finals, key=finals.get)
    return random_return + fraction * (finals[best] - random_return), best


def plateau(runs: Mapping[int, Curve]) -> dict[str, float] | None:
    """How a method's mean curve ends: its best point, and its range over the last half.

    ``best`` / ``best_at``: the highest mean post-adaptation return and its real transitions;
    ``from_transitions``: where the second half of the budget begins (the first point at or
    past half the final transitions); ``low`` / ``high``: the lowest and highest mean from there
    on. A narrow range that holds ``best`` says the method stopped improving within its budget.
    None without curves.
    """
    points = mean_curve(runs.values())
    if not points:
        return None
    best = max(points, key=lambda point: point[1])
    half = points[-1][0] / 2
    tail = [point for point in points if point[0] >= half]
    return {
        "best": best[1],
        "best_at": best[0],
        "from_transitions": tail[0][0],
        "low": min(point[1] for point in tail),
        "high": max(point[1] for point in tail),
    }


def data_efficiency(
    curves: Mapping[str, Mapping[int, Curve]],
    random_return: float,
    *,
    fraction: float = 0.8,
    reference: str = "PEARL-R8",
    baselines: Sequence[str] = ("PEARL-R8", "PEARL-R16", "MAML-R8"),
) -> dict[str, Any]:
    """The data-efficiency table of methods ``curves`` (method -> seed -> learning curve).

    Returns a JSON-ready dict: ``threshold``, ``threshold_from`` (the baseline), ``fraction``,
    ``random_return``, ``reference`` and ``rows``, one per method, with ``seeds``, ``reached``
    (seeds that reached the threshold), ``transitions`` / ``transitions_std`` (mean and std
    over the seeds that reached it; None if none did), ``ratio_to_reference``, ``ratio_bound``
    (where the reference never reached the threshold: the method's transitions over the
    reference's whole budget, an upper bound of the ratio; else None),
    ``final_return`` / ``final_return_std`` and ``final_transitions``; and
    ``reference_plateau``, `plateau` of the reference's curves (None if it has none).

    Where no baseline ends above the random return, there is no threshold to reach (one at or
    below random would be "reached" by chance): ``threshold`` is None, ``baseline_final`` the
    best baseline's final return, and no method reaches it; the final returns still compare.
    """
    threshold, best = threshold_return(
        curves, random_return, fraction=fraction, baselines=baselines
    )
    baseline_final = mean_std(_final_returns(curves[best]))[0]
    if baseline_final <= random_return:
        threshold = None
    rows = []
    for name, runs in curves.items():
        crossings = [
            None if threshold is None else first_crossing(curve, threshold)
            for curve in runs.values()
        ]
        reached = [c for c in crossings if c is not None]
        transitions, spread = mean_std(reached)
        final, final_std = mean_std(_final_returns(runs))
        last = [float(curve[-1]["real_frames"]) for curve in runs.values() if curve]
        # Curves written before episode lengths were logged have none.
        lengths = [c[-1].get("interpolation_length") for c in runs.values() if c]
        lengths = [float(n) for n in lengths if n is not None]
        diagnostics = {
            name: mean_std(values)[0]
            for name in PEARL_DIAGNOSTIC_COLUMNS
            if (values := [c[-1][name] for c in runs.values() if c and c[-1].get(name) is not None])
        }
        rows.append(
            {
                "method": name,
                "seeds": len(runs),
                "reached": len(reached),
                "transitions": transitions if reached else None,
                "transitions_std": spread if len(reached) > 1 else None,
                "final_return": final,
                "final_return_std": final_std,
                "final_transitions": mean_std(last)[0],
                "final_length": mean_std(lengths)[0] if lengths else None,
                **({"diagnostics": diagnostics} if diagnostics else {}),
            }
        )
    by_name = {row["method"]: row for row in rows}
    reference_row = by_name.get(reference, {})
    reference_transitions = reference_row.get("transitions")
    # A reference that no seed brought to the threshold needed more than its whole budget.
    never = reference_row.get("reached") == 0 and reference_row.get("final_transitions")
    for row in rows:
        ratio = bound = None
        if row["transitions"] is not None and reference_transitions:
            ratio = row["transitions"] / reference_transitions
        elif row["transitions"] is not None and never:
            bound = row["transitions"] / reference_row["final_transitions"]
        row["ratio_to_reference"] = ratio
        row["ratio_bound"] = bound
    return {
        "threshold": threshold,
        "threshold_from": best,
        "baseline_final": baseline_final,
        "fraction": fraction,
        "random_return": random_return,
        "reference": reference,
        "reference_plateau": plateau(curves[reference]) if reference in curves else None,
        "rows": rows,
    }


def _number(value: float | None, spec: str = ",.0f") -> str:
    return "not reached" if value is None or math.isnan(value) else format(value, spec)


def render_data_efficiency(result: Mapping[str, Any]) -> list[str]:
    """The markdown table of a `data_efficiency` result."""
    reference = result["reference"]
    if result["threshold"] is None:
        headline = (
            f"No threshold: the best baseline, {result['threshold_from']}, ends at "
            f"{result['baseline_final']:.1f}, not above random {result['random_return']:.1f}, "
            "so no return between the two defines one; only the final returns and the curves "
            "compare."
        )
    else:
        headline = (
            f"Threshold: {result['threshold']:.1f} = random {result['random_return']:.1f} + "
            f"{result['fraction']:g} x ({result['threshold_from']} final - random)."
        )
    lines = [headline, ""]
    references = result.get("references")  # results written before them have none
    if references:
        lines += [_references_sentence(references), ""]
    with_lengths = any(row.get("final_length") is not None for row in result["rows"])
    lines += [
        f"| method | seeds reaching / run | real transitions to threshold | ratio to {reference} "
        "| final return | real transitions at the end | train time [s] |"
        + (" steps per episode at the end |" if with_lengths else ""),
        "|---" * (8 if with_lengths else 7) + "|",
    ]
    for row in result["rows"]:
        transitions = _number(row["transitions"])
        if row["transitions_std"] is not None:
            transitions += f" ± {row['transitions_std']:,.0f}"
        ratio = "-" if row["ratio_to_reference"] is None else f"{row['ratio_to_reference']:.3g}"
        if row.get("ratio_bound") is not None:  # results written before bounds have none
            ratio = f"< {row['ratio_bound']:.3g}"
        final = f"{row['final_return']:.1f}"
        if row["seeds"] > 1:
            final += f" ± {row['final_return_std']:.1f}"
        seconds = "-" if row.get("train_seconds") is None else f"{row['train_seconds']:,.0f}"
        line = (
            f"| {row['method']} | {row['reached']} / {row['seeds']} | {transitions} | {ratio} "
            f"| {final} | {_number(row['final_transitions'])} | {seconds} |"
        )
        if with_lengths:
            length = row.get("final_length")
            line += " - |" if length is None else f" {length:.0f} |"
        lines.append(line)
    lines += _oracle_table(result["rows"], result["random_return"])
    lines += _metric_table(result["rows"], "diagnostics", _DIAGNOSTICS_TEXT)
    lines += _metric_table(result["rows"], "episode_metrics", _EPISODE_METRICS_TEXT)
    shape = result.get("reference_plateau")  # results written before it have none
    if shape is not None:
        lines += [
            "",
            f"{reference}'s own curve (mean over seeds): best {shape['best']:.1f} at "
            f"{_number(shape['best_at'])} real transitions; over the second half of its budget "
            f"(from {_number(shape['from_transitions'])} real transitions) it stays within "
            f"{shape['low']:.1f} to {shape['high']:.1f}.",
        ]
    return lines


_DIAGNOSTICS_TEXT = (
    "PEARL's inference diagnostics at the end, mean over seeds: on the training tasks the "
    "return with z from each task's stored context beside meta-test's from fresh episodes, and "
    "how often meta-test's z lies nearest its own task's (chance: 1 / tasks); on the held-out "
    "tasks the return with z from a context of prior-z episodes, gathered as the encoder "
    "replay's is, to set beside the final (meta-test) return:"
)
_EPISODE_METRICS_TEXT = (
    "The family's own metrics of the last meta-test episode on the held-out tasks at the end "
    "(its `episode_metrics` hook), mean over seeds:"
)


ORACLE_VARIANTS = ("oracle", "oracle_ref")
"""Variants whose method is SAC given the true factors: the others are measured against it."""


def _oracle_table(rows: Sequence[Mapping[str, Any]], random_return: float) -> list[str]:
    """Each method's final return against the first oracle's, if the comparison has one."""
    oracles = [row for row in rows if row["method"].partition("-")[2] in ORACLE_VARIANTS]
    if not oracles:
        return []
    name, oracle = oracles[0]["method"], oracles[0]["final_return"]
    lines = [
        "",
        f"Against {name}'s final return, {oracle:.1f}, means over seeds: the share of the gap "
        f"from random ({random_return:.1f}) to it that each final return closes, and the "
        "shortfall (oracle - final) / |oracle|:",
        "",
        "| method | gap closed | shortfall |",
        "|---|---|---|",
    ]
    for row in rows:
        if row["method"] == name:
            continue
        closed = (row["final_return"] - random_return) / (oracle - random_return)
        shortfall = (oracle - row["final_return"]) / abs(oracle)
        lines.append(f"| {row['method']} | {100 * closed:.1f}% | {100 * shortfall:.1f}% |")
    return lines


def _metric_table(rows: Sequence[Mapping[str, Any]], field: str, text: str) -> list[str]:
    """A table of each method's ``field`` metrics (name -> value), if any method has them."""
    own = [(row["method"], row[field]) for row in rows if row.get(field)]
    if not own:
        return []
    names = sorted({name for _, metrics in own for name in metrics})
    lines = [
        "",
        text,
        "",
        "| method | " + " | ".join(names) + " |",
        "|---" * (len(names) + 1) + "|",
    ]
    for method, metrics in own:
        cells = ["-" if metrics.get(n) is None else f"{metrics[n]:.3g}" for n in names]
        lines.append(f"| {method} | " + " | ".join(cells) + " |")
    return lines


def _references_sentence(references: Mapping[str, float | None]) -> str:
    """The policy-free references on the held-out tasks, each with its episode length."""
    parts = []
    for label, kind in (("uniformly random actions", "random"), ("fastest fall", "fall")):
        if references.get(f"{kind}_return") is not None:
            length = references.get(f"{kind}_length")
            steps = "" if length is None else f" ({length:.0f} steps per episode)"
            parts.append(f"{label} {references[f'{kind}_return']:.1f}{steps}")
    return "References on the same held-out tasks, mean over runs: " + "; ".join(parts) + "."


def plot_comparison(
    curves: Mapping[str, Mapping[int, Curve]], threshold: float | None, *, title: str
) -> plt.Figure:
    """Mean ± std learning curves of every method on one log-x plot, threshold dashed (if any).

    A log axis has no 0: points at 0 real transitions (MAML before its first update) are left
    out.
    """
    fig = plot_learning_curves(
        {name: [p for p in mean_curve(runs.values()) if p[0] > 0] for name, runs in curves.items()},
        hlines={} if threshold is None else {"threshold": threshold},
        ylabel="post-adaptation return, interpolation-test tasks",
        title=title,
    )
    fig.axes[0].set_xscale("log")
    return fig
