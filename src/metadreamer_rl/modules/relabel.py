"""Labels at sample time: the online protocol's z of sampled real transitions.

Under the online protocol the z a transition's behaviour acts on is the posterior of its
episode so far, held once the context is full. Relabelling with a newer encoder needs only
each sampled transition's episode prefix, read from the replay through the transition's step
count, so its cost follows the batch, not the replay (each episode is encoded once a call,
however many of its transitions were drawn).
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.data.replay import TaskReplay
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.modules.latent import episode_latents

__all__ = ["online_labelled", "sample_labelable"]


def sample_labelable(replay: TaskReplay, batch_size: int) -> tuple[torch.Tensor, torch.Tensor]:
    """`TaskReplay.sample_positions` over the transitions whose episode start is stored.

    Uniform over those: a draw whose episode began in transitions the circular buffer has
    dropped is drawn again.
    """
    rows, positions = replay.sample_positions(batch_size)
    lost = (replay.episode_starts(rows, positions) < 0).nonzero().reshape(-1)
    while len(lost):
        rows[lost], positions[lost] = replay.sample_positions(len(lost))
        lost = lost[replay.episode_starts(rows[lost], positions[lost]) < 0]
    return rows, positions


@torch.no_grad()
def online_labelled(
    encoder: ContextEncoder,
    replay: TaskReplay,
    rows: torch.Tensor,
    positions: torch.Tensor,
    *,
    context_steps: int,
    episodes_per_pass: int = 4096,
) -> TensorDictBase:
    """The transitions at ``rows, positions`` ``[n]`` with the online protocol's z set.

    ``z`` before each transition and ``("next", z)`` after it: the ``encoder``'s posterior
    after the episode's first ``min(step, context_steps)`` (and ``+ 1``) tuples, as
    `episode_latents` gives them. Each episode's prefix is encoded once; ``episodes_per_pass``
    bounds the prefixes held at a time.

    Raises:
        ValueError: a transition whose episode start the replay no longer holds
            (`sample_labelable` draws none).
    """
    data = replay.gather(rows, positions)
    steps = data.get(keys.STEP_COUNT).reshape(-1)
    starts = replay.episode_starts(rows, positions, steps=steps)
    if (starts < 0).any():
        raise ValueError(
            "some transitions' episode starts are no longer stored; draw them with sample_labelable"
        )
    L = context_steps
    # One integer per episode (its row, then its start): a flat unique is much faster than
    # unique rows of a [n, 2] tensor.
    rows = rows.to(starts.device)
    codes, episode = torch.unique(rows * replay.capacity_per_task + starts, return_inverse=True)
    episodes = torch.stack(
        [codes // replay.capacity_per_task, codes % replay.capacity_per_task], dim=-1
    )
    # Each episode is encoded as far as its latest drawn step needs (z is held after L tuples),
    # shortest first, so that no pass encodes a longer prefix than its longest need.
    steps = steps.to(starts.device)
    step = steps.clamp(max=L - 1)
    needed = torch.zeros(len(episodes), dtype=torch.long, device=starts.device)
    needed = needed.scatter_reduce(0, episode, step + 1, reduce="amax")
    z = torch.zeros(len(episodes), L, encoder.latent_dim, device=starts.device)
    next_z = torch.zeros_like(z)
    for chunk in torch.split(torch.argsort(needed), episodes_per_pass):
        length = int(needed[chunk].max())
        prefixes = replay.episode_prefixes(
            episodes[chunk, 0], episodes[chunk, 1], length, keys.CONTEXT
        )
        before, after = episode_latents(encoder, prefixes, context_steps=length)
        z[chunk, :length], next_z[chunk, :length] = before.to(z.device), after.to(z.device)
    held = steps >= L
    z_before = torch.where(held[:, None], next_z[episode, L - 1], z[episode, step])
    data.set(keys.LATENT_SAMPLE, z_before.to(data.device))
    data.set((keys.NEXT, *keys.LATENT_SAMPLE), next_z[episode, step].to(data.device))
    return data
