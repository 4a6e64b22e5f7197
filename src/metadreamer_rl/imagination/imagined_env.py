"""MDP-imagination: a trained decoder rolled out as a TorchRL environment, batched over latents.

`ImaginedMetaEnv` has the real env's specs plus the latent; its start states come from real data.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torchrl.data import Bounded, Categorical, Composite, OneHot, Unbounded
from torchrl.envs.model_based import ModelBasedEnvBase

from metadreamer_rl import keys
from metadreamer_rl.data.replay import TaskReplay
from metadreamer_rl.families.base import MetaEnv, checked_action
from metadreamer_rl.modules.decoders import ContextDecoder, decoder_module
from metadreamer_rl.modules.latent import checked_latents, checked_replacement

__all__ = ["ImaginedMetaEnv", "start_observation_pool"]


def start_observation_pool(
    source: TaskReplay | TensorDictBase,
    *,
    task_ids: Sequence[int] | None = None,
    windows_per_task: int = 1,
    num_per_row: int | None = None,
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Real observations to start imagined rollouts from, one pool per row: ``[N, P, S]``.

    Args:
        source: a `TaskReplay` (``windows_per_task`` context windows of each task in
            ``task_ids`` are drawn, so row ``i`` pools task ``i``'s observations) or a real
            tensordict with ``"observation"`` whose first dimension indexes rows, e.g. a rollout
            ``[B, T]`` or context windows ``[N, M, L]`` (all later dimensions are pooled).
        task_ids: the replay's tasks to draw from, in row order (default: all, sorted).
        windows_per_task: context windows drawn per task from a replay (``P = M * L``).
        num_per_row: if given, draw this many observations per row (uniformly, with
            replacement, with ``generator``) instead of returning the whole pool.
        generator: for ``num_per_row``.

    Returns:
        ``[N, P, S]``, or ``[N, num_per_row, S]``; pass it to `ImaginedMetaEnv` (after
        ``repeat_interleave`` to give several rollouts the same task's pool).
    """
    if isinstance(source, TaskReplay):
        source = source.sample_context(windows_per_task, task_ids)
    elif task_ids is not None:
        raise ValueError("task_ids selects replay tasks; index the tensordict instead")
    observation = source.get(keys.OBSERVATION, None)
    if observation is None:
        raise KeyError(f"start observations need {keys.OBSERVATION!r}, found {list(source.keys())}")
    if source.ndim < 1:
        raise ValueError("start observations need a tensordict with a batch dimension")
    pool = observation.reshape(observation.shape[0], -1, observation.shape[-1])
    if num_per_row is None:
        return pool
    if num_per_row < 1:
        raise ValueError(f"num_per_row must be positive, got {num_per_row}")
    N, P = pool.shape[:2]
    index = torch.randint(P, (N, num_per_row), generator=generator).to(pool.device)
    return pool.gather(1, index.unsqueeze(-1).expand(N, num_per_row, pool.shape[-1]))


