"""Decoders p(s', r | s, a, z): the generative world model conditioned on the task latent.

The transition model is physics-informed where the family gives a `physics_prior`: the known
law is applied and only its task-dependent parameters are learned from ``z``. The plain-network
variant (the "without physics" ablation) predicts the state change with an MLP. The reward model
is a plain network, as in the paper; it also reads the predicted next state, since the rewards
of both families are functions of the reached state.
"""

from __future__ import annotations

import math

import torch
from tensordict.nn import TensorDictModule
from tensordict.utils import NestedKey
from torch import nn
from torchrl.modules import MLP

from metadreamer_rl import keys
from metadreamer_rl.families.base import MetaEnv, PhysicsPrior

__all__ = [
    "ContextDecoder",
    "MLPTransition",
    "PhysicsInformedTransition",
    "RewardModel",
    "decoder_module",
    "make_decoder",
]


def _mlp(in_features: int, out_features: int, hidden_dim: int, depth: int = 2) -> MLP:
    return MLP(in_features, out_features, num_cells=[hidden_dim] * depth, activation_class=nn.ELU)


class PhysicsInformedTransition(nn.Module):
    """``s' = f_phy(s, a, theta(z))``: the family's law with parameters read from the latent.

    ``theta(z) = param_scale * softplus(MLP(z)) / log 2`` keeps the physical parameters positive
    and equal to their typical magnitude at initialisation. A family whose transition has no
    task-dependent part (Navigation-2D) has nothing to learn here.
    """

    def __init__(self, prior: PhysicsPrior, latent_dim: int, *, hidden_dim: int = 64) -> None:
        super().__init__()
        self.prior = prior
        self.param_net = (
            _mlp(latent_dim, prior.num_params, hidden_dim) if prior.num_params > 0 else None
        )
        self.register_buffer("param_scale", torch.tensor(prior.param_scale, dtype=torch.float32))

    def physical_params(self, latent: torch.Tensor) -> torch.Tensor:
        """The task-dependent physical parameters ``[..., P]`` the latent encodes."""
        if self.param_net is None:
            return latent.new_zeros(*latent.shape[:-1], 0)
        return self.param_scale * nn.functional.softplus(self.param_net(latent)) / math.log(2.0)

    def forward(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> torch.Tensor:
        """Next observation ``[..., S]``."""
        return self.prior(observation, action.to(observation.dtype), self.physical_params(latent))


class MLPTransition(nn.Module):
    """``s' = s + MLP(s, a, z)``: no physics, for the ablation."""

    def __init__(
        self, observation_dim: int, action_dim: int, latent_dim: int, *, hidden_dim: int = 128
    ) -> None:
        super().__init__()
        self.net = _mlp(observation_dim + action_dim + latent_dim, observation_dim, hidden_dim)

    def forward(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> torch.Tensor:
        """Next observation ``[..., S]``."""
        return observation + self.net(observation, action.to(observation.dtype), latent)


class RewardModel(nn.Module):
    """``r = MLP(s, a, s', z)``, a plain network."""

    def __init__(
        self, observation_dim: int, action_dim: int, latent_dim: int, *, hidden_dim: int = 128
    ) -> None:
        super().__init__()
        self.net = _mlp(2 * observation_dim + action_dim + latent_dim, 1, hidden_dim)

    def forward(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        next_observation: torch.Tensor,
        latent: torch.Tensor,
    ) -> torch.Tensor:
        """Reward ``[..., 1]``."""
        return self.net(observation, action.to(observation.dtype), next_observation, latent)


class ContextDecoder(nn.Module):
    """Transition and reward model together: ``(s, a, z) -> (s', r)``."""

    def __init__(self, transition: nn.Module, reward: nn.Module) -> None:
        super().__init__()
        self.transition = transition
        self.reward = reward

    def forward(
        self, observation: torch.Tensor, action: torch.Tensor, latent: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Predicted next observation ``[..., S]`` and reward ``[..., 1]``."""
        next_observation = self.transition(observation, action, latent)
        return next_observation, self.reward(observation, action, next_observation, latent)


def make_decoder(
    env_class: type[MetaEnv],
    *,
    latent_dim: int,
    physics: bool = True,
    physics_reward: bool = False,
    hidden_dim: int = 128,
) -> ContextDecoder:
    """The decoder of a family: physics-informed when ``physics`` and the family has a prior.

    A family whose physics-informed transition is more than a law with learned parameters (the
    highway vehicle decoder) gives the whole module through `MetaEnv.transition_model`; with
    ``physics`` it is used in place of ``physics_prior``, and ``physics=False`` still gives the
    plain `MLPTransition`. ``physics_reward`` uses the family's `MetaEnv.reward_model` (its
    known reward form, task parameters read from z) instead of the plain `RewardModel`.

    Example:
        >>> from metadreamer_rl.families import CartPoleEnv
        >>> decoder = make_decoder(CartPoleEnv, latent_dim=4)
        >>> action = torch.tensor([[1, 0]] * 5)
        >>> next_obs, reward = decoder(torch.zeros(5, 4), action, torch.zeros(5, 4))
    """
    S, A = env_class.state_dim, env_class.action_dim
    transition = (
        env_class.transition_model(latent_dim=latent_dim, hidden_dim=hidden_dim)
        if physics
        else None
    )
    if transition is None:
        # A family without a prior gets the plain network: the library's default works on any.
        prior = env_class.physics_prior() if physics else None
        transition = (
            PhysicsInformedTransition(prior, latent_dim, hidden_dim=hidden_dim)
            if prior is not None
            else MLPTransition(S, A, latent_dim, hidden_dim=hidden_dim)
        )
    reward = RewardModel(S, A, latent_dim, hidden_dim=hidden_dim)
    if physics_reward:
        reward = env_class.reward_model(latent_dim=latent_dim, hidden_dim=hidden_dim)
        if reward is None:
            raise ValueError(
                f"{env_class.__name__} gives no reward model; use physics_reward=False"
            )
    return ContextDecoder(transition, reward)


def decoder_module(
    decoder: ContextDecoder, *, latent_key: NestedKey = keys.LATENT_SAMPLE
) -> TensorDictModule:
    """Wraps a decoder: ``observation, action, latent`` in, ``("prediction", ...)`` out."""
    return TensorDictModule(
        decoder,
        in_keys=[keys.OBSERVATION, keys.ACTION, latent_key],
        out_keys=[keys.PREDICTED_NEXT_OBSERVATION, keys.PREDICTED_REWARD],
    )
