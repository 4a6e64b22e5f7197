"""Policy-gradient pieces of MAML-RL: its policies, episodes, linear baseline and inner step.

Parameters are handled functionally (`torch.func.functional_call`, vmapped over tasks), so that
one forward pass serves every task's own parameters ``[M, ...]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn
from torch.func import functional_call, vmap
from torchrl.modules import MLP

__all__ = [
    "CategoricalMLPPolicy",
    "GaussianMLPPolicy",
    "Params",
    "Policy",
    "Trajectories",
    "adapt",
    "advantages",
    "baseline_features",
    "batched_forward",
    "discounted_returns",
    "fit_linear_baseline",
    "masked_task_mean",
    "task_gradients",
]

Params = dict[str, torch.Tensor]


# ---- policies ------------------------------------------------------------------------------------
def _relu_mlp(in_features: int, out_features: int, hidden_dim: int, num_layers: int) -> MLP:
    """MAML's policy network; ``num_layers=0`` is a linear map."""
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[hidden_dim] * num_layers,
        activation_class=nn.ReLU,
    )


class GaussianMLPPolicy(nn.Module):
    """MAML's continuous policy: an MLP mean and a state-independent log standard deviation.

    ``forward(observation [..., S]) -> (mean [..., A], log_std [..., A])``.
    """

    def __init__(
        self,
        observation_dim: int,
        action_dim: int,
        *,
        hidden_dim: int = 100,
        num_layers: int = 2,
        init_log_std: float = 0.0,
    ) -> None:
        super().__init__()
        self.mean = _relu_mlp(observation_dim, action_dim, hidden_dim, num_layers)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(init_log_std)))

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Mean and log standard deviation of the action distribution."""
        mean = self.mean(observation)
        return mean, self.log_std.expand_as(mean)

    @staticmethod
    def log_prob(outputs: tuple[torch.Tensor, ...], action: torch.Tensor) -> torch.Tensor:
        """Log-density ``[...]`` of the (unclipped) action under ``outputs``."""
        mean, log_std = outputs
        z = (action - mean) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std - 0.5 * math.log(2 * math.pi)).sum(-1)

    @staticmethod
    def kl(old: tuple[torch.Tensor, ...], new: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """KL(old || new) ``[...]`` of two diagonal Gaussians."""
        (m0, s0), (m1, s1) = old, new
        var0, var1 = torch.exp(2 * s0), torch.exp(2 * s1)
        return (s1 - s0 + (var0 + (m0 - m1).square()) / (2 * var1) - 0.5).sum(-1)

    @staticmethod
    def sample(outputs: tuple[torch.Tensor, ...], generator: torch.Generator) -> torch.Tensor:
        """An action ``[..., A]`` drawn with ``generator``."""
        mean, log_std = outputs
        noise = torch.randn(mean.shape, generator=generator, device=mean.device, dtype=mean.dtype)
        return mean + torch.exp(log_std) * noise


class CategoricalMLPPolicy(nn.Module):
    """A categorical policy over ``num_actions`` discrete actions: ``observation -> logits``."""

    def __init__(
        self, observation_dim: int, num_actions: int, *, hidden_dim: int = 100, num_layers: int = 2
    ) -> None:
        super().__init__()
        self.logits = _relu_mlp(observation_dim, num_actions, hidden_dim, num_layers)

    def forward(self, observation: torch.Tensor) -> tuple[torch.Tensor]:
        """Action logits, as a 1-tuple so that both policies share one output shape."""
        return (self.logits(observation),)

    @staticmethod
    def log_prob(outputs: tuple[torch.Tensor, ...], action: torch.Tensor) -> torch.Tensor:
        """Log-probability ``[...]`` of the action index ``[...]``."""
        log_p = torch.log_softmax(outputs[0], -1)
        return log_p.gather(-1, action.long().unsqueeze(-1)).squeeze(-1)

    @staticmethod
    def kl(old: tuple[torch.Tensor, ...], new: tuple[torch.Tensor, ...]) -> torch.Tensor:
        """KL(old || new) ``[...]`` of two categoricals."""
        log_p0, log_p1 = torch.log_softmax(old[0], -1), torch.log_softmax(new[0], -1)
        return (log_p0.exp() * (log_p0 - log_p1)).sum(-1)

    @staticmethod
    def sample(outputs: tuple[torch.Tensor, ...], generator: torch.Generator) -> torch.Tensor:
        """An action index ``[...]`` drawn with ``generator``."""
        probs = torch.softmax(outputs[0], -1)
        flat = probs.reshape(-1, probs.shape[-1])
        return torch.multinomial(flat, 1, generator=generator).reshape(probs.shape[:-1])


Policy = GaussianMLPPolicy | CategoricalMLPPolicy


def batched_forward(
    policy: Policy, params: Params, observation: torch.Tensor
) -> tuple[torch.Tensor, ...]:
    """The policy's outputs with task ``i``'s parameters on task ``i``'s observations.

    Args:
        policy: the module whose forward is used (its own parameters are ignored).
        params: every parameter with a leading task dimension ``[M, ...]``.
        observation: ``[M, N, S]``.
    """
    return vmap(lambda p, o: functional_call(policy, p, (o,)))(params, observation)


# ---- trajectories and advantages ----------------------------------------------------------------
@dataclass
class Trajectories:
    """Episodes of a meta-batch: M tasks, K episodes each, T steps.

    Attributes:
        observation: ``[M, K, T, S]``, the observation each action was taken in.
        action: ``[M, K, T, A]`` (continuous: the unclipped sample) or indices ``[M, K, T]``.
        reward: ``[M, K, T]``.
        mask: ``[M, K, T]`` bool, False after the step at which the episode ended.
    """

    observation: torch.Tensor
    action: torch.Tensor
    reward: torch.Tensor
    mask: torch.Tensor

    def episode_returns(self) -> torch.Tensor:
        """Undiscounted return of each episode, ``[M, K]``."""
        return torch.where(self.mask, self.reward, 0.0).sum(-1)

    def flat(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Observation ``[M, K*T, S]``, action ``[M, K*T, ...]`` and mask ``[M, K*T]``."""
        M, K, T = self.mask.shape
        return (
            self.observation.reshape(M, K * T, -1),
            self.action.reshape(M, K * T, *self.action.shape[3:]),
            self.mask.reshape(M, K * T),
        )


