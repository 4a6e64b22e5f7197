"""A recurrent history encoder for off-policy RL: TorchRL's `GRUModule` over (o, a_prev, r_prev).

`PreviousActionReward` (a TorchRL transform) writes the last action and reward beside each
observation, zeros after a reset; `make_history_encoder` builds the TorchRL modules that read
them: the step input ``cat(o_t, a_{t-1}, r_{t-1})``, then a `GRUModule` whose output is the
history embedding, written where the z-conditioned SAC networks read their latent
(`make_sac_agent`). In an env rollout the module steps once per transition, its state carried
by TorchRL (`make_tensordict_primer`, reset by `InitTracker`'s ``is_init``); in training,
`embed_sequences` runs it over whole stored sequences (TorchRL's recurrent mode) and adds the
embedding of every next observation.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModule, TensorDictSequential
from torchrl.data import Composite, Unbounded
from torchrl.envs import Compose, InitTracker, Transform
from torchrl.modules import GRUModule, set_recurrent_mode

from metadreamer_rl import keys

__all__ = [
    "HISTORY_INPUT",
    "PREV_ACTION",
    "PREV_REWARD",
    "RECURRENT_STATE",
    "PreviousActionReward",
    "embed_sequences",
    "history_transforms",
    "make_history_encoder",
]

PREV_ACTION, PREV_REWARD = "prev_action", "prev_reward"
HISTORY_INPUT = "history_input"
RECURRENT_STATE = "recurrent_state"


class PreviousActionReward(Transform):
    """Writes ``prev_action`` and ``prev_reward``, the last step's action and reward.

    Zeros at an episode's start (on a partial reset, in the rows that reset only).
    """

    def __init__(self, action_dim: int) -> None:
        super().__init__(in_keys=[], out_keys=[PREV_ACTION, PREV_REWARD])
        self.action_dim = action_dim

    def _zeros(self, batch: torch.Size, device: torch.device) -> dict[str, torch.Tensor]:
        return {
            PREV_ACTION: torch.zeros(*batch, self.action_dim, device=device),
            PREV_REWARD: torch.zeros(*batch, 1, device=device),
        }

    def _reset(
        self, tensordict: TensorDictBase, tensordict_reset: TensorDictBase
    ) -> TensorDictBase:
        zeros = self._zeros(tensordict_reset.batch_size, tensordict_reset.device)
        rows = tensordict.get("_reset", None) if tensordict is not None else None
        for key, value in zeros.items():
            if rows is not None and key in tensordict:  # a partial reset: the rest go on
                value = torch.where(rows.reshape(*rows.shape[:1], 1), value, tensordict.get(key))
            tensordict_reset.set(key, value)
        return tensordict_reset

    def _step(self, tensordict: TensorDictBase, next_tensordict: TensorDictBase) -> TensorDictBase:
        next_tensordict.set(PREV_ACTION, tensordict.get(keys.ACTION).float())
        next_tensordict.set(PREV_REWARD, next_tensordict.get(keys.REWARD))
        return next_tensordict

    def transform_observation_spec(self, observation_spec: Composite) -> Composite:
        """Adds the two entries, unbounded."""
        batch, device = observation_spec.shape, observation_spec.device
        observation_spec[PREV_ACTION] = Unbounded((*batch, self.action_dim), device=device)
        observation_spec[PREV_REWARD] = Unbounded((*batch, 1), device=device)
        return observation_spec


def make_history_encoder(
    observation_dim: int,
    action_dim: int,
    hidden_dim: int,
    *,
    out_key=keys.LATENT_SAMPLE,
    device: torch.device | str = "cpu",
) -> tuple[TensorDictSequential, GRUModule]:
    """``(encoder, gru)``: the step input's concatenation followed by the `GRUModule`.

    The encoder reads ``observation``, ``prev_action``, ``prev_reward``, ``is_init`` and
    ``recurrent_state`` and writes the embedding ``[..., hidden_dim]`` under ``out_key`` (and
    the next ``recurrent_state``).
    """
    concatenate = TensorDictModule(
        lambda observation, action, reward: torch.cat([observation, action, reward], -1),
        in_keys=[keys.OBSERVATION, PREV_ACTION, PREV_REWARD],
        out_keys=[HISTORY_INPUT],
    )
    gru = GRUModule(
        input_size=observation_dim + action_dim + 1,
        hidden_size=hidden_dim,
        in_keys=[HISTORY_INPUT, RECURRENT_STATE],
        out_keys=[out_key, (keys.NEXT, RECURRENT_STATE)],
        python_based=True,  # differentiable step by step, in both modes
        device=device,
    )
    return TensorDictSequential(concatenate, gru), gru


def history_transforms(gru: GRUModule, action_dim: int) -> Compose:
    """What an env needs for the encoder to step in its rollouts.

    ``is_init``, the previous action and reward, and the GRU's state (zeros at each reset).
    """
    return Compose(InitTracker(), PreviousActionReward(action_dim), gru.make_tensordict_primer())


def embed_sequences(
    encoder: TensorDictSequential, batch: TensorDictBase, *, out_key=keys.LATENT_SAMPLE
) -> TensorDictBase:
    """Writes the embedding of every step of ``batch`` ``[B, T]`` and of every next observation.

    The steps' embeddings keep their gradient; the next ones are detached (they only enter the
    critic's target). The sequences run from zero states at their ``is_init`` steps, which must
    include each row's first step. The next embedding of step t continues step t's own state with
    ``(o_{t+1}, a_t, r_t)``, so that it is right across an episode's end inside a sequence.
    """
    if not bool(batch.get("is_init")[:, 0].all()):
        raise ValueError("every sequence must start at an episode start (is_init at step 0)")
    with set_recurrent_mode(True):
        encoder(batch)
    embedding = batch.get(out_key)
    following = batch.get(keys.NEXT).empty()
    following.update(
        {
            keys.OBSERVATION: batch.get((keys.NEXT, keys.OBSERVATION)),
            PREV_ACTION: batch.get(keys.ACTION).float(),
            PREV_REWARD: batch.get((keys.NEXT, keys.REWARD)),
            "is_init": torch.zeros_like(batch.get("is_init")),
            RECURRENT_STATE: embedding.detach().unsqueeze(-2),  # [B, T, layers = 1, H]
        }
    )
    with torch.no_grad(), set_recurrent_mode(False):
        encoder(following)
    batch.set((keys.NEXT, out_key), following.get(out_key))
    return batch
