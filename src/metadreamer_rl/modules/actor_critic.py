"""The z-conditioned soft actor-critic agent: TorchRL actor and critic factories and their loss.

The networks read ``"observation"`` and a latent detached on entry: no policy gradient reaches z.
"""

from __future__ import annotations

from typing import Any, NamedTuple

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from tensordict.utils import NestedKey
from torch import nn
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec
from torchrl.modules import (
    MLP,
    NormalParamExtractor,
    OneHotCategorical,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.objectives import DiscreteSACLoss, SACLoss, SoftUpdate, ValueEstimators

from metadreamer_rl import keys
from metadreamer_rl.families.base import MetaEnv

__all__ = [
    "POLICY_LATENT",
    "DetachLatent",
    "SACObjective",
    "box_target_entropy",
    "latent_input_module",
    "make_discrete_sac_agent",
    "make_sac_agent",
    "make_sac_loss",
    "make_value_network",
]

POLICY_LATENT: NestedKey = keys.POLICY_LATENT  # re-exported; defined with the other keys

# Output keys the TorchRL losses expect of the networks.
_LOC, _SCALE, _LOGITS = "loc", "scale", "logits"
_STATE_ACTION_VALUE = "state_action_value"
_ACTION_VALUE = "action_value"
_STATE_VALUE = "state_value"


class DetachLatent(nn.Module):
    """Identity on values, a wall for gradients: ``z -> z.detach()``."""

    def forward(self, latent: torch.Tensor) -> torch.Tensor:
        """The latent, cut from its graph."""
        return latent.detach()


def latent_input_module(
    latent_key: NestedKey = keys.LATENT_SAMPLE, *, detach: bool = True
) -> TensorDictModule:
    """The first module of every policy network: copies the latent to `POLICY_LATENT`.

    Args:
        latent_key: where the latent is read (the encoder's sample, or an imagined env's latent).
        detach: cut the gradient (MetaDreamer, the default). ``False`` lets losses reach the
            latent's producer; for experiments only.
    """
    return TensorDictModule(
        DetachLatent() if detach else nn.Identity(),
        in_keys=[latent_key],
        out_keys=[POLICY_LATENT],
    )


def _reference_env(env_class: type[MetaEnv], env_kwargs: dict[str, Any] | None) -> MetaEnv:
    if not (isinstance(env_class, type) and issubclass(env_class, MetaEnv)):
        raise TypeError(f"env_class must be a MetaEnv subclass, got {env_class!r}")
    defaults = torch.tensor([[f.default_value for f in env_class.family.factors]])
    return env_class(defaults, seed=0, **(env_kwargs or {}))


def _mlp(
    in_features: int,
    out_features: int,
    hidden_dim: int,
    num_layers: int,
    activation_class: type[nn.Module],
) -> MLP:
    if hidden_dim < 1 or num_layers < 1:
        raise ValueError(
            f"hidden_dim and num_layers must be positive, got {hidden_dim}, {num_layers}"
        )
    return MLP(
        in_features=in_features,
        out_features=out_features,
        num_cells=[hidden_dim] * num_layers,
        activation_class=activation_class,
    )


class _GaussianHead(nn.Module):
    """An MLP of several inputs, its output split into ``loc, scale`` by `NormalParamExtractor`."""

    def __init__(self, mlp: MLP) -> None:
        super().__init__()
        self.mlp = mlp
        self.extractor = NormalParamExtractor()

    def forward(self, *inputs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``loc, scale`` of the concatenated inputs."""
        return self.extractor(self.mlp(*inputs))


def _specs(env_class: type[MetaEnv], env_kwargs: dict[str, Any] | None) -> tuple[int, TensorSpec]:
    env = _reference_env(env_class, env_kwargs)
    observation_dim = env.observation_spec_unbatched[keys.OBSERVATION].shape[-1]
    return observation_dim, env.action_spec_unbatched.clone()


def make_sac_agent(
    env_class: type[MetaEnv],
    *,
    latent_dim: int,
    hidden_dim: int = 256,
    num_layers: int = 2,
    activation_class: type[nn.Module] = nn.ReLU,
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    detach_latent: bool = True,
    critic_latent_grad: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    device: torch.device | str = "cpu",
) -> tuple[ProbabilisticActor, TensorDictSequential]:
    """Actor and Q-network of continuous-action SAC, conditioned on the task latent.

    The actor is a `ProbabilisticActor` with a `TanhNormal` over the env's bounded action box
    (``loc, scale`` from a `NormalParamExtractor`); the critic is a `ValueOperator` writing
    ``"state_action_value"`` from ``(observation, action, z)``. Both start with
    `latent_input_module`, so ``z`` enters detached. Use them with `make_sac_loss` (``discrete
    =False``), in ``env.rollout(policy=actor)`` or as a collector's policy.

    Args:
        env_class: the family's batched env class (its observation size and action box).
        latent_dim: Z.
        hidden_dim: width of the hidden layers.
        num_layers: hidden layers of each network.
        activation_class: nonlinearity of the hidden layers.
        latent_key: where the latent is read.
        detach_latent: detach the latent on entry (keep True for MetaDreamer).
        critic_latent_grad: let the critic's loss reach the latent's producer while the actor
            still reads it detached (PEARL trains its encoder through the critic).
        env_kwargs: constructor options of ``env_class`` that change its specs.
        device: where the networks live.

    Returns:
        ``(actor, qvalue)``.

    Example:
        >>> actor, qvalue = make_sac_agent(Navigation2DEnv, latent_dim=4, hidden_dim=64)
        >>> td = TransformedEnv(env, LatentContext(z)).rollout(10, actor)
    """
    observation_dim, action_spec = _specs(env_class, env_kwargs)
    if not isinstance(action_spec, Bounded) or action_spec.domain != "continuous":
        raise TypeError(
            f"make_sac_agent needs a bounded continuous action spec; {env_class.__name__} has "
            f"{type(action_spec).__name__} (use make_discrete_sac_agent)"
        )
    if latent_dim < 1:
        raise ValueError(f"latent_dim must be positive, got {latent_dim}")
    A = action_spec.shape[-1]
    net = _GaussianHead(
        _mlp(observation_dim + latent_dim, 2 * A, hidden_dim, num_layers, activation_class)
    )
    actor = ProbabilisticActor(
        TensorDictSequential(
            latent_input_module(latent_key, detach=detach_latent),
            TensorDictModule(
                net, in_keys=[keys.OBSERVATION, POLICY_LATENT], out_keys=[_LOC, _SCALE]
            ),
        ),
        in_keys=[_LOC, _SCALE],
        out_keys=[keys.ACTION],
        spec=action_spec,
        distribution_class=TanhNormal,
        distribution_kwargs={"low": action_spec.space.low, "high": action_spec.space.high},
        return_log_prob=False,
    )
    qvalue = TensorDictSequential(
        latent_input_module(latent_key, detach=detach_latent and not critic_latent_grad),
        ValueOperator(
            _mlp(observation_dim + A + latent_dim, 1, hidden_dim, num_layers, activation_class),
            in_keys=[keys.OBSERVATION, keys.ACTION, POLICY_LATENT],
            out_keys=[_STATE_ACTION_VALUE],
        ),
    )
    return actor.to(device), qvalue.to(device)


class OneHotArgmax(OneHotCategorical):
    """TorchRL's `OneHotCategorical` whose mode is one-hot even where logits tie.

    TorchRL's mode marks every tied maximum (``[1, 1]`` for equal logits), which no one-hot
    action spec accepts; this one takes the first maximum, as ``argmax`` does.
    """

    @property
    def mode(self) -> torch.Tensor:
        """The first most likely action, one-hot."""
        scores = self.logits if hasattr(self, "logits") else self.probs
        return nn.functional.one_hot(scores.argmax(-1), scores.shape[-1]).to(torch.long)

    @property
    def deterministic_sample(self) -> torch.Tensor:
        """The mode (deterministic exploration reads this)."""
        return self.mode


def make_discrete_sac_agent(
    env_class: type[MetaEnv],
    *,
    latent_dim: int,
    hidden_dim: int = 256,
    num_layers: int = 2,
    activation_class: type[nn.Module] = nn.ReLU,
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    detach_latent: bool = True,
    critic_latent_grad: bool = False,
    env_kwargs: dict[str, Any] | None = None,
    device: torch.device | str = "cpu",
) -> tuple[ProbabilisticActor, TensorDictSequential]:
    """Actor and Q-network of discrete SAC, conditioned on the task latent.

    The actor is a `ProbabilisticActor` over ``"logits"``: a `OneHotCategorical` for a one-hot
    action spec, a categorical over indices for a `Categorical` spec (e.g. CartPole with
    ``env_kwargs={"categorical_action_encoding": True}``). The critic writes
    ``"action_value"`` ``[..., n]`` (one value per action) from ``(observation, z)``, which is
    what `DiscreteSACLoss` reads. Both start with `latent_input_module`. Arguments as in
    `make_sac_agent`.

    Returns:
        ``(actor, qvalue)``.
    """
    observation_dim, action_spec = _specs(env_class, env_kwargs)
    if not isinstance(action_spec, (OneHot, Categorical)):
        raise TypeError(
            f"make_discrete_sac_agent needs a one-hot or categorical action spec; "
            f"{env_class.__name__} has {type(action_spec).__name__} (use make_sac_agent)"
        )
    if latent_dim < 1:
        raise ValueError(f"latent_dim must be positive, got {latent_dim}")
    n = action_spec.space.n
    distribution = (
        OneHotArgmax if isinstance(action_spec, OneHot) else torch.distributions.Categorical
    )
    actor = ProbabilisticActor(
        TensorDictSequential(
            latent_input_module(latent_key, detach=detach_latent),
            TensorDictModule(
                _mlp(observation_dim + latent_dim, n, hidden_dim, num_layers, activation_class),
                in_keys=[keys.OBSERVATION, POLICY_LATENT],
                out_keys=[_LOGITS],
            ),
        ),
        in_keys=[_LOGITS],
        out_keys=[keys.ACTION],
        spec=action_spec,
        distribution_class=distribution,
        return_log_prob=False,
    )
    qvalue = TensorDictSequential(
        latent_input_module(latent_key, detach=detach_latent and not critic_latent_grad),
        ValueOperator(
            _mlp(observation_dim + latent_dim, n, hidden_dim, num_layers, activation_class),
            in_keys=[keys.OBSERVATION, POLICY_LATENT],
            out_keys=[_ACTION_VALUE],
        ),
    )
    return actor.to(device), qvalue.to(device)


def make_value_network(
    env_class: type[MetaEnv],
    *,
    latent_dim: int,
    hidden_dim: int = 256,
    num_layers: int = 2,
    activation_class: type[nn.Module] = nn.ReLU,
    latent_key: NestedKey = keys.LATENT_SAMPLE,
    env_kwargs: dict[str, Any] | None = None,
    device: torch.device | str = "cpu",
) -> TensorDictSequential:
    """The state-value network V(s, z) of SAC's first version (``SACLoss(value_network=...)``).

    Writes ``"state_value"`` from ``(observation, z)``, z detached on entry. Arguments as in
    `make_sac_agent`.
    """
    observation_dim, _ = _specs(env_class, env_kwargs)
    if latent_dim < 1:
        raise ValueError(f"latent_dim must be positive, got {latent_dim}")
    value = TensorDictSequential(
        latent_input_module(latent_key),
        ValueOperator(
            _mlp(observation_dim + latent_dim, 1, hidden_dim, num_layers, activation_class),
            in_keys=[keys.OBSERVATION, POLICY_LATENT],
            out_keys=[_STATE_VALUE],
        ),
    )
    return value.to(device)


class SACObjective(NamedTuple):
    """A SAC loss and the soft update of its target critics (call ``target_updater.step()``)."""

    loss: SACLoss | DiscreteSACLoss
    target_updater: SoftUpdate


def box_target_entropy(action_spec: TensorSpec) -> float:
    """SAC's ``-dim(A)`` target entropy, moved to the action box the actor's tanh is scaled to.

    The usual target assumes actions in [-1, 1]; half-widths ``h`` shift every entropy by
    ``sum(log h)``. Unshifted, a small box never reaches it (the point robot's [-0.1, 0.1]^2
    holds at most -3.2 nats, the target is -2): the temperature grows without bound.
    """
    half_width = (action_spec.space.high - action_spec.space.low) / 2
    half_width = half_width.reshape(-1, half_width.shape[-1])[0]  # one row of a batched spec
    return float(torch.log(half_width).sum() - half_width.numel())


def make_sac_loss(
    actor: ProbabilisticActor,
    qvalue: TensorDictModule,
    *,
    discrete: bool,
    gamma: float = 0.99,
    tau: float = 0.005,
    num_qvalue_nets: int = 2,
    loss_function: str = "l2",
    alpha_init: float = 1.0,
    fixed_alpha: bool = False,
    target_entropy: str | float = "auto",
    value_estimator: ValueEstimators = ValueEstimators.TD0,
    **loss_kwargs: Any,
) -> SACObjective:
    """TorchRL's `SACLoss` (or `DiscreteSACLoss`) for a z-conditioned agent, with its updater.

    The loss gets its value estimator from ``make_value_estimator(value_estimator,
    gamma=gamma)`` and a `SoftUpdate` of rate ``tau`` for the target Q-networks. For discrete
    actions the action space and number of actions come from the actor's spec. Its forward
    returns ``loss_actor``, ``loss_qvalue`` and ``loss_alpha`` (plus ``alpha``, ``entropy``).

    Args:
        actor: from `make_sac_agent` / `make_discrete_sac_agent`.
        qvalue: the matching critic (copied ``num_qvalue_nets`` times by the loss).
        discrete: build `DiscreteSACLoss` instead of `SACLoss`.
        gamma: discount.
        tau: soft-update rate of the target critics.
        num_qvalue_nets: size of the critic ensemble (min over it is used).
        loss_function: critic regression loss (``"l2"``, ``"smooth_l1"``, ``"l1"``).
        alpha_init: initial entropy temperature.
        fixed_alpha: keep the temperature fixed.
        target_entropy: ``"auto"`` or a number.
        value_estimator: TorchRL value estimator of the target.
        **loss_kwargs: passed to the loss constructor.

    Example:
        >>> loss, updater = make_sac_loss(actor, qvalue, discrete=False, gamma=0.99)
        >>> out = loss(batch)  # batch with observation, action, latent and next
        >>> (out["loss_actor"] + out["loss_qvalue"] + out["loss_alpha"]).backward()
        >>> updater.step()
    """
    common = {
        "num_qvalue_nets": num_qvalue_nets,
        "loss_function": loss_function,
        "alpha_init": alpha_init,
        "fixed_alpha": fixed_alpha,
        "target_entropy": target_entropy,
        **loss_kwargs,
    }
    action_spec = actor.spec[keys.ACTION] if actor.spec is not None else None
    if discrete:
        if not isinstance(action_spec, (OneHot, Categorical)):
            raise TypeError(
                f"discrete SAC needs an actor with a one-hot or categorical action spec, got "
                f"{type(action_spec).__name__}"
            )
        loss = DiscreteSACLoss(
            actor,
            qvalue,
            action_space=action_spec,
            num_actions=action_spec.space.n,
            **common,
        )
    else:
        if target_entropy == "auto" and action_spec is not None:
            common["target_entropy"] = box_target_entropy(action_spec)
        loss = SACLoss(actor, qvalue, action_spec=action_spec, **common)
    loss.make_value_estimator(value_estimator, gamma=gamma)
    # TorchRL registers this buffer on first use; made now, a fresh loss's state_dict has the
    # keys of a trained one's and loads it.
    _ = loss.target_entropy
    return SACObjective(loss, SoftUpdate(loss, tau=tau))