class ImaginedMetaEnv(ModelBasedEnvBase):
    """A `ContextDecoder` rolled out for a batch of task latents, as a TorchRL env.

    Row ``b`` imagines the task of latent ``z_b``: ``(s', r) = decoder(s, a, z_b)``, from a start
    observation drawn (with the env's generator) out of the row's pool of real observations.
    Specs are those of the family's real env for ``"observation"``, ``"action"``, ``"reward"``
    and ``"done"/"terminated"/"truncated"``, plus ``"step_count"`` and the latent under
    ``latent_key`` (constant during a rollout; `set_latents` changes it). Ground-truth
    ``"factors"`` and ``"task_id"`` are not shown: an imagined task has none.

    Stateless, as TorchRL's world-model envs: the observation and step count a step starts from
    are read from its input tensordict (reset writes them, `step_mdp` carries them), and the
    decoder runs as the env's TensorDict ``world_model``. The env holds only what defines its
    tasks: the latents (a policy that overwrites the latent it reads changes no task) and the
    pools of start observations.

    An episode terminates by the family's rule ``env_class.is_terminal(s')`` and is truncated
    after ``horizon`` steps (keep it short: model error compounds). Predicted observations are
    clamped to a bounded observation spec (e.g. the Navigation-2D arena); index actions of a
    categorical action spec are one-hot encoded for the decoder. The decoder runs under
    ``torch.no_grad()``: imagination produces data, no gradient reaches the world model.

    Args:
        env_class: the family's batched real env class (its specs and termination rule).
        decoder: the trained decoder; moved to ``device`` in place (as TorchRL's
            `ModelBasedEnvBase` does with its world model).
        latents: ``[B, Z]``, one task latent per row (B is the env batch size).
        start_observations: real start states, ``[B, S]`` (one per row) or ``[B, P, S]`` (a pool
            of P per row; see `start_observation_pool`).
        horizon: steps before truncation; default the family's horizon.
        latent_key: where the latent appears in every tensordict.
        env_kwargs: constructor options of ``env_class`` that change its specs (e.g.
            ``{"categorical_action_encoding": True}`` for CartPole).
        device: where the env runs; default the decoder's device.
        seed: seed of the start-state generator (None: drawn from torch's global RNG).

    Example:
        >>> env = ImaginedMetaEnv(Navigation2DEnv, decoder, z, torch.zeros(len(z), 2), horizon=10)
        >>> td = env.rollout(10, policy)  # policy reads "observation" and ("latent", "sample")
        >>> td.shape
        torch.Size([B, 10])
    """

    def __init__(
        self,
        env_class: type[MetaEnv],
        decoder: ContextDecoder,
        latents: torch.Tensor,
        start_observations: torch.Tensor,
        *,
        horizon: int | None = None,
        latent_key: NestedKey = keys.LATENT_SAMPLE,
        env_kwargs: dict[str, Any] | None = None,
        device: torch.device | str | None = None,
        seed: int | None = None,
    ) -> None:
        if not (isinstance(env_class, type) and issubclass(env_class, MetaEnv)):
            raise TypeError(f"env_class must be a MetaEnv subclass, got {env_class!r}")
        latents = checked_latents(latents, "latents")
        horizon = env_class.horizon if horizon is None else horizon
        if int(horizon) != horizon or horizon < 1:
            raise ValueError(f"horizon must be a positive integer, got {horizon}")
        if device is None:
            param = next(iter(decoder.parameters()), None)
            device = param.device if param is not None else latents.device
        B = latents.shape[0]
        super().__init__(
            decoder_module(decoder, latent_key=latent_key),
            device=device,
            batch_size=torch.Size([B]),
        )
        self.env_class = env_class
        self.decoder = decoder.to(self.device)
        self.horizon = int(horizon)
        self.latent_key = latent_key
        self.env_kwargs = dict(env_kwargs or {})
        self._make_specs(latents.shape[-1])
        self._latents = latents.to(self.device)
        self._pool = self._checked_starts(start_observations)
        self._generator = torch.Generator(device=self.device)
        self.set_seed(seed)

    @property
    def batch_locked(self) -> bool:
        """True: every row holds its own state, so steps come with the full batch (as MetaEnv).

        `ModelBasedEnvBase` unlocks its batch; this env's rows are tasks, so it stays locked.
        """
        return True

    # ---- latents and start states ------------------------------------------------------------
    @property
    def latents(self) -> torch.Tensor:
        """The rows' task latents, ``[B, Z]``."""
        return self._latents

    @property
    def start_observations(self) -> torch.Tensor:
        """The rows' pools of start observations, ``[B, P, S]``."""
        return self._pool

    def set_latents(
        self, latents: torch.Tensor, start_observations: torch.Tensor | None = None
    ) -> None:
        """Replaces the latents (and, if given, the start pools); same B and Z.

        They take effect at the next step; call `reset` (or `rollout`, which resets) to start
        episodes of the new tasks.
        """
        latents = checked_replacement(
            latents,
            self._latents,
            "batch size and latent size are fixed; build a new env to change them",
        )
        pool = (
            self._pool if start_observations is None else self._checked_starts(start_observations)
        )
        self._latents = latents.to(self.device)
        self._pool = pool

    def _checked_starts(self, starts: Any) -> torch.Tensor:
        B, S = self.batch_size[0], self._obs_spec.shape[-1]
        if not isinstance(starts, torch.Tensor) or starts.ndim not in (2, 3):
            shape = tuple(starts.shape) if isinstance(starts, torch.Tensor) else type(starts)
            raise ValueError(f"start_observations must be [B, S] or [B, P, S], got {shape}")
        if starts.ndim == 2:
            starts = starts.unsqueeze(1)
        if starts.shape[0] != B or starts.shape[-1] != S or starts.shape[1] < 1:
            raise ValueError(
                f"start_observations must be [{B}, {S}] or [{B}, P, {S}] (batch {B}, "
                f"{self.env_class.__name__} observations of size {S}), got {tuple(starts.shape)}"
            )
        if not bool(torch.isfinite(starts).all()):
            raise ValueError("start_observations contain non-finite values")
        return starts.detach().to(device=self.device, dtype=self._obs_spec.dtype)

    # ---- TorchRL plumbing ---------------------------------------------------------------------
    def _make_specs(self, latent_dim: int) -> None:
        B = self.batch_size
        family = self.env_class.family
        defaults = torch.tensor([f.default_value for f in family.factors]).expand(B[0], -1)
        reference = self.env_class(defaults, device=self.device, seed=0, **self.env_kwargs)
        self._obs_spec = reference.observation_spec[keys.OBSERVATION].clone()
        self.observation_spec = Composite(
            {
                keys.OBSERVATION: self._obs_spec.clone(),
                keys.STEP_COUNT: Bounded(
                    0, self.horizon, shape=(*B, 1), dtype=torch.int64, device=self.device
                ),
                self.latent_key: Unbounded(shape=(*B, latent_dim), device=self.device),
            },
            shape=B,
            device=self.device,
        )
        self.action_spec = reference.action_spec.clone()
        self.reward_spec = reference.reward_spec.clone()
        self.done_spec = reference.full_done_spec.clone()

    @property
    def generator(self) -> torch.Generator:
        """The generator of start observations (``set_seed`` seeds it; checkpoints save it)."""
        return self._generator

    def _set_seed(self, seed: int | None) -> None:
        if seed is None:  # drawn from torch's global RNG, so torch.manual_seed governs it
            seed = int(torch.randint(2**31, ()))
        self._generator.manual_seed(int(seed))

    def _draw_starts(self) -> torch.Tensor:
        B, P = self._pool.shape[:2]
        if P == 1:
            return self._pool[:, 0].clone()
        index = torch.randint(P, (B,), generator=self._generator, device=self.device)
        return self._pool[torch.arange(B, device=self.device), index]

    def _state(self, tensordict: TensorDictBase, key: NestedKey) -> torch.Tensor:
        """An entry of the state a step starts from, named if missing."""
        value = tensordict.get(key, None)
        if value is None:
            raise KeyError(
                f"{type(self).__name__} is stateless: a step reads {key!r} "
                f"from its input, which has {list(tensordict.keys(True, True))}; pass the "
                f"previous step's output through step_mdp (rollout and collectors do)"
            )
        return value

    def _outputs(self, observation, step_count, latent, **extra: torch.Tensor) -> TensorDict:
        return TensorDict(
            {
                keys.OBSERVATION: observation,
                keys.STEP_COUNT: step_count,
                self.latent_key: latent,
                **extra,
            },
            batch_size=self.batch_size,
            device=self.device,
        )

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs: Any) -> TensorDict:
        # Fresh states for every row: on a partial reset TorchRL keeps the rows not reset from
        # the caller's tensordict (EnvBase.reset), so the env needs no state of its own.
        done = torch.zeros(*self.batch_size, 1, dtype=torch.bool, device=self.device)
        return self._outputs(
            self._draw_starts(),
            torch.zeros(*self.batch_size, 1, dtype=torch.int64, device=self.device),
            self._latents.clone(),
            **{keys.DONE: done, keys.TERMINATED: done.clone(), keys.TRUNCATED: done.clone()},
        )

    def _decoder_action(self, tensordict: TensorDictBase) -> torch.Tensor:
        """The checked action, one-hot encoded for the decoder when it is an index."""
        spec = self.action_spec
        action = checked_action(tensordict, spec, owner=type(self).__name__)
        if isinstance(spec, Categorical) and not isinstance(spec, OneHot):
            return torch.nn.functional.one_hot(action.long(), spec.space.n)
        return action

    def _step(self, tensordict: TensorDictBase) -> TensorDict:
        observation = self._state(tensordict, keys.OBSERVATION)
        step_count = self._state(tensordict, keys.STEP_COUNT)
        latent = self._latents
        model_input = TensorDict(
            {
                keys.OBSERVATION: observation,
                keys.ACTION: self._decoder_action(tensordict),
                self.latent_key: latent,
            },
            batch_size=self.batch_size,
            device=self.device,
        )
        with torch.no_grad():
            prediction = self.world_model(model_input)
        next_observation = prediction.get(keys.PREDICTED_NEXT_OBSERVATION)
        reward = prediction.get(keys.PREDICTED_REWARD)
        B, S = self.batch_size[0], self._obs_spec.shape[-1]
        if next_observation.shape != (B, S) or reward.shape != (B, 1):
            raise ValueError(
                f"the decoder must return next observations [{B}, {S}] and rewards [{B}, 1], "
                f"got {tuple(next_observation.shape)} and {tuple(reward.shape)}"
            )
        next_observation = next_observation.to(self._obs_spec.dtype)
        if isinstance(self._obs_spec, Bounded):
            space = self._obs_spec.space
            next_observation = next_observation.clamp(space.low, space.high)
        step_count = step_count + 1
        terminated = self.env_class.is_terminal(next_observation)
        truncated = step_count >= self.horizon
        return self._outputs(
            next_observation,
            step_count,
            latent.clone(),
            **{
                keys.REWARD: reward.to(self.reward_spec.dtype),
                keys.DONE: terminated | truncated,
                keys.TERMINATED: terminated,
                keys.TRUNCATED: truncated,
            },
        )
