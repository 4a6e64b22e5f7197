# Over 400 lines: the three latent providers and their helpers: one latent path.
"""The latent path: one implementation of the z a policy acts on, for every use of it.

A `LatentTracker` holds the z of each row of a batched env and updates it from the row's
transitions. Collection (through the env transforms below), relabelling of stored episodes
(`episode_latents`) and meta-test (`evaluation.adaptation`) all run the same tracker, so the z a
behaviour acted on, the z its transitions carry into replay and the z meta-test produces agree
for the same encoder weights and transitions.

Protocols of the online posterior (`PROTOCOLS`):

* ``"online"``: every episode starts at the prior mean (zeros); after each of its first
  ``context_steps`` transitions the posterior q(z | c) of the episode so far is what the policy
  acts on next; z is then held for the rest of the episode (the encoder is trained on windows of
  that length).
* ``"explore_exploit"`` (PEARL's): the context persists across the episodes of a task and its
  posterior is revealed only at episode starts: the first episode explores (acting on the prior,
  or with random actions: `EXPLORATIONS`) while its first ``context_steps`` transitions fill the
  context; later episodes act on the posterior of that context, held. `explored_latents` gives
  that posterior for recorded exploration episodes.
* ``"accumulate"`` (oyster's PEARL meta-test): the context persists across the episodes of a
  task, up to ``context_steps`` transitions, and each episode acts on a z drawn at its start
  and held: with ``posterior="sample"`` a fresh sample of the posterior of everything seen so
  far (the first episode: a sample of the prior N(0, I)), with ``"mean"`` its mean. Meta-test
  only: training collection reproduces the other two (`COLLECTION_PROTOCOLS`).

Env transforms (TorchRL `Transform`), each writing ``latent_key`` into reset and step outputs:
`LatentContext` (a fixed latent per row), `OnlinePosterior` (a `LatentTracker` on an encoder)
and `OracleLatent` (the normalised true factors).
"""

from __future__ import annotations

import abc
from typing import Any, Literal

import torch
from tensordict import TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Composite, Unbounded
from torchrl.envs import Transform

from metadreamer_rl import keys
from metadreamer_rl.modules.encoders import ContextEncoder, GRUContextEncoder
from metadreamer_rl.tasks import TaskFamily

__all__ = [
    "COLLECTION_PROTOCOLS",
    "EXPLORATIONS",
    "PROTOCOLS",
    "LatentContext",
    "LatentTracker",
    "OnlinePosterior",
    "OracleLatent",
    "RunningPosterior",
    "checked_latents",
    "episode_latents",
    "explored_latents",
    "normalised_factors",
]

Protocol = Literal["online", "explore_exploit", "accumulate"]
PROTOCOLS = ("online", "explore_exploit", "accumulate")
COLLECTION_PROTOCOLS = ("online", "explore_exploit")
"""The protocols MetaDreamer's real episodes are also collected under."""
Exploration = Literal["policy", "random"]
EXPLORATIONS = ("policy", "random")
"""How the explore-exploit protocol's first episode acts: the policy on the prior mean z, or
uniformly random actions (the data the encoder is pretrained on)."""
PosteriorKind = Literal["mean", "sample"]
POSTERIOR_KINDS = ("mean", "sample")


def normalised_factors(factors: torch.Tensor, family: TaskFamily) -> torch.Tensor:
    """True factors ``[..., K]`` mapped to [-1, 1] over the family's ranges: the oracle's z."""
    low, high = family.low().to(factors.device), family.high().to(factors.device)
    return (2 * (factors - low) / (high - low) - 1).float()


def _encoder_action(action: torch.Tensor, observation: torch.Tensor, width: int) -> torch.Tensor:
    """Actions as the encoders read them: category indices (one fewer dim) become one-hot."""
    if action.ndim == observation.ndim - 1:
        action = torch.nn.functional.one_hot(action.long(), width)
    return action.to(observation.dtype)