def discounted_returns(reward: torch.Tensor, mask: torch.Tensor, gamma: float) -> torch.Tensor:
    """Reward-to-go ``sum_{t' >= t} gamma^(t'-t) r_t'`` over the valid steps, ``[..., T]``."""
    reward = torch.where(mask, reward, 0.0)
    out = torch.empty_like(reward)
    running = torch.zeros_like(reward[..., 0])
    for t in range(reward.shape[-1] - 1, -1, -1):
        running = reward[..., t] + gamma * running
        out[..., t] = running
    return out


def baseline_features(observation: torch.Tensor) -> torch.Tensor:
    """The linear-baseline features (rllab's) of every step: ``[..., T, 2 S + 4]``.

    ``(o, o^2, t/100, (t/100)^2, (t/100)^3, 1)`` with the observation clipped to [-10, 10].
    """
    o = observation.clamp(-10, 10)
    T = observation.shape[-2]
    t = (torch.arange(T, device=o.device, dtype=o.dtype) / 100).reshape(T, 1)
    t = t.expand(*o.shape[:-1], 1)
    return torch.cat([o, o.square(), t, t.square(), t.pow(3), torch.ones_like(t)], -1)


def fit_linear_baseline(
    features: torch.Tensor, targets: torch.Tensor, mask: torch.Tensor, reg: float
) -> torch.Tensor:
    """Ridge-regression coefficients ``[M, F]``, one fit per task on its valid steps.

    Solves ``(X^T X + reg I) w = X^T y`` in float64 (rllab fits in float64 too).

    Args:
        features: ``[M, N, F]``.
        targets: ``[M, N]``, the discounted returns.
        mask: ``[M, N]`` bool: only these steps enter the fit.
        reg: the ridge coefficient.
    """
    X = torch.where(mask.unsqueeze(-1), features, 0.0).double()
    y = torch.where(mask, targets, 0.0).double()
    eye = torch.eye(X.shape[-1], dtype=X.dtype, device=X.device)
    gram = X.transpose(-1, -2) @ X + reg * eye
    return torch.linalg.solve(gram, (X.transpose(-1, -2) @ y.unsqueeze(-1))).squeeze(-1)


