"""Meta-test adaptation: PEARL's protocol of inferring a held-out task's z from its own data.

`meta_test` runs, for every task of a batched `MetaEnv` at once (one task per row),
``num_episodes`` episodes of ``env.horizon`` steps with a z-conditioned actor:

* z starts at the prior mean (zeros): the first action knows nothing of the task.
* After every transition the actor makes, the task's posterior q(z | c) is updated from the
  context c of the task's transitions so far, and the next action uses the new z. The context
  persists across episodes (the task is the same), so later episodes start with what earlier
  ones learnt.
* Only the first ``context_steps`` transitions of a task enter its context; after them z is held
  for the rest of the run. The reading: the encoder is trained on context windows of that length,
  so a posterior of a longer context is one it never saw in training, and holding z also makes
  the later episodes a clean test of the inferred task rather than of further inference.
* A row that is done (terminated or truncated) stops counting until the next episode's reset:
  its later rewards are left out of its return and its later transitions out of its context.
  The env keeps stepping it (the batch is stepped as one), which `MetaEnv` tolerates.

The returned `AdaptationResult` holds the undiscounted return of every task and episode; the
last episode's mean is the post-adaptation return. `evaluate_fixed_latents` runs the same
episodes with a fixed z per task and no encoder, for the baselines: the prior (zeros) and an
oracle latent (e.g. the normalised true factors).
"""

from __future__ import annotations

import abc
from dataclasses import dataclass
from typing import Any, Literal

import torch
from tensordict import TensorDict
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical
from torchrl.envs.utils import ExplorationType, set_exploration_type

from metadreamer_rl import keys
from metadreamer_rl.families.base import MetaEnv
from metadreamer_rl.modules.encoders import ContextEncoder, GRUContextEncoder

__all__ = ["AdaptationResult", "evaluate_fixed_latents", "meta_test"]

PosteriorKind = Literal["mean", "sample"]
_POSTERIOR_KINDS = ("mean", "sample")


@dataclass(frozen=True)
class AdaptationResult:
    """Episode returns of a meta-test run.

    Attributes:
        returns: undiscounted return of each task and episode, ``[N, E]``.
        task_ids: the env's task ids, ``[N]``.
        latents: the z each task ended the run with, ``[N, Z]`` (the held posterior for
            `meta_test`, the given latents for `evaluate_fixed_latents`); None if not recorded.
    """

    returns: torch.Tensor
    task_ids: torch.Tensor
    latents: torch.Tensor | None = None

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
        return out


# ---- the latent the actor reads ------------------------------------------------------------------
class _FixedLatent:
    """A latent per row that no transition changes."""

    def __init__(self, latents: torch.Tensor) -> None:
        self.latent = latents

    def observe(self, *transition: torch.Tensor, counting: torch.Tensor) -> None:
        """Nothing to learn from a transition."""


