"""Meta-test adaptation: inferring a held-out task's z from its own data, then acting on it.

`meta_test` runs, for every task of a batched `MetaEnv` at once (one task per row),
``num_episodes`` episodes of ``env.horizon`` steps with a z-conditioned actor, z given by a
`LatentTracker` (`modules.latent`: the same implementation collection and relabelling use):

* ``protocol="online"`` (the paper's online GRU update): each episode starts at the prior mean
  (zeros) and z is the posterior of the episode's transitions so far, updated after each of its
  first ``context_steps`` and then held.
* ``protocol="explore_exploit"`` (PEARL's): the first episode explores while its first
  ``context_steps`` transitions fill the task's context; later episodes act on that posterior.
  It explores with the actor on the prior mean (``exploration="policy"``, PEARL's) or with
  uniformly random actions (``"random"``, the kind of data the encoder is pretrained on).
* ``protocol="accumulate"`` (oyster's PEARL meta-test): the context gathers every counted
  transition of the task's episodes (up to ``context_steps``); each episode acts on a z drawn
  at its start from the posterior of the context so far (the first: from the prior), held.

A row that is done (terminated or truncated) stops counting until the next episode's reset: its
later rewards are left out of its return and its later transitions out of its context. The env
keeps stepping it (the batch is stepped as one), which `MetaEnv` tolerates.

The returned `AdaptationResult` holds the undiscounted return of every task and episode; the
last episode's mean is the post-adaptation return. `evaluate_fixed_latents` runs the same
episodes with a fixed z per task and no encoder: the prior (zeros), a task's own z, or an
oracle latent (the normalised true factors).
"""

from __future__ import annotations

import dataclasses
from contextlib import nullcontext
from dataclasses import dataclass
from typing import Any

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.envs import Transform, TransformedEnv
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.config import check_positive_int
from metadreamer_rl.data.exploration import make_exploration_policy
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.modules.latent import (
    EXPLORATIONS,
    Exploration,
    LatentContext,
    LatentTracker,
    OnlinePosterior,
    PosteriorKind,
    Protocol,
)

__all__ = ["AdaptationResult", "evaluate_fixed_latents", "evaluate_with_transform", "meta_test"]


@dataclass(frozen=True)
class AdaptationResult:
    """Episode returns of a meta-test run.

    Attributes:
        returns: undiscounted return of each task and episode, ``[N, E]``.
        task_ids: the env's task ids, ``[N]``.
        latents: the z each task ended the run with, ``[N, Z]`` (the held posterior for
            `meta_test`, the given latents for `evaluate_fixed_latents`); None if not recorded.
        lengths: steps of each task and episode until it ended, ``[N, E]`` (a family that
            terminates: a policy that learned to die ends early); None if not recorded.
        last_episode: the last episode's TorchRL rollout ``[N, T]``, steps after a row's end
            included (its ``("next", "done")`` says where), for a family's own episode
            metrics; None if not recorded.
    """

    returns: torch.Tensor
    task_ids: torch.Tensor
    latents: torch.Tensor | None = None
    lengths: torch.Tensor | None = None
    last_episode: TensorDictBase | None = None

    @property
    def per_task_final(self) -> torch.Tensor:
        """Return of the last episode of each task, ``[N]``."""
        return self.returns[:, -1]

    @property
    def post_adaptation_return(self) -> float:
        """Mean over tasks of the last episode's return."""
        return float(self.per_task_final.mean())

    @property
    def first_episode_return(self) -> float:
        """Mean over tasks of the first episode's return."""
        return float(self.returns[:, 0].mean())

    @property
    def post_adaptation_length(self) -> float | None:
        """Mean over tasks of the last episode's length in steps (None if not recorded)."""
        return None if self.lengths is None else float(self.lengths[:, -1].float().mean())

    def to_dict(self) -> dict[str, Any]:
        """JSON-able summary: the two mean returns, every return and the task ids."""
        out: dict[str, Any] = {
            "post_adaptation_return": self.post_adaptation_return,
            "first_episode_return": self.first_episode_return,
            "num_episodes": self.returns.shape[1],
            "returns": self.returns.tolist(),
            "task_ids": self.task_ids.tolist(),
        }
        if self.latents is not None:
            out["latents"] = self.latents.tolist()
        if self.lengths is not None:
            out["post_adaptation_length"] = self.post_adaptation_length
            out["lengths"] = self.lengths.tolist()
        return out


