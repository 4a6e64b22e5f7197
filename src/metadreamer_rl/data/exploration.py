"""Exploration policies for collecting context data before any task policy exists.

``"random"``: TorchRL's `RandomPolicy`, independent uniform actions each step (for
Navigation-2D this wanders only about half a metre from the start). ``"ou"``: temporally
correlated actions from TorchRL's Ornstein-Uhlenbeck process around a zero action (clipped to the
action bounds), which sweeps the Navigation-2D arena within an episode and so shows the encoder
more of each task's reward landscape. Continuous actions only.
"""

from __future__ import annotations

from typing import Literal

import torch
from tensordict.nn import TensorDictModule, TensorDictModuleBase, TensorDictSequential
from torchrl.data import Bounded, TensorSpec
from torchrl.envs.utils import RandomPolicy
from torchrl.modules import OrnsteinUhlenbeckProcessModule

from metadreamer_rl import keys

__all__ = ["ExplorationKind", "make_exploration_policy"]

ExplorationKind = Literal["random", "ou"]


class _ZeroAction(torch.nn.Module):
    def __init__(self, action_shape: torch.Size) -> None:
        super().__init__()
        self.action_shape = action_shape

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        return observation.new_zeros(*observation.shape[:-1], *self.action_shape)


def make_exploration_policy(
    action_spec: TensorSpec, kind: ExplorationKind = "random", *, ou_sigma: float = 1.0
) -> TensorDictModuleBase:
    """An exploration policy for ``action_spec`` (a batched env's spec).

    The ``"ou"`` policy needs ``"is_init"`` in its input: run it in an env with TorchRL's
    ``InitTracker`` transform (`collect_transitions` adds one).
    """
    if kind == "random":
        return RandomPolicy(action_spec)
    if kind != "ou":
        raise ValueError(f"unknown exploration kind {kind!r}; choose 'random' or 'ou'")
    if not isinstance(action_spec, Bounded):
        raise ValueError(
            f"'ou' exploration needs continuous bounded actions, got {type(action_spec).__name__}"
        )
    zero = TensorDictModule(
        _ZeroAction(action_spec.shape[-1:]), in_keys=[keys.OBSERVATION], out_keys=[keys.ACTION]
    )
    noise = OrnsteinUhlenbeckProcessModule(
        spec=action_spec, sigma=ou_sigma, sigma_min=ou_sigma, annealing_num_steps=1
    )
    return TensorDictSequential(zero, noise)