class _Posterior(abc.ABC):
    """The task posterior of each row, updated from its first ``context_steps`` transitions.

    Subclasses give the encoder-specific update (`_update`): the posterior ``loc, scale``
    ``[N, Z]`` after appending one transition to the context of the rows in ``rows``.
    """

    def __init__(
        self,
        env: MetaEnv,
        encoder: ContextEncoder,
        *,
        context_steps: int,
        posterior: PosteriorKind,
        generator: torch.Generator | None,
    ) -> None:
        N, Z, device = env.batch_size[0], encoder.latent_dim, env.device
        self.encoder = encoder
        self.context_steps = context_steps
        self.num_actions = env.action_dim
        # A categorical env stores action indices; the encoders read one-hot rows.
        self.one_hot_actions = isinstance(env.action_spec, Categorical)
        self.count = torch.zeros(N, dtype=torch.int64, device=device)
        self.latent = torch.zeros(N, Z, device=device)  # the prior mean
        # "sample": one noise draw per task, z = loc + scale * noise. Each z is a sample of the
        # current posterior, and z moves smoothly as the posterior sharpens rather than
        # jumping with fresh noise at every step.
        self.noise = (
            torch.randn(N, Z, generator=generator, device=device) if posterior == "sample" else None
        )

    def observe(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
        *,
        counting: torch.Tensor,
    ) -> None:
        """Adds the transition to the context of the rows that count it and whose is not full."""
        rows = counting & (self.count < self.context_steps)
        if not bool(rows.any()):
            return
        if self.one_hot_actions:
            action = torch.nn.functional.one_hot(action.long(), self.num_actions)
        loc, scale = self._update(rows, observation, action, reward, next_observation)
        z = loc if self.noise is None else loc + scale * self.noise
        self.latent = torch.where(rows.unsqueeze(-1), z.to(self.latent.dtype), self.latent)
        self.count += rows

    @abc.abstractmethod
    def _update(
        self,
        rows: torch.Tensor,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``loc, scale`` ``[N, Z]`` after adding the transition to ``rows``."""


class _RecurrentPosterior(_Posterior):
    """The GRU's online update: one `GRUContextEncoder.step` per transition."""

    encoder: GRUContextEncoder

    def __init__(self, env: MetaEnv, encoder: GRUContextEncoder, **kwargs: Any) -> None:
        super().__init__(env, encoder, **kwargs)
        # Zeros, which is what the GRU starts from when given no state.
        self.hidden = torch.zeros(1, env.batch_size[0], encoder.hidden_dim, device=env.device)

    def _update(self, rows, observation, action, reward, next_observation):
        loc, scale, hidden = self.encoder.step(
            observation, action, reward, next_observation, self.hidden
        )
        # Rows that do not count this transition keep their state, as if it never happened.
        self.hidden = torch.where(rows.view(1, -1, 1), hidden, self.hidden)
        return loc, scale


class _WindowPosterior(_Posterior):
    """Any other encoder: the context kept in a ``[N, context_steps]`` buffer, re-encoded whole.

    The encoders are causal (step t reads tuples 0..t), so the unfilled tail of a row's buffer
    does not affect the posterior at its last filled index, which is the one read.
    """

    def __init__(self, env: MetaEnv, encoder: ContextEncoder, **kwargs: Any) -> None:
        super().__init__(env, encoder, **kwargs)
        N, C, device = env.batch_size[0], self.context_steps, env.device
        S, A = encoder.observation_dim, encoder.action_dim
        self.buffers = [
            torch.zeros(N, C, S, device=device),
            torch.zeros(N, C, A, device=device),
            torch.zeros(N, C, 1, device=device),
            torch.zeros(N, C, S, device=device),
        ]

    def _update(self, rows, observation, action, reward, next_observation):
        index = rows.nonzero().squeeze(-1)
        position = self.count[index]
        for buffer, value in zip(
            self.buffers, (observation, action, reward, next_observation), strict=True
        ):
            buffer[index, position] = value[index].to(buffer.dtype)
        # Only the updated rows are re-encoded; the others keep their z in `observe`.
        loc, scale = self.encoder(*(buffer[index] for buffer in self.buffers))
        last = torch.arange(len(index), device=loc.device)
        N, Z = rows.shape[0], loc.shape[-1]
        full_loc = torch.zeros(N, Z, dtype=loc.dtype, device=loc.device)
        full_scale = torch.ones(N, Z, dtype=scale.dtype, device=scale.device)
        full_loc[index] = loc[last, position]
        full_scale[index] = scale[last, position]
        return full_loc, full_scale


# ---- the shared episode loop ---------------------------------------------------------------------
def _run_episodes(
    env: MetaEnv,
    actor: TensorDictModuleBase,
    context: _FixedLatent | _Posterior,
    *,
    num_episodes: int,
    latent_key: NestedKey,
    deterministic: bool,
) -> torch.Tensor:
    """Undiscounted returns ``[N, num_episodes]`` of ``actor`` acting on ``context.latent``.

    All rows step together. The actor sees only the observation and the latent: the env's
    ground-truth factors and task ids never reach it. An episode stops early once every row is
    done, since its remaining steps would count for nothing.
    """
    N = env.batch_size[0]
    returns = torch.zeros(N, num_episodes, device=env.device)
    exploration = ExplorationType.DETERMINISTIC if deterministic else ExplorationType.RANDOM
    with torch.no_grad(), set_exploration_type(exploration):
        for episode in range(num_episodes):
            observation = env.reset().get(keys.OBSERVATION)
            counting = torch.ones(N, dtype=torch.bool, device=env.device)
            for _ in range(env.horizon):
                policy_input = TensorDict(
                    {keys.OBSERVATION: observation, latent_key: context.latent},
                    batch_size=env.batch_size,
                    device=env.device,
                )
                action = actor(policy_input).get(keys.ACTION)
                stepped = env.step(
                    TensorDict({keys.ACTION: action}, batch_size=env.batch_size, device=env.device)
                )
                next_observation = stepped.get((keys.NEXT, keys.OBSERVATION))
                reward = stepped.get((keys.NEXT, keys.REWARD))
                returns[:, episode] += torch.where(counting, reward.squeeze(-1), 0.0)
                # The action as the env holds it (one-hot or index for CartPole, as its spec says).
                context.observe(observation, action, reward, next_observation, counting=counting)
                counting = counting & ~stepped.get((keys.NEXT, keys.DONE)).squeeze(-1)
                if not bool(counting.any()):
                    break  # every row is done: the rest of the episode would count for nothing
                observation = next_observation
    return returns


# ---- validation ----------------------------------------------------------------------------------
def _check_env(env: Any) -> None:
    if not isinstance(env, MetaEnv):
        raise TypeError(f"env must be a MetaEnv (one task per row), got {type(env).__name__}")


def _check_positive(value: Any, name: str) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ValueError(f"{name} must be a positive integer, got {value!r}")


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
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    posterior: PosteriorKind = "mean",
    deterministic: bool = True,
    generator: torch.Generator | None = None,
) -> AdaptationResult:
    """Adapts to every task of ``env`` from its own transitions and returns the episode returns.

    See the module docstring for the protocol. A `GRUContextEncoder` is updated online with
    `GRUContextEncoder.step`; any other encoder is re-run on the context buffer after each
    transition. Put the encoder and actor in eval mode beforehand where that matters.

    Args:
        env: the held-out tasks, one per row.
        encoder: the trained context encoder q(z | c).
        actor: a TensorDict policy reading ``"observation"`` and ``latent_key`` and writing
            ``"action"`` (e.g. from `make_sac_agent`).
        num_episodes: episodes per task; the context carries over between them.
        context_steps: counted transitions per task that update the posterior; z is held after.
        latent_key: where the actor reads z.
        posterior: ``"mean"`` (z = posterior mean) or ``"sample"`` (z = a posterior sample).
        deterministic: act with the policy's mode (else sample actions).
        generator: the noise of ``posterior="sample"``.

    Returns:
        `AdaptationResult` with returns ``[N, num_episodes]`` and the held z per task.
    """
    _check_env(env)
    _check_positive(num_episodes, "num_episodes")
    _check_positive(context_steps, "context_steps")
    if posterior not in _POSTERIOR_KINDS:
        raise ValueError(f"posterior must be one of {_POSTERIOR_KINDS}, got {posterior!r}")
    _check_encoder(env, encoder)
    kind = _RecurrentPosterior if isinstance(encoder, GRUContextEncoder) else _WindowPosterior
    context = kind(
        env, encoder, context_steps=context_steps, posterior=posterior, generator=generator
    )
    returns = _run_episodes(
        env,
        actor,
        context,
        num_episodes=num_episodes,
        latent_key=latent_key,
        deterministic=deterministic,
    )
    return AdaptationResult(returns, env.task_ids.clone(), context.latent.clone())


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
    _check_positive(num_episodes, "num_episodes")
    latents = _check_latents(env, latents)
    returns = _run_episodes(
        env,
        actor,
        _FixedLatent(latents),
        num_episodes=num_episodes,
        latent_key=latent_key,
        deterministic=deterministic,
    )
    return AdaptationResult(returns, env.task_ids.clone(), latents.clone())
