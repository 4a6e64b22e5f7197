"""Exploration policies for collecting context data before any task policy exists.

``"random"``: TorchRL's `RandomPolicy`, independent uniform actions each step (for
Navigation-2D this wanders only about half a metre from the start), or, given
``action_weights`` for discrete actions (a family's `MetaEnv.exploration_action_weights`),
independent actions drawn with those probabilities. ``"ou"``: temporally
correlated actions from TorchRL's Ornstein-Uhlenbeck process around a zero action (clipped to the
action bounds), which sweeps the Navigation-2D arena within an episode and so shows the encoder
more of each task's reward landscape. Continuous actions only.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Literal

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import Bounded, Categorical, OneHot, TensorSpec
from torchrl.envs.utils import RandomPolicy
from torchrl.modules import OrnsteinUhlenbeckProcessModule

from metadreamer_rl import keys

__all__ = ["ExplorationKind", "constant_action_policy", "make_exploration_policy"]

ExplorationKind = Literal["random", "ou"]


class _ConstantAction(torch.nn.Module):
    def __init__(self, action_shape: torch.Size, value: float) -> None:
        super().__init__()
        self.action_shape = action_shape
        self.value = value

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.new_full((*observation.shape[:-1], *self.action_shape), self.value)


def constant_action_policy(action_spec: TensorSpec, value: float = 0.0) -> TensorDictModule:
    """A policy writing ``value`` to every entry of a continuous action, whatever it observes."""
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"a constant action needs continuous bounded actions, got {type(action_spec).__name__}"
        )
    low, high = float(action_spec.space.low.min()), float(action_spec.space.high.max())
    if not low <= value <= high:
        raise ValueError(f"constant action {value} lies outside the action bounds [{low}, {high}]")
    return TensorDictModule(
        _ConstantAction(action_spec.shape[-1:], value),
        in_keys=[keys.OBSERVATION],
        out_keys=[keys.ACTION],
    )


class _WeightedDiscreteAction(torch.nn.Module):
    """Independent discrete actions with fixed probabilities, one-hot or as indices."""

    def __init__(self, action_spec: TensorSpec, weights: torch.Tensor) -> None:
        super().__init__()
        self.register_buffer("probabilities", weights / weights.sum())
        self.one_hot = isinstance(action_spec, OneHot)
        self.dtype = action_spec.dtype

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        batch = observation.shape[:-1]
        n = len(self.probabilities)
        flat = torch.multinomial(self.probabilities.expand(batch.numel(), n), 1, replacement=True)
        index = flat.reshape(batch).to(observation.device)
        if self.one_hot:
            return torch.nn.functional.one_hot(index, n).to(self.dtype)
        return index.to(self.dtype)


def _checked_weights(action_spec: TensorSpec, action_weights) -> torch.Tensor:
    if not isinstance(action_spec, (OneHot, Categorical)):
        raise ValueError(f"action_weights need discrete actions, got {type(action_spec).__name__}")
    n = action_spec.space.n
    weights = torch.as_tensor(action_weights, dtype=torch.float32)
    if weights.shape != (n,) or not bool(torch.isfinite(weights).all()):
        raise ValueError(f"action_weights must be {n} finite numbers, got {action_weights!r}")
    if bool((weights < 0).any()) or not float(weights.sum()) > 0:
        raise ValueError(
            f"action_weights must be non-negative with a positive sum, got {action_weights!r}"
        )
    return weights


def make_exploration_policy(
    action_spec: TensorSpec,
    kind: ExplorationKind = "random",
    *,
    ou_sigma: float = 1.0,
    action_weights: Sequence[float] | None = None,
) -> TensorDictModuleBase:
    """An exploration policy for ``action_spec`` (a batched env's spec).

    ``action_weights`` (discrete actions, ``"random"`` only): relative probabilities of the
    actions; None draws them uniformly. The ``"ou"`` policy needs ``"is_init"`` in its input:
    run it in an env with TorchRL's ``InitTracker`` transform (`collect_transitions` adds one).
    """
    if kind == "random" and action_weights is not None:
        weights = _checked_weights(action_spec, action_weights)
        return TensorDictModule(
            _WeightedDiscreteAction(action_spec, weights),
            in_keys=[keys.OBSERVATION],
            out_keys=[keys.ACTION],
        )
    if kind == "random":
        return RandomPolicy(action_spec)
    if kind != "ou":
        raise ValueError(f"unknown exploration kind {kind!r}; choose 'random' or 'ou'")
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"'ou' exploration needs continuous bounded actions, got {type(action_spec).__name__}"
        )
    zero = constant_action_policy(action_spec, 0.0)
    noise = OrnsteinUhlenbeckProcessModule(
        spec=action_spec, sigma=ou_sigma, sigma_min=ou_sigma, annealing_num_steps=1
    )
    return TensorDictSequential(zero, noise)
