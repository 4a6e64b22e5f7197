"""Context encoders q(z | c): a Gaussian task posterior after every context tuple.

Three architectures behind one interface (the paper's encoder ablation): the GRU of MetaDreamer,
PEARL's product-of-Gaussians MLP, and multi-head attention whose per-step Gaussians are
multiplied. Each maps the context tuples ``(s, a, r, s')`` ``[..., L, *]`` to ``loc, scale``
``[..., L, Z]``, where step ``t`` uses tuples ``0..t`` only, so the posterior can be read (and,
for the GRU, updated) online.
"""

from __future__ import annotations

import abc
from typing import Literal

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
    TensorDictModule,
    TensorDictModuleBase,
)
from torch import nn
from torchrl.modules import MLP, IndependentNormal

from metadreamer_rl import keys

__all__ = [
    "AttentionContextEncoder",
    "ContextEncoder",
    "GRUContextEncoder",
    "ProductOfGaussiansEncoder",
    "context_encoder_module",
    "gaussian_product",
    "latent_prior_kl",
    "make_context_encoder",
]

EncoderKind = Literal["gru", "mlp", "attention"]

# Posterior scales are kept above this so the KL and the products of Gaussians stay finite.
MIN_SCALE = 1e-3


def gaussian_product(
    loc: torch.Tensor, var: torch.Tensor, dim: int = -2
) -> tuple[torch.Tensor, torch.Tensor]:
    """Running product of Gaussian factors along ``dim``: ``loc, scale`` after each factor.

    For factors ``N(mu_i, var_i)`` the product of the first t is Gaussian with precision
    ``sum_i 1/var_i`` and mean ``sum_i (mu_i / var_i) / precision`` (PEARL, Rakelly et al. 2019).
    """
    precision = torch.cumsum(1.0 / var, dim=dim)
    mean = torch.cumsum(loc / var, dim=dim) / precision
    return mean, precision.rsqrt()


