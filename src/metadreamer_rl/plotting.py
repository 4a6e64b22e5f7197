"""Figures shared by the demo, the recipes and the report command.

Every function takes data and returns (or saves) a matplotlib figure; none trains anything.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures are written to files; no screen on these machines

import matplotlib.pyplot as plt
import torch

from metadreamer_rl.tasks import TaskSplits

__all__ = ["plot_navigation_layout", "save_figure"]

_SPLIT_STYLE = {
    "train": {"marker": "*", "s": 180, "color": "tab:red", "label": "meta-train goals"},
    "interpolation": {
        "marker": "o",
        "s": 40,
        "color": "tab:green",
        "label": "interpolation-test goals",
    },
    "extrapolation": {
        "marker": "x",
        "s": 40,
        "color": "tab:purple",
        "label": "extrapolation-test goals",
    },
}


def plot_navigation_layout(
    splits: TaskSplits, trajectories: torch.Tensor | None = None, *, title: str = ""
) -> plt.Figure:
    """Navigation-2D goals of each split, the meta-training range, and optional trajectories.

    Args:
        splits: Navigation-2D task splits.
        trajectories: agent positions ``[N, T, 2]`` to draw as lines (e.g. random-policy runs).
        title: figure title.
    """
    family = splits.train.family
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    if trajectories is not None:
        for path in trajectories:
            ax.plot(path[:, 0], path[:, 1], color="0.6", lw=0.7, alpha=0.7)
        ax.plot([], [], color="0.6", lw=0.7, label="random-policy trajectories")
    x, y = family.factors
    ax.add_patch(
        plt.Rectangle(
            (x.low, y.low),
            x.width,
            y.width,
            fill=False,
            ls="--",
            color="k",
            label="meta-training range",
        )
    )
    for name, style in _SPLIT_STYLE.items():
        goals = getattr(splits, name).factors
        ax.scatter(goals[:, 0], goals[:, 1], zorder=3, **style)
    ax.scatter([0], [0], marker="s", color="k", zorder=3, label="start")
    half = family.constants["arena_half_width"]
    ax.set(xlim=(-half, half), ylim=(-half, half), xlabel="x [m]", ylabel="y [m]", title=title)
    ax.set_aspect("equal")
    ax.legend(loc="lower left", fontsize=8)
    fig.tight_layout()
    return fig


def save_figure(fig: plt.Figure, path: str | Path) -> Path:
    """Writes ``fig`` to ``path`` (parents created) and closes it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
