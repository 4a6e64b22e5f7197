"""Walker-2D's analyses: the decoder's reward over velocity, and meta-test's velocity tracking.

The reward figure shows, per latent dimension, a goal velocity as a band that moves with the
latent. Its `MetaEnv.analysis` module, in the experiments' layer.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.algorithms import EncoderDecoderTrainer
from metadreamer_rl.experiments.family_hooks import decoder_reward_on_cpu
from metadreamer_rl.families.walker2d.speculate import VELOCITY_INDEX
from metadreamer_rl.families.walker2d.task import WALKER2D
from metadreamer_rl.families.walker2d.tracking import velocity_tracking
from metadreamer_rl.plotting import save_figure

__all__ = [
    "REWARD_VELOCITY_PLOT",
    "encoder_decoder_figures",
    "episode_metrics",
    "plot_reward_over_velocity",
]

REWARD_VELOCITY_PLOT = "reward_over_velocity.png"


def episode_metrics(episode: TensorDictBase, factors: torch.Tensor) -> dict[str, float | None]:
    """The family's meta-test metrics: `velocity_tracking` of one episode per task."""
    return velocity_tracking(episode, factors[:, WALKER2D.factor_names.index("v_goal")])


def encoder_decoder_figures(
    trainer: EncoderDecoderTrainer, context: TensorDictBase, run_dir: Path, seed: int
) -> None:
    """Writes ``reward_over_velocity.png`` around the mean latent and the mean context state."""
    del seed  # the sweep is deterministic
    mean_state = context.get(keys.OBSERVATION).flatten(0, -2).mean(0).cpu()
    with decoder_reward_on_cpu(trainer, context) as (reward, latent):
        fig = plot_reward_over_velocity(
            reward,
            mean_state,
            latent,
            action_dim=trainer.env_class.action_dim,
            velocity_index=VELOCITY_INDEX,
            velocities=torch.linspace(-4.0, 4.0, 81),
            values=torch.linspace(-2.0, 2.0, 41),
        )
    save_figure(fig, run_dir / REWARD_VELOCITY_PLOT)


def plot_reward_over_velocity(
    reward_model: torch.nn.Module,
    base_state: torch.Tensor,
    base_latent: torch.Tensor,
    *,
    action_dim: int,
    velocity_index: int,
    velocities: torch.Tensor,
    values: torch.Tensor,
) -> plt.Figure:
    """Heatmaps of the decoder's reward over one velocity as each latent dimension sweeps.

    Panel d: rows are latent dimension d set to each of ``values`` (the others at
    ``base_latent``), columns the state's ``velocity_index`` set to each of ``velocities``
    (``base_state`` otherwise, zero action, next state = state). A task with a goal velocity
    shows as a bright column that moves with the latent.
    """
    Z = base_latent.shape[-1]
    state = base_state.expand(len(velocities), -1).clone()
    state[:, velocity_index] = velocities
    fig, axes = plt.subplots(1, Z, figsize=(2.6 * Z, 2.4), squeeze=False)
    for d in range(Z):
        image = []
        for value in values.tolist():
            latent = base_latent.clone()
            latent[d] = value
            action = torch.zeros(len(state), action_dim)
            with torch.no_grad():
                reward = reward_model(state, action, state, latent.expand(len(state), Z))
            image.append(reward.reshape(-1))
        ax = axes[0, d]
        ax.imshow(
            torch.stack(image),
            origin="lower",
            aspect="auto",
            cmap="magma",
            extent=(
                float(velocities[0]),
                float(velocities[-1]),
                float(values[0]),
                float(values[-1]),
            ),
        )
        ax.set_xlabel("forward velocity [m/s]")
        ax.set_ylabel(f"z{d}")
    fig.suptitle("decoder reward over velocity as one latent dimension sweeps")
    fig.tight_layout()
    return fig
