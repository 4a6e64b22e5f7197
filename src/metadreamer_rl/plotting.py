"""Figures shared by the demo, the recipes and the report command.

Every function takes data and returns (or saves) a matplotlib figure; none trains anything.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # figures are written to files; no screen on these machines

import matplotlib.pyplot as plt
import torch

from metadreamer_rl.tasks import TaskSplits

__all__ = [
    "plot_latents_vs_factors",
    "plot_learning_curves",
    "plot_navigation_layout",
    "plot_rear_acceleration_profiles",
    "save_figure",
]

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
    splits: TaskSplits,
    trajectories: torch.Tensor | None = None,
    *,
    title: str = "",
    trajectory_label: str = "random-policy trajectories",
) -> plt.Figure:
    """Navigation-2D goals of each split, the meta-training range, and optional trajectories.

    Args:
        splits: Navigation-2D task splits.
        trajectories: agent positions ``[N, T, 2]`` to draw as lines (e.g. random-policy runs).
        title: figure title.
        trajectory_label: legend entry of the trajectories.
    """
    family = splits.train.family
    fig, ax = plt.subplots(figsize=(6.5, 5.5))
    if trajectories is not None:
        for path in trajectories:
            ax.plot(path[:, 0], path[:, 1], color="0.6", lw=0.7, alpha=0.7)
        ax.plot([], [], color="0.6", lw=0.7, label=trajectory_label)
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


def plot_latents_vs_factors(
    latents: torch.Tensor,
    factors: torch.Tensor,
    factor_names: tuple[str, ...],
    *,
    active: torch.Tensor | None = None,
    title: str = "",
) -> plt.Figure:
    """Each latent dimension's value against each factor (the disentangled-latent figure).

    Args:
        latents: posterior means ``[N, Z]`` (one per context window or per task).
        factors: the true factors ``[N, K]`` of the same rows.
        factor_names: K names, for the axes.
        active: bool ``[Z]``; inactive dimensions are drawn grey.
        title: figure title.
    """
    Z, K = latents.shape[-1], factors.shape[-1]
    fig, axes = plt.subplots(Z, K, figsize=(3.2 * K, 1.9 * Z), squeeze=False, sharey="row")
    for d in range(Z):
        is_active = active is None or bool(active[d])
        for k in range(K):
            ax = axes[d, k]
            other = factors[:, (k + 1) % K] if K > 1 else None
            ax.scatter(
                factors[:, k],
                latents[:, d],
                s=8,
                c=other if is_active else "0.7",
                # coloured by the next factor, where there is one
                cmap="viridis" if is_active and other is not None else None,
            )
            if d == Z - 1:
                ax.set_xlabel(factor_names[k])
            if k == 0:
                ax.set_ylabel(f"z{d}" + ("" if is_active else " (inactive)"))
    fig.suptitle(title or "latent value per dimension against each factor")
    fig.tight_layout()
    return fig


def plot_learning_curves(
    curves: Mapping[str, torch.Tensor | Sequence[Sequence[float]]],
    *,
    styles: Mapping[str, dict] | None = None,
    hlines: Mapping[str, float] | None = None,
    xlabel: str = "real transitions",
    ylabel: str = "post-adaptation return",
    title: str = "",
) -> plt.Figure:
    """One line per curve against the real data used, with a mean +- std band where given.

    Args:
        curves: label -> rows ``(x, mean)`` or ``(x, mean, std)``, ``[T, 2]`` or ``[T, 3]`` (e.g.
            one run's returns, or the mean and std over seeds of one variant).
        styles: label -> extra `Axes.plot` keywords (e.g. ``{"ls": "--"}`` for a baseline).
        hlines: label -> y of a dashed horizontal line (e.g. a baseline's final return); its
            style is updated by ``styles`` too.
        xlabel: x-axis label.
        ylabel: y-axis label.
        title: figure title.
    """
    tables = {}
    for label, rows in curves.items():  # all checked before a figure exists
        table = torch.as_tensor(rows, dtype=torch.float64).reshape(len(rows), -1)
        if table.shape[-1] not in (2, 3):
            raise ValueError(f"curve {label!r}: rows must be (x, mean[, std]), got {table.shape}")
        tables[label] = table
    fig, ax = plt.subplots(figsize=(6.5, 4.2))
    for label, table in tables.items():
        x, mean = table[:, 0], table[:, 1]
        (line,) = ax.plot(x, mean, marker="o", ms=3, label=label, **(styles or {}).get(label, {}))
        if table.shape[-1] == 3:
            std = table[:, 2]
            ax.fill_between(x, mean - std, mean + std, color=line.get_color(), alpha=0.2, lw=0)
    for label, y in (hlines or {}).items():
        ax.axhline(y, label=label, **{"ls": "--", "color": "k", **(styles or {}).get(label, {})})
    ax.set(xlabel=xlabel, ylabel=ylabel, title=title)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    return fig


def _decision_steps(ax: plt.Axes, values: Sequence[float], **style) -> None:
    """One constant value per decision, drawn as a step line over ``[t, t + 1)``."""
    ax.step(range(len(values) + 1), [*values, values[-1]], where="post", **style)


def plot_rear_acceleration_profiles(profiles: Mapping[str, Mapping]) -> plt.Figure:
    """Highway-Merging-v0's rear-vehicle acceleration profiles, one panel per model.

    ``profiles`` maps a panel title to the dict of `rear_acceleration_profiles`. Black: the
    ego's acceleration; solid: the decoder's rear acceleration on real tasks (ideally ``p`` times
    the black line); dashed: on tasks imagined between neighbouring ``p``; dotted grey: the
    simulator's rear acceleration on the real tasks. Colours run with ``p``.
    """
    if not profiles:
        raise ValueError("no profiles to plot")
    fig, axes = plt.subplots(
        1, len(profiles), figsize=(4.2 * len(profiles), 3.6), squeeze=False, sharey=True
    )
    cmap = plt.get_cmap("coolwarm")
    for ax, (title, profile) in zip(axes[0], profiles.items(), strict=True):
        p = profile["p"]
        norm = matplotlib.colors.Normalize(min(p), max(p))
        _decision_steps(ax, profile["ego_acc"], color="k", lw=2, label="ego")
        for true in profile["true"]:
            _decision_steps(ax, true, color="0.6", ls=":", lw=1)
        for value, curve in zip(p, profile["real"], strict=True):
            _decision_steps(ax, curve, color=cmap(norm(value)), label=f"p={value:+.2f}")
        for value, curve in zip(profile["p_between"], profile["imagined"], strict=True):
            _decision_steps(ax, curve, color=cmap(norm(value)), ls="--", lw=1)
        ax.set(title=title, xlabel="decision")
        ax.grid(alpha=0.3)
    axes[0, 0].set_ylabel("acceleration (m/s$^2$)")
    axes[0, -1].legend(fontsize=7, loc="best")
    fig.suptitle("rear vehicle: real tasks (solid), between p (dashed), simulator (dotted)")
    fig.tight_layout()
    return fig


def save_figure(fig: plt.Figure, path: str | Path) -> Path:
    """Writes ``fig`` to ``path`` (parents created) and closes it."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path
