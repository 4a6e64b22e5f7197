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

__all__ = ["episode_codes", "online_labelled", "sample_labelable"]


def episode_codes(replay: TaskReplay, rows: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
    """One integer per episode, its row then its start (`TaskReplay.episode_starts`).

    A flat unique of these is much faster than unique rows of a ``[n, 2]`` tensor.
    """
    return rows.to(starts.device) * replay.capacity_per_task + starts


def sample_labelable(
    replay: TaskReplay, batch_size: int, *, max_episodes: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """`TaskReplay.sample_positions` over the transitions whose episode start is stored.

    Uniform over those: a draw whose episode began in transitions the circular buffer has
    dropped is drawn again. ``max_episodes``: where the draws would meet more episodes than
    that (many short ones), they come from ``max_episodes`` episodes instead, so that
    labelling encodes no more prefixes however many episodes the replay holds. Those are
    the episodes of the first ``max_episodes`` uniform draws (an episode in proportion to its
    length), each draw then a uniform one of their transitions: every transition is still
    equally likely, but the draws of one call are grouped by episode.
    """
    rows, positions = replay.sample_positions(batch_size)
    starts = replay.episode_starts(rows, positions)
    lost = (starts < 0).nonzero().reshape(-1)
    while len(lost):
        rows[lost], positions[lost] = replay.sample_positions(len(lost))
        starts[lost] = replay.episode_starts(rows[lost], positions[lost])
        lost = lost[starts[lost] < 0]
    if max_episodes is None or batch_size <= max_episodes:
        return rows, positions
    if len(torch.unique(episode_codes(replay, rows, starts))) <= max_episodes:
        return rows, positions
    return replay.sample_in_episodes(rows[:max_episodes], starts[:max_episodes], batch_size)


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
    codes, episode = torch.unique(episode_codes(replay, rows, starts), return_inverse=True)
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