# ---- the running posterior ----------------------------------------------------------------------
class RunningPosterior(abc.ABC):
    """The posterior of each row after the transitions added to its context so far.

    A row's context takes at most ``context_steps`` transitions; later ones leave it unchanged.
    `latent` is the posterior mean (or, with ``posterior="sample"``, ``loc + scale * noise`` with
    one noise draw per row, so that z moves smoothly as the posterior sharpens), zeros (the
    prior mean) for an empty context.
    """

    def __init__(
        self,
        encoder: ContextEncoder,
        num_rows: int,
        *,
        context_steps: int,
        posterior: PosteriorKind = "mean",
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if posterior not in POSTERIOR_KINDS:
            raise ValueError(f"posterior must be one of {POSTERIOR_KINDS}, got {posterior!r}")
        self.encoder = encoder
        self.num_rows = num_rows
        self.context_steps = context_steps
        self.device = torch.device(device)
        Z = encoder.latent_dim
        self.count = torch.zeros(num_rows, dtype=torch.int64, device=self.device)
        self.latent = torch.zeros(num_rows, Z, device=self.device)
        # The posterior itself, N(0, I) for an empty context.
        self.loc = torch.zeros(num_rows, Z, device=self.device)
        self.scale = torch.ones(num_rows, Z, device=self.device)
        self.noise = (
            torch.randn(num_rows, Z, generator=generator, device=self.device)
            if posterior == "sample"
            else None
        )

    def reset(self, rows: torch.Tensor | None = None) -> None:
        """Empties the context of ``rows`` (bool ``[N]``; default all)."""
        rows = self._all() if rows is None else rows.reshape(self.num_rows).to(self.device)
        self.count = torch.where(rows, 0, self.count)
        self.latent = torch.where(rows[:, None], 0.0, self.latent)
        self.loc = torch.where(rows[:, None], 0.0, self.loc)
        self.scale = torch.where(rows[:, None], 1.0, self.scale)
        self._reset_state(rows)

    def _all(self) -> torch.Tensor:
        return torch.ones(self.num_rows, dtype=torch.bool, device=self.device)

    @torch.no_grad()
    def observe(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
        *,
        counting: torch.Tensor | None = None,
    ) -> None:
        """Adds a transition ``[N, *]`` to the contexts of the counting rows that are not full."""
        counting = self._all() if counting is None else counting.reshape(self.num_rows)
        rows = counting.to(self.device) & (self.count < self.context_steps)
        if not bool(rows.any()):
            return
        action = _encoder_action(action, observation, self.encoder.action_dim)
        loc, scale = self._update(rows, observation, action, reward, next_observation)
        z = loc if self.noise is None else loc + scale * self.noise
        self.latent = torch.where(rows[:, None], z.to(self.latent.dtype), self.latent)
        self.loc = torch.where(rows[:, None], loc.to(self.loc.dtype), self.loc)
        self.scale = torch.where(rows[:, None], scale.to(self.scale.dtype), self.scale)
        self.count = self.count + rows

    @abc.abstractmethod
    def _reset_state(self, rows: torch.Tensor) -> None:
        """Clears the encoder state of ``rows``."""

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

    @staticmethod
    def build(encoder: ContextEncoder, num_rows: int, **kwargs: Any) -> RunningPosterior:
        """The running posterior of an encoder: the GRU's online step, else a context buffer."""
        kind = _RecurrentPosterior if isinstance(encoder, GRUContextEncoder) else _WindowPosterior
        return kind(encoder, num_rows, **kwargs)


class _RecurrentPosterior(RunningPosterior):
    """The GRU's online update: one `GRUContextEncoder.step` per transition."""

    encoder: GRUContextEncoder

    def __init__(self, encoder: GRUContextEncoder, num_rows: int, **kwargs: Any) -> None:
        super().__init__(encoder, num_rows, **kwargs)
        # Zeros, which is what the GRU starts from when given no state.
        self.hidden = torch.zeros(1, num_rows, encoder.hidden_dim, device=self.device)

    def _reset_state(self, rows):
        self.hidden = torch.where(rows.view(1, -1, 1), 0.0, self.hidden)

    def _update(self, rows, observation, action, reward, next_observation):
        loc, scale, hidden = self.encoder.step(
            observation, action, reward, next_observation, self.hidden
        )
        # Rows that do not count this transition keep their state, as if it never happened.
        self.hidden = torch.where(rows.view(1, -1, 1), hidden, self.hidden)
        return loc, scale


class _WindowPosterior(RunningPosterior):
    """Any other encoder: the context kept in a ``[N, context_steps]`` buffer, re-encoded.

    The encoders are causal (step t reads tuples 0..t), so the unfilled tail of a row's buffer
    does not affect the posterior at its last filled index, which is the one read.
    """

    def __init__(self, encoder: ContextEncoder, num_rows: int, **kwargs: Any) -> None:
        super().__init__(encoder, num_rows, **kwargs)
        C, S, A = self.context_steps, encoder.observation_dim, encoder.action_dim
        widths = (S, A, 1, S)
        self.buffers = [torch.zeros(num_rows, C, w, device=self.device) for w in widths]

    def _reset_state(self, rows):
        pass  # `count` says which part of a buffer is filled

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
        full_loc = torch.zeros(self.num_rows, loc.shape[-1], dtype=loc.dtype, device=loc.device)
        full_scale = torch.ones_like(full_loc)
        full_loc[index] = loc[last, position]
        full_scale[index] = scale[last, position]
        return full_loc, full_scale


# ---- the protocol -------------------------------------------------------------------------------
class LatentTracker:
    """The z each row's policy acts on under a meta-test protocol (see the module docstring).

    Call `start_task` when the rows get new tasks, `start_episode` at every episode start, and
    `observe` after every transition; read `latent` before each action.
    """

    def __init__(
        self,
        encoder: ContextEncoder,
        num_rows: int,
        *,
        context_steps: int,
        protocol: Protocol = "online",
        posterior: PosteriorKind = "mean",
        generator: torch.Generator | None = None,
        device: torch.device | str = "cpu",
    ) -> None:
        if protocol not in PROTOCOLS:
            raise ValueError(f"protocol must be one of {PROTOCOLS}, got {protocol!r}")
        if isinstance(context_steps, bool) or not isinstance(context_steps, int):
            raise ValueError(f"context_steps must be a positive integer, got {context_steps!r}")
        if context_steps < 1:
            raise ValueError(f"context_steps must be a positive integer, got {context_steps}")
        self.protocol = protocol
        self.generator = generator
        self.posterior = RunningPosterior.build(
            encoder,
            num_rows,
            context_steps=context_steps,
            posterior=posterior,
            generator=generator,
            device=device,
        )
        self._revealed = self.posterior.latent.clone()

    @property
    def num_rows(self) -> int:
        """Rows tracked."""
        return self.posterior.num_rows

    @property
    def latent(self) -> torch.Tensor:
        """``[N, Z]``: the z the policy acts on now."""
        if self.protocol == "online":
            return self.posterior.latent
        return self._revealed

    def start_task(self, rows: torch.Tensor | None = None) -> None:
        """Forgets everything of ``rows`` (bool ``[N]``; default all): z back at the prior."""
        self.posterior.reset(rows)
        rows = self.posterior._all() if rows is None else rows.reshape(self.num_rows)
        self._revealed = torch.where(rows[:, None], 0.0, self._revealed)

    def start_episode(self, rows: torch.Tensor | None = None) -> None:
        """An episode starts in ``rows``: a fresh context (online) or the posterior revealed.

        Explore-exploit reveals the posterior's z; accumulate a new draw of it.
        """
        if self.protocol == "online":
            self.posterior.reset(rows)
            return
        rows = self.posterior._all() if rows is None else rows.reshape(self.num_rows)
        revealed = self.posterior.latent
        if self.protocol == "accumulate":
            revealed = self._draw()
        self._revealed = torch.where(rows[:, None], revealed, self._revealed)

    def _draw(self) -> torch.Tensor:
        """Each row's posterior mean, or (``posterior="sample"``) a fresh sample of it."""
        posterior = self.posterior
        if posterior.noise is None:
            return posterior.loc
        noise = torch.randn(
            posterior.loc.shape, generator=self.generator, device=posterior.loc.device
        )
        return posterior.loc + posterior.scale * noise

    def observe(self, *transition: torch.Tensor, counting: torch.Tensor | None = None) -> None:
        """Adds ``(s, a, r, s')`` ``[N, *]`` of the counting rows to their contexts."""
        self.posterior.observe(*transition, counting=counting)


@torch.no_grad()
def episode_latents(
    encoder: ContextEncoder,
    episodes: TensorDictBase,
    *,
    context_steps: int,
    valid: torch.Tensor | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """The online protocol's z before and after every transition of whole episodes.

    Relabels stored episodes ``[E, T]`` (each starting at its first step) with a `LatentTracker`,
    as collection under ``protocol="online"`` would have labelled them with this encoder.
    ``valid`` ``[E, T]`` marks real steps (padding after an episode's end is False).

    Returns:
        ``z, next_z`` ``[E, T, Z]``: the z acted on at each step and the z after it.
    """
    E, T = episodes.shape[:2]
    tracker = LatentTracker(
        encoder, E, context_steps=context_steps, device=episodes.device or "cpu"
    )
    z = torch.zeros(E, T, encoder.latent_dim, device=tracker.latent.device)
    next_z = torch.zeros_like(z)
    observation = episodes.get(keys.OBSERVATION)
    action = episodes.get(keys.ACTION)
    reward = episodes.get((keys.NEXT, keys.REWARD))
    next_observation = episodes.get((keys.NEXT, keys.OBSERVATION))
    steps = min(T, context_steps)
    for t in range(steps):
        z[:, t] = tracker.latent
        counting = None if valid is None else valid[:, t]
        tracker.observe(
            observation[:, t], action[:, t], reward[:, t], next_observation[:, t], counting=counting
        )
        next_z[:, t] = tracker.latent
    if steps < T:  # held after the context is full
        z[:, steps:] = tracker.latent[:, None]
        next_z[:, steps:] = tracker.latent[:, None]
    return z, next_z


@torch.no_grad()
def explored_latents(
    encoder: ContextEncoder, episodes: TensorDictBase, *, context_steps: int
) -> torch.Tensor:
    """``[E, Z]``: the z the explore-exploit protocol reveals after each exploration episode.

    ``episodes`` ``[E, T]`` start at their first step, one task per row; a row's context takes
    its first ``context_steps`` transitions up to and including its first done one, as
    `evaluation.meta_test` counts them.
    """
    E, T = episodes.shape[:2]
    done = episodes.get((keys.NEXT, keys.DONE)).reshape(E, T).long()
    valid = done.cumsum(1) - done == 0  # up to and including the first done transition
    # The revealed posterior is the one the online protocol holds after the same context.
    _, next_z = episode_latents(encoder, episodes, context_steps=context_steps, valid=valid)
    return next_z[:, min(T, context_steps) - 1].clone()


# ---- env transforms ---------------------------------------------------------------------------
def checked_latents(latents: Any, name: str) -> torch.Tensor:
    """``latents`` detached, after checking it is a finite floating-point ``[N, Z]``."""
    if not isinstance(latents, torch.Tensor) or latents.ndim != 2 or 0 in latents.shape:
        shape = tuple(latents.shape) if isinstance(latents, torch.Tensor) else type(latents)
        raise ValueError(f"{name} must be a non-empty tensor [N, Z], got {shape}")
    if not latents.is_floating_point():
        raise ValueError(f"{name} must be floating point, got {latents.dtype}")
    if not bool(torch.isfinite(latents).all()):
        raise ValueError(f"{name} contain non-finite values")
    return latents.detach()


def checked_replacement(latents: Any, current: torch.Tensor, why_fixed: str) -> torch.Tensor:
    """`checked_latents` of a ``set_latents`` call, which must keep ``current``'s shape."""
    latents = checked_latents(latents, "latents")
    if latents.shape != current.shape:
        raise ValueError(
            f"set_latents needs latents of shape {tuple(current.shape)} ({why_fixed}), got "
            f"{tuple(latents.shape)}"
        )
    return latents


class _LatentWriter(Transform):
    """Base of the latent providers: writes ``latent_key`` ``[N, Z]`` and declares its spec."""

    def __init__(self, latent_dim: int, latent_key: NestedKey) -> None:
        super().__init__(in_keys=[], out_keys=[latent_key])
        self.latent_key = latent_key
        self.latent_dim = latent_dim

    def _write(self, tensordict: TensorDictBase, latent: torch.Tensor) -> TensorDictBase:
        if tensordict.device is not None:
            latent = latent.to(tensordict.device)
        tensordict.set(self.latent_key, latent.clone())
        return tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the latent's spec, ``Unbounded`` ``[N, Z]``."""
        observation_spec[self.latent_key] = Unbounded(
            shape=(*observation_spec.shape, self.latent_dim),
            dtype=torch.float32,
            device=observation_spec.device,
        )
        return observation_spec


class LatentContext(_LatentWriter):
    """A fixed task latent per row of a batched env, written at reset and at every step.

    Row ``b`` (one task per row, as in `MetaEnv`) gets ``latents[b]`` under ``latent_key``, so
    a z-conditioned policy can act on the real env and SAC finds the latent of ``s'``. The table
    is a buffer (it moves with ``.to`` and is in ``state_dict``); `set_latents` replaces it
    (reset afterwards so that no transition mixes two latents).

    Example:
        >>> env = TransformedEnv(Navigation2DEnv(tasks), LatentContext(z))  # z: [len(tasks), Z]
        >>> env.rollout(10, actor)["latent", "sample"].shape
        torch.Size([N, 10, Z])
    """

    latents: torch.Tensor

    def __init__(self, latents: torch.Tensor, *, latent_key: NestedKey = keys.LATENT_SAMPLE):
        latents = checked_latents(latents, "latents")
        super().__init__(latents.shape[-1], latent_key)
        self.register_buffer("latents", latents.clone())

    def set_latents(self, latents: torch.Tensor) -> None:
        """Replaces the latent table (same shape ``[N, Z]``).

        The new latents are written at the next reset or step. A TorchRL collector's policy
        reads z from the tensordict it carries between steps, so its next action still sees
        the old z unless the env is reset after this call (``collector.reset()``);
        `MixedSourceCollector.set_latents` does that reset.
        """
        latents = checked_replacement(latents, self.latents, "one per env row; Z is fixed")
        self.latents.copy_(latents)

    def _check_batch(self, batch: torch.Size) -> None:
        if tuple(batch) != tuple(self.latents.shape[:-1]):
            raise ValueError(
                f"LatentContext holds {self.latents.shape[0]} latents but the env has batch "
                f"size {tuple(batch)}; give one latent per env row"
            )

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        self._check_batch(tensordict_reset.batch_size)
        return self._write(tensordict_reset, self.latents)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        self._check_batch(next_tensordict.batch_size)
        return self._write(next_tensordict, self.latents)

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the latent's spec, ``Unbounded`` ``[N, Z]``."""
        self._check_batch(observation_spec.shape)
        return super().transform_observation_spec(observation_spec)


class OracleLatent(_LatentWriter):
    """The oracle's latent: each row's true ``"factors"``, normalised to [-1, 1].

    For SAC given the task instead of z (the upper bound the z-conditioned policies face).
    """

    def __init__(self, family: TaskFamily, *, latent_key: NestedKey = keys.LATENT_SAMPLE):
        super().__init__(family.num_factors, latent_key)
        self.family = family

    def _latent(self, tensordict: TensorDictBase) -> torch.Tensor:
        return normalised_factors(tensordict.get(keys.FACTORS), self.family)

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        return self._write(tensordict_reset, self._latent(tensordict_reset))

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        # The factors are the env's state (its state_spec): on the step's input, not its output.
        return self._write(next_tensordict, self._latent(tensordict))


class OnlinePosterior(_LatentWriter):
    """The online task posterior as an env transform: a `LatentTracker` over an encoder.

    At a (partial) reset the reset rows start an episode of the tracker's protocol; after every
    step the transition ``(s, a, r, s')`` of each row not already done enters its context (a
    row stepped past its episode's end, as in a rollout stopped only when all rows are done,
    adds nothing). The tracker is built at the first
    reset, for the env's batch; `start_task` forgets all contexts (new tasks, or a new round of
    collection with the explore-then-exploit protocol). The encoder is not a submodule: its
    weights belong to whoever trains it.

    Args:
        encoder: the context encoder (its current weights are used at every step).
        context_steps: transitions per context (z is held after them).
        protocol: ``"online"``, ``"explore_exploit"`` or ``"accumulate"``.
        latent_key: where z is written.
    """

    def __init__(
        self,
        encoder: ContextEncoder,
        *,
        context_steps: int,
        protocol: Protocol = "online",
        latent_key: NestedKey = keys.LATENT_SAMPLE,
    ) -> None:
        super().__init__(encoder.latent_dim, latent_key)
        self._encoder = (encoder,)  # a tuple: not registered, not in this transform's state
        self.context_steps = context_steps
        self.protocol = protocol
        self.tracker: LatentTracker | None = None
        LatentTracker(encoder, 1, context_steps=context_steps, protocol=protocol)  # validates

    @classmethod
    def following(
        cls, tracker: LatentTracker, *, latent_key: NestedKey = keys.LATENT_SAMPLE
    ) -> OnlinePosterior:
        """The transform driving a given tracker (for an env whose batch is its rows)."""
        posterior = tracker.posterior
        transform = cls(
            posterior.encoder,
            context_steps=posterior.context_steps,
            protocol=tracker.protocol,
            latent_key=latent_key,
        )
        transform.tracker = tracker
        return transform

    @property
    def encoder(self) -> ContextEncoder:
        """The encoder whose posterior is tracked."""
        return self._encoder[0]

    def start_task(self) -> None:
        """Forgets every row's context (z back at the prior at the next reset)."""
        if self.tracker is not None:
            self.tracker.start_task()

    def _reset(self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase):
        N = tensordict_reset.batch_size[0]
        if self.tracker is None or self.tracker.num_rows != N:
            self.tracker = LatentTracker(
                self.encoder,
                N,
                context_steps=self.context_steps,
                protocol=self.protocol,
                device=tensordict_reset.device or "cpu",
            )
        mask = None if tensordict is None else tensordict.get(keys.RESET, None)
        self.tracker.start_episode(None if mask is None else mask.reshape(N))
        return self._write(tensordict_reset, self.tracker.latent)

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        if self.tracker is None:
            raise RuntimeError("OnlinePosterior: reset the env before stepping it")
        done = tensordict.get(keys.DONE, None)
        self.tracker.observe(
            tensordict.get(keys.OBSERVATION),
            tensordict.get(keys.ACTION),
            next_tensordict.get(keys.REWARD),
            next_tensordict.get(keys.OBSERVATION),
            counting=None if done is None else ~done.reshape(self.tracker.num_rows),
        )
        return self._write(next_tensordict, self.tracker.latent)
