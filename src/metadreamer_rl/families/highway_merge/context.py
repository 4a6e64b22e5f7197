"""Highway-Merging-v0's context features: the rear vehicle's answer to the ego, per tuple.

The rear vehicle of v0 accelerates at ``p * a_ego`` while the ego is on the merging lane in
front of it, so ``p`` is the least-squares slope of its mean acceleration on the ego's over
those decisions (`speculate_proportional_factors`). From raw tuples of few tasks a GRU
learns that division poorly (even trained on p directly it memorises the tasks); given the
slope's sufficient statistics per tuple, it has only to sum and divide them.
"""

from __future__ import annotations

import torch
from torch import nn

from metadreamer_rl.families.highway_merge.decoder import MAX_ACCELERATION
from metadreamer_rl.families.highway_merge.speculate import rear_accelerations

__all__ = ["RearResponseFeatures"]


class RearResponseFeatures(nn.Module):
    """``(w, w a_e, w a_r, w a_e a_r, w a_e^2)`` of each context tuple ``[..., 5]``.

    ``w`` is 1 where the rear vehicle follows v0's law over the decision (`rear_samples`'
    ``valid``), 0 elsewhere; ``a_e`` and ``a_r`` are the ego's and the rear vehicle's mean
    accelerations over it, in units of `MAX_ACCELERATION`. Read from the normalised
    observations only (``action`` and ``reward`` are not needed).
    """

    dim = 5

    def forward(
        self,
        observation: torch.Tensor,
        action: torch.Tensor,
        reward: torch.Tensor,
        next_observation: torch.Tensor,
    ) -> torch.Tensor:
        """Features ``[..., 5]`` of tuples with any leading dimensions."""
        samples = rear_accelerations(observation, next_observation)
        weight = samples["valid"].double()
        ego = samples["ego_acc"] / MAX_ACCELERATION
        rear = samples["rear_acc"] / MAX_ACCELERATION
        moments = torch.stack([torch.ones_like(ego), ego, rear, ego * rear, ego.square()], -1)
        return (weight.unsqueeze(-1) * moments).to(observation.dtype)