class ContextEncoder(nn.Module, abc.ABC):
    """Base: concatenates the context tuple and flattens batch dimensions for the subclass.

    Args:
        observation_dim: S.
        action_dim: A (one-hot width for discrete actions).
        latent_dim: Z.
        features: a family's context features (`MetaEnv.context_features`): a module
            ``(s, a, r, s') -> [..., F]`` with an int attribute ``dim`` (F), appended to every
            tuple; None: the tuple alone.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        latent_dim: int,
        *,
        features: nn.Module | None = None,
    ) -> None:
        super().__init__()
        self.observation_dim = observation_dim
        self.action_dim = action_dim
        self.latent_dim = latent_dim
        feature_dim = 0 if features is None else getattr(features, "dim", None)
        if isinstance(feature_dim, bool) or not isinstance(feature_dim, int) or feature_dim < 0:
            raise ValueError(
                f"context features need a non-negative int attribute 'dim', got {feature_dim!r}"
            )
        self.features = features
        self.context_dim = 2 * observation_dim + action_dim + 1 + feature_dim

    def forward(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior ``loc, scale`` ``[..., L, Z]`` after each of the L context tuples."""
        context = self.context_tuples(observation, action, reward, next_observation)
        if context.ndim < 2:
            raise ValueError(
                f"{type(self).__name__}: context tuples must be [..., L, {self.context_dim}] "
                f"(2*S + A + 1 + features), got {tuple(context.shape)}"
            )
        batch, (L, D) = context.shape[:-2], context.shape[-2:]
        loc, scale = self._encode(context.reshape(-1, L, D))
        return loc.reshape(*batch, L, -1), scale.reshape(*batch, L, -1)

    def context_tuples(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> torch.Tensor:
        """The encoder's input ``[..., D]``: ``(s, a, r, s' - s)``, after checking the widths.

        s' enters as the change s' - s: the same information, but a task's effect (an
        acceleration, say) is the whole of the change and a tiny part of s'.
        """
        widths = (observation.shape[-1], action.shape[-1], reward.shape[-1])
        expected = (self.observation_dim, self.action_dim, 1)
        if widths != expected or next_observation.shape != observation.shape:
            raise ValueError(
                f"{type(self).__name__}: context tuples must be [..., L, {self.context_dim}] "
                f"(2*S + A + 1 + features): observation, action and reward widths {expected} "
                f"and s' shaped like s, got widths {widths} and s' "
                f"{tuple(next_observation.shape)} for s {tuple(observation.shape)}"
            )
        change = next_observation - observation
        parts = [observation, action.to(observation.dtype), reward, change]
        if self.features is not None:
            parts.append(self._features(observation, action, reward, next_observation))
        return torch.cat(parts, dim=-1)

    def _features(self, *tuple_parts: torch.Tensor) -> torch.Tensor:
        features = self.features(*tuple_parts)
        expected = (*tuple_parts[0].shape[:-1], self.features.dim)
        if features.shape != expected:
            raise ValueError(
                f"{type(self.features).__name__} must return features {expected}, got "
                f"{tuple(features.shape)}"
            )
        return features.to(tuple_parts[0].dtype)

    @abc.abstractmethod
    def _encode(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Posterior per step for flat context ``[B, L, D]``."""


class GRUContextEncoder(ContextEncoder):
    """MetaDreamer's encoder: a GRU reads the tuples in order; its state holds the posterior.

    Online use at meta-test: `step` consumes one tuple and returns the updated posterior and
    GRU state, so the posterior improves with every environment step.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        latent_dim: int,
        *,
        hidden_dim: int = 64,
        features: nn.Module | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim, latent_dim, features=features)
        self.hidden_dim = hidden_dim
        self.embed = MLP(
            self.context_dim, hidden_dim, num_cells=[hidden_dim] * 2, activation_class=nn.ELU
        )
        self.gru = nn.GRU(hidden_dim, hidden_dim, batch_first=True)
        self.head = MLP(hidden_dim, 2 * latent_dim, num_cells=[hidden_dim], activation_class=nn.ELU)

    def _posterior(self, features: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw_scale = self.head(features).chunk(2, dim=-1)
        return loc, nn.functional.softplus(raw_scale) + MIN_SCALE

    def _encode(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        features, _ = self.gru(self.embed(context))  # [B, L, H]
        return self._posterior(features)

    def step(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
        hidden: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """One online update from one transition ``[B, *]`` and the state ``[1, B, H]``.

        ``hidden`` is None at the start of a task. Returns ``loc, scale`` ``[B, Z]`` and the
        new state.
        """
        context_tuple = self.context_tuples(observation, action, reward, next_observation)
        features, hidden = self.gru(self.embed(context_tuple).unsqueeze(1), hidden)
        loc, scale = self._posterior(features[:, 0])
        return loc, scale, hidden


class ProductOfGaussiansEncoder(ContextEncoder):
    """PEARL's encoder: a shared MLP gives one Gaussian per tuple; the posterior is their product.

    Permutation invariant, so every tuple counts the same however informative it is.
    ``num_layers`` hidden layers (PEARL's reference uses three of 200 units).
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        latent_dim: int,
        *,
        hidden_dim: int = 64,
        num_layers: int = 2,
        features: nn.Module | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim, latent_dim, features=features)
        if num_layers < 1:
            raise ValueError(f"num_layers must be positive, got {num_layers}")
        self.net = MLP(
            self.context_dim,
            2 * latent_dim,
            num_cells=[hidden_dim] * num_layers,
            activation_class=nn.ELU,
        )

    def _encode(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        loc, raw_var = self.net(context).chunk(2, dim=-1)
        return gaussian_product(loc, nn.functional.softplus(raw_var) + MIN_SCALE**2)


class AttentionContextEncoder(ContextEncoder):
    """Causal multi-head self-attention over the tuples; the per-step Gaussians are multiplied.

    Step t attends to tuples 0..t only, so its posterior uses no future data; it must keep every
    tuple in memory, unlike the GRU.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        latent_dim: int,
        *,
        hidden_dim: int = 64,
        num_heads: int = 4,
        features: nn.Module | None = None,
    ) -> None:
        super().__init__(observation_dim, action_dim, latent_dim, features=features)
        if hidden_dim % num_heads:
            raise ValueError(
                f"hidden_dim ({hidden_dim}) must be divisible by num_heads ({num_heads})"
            )
        self.embed = MLP(
            self.context_dim, hidden_dim, num_cells=[hidden_dim] * 2, activation_class=nn.ELU
        )
        self.attention = nn.MultiheadAttention(hidden_dim, num_heads, batch_first=True)
        self.head = MLP(hidden_dim, 2 * latent_dim, num_cells=[hidden_dim], activation_class=nn.ELU)

    def _encode(self, context: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        L = context.shape[1]
        embedded = self.embed(context)
        future = torch.ones(L, L, dtype=torch.bool, device=context.device).triu(1)
        attended, _ = self.attention(
            embedded, embedded, embedded, attn_mask=future, need_weights=False
        )
        loc, raw_var = self.head(attended + embedded).chunk(2, dim=-1)
        return gaussian_product(loc, nn.functional.softplus(raw_var) + MIN_SCALE**2)


_ENCODERS: dict[str, type[ContextEncoder]] = {
    "gru": GRUContextEncoder,
    "mlp": ProductOfGaussiansEncoder,
    "attention": AttentionContextEncoder,
}


def make_context_encoder(
    kind: EncoderKind,
    *,
    observation_dim: int,
    action_dim: int,
    latent_dim: int = 4,
    hidden_dim: int = 64,
    **kwargs,
) -> ContextEncoder:
    """The context encoder of the given kind (``"gru"``, ``"mlp"`` or ``"attention"``).

    Example:
        >>> encoder = make_context_encoder("gru", observation_dim=2, action_dim=2)
        >>> loc, scale = encoder(torch.zeros(8, 32, 2), torch.zeros(8, 32, 2),
        ...                      torch.zeros(8, 32, 1), torch.zeros(8, 32, 2))
        >>> loc.shape
        torch.Size([8, 32, 4])
    """
    if kind not in _ENCODERS:
        raise ValueError(f"unknown encoder kind {kind!r}; choose one of {sorted(_ENCODERS)}")
    if latent_dim < 1 or hidden_dim < 1:
        raise ValueError(
            f"latent_dim and hidden_dim must be positive, got {latent_dim}, {hidden_dim}"
        )
    return _ENCODERS[kind](observation_dim, action_dim, latent_dim, hidden_dim=hidden_dim, **kwargs)


class _OneTaskPerWindow(TensorDictModuleBase):
    """Refuses a context whose last (time) dimension mixes tasks.

    A collector's per-step batch ``[B]`` of B tasks would otherwise be read as one task's
    time series of length B. Checked where ``"task_id"`` is present.
    """

    in_keys: list = []  # noqa: RUF012 (TensorDictModuleBase declares them as lists)
    out_keys: list = []  # noqa: RUF012

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        if tensordict.ndim == 0:
            raise ValueError("a context needs a time dimension: batch [..., L], got []")
        task_id = tensordict.get(keys.TASK_ID, None)
        if task_id is not None and bool((task_id != task_id[..., :1]).any()):
            raise ValueError(
                f"the context's last dimension (time) mixes tasks (task_id "
                f"{task_id.reshape(-1)[:8].tolist()}...): give a per-step batch of B tasks a "
                f"time dimension of its own, [B, 1] (tensordict.unsqueeze(-1))"
            )
        return tensordict


def context_encoder_module(encoder: ContextEncoder) -> ProbabilisticTensorDictSequential:
    """Wraps an encoder for tensordicts: context keys in, ``("latent", ...)`` out.

    Reads ``observation``, ``action``, ``("next", "reward")``, ``("next", "observation")`` of a
    ``[..., L]`` tensordict and writes ``("latent", "loc")``, ``("latent", "scale")`` and a
    sample ``("latent", "sample")`` (the mode under ``set_interaction_type("deterministic")``).
    The last dimension is time: a context that mixes tasks along it raises ValueError.
    """
    params = TensorDictModule(
        encoder,
        in_keys=[
            keys.OBSERVATION,
            keys.ACTION,
            (keys.NEXT, keys.REWARD),
            (keys.NEXT, keys.OBSERVATION),
        ],
        out_keys=[keys.LATENT_LOC, keys.LATENT_SCALE],
    )
    sampler = ProbabilisticTensorDictModule(
        in_keys={"loc": keys.LATENT_LOC, "scale": keys.LATENT_SCALE},
        out_keys=[keys.LATENT_SAMPLE],
        distribution_class=IndependentNormal,
    )
    return ProbabilisticTensorDictSequential(_OneTaskPerWindow(), params, sampler)


def latent_prior_kl(loc: torch.Tensor, scale: torch.Tensor) -> torch.Tensor:
    """KL(N(loc, scale^2) || N(0, 1)) per latent dimension (same shape as ``loc``)."""
    return 0.5 * (loc.square() + scale.square() - 1.0) - torch.log(scale)
