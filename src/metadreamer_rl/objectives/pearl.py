"""PEARL's objective: SAC on a z inferred by a product-of-Gaussians encoder (Rakelly et al. 2019).

A TorchRL `LossModule`. One call takes a meta-batch ``[N]`` holding, under its accepted keys, a
context ``[N, C]`` (C transitions of each of N tasks, drawn from the encoder's replay) and an RL
batch ``[N, M]`` of the same tasks (`PEARLLoss.meta_batch` builds it), and returns the terms:

* the posterior q(z | c_n) of each task is the product of the encoder's per-transition Gaussians
  (`ProductOfGaussiansEncoder`); z_n is one reparameterised sample of it;
* ``loss_kl = kl_lambda * sum_n KL(q(z | c_n) || N(0, I))`` (a sum over tasks, as in the
  reference implementation);
* ``loss_qvalue``: the critic's Bellman loss with rewards times ``reward_scale``. The critic
  reads z *with* its gradient, so this loss and the KL are what train the encoder;
* ``loss_actor`` and (continuous actions) ``loss_value`` read z detached: the encoder gets no
  gradient from them. ``loss_policy_reg`` is the reference's penalty on the pre-squash mean and
  log standard deviation.

The SAC terms come from TorchRL: `SACLoss` with a value network (SAC's first version, which is
PEARL's) for continuous actions and `DiscreteSACLoss` for discrete ones, both with the
temperature fixed at 1 (PEARL controls entropy through the reward scale). Their loss methods are
called one by one, rather than through ``forward``, so that the actor's loss can be given the
detached z while the critic's is given z with its gradient.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import nn
from torchrl.objectives import DiscreteSACLoss, LossModule, SACLoss

from metadreamer_rl import keys
from metadreamer_rl.modules.encoders import ProductOfGaussiansEncoder, latent_prior_kl

__all__ = ["PEARLLoss", "task_posterior"]


def task_posterior(
    encoder: ProductOfGaussiansEncoder, context: TensorDictBase, *, num_actions: int | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """``loc, scale`` ``[N, Z]`` of q(z | c) from all of each task's context ``[N, C]``.

    ``num_actions`` one-hot encodes index actions (a categorical env); one-hot or continuous
    actions are read as they are.
    """
    missing = [k for k in keys.CONTEXT if k not in context.keys(include_nested=True)]
    if missing:
        raise KeyError(f"PEARL context lacks {missing}")
    if context.ndim != 2:
        raise ValueError(f"context must be [tasks, transitions], got batch {context.batch_size}")
    observation, action, reward, next_observation = (context.get(k) for k in keys.CONTEXT)
    if num_actions is not None and action.shape[-1] != num_actions:
        action = nn.functional.one_hot(action.long(), num_actions)
    loc, scale = encoder(observation, action, reward, next_observation)
    return loc[:, -1], scale[:, -1]  # the product over all C transitions


class PEARLLoss(LossModule):
    """PEARL's encoder, KL and SAC terms on one meta-batch (see the module docstring).

    Args:
        encoder: the product-of-Gaussians context encoder.
        sac_loss: TorchRL ``SACLoss`` built with a ``value_network`` and ``fixed_alpha``, or
            ``DiscreteSACLoss``; its critic must read z with its gradient (``make_sac_agent(...,
            critic_latent_grad=True)``) and its actor detached.
        kl_lambda: weight of the KL term.
        reward_scale: factor on the rewards of the Bellman target.
        latent_key: where the networks read z (also ``set_keys(latent=...)``).
        policy_mean_reg: weight of the squared pre-squash mean (continuous actions).
        policy_std_reg: weight of the squared log standard deviation (continuous actions).
        num_actions: one-hot width for index actions in the context (None otherwise).

    Example:
        >>> terms = loss(loss.meta_batch(context, batch))  # doctest: +SKIP
        >>> total = sum(v for k, v in terms.items() if k.startswith("loss_"))  # doctest: +SKIP
    """

    @dataclass
    class _AcceptedKeys:
        """The tensordict keys `set_keys` may change.

        Attributes:
            context: the context ``[N, C]`` in the meta-batch. Defaults to ``"context"``.
            rl_batch: the RL batch ``[N, M]`` in the meta-batch. Defaults to ``"rl_batch"``.
            latent: where the actor and critics read z. Defaults to ``("latent", "sample")``.
            reward: the RL batch's reward, scaled in the Bellman target. Defaults to
                ``("next", "reward")``.
        """

        context: NestedKey = "context"
        rl_batch: NestedKey = "rl_batch"
        latent: NestedKey = keys.LATENT_SAMPLE
        reward: NestedKey = (keys.NEXT, keys.REWARD)

    tensor_keys: _AcceptedKeys
    default_keys = _AcceptedKeys

    def __init__(
        self,
        encoder: ProductOfGaussiansEncoder,
        sac_loss: SACLoss | DiscreteSACLoss,
        *,
        kl_lambda: float = 0.1,
        reward_scale: float = 5.0,
        latent_key=keys.LATENT_SAMPLE,
        policy_mean_reg: float = 1e-3,
        policy_std_reg: float = 1e-3,
        num_actions: int | None = None,
    ) -> None:
        super().__init__()
        if not isinstance(encoder, ProductOfGaussiansEncoder):
            raise TypeError(
                f"PEARL needs a ProductOfGaussiansEncoder, got {type(encoder).__name__}"
            )
        self.discrete = isinstance(sac_loss, DiscreteSACLoss)
        # SACLoss's first version (with a value network) is the one that keeps its params.
        if not self.discrete and getattr(sac_loss, "value_network_params", None) is None:
            raise ValueError("continuous PEARL needs SACLoss built with a value_network")
        for name, value in (
            ("kl_lambda", kl_lambda),
            ("reward_scale", reward_scale),
            ("policy_mean_reg", policy_mean_reg),
            ("policy_std_reg", policy_std_reg),
        ):
            if not value >= 0:
                raise ValueError(f"{name} must be non-negative, got {value}")
        self.encoder = encoder
        self.sac_loss = sac_loss
        self.kl_lambda = kl_lambda
        self.reward_scale = reward_scale
        self.set_keys(latent=latent_key)
        self.policy_mean_reg = policy_mean_reg
        self.policy_std_reg = policy_std_reg
        self.num_actions = num_actions

    @property
    def latent_key(self) -> NestedKey:
        """Where the networks read z."""
        return self.tensor_keys.latent

    def _forward_value_estimator_keys(self, **kwargs) -> None:
        pass  # no value estimator of its own: the SAC loss keeps its keys

    def meta_batch(self, context: TensorDictBase, batch: TensorDictBase) -> TensorDict:
        """The input of a call: a context ``[N, C]`` and an RL batch ``[N, M]`` of N tasks.

        Under this loss's keys; refuses batches of different tasks by their shapes.
        """
        if context.ndim != 2 or batch.ndim != 2 or context.shape[0] != batch.shape[0]:
            raise ValueError(
                f"context [N, C] and batch [N, M] must hold the same N tasks, got "
                f"{tuple(context.shape)} and {tuple(batch.shape)}"
            )
        return TensorDict(
            {self.tensor_keys.context: context, self.tensor_keys.rl_batch: batch},
            batch_size=context.shape[:1],
        )

    def sac_batch(self, batch: TensorDictBase, latent: torch.Tensor) -> TensorDictBase:
        """The RL batch ``[N, M]`` flattened to ``[N * M]``, with z and the scaled reward.

        The z of s' (the target's) is a detached copy.
        """
        N, M = batch.shape
        flat = batch.reshape(N * M).clone(recurse=False)
        flat.set(keys.NEXT, flat.get(keys.NEXT).clone(recurse=False))
        z = latent.unsqueeze(1).expand(N, M, latent.shape[-1]).reshape(N * M, -1)
        flat.set(self.latent_key, z)
        flat.set((keys.NEXT, *_as_tuple(self.latent_key)), z.detach())
        reward = flat.get(self.tensor_keys.reward)
        flat.set(self.tensor_keys.reward, reward * self.reward_scale)
        return flat

    def forward(self, tensordict: TensorDictBase) -> TensorDict:
        """Loss terms and statistics of a meta-batch ``[N]`` (see `meta_batch`)."""
        missing = [
            key
            for key in (self.tensor_keys.context, self.tensor_keys.rl_batch)
            if key not in tensordict.keys(include_nested=True)
        ]
        if missing:
            raise KeyError(f"PEARLLoss input lacks {missing} (see PEARLLoss.meta_batch)")
        context = tensordict.get(self.tensor_keys.context)
        batch = tensordict.get(self.tensor_keys.rl_batch)
        if batch.ndim != 2 or context.ndim != 2:
            raise ValueError(
                f"context [N, C] and batch [N, M] must hold the same N tasks, got "
                f"{tuple(context.shape)} and {tuple(batch.shape)}"
            )
        loc, scale = task_posterior(self.encoder, context, num_actions=self.num_actions)
        kl = latent_prior_kl(loc, scale).sum()
        latent = loc + scale * torch.randn_like(loc)
        with_grad = self.sac_batch(batch, latent)
        detached = with_grad.clone(recurse=False)
        detached.set(self.latent_key, latent.detach().repeat_interleave(batch.shape[1], dim=0))

        loss = self.sac_loss
        out = {"loss_kl": self.kl_lambda * kl, "kl": kl.detach()}
        if self.discrete:
            out["loss_qvalue"], _ = loss.qvalue_loss(with_grad)
            out["loss_actor"], _ = loss.actor_loss(detached)
        else:
            # TorchRL trains each critic on its share of the batch and averages; the reference
            # sums the critics' mean losses, which sets the scale the KL is weighed against.
            loss_qvalue, _ = loss.qvalue_v1_loss(with_grad)
            out["loss_qvalue"] = loss.num_qvalue_nets * loss_qvalue
            out["loss_value"], _ = loss.value_loss(detached)
            out["loss_actor"], _ = loss.actor_loss(detached)
            # The policy's pre-squash loc and scale, from the actor's public API rather than
            # what actor_loss happens to leave in its input.
            params = loss.actor_network.get_dist_params(detached.copy())
            log_std = params.get("scale").log()
            out["loss_policy_reg"] = (
                self.policy_mean_reg * params.get("loc").square().mean()
                + self.policy_std_reg * log_std.square().mean()
            )
        out["latent_loc_abs"] = loc.detach().abs().mean()
        out["latent_scale"] = scale.detach().mean()
        return TensorDict(out, [])


def _as_tuple(key) -> tuple:
    return key if isinstance(key, tuple) else (key,)