# ---- the shared episode loop ---------------------------------------------------------------------
def _run_episodes(
    env: MetaEnv,
    actor: TensorDictModuleBase,
    latents: Transform,
    *,
    num_episodes: int,
    deterministic: bool,
    explorer: TensorDictModuleBase | None = None,
) -> tuple[torch.Tensor, torch.Tensor, TensorDictBase]:
    """Returns, lengths ``[N, num_episodes]`` and last rollout of ``actor`` under ``latents``.

    ``latents`` is the transform that gives the actor its z: `LatentContext`, `OnlinePosterior`,
    or a recurrent history's. Each episode is one TorchRL rollout of ``env`` under it, all rows
    stepped together until every row is done (``break_when_all_done``: done rows are not reset, and
    their later steps count for nothing). The actor reads only its in_keys (the observation and
    the latent): the env's ground-truth factors and task ids never reach it. An ``explorer``
    (reading the observation) acts in the first episode instead of the actor.
    """
    N = env.batch_size[0]
    returns = torch.zeros(N, num_episodes, device=env.device)
    lengths = torch.zeros(N, num_episodes, dtype=torch.long, device=env.device)
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with_latents = TransformedEnv(env, latents)
    with torch.no_grad(), set_exploration_type(exploration):
        for episode in range(num_episodes):
            acting = explorer if episode == 0 and explorer is not None else actor
            rollout = with_latents.rollout(env.horizon, acting, break_when_all_done=True)
            reward = rollout.get((keys.NEXT, keys.REWARD)).squeeze(-1)
            done = rollout.get((keys.NEXT, keys.DONE)).squeeze(-1)
            counting = torch.ones(N, dtype=torch.bool, device=env.device)
            for t in range(rollout.shape[1]):  # in order: the same sums as a step-by-step loop
                returns[:, episode] += torch.where(counting, reward[:, t], 0.0)
                lengths[:, episode] += counting
                counting = counting & ~done[:, t]
    return returns, lengths, rollout


# ---- validation ----------------------------------------------------------------------------------
def _check_env(env: Any) -> None:
    if not isinstance(env, MetaEnv):
        raise TypeError(f"env must be a MetaEnv (one task per row), got {type(env).__name__}")


def _check_encoder(env: MetaEnv, encoder: Any) -> None:
    if not isinstance(encoder, ContextEncoder):
        raise TypeError(f"encoder must be a ContextEncoder, got {type(encoder).__name__}")
    observation_dim = env.observation_spec[keys.OBSERVATION].shape[-1]
    expected = (observation_dim, env.action_dim)
    got = (encoder.observation_dim, encoder.action_dim)
    if got != expected:
        raise ValueError(
            f"encoder widths (observation_dim, action_dim) = {got} do not match "
            f"{type(env).__name__}'s {expected} (action_dim is the one-hot width)"
        )


def _check_latents(env: MetaEnv, latents: Any) -> torch.Tensor:
    N = env.batch_size[0]
    if not isinstance(latents, torch.Tensor) or latents.ndim != 2 or latents.shape[0] != N:
        shape = tuple(latents.shape) if isinstance(latents, torch.Tensor) else type(latents)
        raise ValueError(f"latents must be [N, Z] with N = {N} (the env's batch), got {shape}")
    if not latents.is_floating_point():
        raise ValueError(f"latents must be finite floating-point values, got {latents.dtype}")
    if not bool(torch.isfinite(latents).all()):
        raise ValueError("latents must be finite floating-point values, got NaN or inf")
    return latents.detach().to(env.device)


