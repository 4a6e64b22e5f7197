"""The meta-RL trainers' contract (MetaDreamer, PEARL, MAML): counters, iterations, meta-test."""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase

from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.tasks import TaskSet

__all__ = ["MetaTrainer"]


@runtime_checkable
class MetaTrainer(Protocol):
    """What a meta-RL method's trainer offers, and `experiments.run_meta_training` uses."""

    STATE_KEYS: ClassVar[tuple[str, ...]]
    """The keys `state_dict` holds, checked on load."""

    iteration: int
    """Iterations done."""
    real_frames: int
    """Real environment transitions consumed so far."""
    device: torch.device

    @property
    def updates(self) -> int:
        """Gradient updates of the policy (or meta-policy) so far."""
        ...

    def pretrain(self, *, progress: bool = False) -> None:
        """Work before the first iteration (initial data, model pretraining); idempotent."""

    def train_iteration(self) -> TensorDictBase:
        """One iteration; returns scalars to log."""
        ...

    def evaluate(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """Meta-test: the last episode of each task is the post-adaptation one."""
        ...

    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The policy before adapting to the task."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; raises ValueError on a mismatch."""
