"""Navigation-2D's figures: where the decoder imagines the goal as one latent dimension sweeps.

Its `MetaEnv.analysis` module, in the experiments' layer.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDictBase

from metadreamer_rl.algorithms import EncoderDecoderTrainer
from metadreamer_rl.experiments.family_hooks import decoder_reward_on_cpu
from metadreamer_rl.plotting import save_figure

__all__ = ["REWARD_SWEEPS_PLOT", "encoder_decoder_figures", "plot_navigation_reward_sweeps"]

REWARD_SWEEPS_PLOT = "reward_sweeps.png"


def encoder_decoder_figures(
    trainer: EncoderDecoderTrainer, context: TensorDictBase, run_dir: Path, seed: int
) -> None:
    """Writes ``reward_sweeps.png``: the decoder's reward maps around the mean latent."""
    del seed  # the sweep is deterministic
    with decoder_reward_on_cpu(trainer, context) as (reward, latent):
        fig = plot_navigation_reward_sweeps(reward, latent, values=torch.linspace(-2.0, 2.0, 7))
    save_figure(fig, run_dir / REWARD_SWEEPS_PLOT)


@torch.no_grad()
def plot_navigation_reward_sweeps(
    reward_model: torch.nn.Module,
    base_latent: torch.Tensor,
    *,
    values: torch.Tensor,
    grid_size: int = 41,
    half_width: float = 4.0,
) -> plt.Figure:
    """Reward heatmaps of generated Navigation-2D tasks as one latent dimension sweeps.

    Row d sets latent dimension d to each of ``values`` (left to right), the other dimensions
    staying at ``base_latent``; each panel is the decoder's reward of standing at each position
    (zero action), so its brightest spot is the imagined goal.
    """
    Z = base_latent.shape[-1]
    axis = torch.linspace(-half_width, half_width, grid_size)
    position = torch.cartesian_prod(axis, axis).flip(-1)  # rows: y, columns: x
    action = torch.zeros_like(position)
    fig, axes = plt.subplots(Z, len(values), figsize=(1.6 * len(values), 1.6 * Z), squeeze=False)
    for d in range(Z):
        for j, value in enumerate(values.tolist()):
            latent = base_latent.clone()
            latent[d] = value
            reward = reward_model(position, action, position, latent.expand(len(position), Z))
            ax = axes[d, j]
            ax.imshow(
                reward.reshape(grid_size, grid_size),
                origin="lower",
                cmap="magma",
                extent=(-half_width, half_width, -half_width, half_width),
            )
            ax.set_xticks([])
            ax.set_yticks([])
            if j == 0:
                ax.set_ylabel(f"z{d}")
            if d == 0:
                ax.set_title(f"{value:+.1f}", fontsize=8)
    fig.suptitle("decoder reward as one latent dimension sweeps (low to high)")
    fig.tight_layout()
    return fig
