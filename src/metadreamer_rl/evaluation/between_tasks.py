"""How right the decoder is between the real tasks, where meta-imagination asks it to be.

Eq. 2 imagines a task by mixing real tasks' latents. Its rewards teach the encoder (and the
policy) what that task is like, so they must be close to the rewards of a real task in
between. `between_task_error` measures it: for every pair of training tasks ``(i, j)`` and
mix ``lam``, the task with factors ``(1 - lam) f_i + lam f_j`` is stepped in the real env
(random actions, as the encoder's context data), and the decoder predicts its rewards and
next states from

* ``interpolated``: the mixed latent ``(1 - lam) z_i + lam z_j`` (what imagination uses);
* ``own``: the task's own z, inferred by the encoder from that real data;
* ``nearest``: the z of the nearer of the two real tasks (imagining a real task instead).

Random actions keep to the states near the episodes' starts; imagination rolls the policy
out. Given the ``actor``, its own episodes of the tasks between, acting on the mixed latent,
are scored too (``policy``): the states imagination visits under that latent, where a reward
model that merely blends the two tasks' rewards misplaces the goal.

On the real tasks themselves (``real``, their own z) the same errors give the floor. Errors
are root mean squares over transitions: rewards in the family's reward units, next states
over every state dimension. An ``interpolated`` reward error near or above ``nearest`` says
the mixed latents do not describe the task between; the reward model is what a physics
prior of the reward (`MetaEnv.reward_model`) replaces.

It assumes a factor mix is "the task between"; a family whose latent is a curved function
of its factors shows ``interpolated`` above ``own`` even with a faithful decoder.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from metadreamer_rl import keys
from metadreamer_rl.data.collection import collect_transitions
from metadreamer_rl.evaluation.adaptation import evaluate_fixed_latents
from metadreamer_rl.evaluation.metrics.base import seeded, task_mean_posterior
from metadreamer_rl.families import make_meta_env
from metadreamer_rl.modules.decoders import ContextDecoder
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.tasks import TaskSet

__all__ = ["between_task_error", "decoder_errors", "tasks_between"]

FRACTIONS = (0.25, 0.5, 0.75)
ROLLOUTS = 2  # random-action episodes per task


def tasks_between(
    tasks: TaskSet, fractions: Sequence[float] = FRACTIONS
) -> tuple[TaskSet, torch.Tensor, torch.Tensor]:
    """The tasks on the segment between every pair of ``tasks``.

    Returns:
        The tasks between (factors ``(1 - lam) f_i + lam f_j``, pair-major), the index
        pairs ``[P, 2]`` and the mixes ``lam`` ``[P]``, one row per task between.
    """
    if len(tasks) < 2:
        raise ValueError(f"need at least two tasks to mix, got {len(tasks)}")
    if not fractions or not all(0.0 < f < 1.0 for f in fractions):
        raise ValueError(f"fractions must lie strictly between 0 and 1, got {list(fractions)}")
    pairs = torch.tensor(list(itertools.combinations(range(len(tasks)), 2)))
    pairs = pairs.repeat_interleave(len(fractions), dim=0)
    lam = torch.tensor(fractions, dtype=tasks.factors.dtype).repeat(len(pairs) // len(fractions))
    factors = tasks.factors[pairs[:, 0]].lerp(tasks.factors[pairs[:, 1]], lam[:, None])
    return TaskSet(tasks.family, factors), pairs, lam


@torch.no_grad()
def decoder_errors(
    decoder: ContextDecoder,
    latents: torch.Tensor,
    transitions: TensorDictBase,
    *,
    valid: torch.Tensor | None = None,
) -> dict[str, float]:
    """RMS reward and next-state errors of ``decoder`` on ``transitions`` ``[M, T]``.

    ``latents`` ``[M, Z]``: one z per row. The reward model is given the true next state, so
    the reward error is the reward model's alone; episode-ending steps are left out of the
    next-state error. ``valid`` ``[M, T]``: the steps to score (default: all).
    """
    if latents.ndim != 2 or latents.shape[0] != transitions.shape[0]:
        raise ValueError(
            f"latents must be [M, Z] with M = {transitions.shape[0]} rows, got "
            f"{tuple(latents.shape)}"
        )
    z = latents[:, None].expand(*transitions.shape, latents.shape[-1])
    observation, action = transitions[keys.OBSERVATION], transitions[keys.ACTION]
    next_observation = transitions[keys.NEXT, keys.OBSERVATION]
    predicted_next, _ = decoder(observation, action, z)
    predicted_reward = decoder.reward(observation, action, next_observation, z)
    scored = torch.ones(transitions.shape, dtype=torch.bool) if valid is None else valid
    scored = scored.to(predicted_reward.device)
    reward_error = (predicted_reward - transitions[keys.NEXT, keys.REWARD])[scored].square().mean()
    continuing = ~transitions[keys.NEXT, keys.DONE].squeeze(-1) & scored
    state_error = (predicted_next - next_observation)[continuing].square().mean()
    return {"reward": float(reward_error.sqrt()), "transition": float(state_error.sqrt())}


@torch.no_grad()
def between_task_error(
    encoder: ContextEncoder,
    decoder: ContextDecoder,
    tasks: TaskSet,
    task_latents: torch.Tensor,
    *,
    context_length: int,
    fractions: Sequence[float] = FRACTIONS,
    seed: int = 0,
    device: torch.device | str = "cpu",
    actor: TensorDictModuleBase | None = None,
) -> dict[str, float]:
    """The decoder's errors between and on the real tasks (see the module docstring).

    Args:
        encoder: infers the ``own`` z from windows of ``context_length`` transitions.
        decoder: the decoder imagination rolls out.
        tasks: the real (training) tasks.
        task_latents: their z ``[N, Z]``, as imagination mixes them.
        context_length: the encoder's window length.
        fractions: the mixes ``lam`` of every pair.
        seed: seeds the real data.
        device: where the envs run.
        actor: a z-conditioned policy (reading ``"z"``); where given, also the errors on its
            deterministic episodes of the tasks between, acting on the mixed latent.

    Returns:
        ``between_{reward,transition}_error_{interpolated,own,nearest,real}``, and with an
        ``actor`` ``..._policy``.
    """
    if task_latents.ndim != 2 or len(task_latents) != len(tasks):
        raise ValueError(
            f"task_latents must be [N, Z] with one row per task ({len(tasks)}), got "
            f"{tuple(task_latents.shape)}"
        )
    between, pairs, lam = tasks_between(tasks, fractions)
    z_i, z_j = task_latents[pairs[:, 0]], task_latents[pairs[:, 1]]
    lam = lam.to(task_latents)[:, None]
    with seeded(seed, torch.device(device)):  # the caller's RNG streams stay as they were
        data = collect_transitions(between, rollouts_per_task=ROLLOUTS, seed=seed, device=device)
        real = collect_transitions(tasks, rollouts_per_task=ROLLOUTS, seed=seed + 1, device=device)
    own = task_mean_posterior(encoder, data, len(between), context_length)
    latents = {
        "interpolated": z_i.lerp(z_j, lam),
        "own": own,
        "nearest": torch.where(lam < 0.5, z_i, z_j),
    }
    out = {}
    for name, z in latents.items():
        errors = decoder_errors(decoder, z.repeat_interleave(ROLLOUTS, 0), data)
        out |= {f"between_{kind}_error_{name}": value for kind, value in errors.items()}
    errors = decoder_errors(decoder, task_latents.repeat_interleave(ROLLOUTS, 0), real)
    out |= {f"between_{kind}_error_real": value for kind, value in errors.items()}
    if actor is not None:
        with seeded(seed, torch.device(device)):
            env = make_meta_env(between, seed=seed, device=device)
            played = evaluate_fixed_latents(env, actor, latents["interpolated"])
        episode, length = played.last_episode, played.lengths[:, -1:]
        before_end = torch.arange(episode.shape[1], device=length.device) < length
        errors = decoder_errors(decoder, latents["interpolated"], episode, valid=before_end)
        out |= {f"between_{kind}_error_policy": value for kind, value in errors.items()}
    return out
