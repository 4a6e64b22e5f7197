"""Pick-Place's analyses: the ML1 success rate of meta-test episodes.

Its `MetaEnv.analysis` module, in the experiments' layer.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from metadreamer_rl.families.pick_place.success import episode_success

__all__ = ["episode_metrics"]


def episode_metrics(episode: TensorDictBase, factors: torch.Tensor) -> dict[str, float]:
    """The family's meta-test metric: the share of tasks whose episode succeeded."""
    return {"success_rate": float(episode_success(episode, factors[:, 0]).double().mean())}
