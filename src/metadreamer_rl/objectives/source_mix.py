"""One SAC loss call on several data sources at once, each weighted as a separate loss would be.

MetaDreamer's policy loss is ``alpha_PR * L(B) + alpha_PI * L(B~)``: a mean over real
transitions plus a mean over imagined ones. Every SAC term (critic, actor, temperature) is a
mean over its batch, so the same sum is one weighted mean over the concatenated batch, times the
sum of the source weights. TorchRL's losses take per-transition weights from the input (the
``priority_weight`` key prioritised replay uses); one forward and backward of a batch of 2B
costs about 0.75 of two of B on these small networks.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from torchrl.objectives import LossModule

__all__ = ["weighted_sources"]


def weighted_sources(
    loss: LossModule, sources: Sequence[tuple[TensorDictBase, float]]
) -> tuple[TensorDictBase, float]:
    """One batch for ``loss`` out of ``(batch, weight)`` pairs, and the factor its losses need.

    Each row of source ``i`` (``n_i`` rows) carries the weight ``w_i / n_i`` under the loss's
    ``priority_weight`` key; TorchRL's weighted mean then gives ``sum_i w_i L_i / sum_i w_i``,
    so ``factor * loss(batch)[term]`` is ``sum_i w_i L_i`` for every term. Only the keys the
    loss reads travel (`LossModule.in_keys`), so sources with other extra keys mix.

    Raises:
        ValueError: no source, a source without rows, or a weight that is negative, non-finite
            or leaves every weight zero.
    """
    if not sources:
        raise ValueError("weighted_sources needs at least one (batch, weight) source")
    total = 0.0
    for i, (batch, weight) in enumerate(sources):
        if batch.ndim != 1 or batch.shape[0] == 0:
            raise ValueError(f"source {i} must be a non-empty batch [n], got {tuple(batch.shape)}")
        if not (weight >= 0 and weight < float("inf")):
            raise ValueError(f"source {i} has weight {weight}; weights must be finite and >= 0")
        total += weight
    if total == 0:
        raise ValueError("every source weight is 0: the loss would be empty")
    key = loss.tensor_keys.priority_weight
    parts = []
    for batch, weight in sources:
        part = batch.select(*loss.in_keys, strict=False)
        part.set(key, torch.full(batch.shape, weight / len(batch), device=batch.device))
        parts.append(part)
    return torch.cat(parts), total
