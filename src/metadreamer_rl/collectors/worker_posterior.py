"""The online posterior for real envs stepped in worker processes.

In this process the online posterior is an env transform (`OnlinePosterior`). A worker's env
cannot see the trainer's encoder, but its policy copy can: TorchRL syncs the policy's weights
before every batch. So there the posterior runs on the policy's side (`PolicyPosterior`, the
encoder a submodule), fed by `LastTransition`, a transform on the worker's env that carries
each row's last ``(s, a, r, s')`` into the next step's input. In this process the same
module runs over the gathered batch step by step, as `OnlinePosterior` would have, for the
``next`` latents the workers cannot know (`next_latents`).
"""

from __future__ import annotations

from collections.abc import Callable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torchrl.data import Categorical, Composite
from torchrl.envs import EnvBase, Transform, TransformedEnv

from metadreamer_rl import keys
from metadreamer_rl.modules.encoders import ContextEncoder
from metadreamer_rl.modules.latent import LatentTracker, Protocol

__all__ = ["LastTransition", "PolicyPosterior", "with_last_transition"]

_NEXT_OBSERVATION = "next_observation"


class LastTransition(Transform):
    """Writes each row's last ``(s, a, r, s')`` under ``"last_transition"``, for the next step.

    Set at every step from its input and output, and kept through a reset (a reset row's last
    transition is its episode's final one, which TorchRL's reset does not pass to transforms:
    so it is remembered here). ``"valid"`` is False until the env's first step.
    """

    def __init__(self) -> None:
        super().__init__(in_keys=[], out_keys=[keys.LAST_TRANSITION])
        self._last: TensorDictBase | None = None

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase):
        last = TensorDict(
            {
                keys.OBSERVATION: tensordict.get(keys.OBSERVATION),
                keys.ACTION: tensordict.get(keys.ACTION),
                keys.REWARD: next_tensordict.get(keys.REWARD),
                _NEXT_OBSERVATION: next_tensordict.get(keys.OBSERVATION),
                "valid": torch.ones(
                    (*next_tensordict.batch_size, 1), dtype=torch.bool, device=tensordict.device
                ),
            },
            batch_size=next_tensordict.batch_size,
        ).clone()  # copies: a collector updates its tensordicts in place, aliases would clash
        self._last = last
        next_tensordict.set(keys.LAST_TRANSITION, last.clone())
        return next_tensordict

    def _reset(self, tensordict: TensorDictBase | None, tensordict_reset: TensorDictBase):
        last = self._last
        if last is None or last.batch_size != tensordict_reset.batch_size:  # no step yet
            last = self.container.full_observation_spec[keys.LAST_TRANSITION].zero()
        tensordict_reset.set(keys.LAST_TRANSITION, last.clone())
        return tensordict_reset

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the ``"last_transition"`` entries (the parent's own specs, and ``"valid"``)."""
        parent = self.parent
        observation = observation_spec[keys.OBSERVATION]
        observation_spec[keys.LAST_TRANSITION] = Composite(
            {
                keys.OBSERVATION: observation.clone(),
                keys.ACTION: parent.full_action_spec[keys.ACTION].clone(),
                keys.REWARD: parent.full_reward_spec[keys.REWARD].clone(),
                _NEXT_OBSERVATION: observation.clone(),
                "valid": Categorical(
                    2,
                    shape=(*observation_spec.shape, 1),
                    dtype=torch.bool,
                    device=observation_spec.device,
                ),
            },
            shape=observation_spec.shape,
            device=observation_spec.device,
        )
        return observation_spec


def with_last_transition(make_env: Callable[[], EnvBase]) -> EnvBase:
    """``make_env()`` with `LastTransition` appended (a worker's env for `PolicyPosterior`)."""
    env = make_env()
    if not isinstance(env, TransformedEnv):
        env = TransformedEnv(env)
    env.append_transform(LastTransition())
    return env


class PolicyPosterior(TensorDictModuleBase):
    """`OnlinePosterior` on the policy's side, for real envs stepped in worker processes.

    At every call the last valid transition of each row enters its context, a new round of
    tasks (`start_task`) forgets every context, and the rows whose ``"is_init"`` is set start
    an episode; then z is written under ``latent_key``. That is `OnlinePosterior`'s order, one
    step later, so both give the same z. The encoder is a submodule, so TorchRL's weight sync
    brings each worker the trainer's current weights, and `start_task` bumps a buffer that the
    workers see at their next batch. The worker's env needs TorchRL's `InitTracker` and
    `LastTransition` (`with_last_transition`).

    Args:
        encoder: the context encoder (its weights are the trainer's; they are not copied).
        context_steps: transitions per context (z is held after them).
        protocol: ``"online"`` or ``"explore_exploit"``.
        latent_key: where z is written.
    """

    task_round: torch.Tensor

    def __init__(
        self,
        encoder: ContextEncoder,
        *,
        context_steps: int,
        protocol: Protocol = "online",
        latent_key: NestedKey = keys.LATENT_SAMPLE,
    ) -> None:
        super().__init__()
        LatentTracker(encoder, 1, context_steps=context_steps, protocol=protocol)  # validates
        self.encoder = encoder
        self.context_steps = context_steps
        self.protocol = protocol
        self.latent_key = latent_key
        self.in_keys = [keys.LAST_TRANSITION, keys.IS_INIT]
        self.out_keys = [latent_key]
        self.register_buffer("task_round", torch.zeros((), dtype=torch.long))
        # The tracker of whoever runs this copy: the rows of a worker's env, or `next_latents`.
        self._tracker: LatentTracker | None = None
        self._round = 0

    def start_task(self) -> None:
        """Forgets every row's context from the next batch on (new tasks, a new round)."""
        self.task_round += 1

    def _tracker_for(self, rows: int, device: torch.device | str) -> LatentTracker:
        if self._tracker is None or self._tracker.num_rows != rows:
            self._tracker = LatentTracker(
                self.encoder,
                rows,
                context_steps=self.context_steps,
                protocol=self.protocol,
                device=device,
            )
            self._round = int(self.task_round)
        if int(self.task_round) != self._round:
            self._tracker.start_task()
            self._round = int(self.task_round)
        return self._tracker

    @torch.no_grad()
    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Adds the last transitions, starts the new episodes and writes each row's z."""
        last = tensordict.get(keys.LAST_TRANSITION, None)
        is_init = tensordict.get(keys.IS_INIT, None)
        if last is None or is_init is None or tensordict.batch_dims != 1:
            raise KeyError(
                "PolicyPosterior needs a batch of rows [n] with 'last_transition' and 'is_init': "
                "step it on an env with TorchRL's InitTracker and with_last_transition"
            )
        rows = tensordict.batch_size[0]
        if self._tracker is not None and self._tracker.num_rows == rows:
            # The transition stepped since the last call, before any new round forgets it.
            self._tracker.observe(*_transition(last), counting=last.get("valid").reshape(rows))
        tracker = self._tracker_for(rows, tensordict.device or "cpu")
        tracker.start_episode(is_init.reshape(rows))
        tensordict.set(self.latent_key, tracker.latent.clone().to(tensordict.device))
        return tensordict

    @torch.no_grad()
    def next_latents(self, data: TensorDictBase) -> torch.Tensor:
        """``[N, T, Z]``: the z after each transition of a gathered batch ``[N, T]``.

        What `OnlinePosterior` writes under ``"next"`` and the workers cannot know: this
        process's own tracker runs over the batch, carried from batch to batch as a worker's is.
        """
        N, T = data.batch_size
        tracker = self._tracker_for(N, data.device or "cpu")
        is_init = data.get(keys.IS_INIT).reshape(N, T)
        transition = _transition(data.get((keys.NEXT, keys.LAST_TRANSITION)))
        next_z = torch.empty(N, T, self.encoder.latent_dim, device=tracker.latent.device)
        for t in range(T):
            tracker.start_episode(is_init[:, t])
            tracker.observe(*(x[:, t] for x in transition))
            next_z[:, t] = tracker.latent
        return next_z


def _transition(last: TensorDictBase) -> tuple[torch.Tensor, ...]:
    return tuple(
        last.get(k) for k in (keys.OBSERVATION, keys.ACTION, keys.REWARD, _NEXT_OBSERVATION)
    )