def masked_task_mean(values: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Mean of ``values`` ``[M, N]`` over each task's valid steps: ``[M]``."""
    return torch.where(mask, values, 0.0).sum(-1) / mask.sum(-1).clamp(min=1)


def advantages(batch: Trajectories, *, gamma: float, reg: float, normalise: bool) -> torch.Tensor:
    """Baseline-subtracted discounted returns ``[M, K*T]``, per task optionally normalised.

    The baseline is fitted on the batch it is subtracted from, as MAML-RL does.
    """
    returns = discounted_returns(batch.reward, batch.mask, gamma)  # [M, K, T]
    features = baseline_features(batch.observation)  # [M, K, T, F]
    M, K, T = batch.mask.shape
    features, returns, mask = (
        features.reshape(M, K * T, -1),
        returns.reshape(M, -1),
        batch.flat()[2],
    )
    coef = fit_linear_baseline(features, returns, mask, reg)
    adv = returns - (features.double() @ coef.unsqueeze(-1)).squeeze(-1).to(returns.dtype)
    if normalise:
        mean = masked_task_mean(adv, mask).unsqueeze(-1)
        std = masked_task_mean((adv - mean).square(), mask).sqrt().unsqueeze(-1)
        adv = (adv - mean) / (std + 1e-8)
    return torch.where(mask, adv, 0.0)


# ---- the inner step ------------------------------------------------------------------------------
def task_gradients(
    policy: Policy,
    expanded: Params,
    batch: Trajectories,
    advantage: torch.Tensor,
    *,
    create_graph: bool,
) -> list[torch.Tensor]:
    """``grad L_i`` of every task's REINFORCE loss at its own parameters ``expanded[i]``.

    ``L_i = -mean_t log pi(a_t | s_t) A_t`` over task i's valid steps.

    Args:
        policy: the policy module.
        expanded: parameters ``[M, ...]`` that require grad (graph leaves or not).
        batch: the episodes, M tasks.
        advantage: ``[M, K*T]``.
        create_graph: keep the gradients differentiable (for second-order terms).
    """
    observation, action, mask = batch.flat()
    with torch.enable_grad():
        log_p = policy.log_prob(batched_forward(policy, expanded, observation), action)
        loss = -masked_task_mean(log_p * advantage, mask).sum()
        return list(torch.autograd.grad(loss, list(expanded.values()), create_graph=create_graph))


def adapt(
    policy: Policy,
    params: Params,
    batch: Trajectories,
    advantage: torch.Tensor,
    *,
    lr: float,
    first_order: bool = False,
) -> Params:
    """One REINFORCE step per task: ``theta'_i = theta - lr * grad L_i(theta)``, ``[M, ...]``.

    ``L_i = -mean_t log pi_theta(a_t | s_t) A_t`` over task i's valid steps. Where ``params``
    require grad, theta' is differentiable in them: through the gradient itself
    (``create_graph=True``) or, with ``first_order``, as ``theta - lr * const``.

    Args:
        policy: the policy module.
        params: the shared parameters, unbatched.
        batch: the pre-update episodes.
        advantage: ``[M, K*T]``, from `advantages`.
        lr: the inner step size.
        first_order: detach the inner gradient.
    """
    M = batch.mask.shape[0]
    tracked = any(p.requires_grad for p in params.values())
    # Every task gets its own copy of theta, so that one backward pass gives each task's gradient.
    expanded = {
        k: v.expand(M, *v.shape) if tracked else v.expand(M, *v.shape).clone().requires_grad_()
        for k, v in params.items()
    }
    grads = task_gradients(
        policy, expanded, batch, advantage, create_graph=tracked and not first_order
    )
    adapted = {
        k: v - lr * (g if tracked and not first_order else g.detach())
        for (k, v), g in zip(expanded.items(), grads, strict=True)
    }
    return adapted if tracked else {k: v.detach() for k, v in adapted.items()}