# ---- the public protocol -------------------------------------------------------------------------
def meta_test(
    env: MetaEnv,
    encoder: ContextEncoder,
    actor: TensorDictModuleBase,
    *,
    num_episodes: int = 2,
    context_steps: int,
    protocol: Protocol = "online",
    exploration: Exploration = "policy",
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    posterior: PosteriorKind = "mean",
    deterministic: bool = True,
    generator: torch.Generator | None = None,
    seed: int = 0,
) -> AdaptationResult:
    """Adapts to every task of ``env`` from its own transitions and returns the episode returns.

    See the module docstring for the protocols. Put the encoder and actor in eval mode
    beforehand where that matters.

    Args:
        env: the held-out tasks, one per row.
        encoder: the trained context encoder q(z | c).
        actor: a TensorDict policy reading ``"observation"`` and ``latent_key`` and writing
            ``"action"`` (e.g. from `make_sac_agent`).
        num_episodes: episodes per task.
        context_steps: transitions per context; z is held after them.
        protocol: ``"online"``, ``"explore_exploit"`` or ``"accumulate"``.
        exploration: how ``"explore_exploit"``'s first episode acts: ``"policy"`` (the actor on
            the prior mean) or ``"random"`` (uniformly random actions).
        latent_key: where the actor reads z.
        posterior: ``"mean"`` (z = posterior mean) or ``"sample"`` (z = a posterior sample).
        deterministic: act with the policy's mode (else sample actions).
        generator: the noise of ``posterior="sample"`` (and of accumulate's draws).
        seed: seeds the random exploration actions (torch's global generator is restored).

    Returns:
        `AdaptationResult` with returns ``[N, num_episodes]`` and each task's last z.
    """
    _check_env(env)
    check_positive_int("num_episodes", num_episodes)
    check_positive_int("context_steps", context_steps)
    _check_encoder(env, encoder)
    if exploration not in EXPLORATIONS:
        raise ValueError(f"exploration must be one of {EXPLORATIONS}, got {exploration!r}")
    explorer = None
    if protocol == "explore_exploit" and exploration == "random":
        explorer = make_exploration_policy(
            env.action_spec, "random", action_weights=env.exploration_action_weights
        )
    tracker = LatentTracker(
        encoder,
        env.batch_size[0],
        context_steps=context_steps,
        protocol=protocol,
        posterior=posterior,
        generator=generator,
        device=env.device,
    )
    # TorchRL's random policy draws from the global generator: seed it, and restore it after.
    with torch.random.fork_rng(devices=[]) if explorer is not None else nullcontext():
        if explorer is not None:
            torch.manual_seed(seed)
        returns, lengths, last = _run_episodes(
            env,
            actor,
            OnlinePosterior.following(tracker, latent_key=latent_key),
            num_episodes=num_episodes,
            deterministic=deterministic,
            explorer=explorer,
        )
    return AdaptationResult(returns, env.task_ids.clone(), tracker.latent.clone(), lengths, last)


def evaluate_with_transform(
    env: MetaEnv,
    policy: TensorDictModuleBase,
    transform: Transform,
    *,
    num_episodes: int = 1,
    deterministic: bool = True,
) -> AdaptationResult:
    """Episodes of ``policy`` on ``env`` under ``transform``, each from a reset.

    For a policy whose inputs a transform supplies, such as a recurrent policy's history
    (`metadreamer_rl.modules.history.history_transforms`); ``transform`` must be fresh (it takes
    ``env`` as its parent).
    """
    _check_env(env)
    check_positive_int("num_episodes", num_episodes)
    returns, lengths, last = _run_episodes(
        env, policy, transform, num_episodes=num_episodes, deterministic=deterministic
    )
    return AdaptationResult(returns, env.task_ids.clone(), None, lengths, last)


def evaluate_fixed_latents(
    env: MetaEnv,
    actor: TensorDictModuleBase,
    latents: torch.Tensor,
    *,
    num_episodes: int = 1,
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    deterministic: bool = True,
) -> AdaptationResult:
    """Returns of the actor acting on a fixed z per task: the same episodes, no inference.

    For the baselines: zeros (the prior, no adaptation) and an oracle latent such as the
    normalised true factors.

    Args:
        env: the tasks, one per row.
        actor: as in `meta_test`.
        latents: ``[N, Z]``, one per env row.
        num_episodes: episodes per task.
        latent_key: where the actor reads z.
        deterministic: act with the policy's mode (else sample actions).
    """
    _check_env(env)
    latents = _check_latents(env, latents)
    result = evaluate_with_transform(
        env,
        actor,
        LatentContext(latents, latent_key=latent_key),
        num_episodes=num_episodes,
        deterministic=deterministic,
    )
    return dataclasses.replace(result, latents=latents.clone())
