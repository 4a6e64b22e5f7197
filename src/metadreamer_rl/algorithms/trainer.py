"""The trainers' contract: `Trainer` for every one, `MetaTrainer` for the meta-RL methods.

`Trainer` is iterations and checkpoints, which `train_until` drives (the encoder-decoder
study's trainer is one); `MetaTrainer` adds real-data counters and meta-test (MetaDreamer,
PEARL, MAML).
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import torch
from tensordict import TensorDictBase
from torchrl.data import OneHot

from metadreamer_rl.evaluation.adaptation import AdaptationResult
from metadreamer_rl.families import MetaEnv, get_env_class, make_meta_env
from metadreamer_rl.tasks import TaskSet

__all__ = ["MetaTrainer", "Trainer", "trainer_env"]


def trainer_env(
    tasks: TaskSet, device: torch.device, seed: int
) -> tuple[type[MetaEnv], MetaEnv, bool]:
    """A baseline trainer's start: its family's env class, a one-row env and whether it is discrete.

    Refuses anything but a non-empty `TaskSet`, and seeds torch for the networks the caller
    builds next (the one-row env's specs size them).
    """
    if not isinstance(tasks, TaskSet) or len(tasks) == 0:
        raise ValueError(f"tasks must be a non-empty TaskSet, got {tasks!r}")
    env_class = get_env_class(tasks.family.name)
    torch.manual_seed(seed)  # network initialisation
    reference = make_meta_env(tasks[:1], device=device)
    return env_class, reference, isinstance(reference.action_spec, OneHot)


@runtime_checkable
class Trainer(Protocol):
    """What every trainer offers: one iteration at a time, counted, and a resumable state.

    `train_until(trainer.train_iteration, lambda: trainer.iteration, total)` runs any of them.
    """

    STATE_KEYS: ClassVar[tuple[str, ...]]
    """The keys `state_dict` holds, checked on load."""

    iteration: int
    """Iterations done."""
    device: torch.device

    def train_iteration(self) -> TensorDictBase:
        """One iteration; returns scalars to log."""
        ...

    def state_dict(self) -> dict[str, Any]:
        """Everything needed to resume exactly."""
        ...

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores `state_dict`; raises ValueError on a mismatch."""


@runtime_checkable
class MetaTrainer(Trainer, Protocol):
    """What a meta-RL method's trainer adds, and `experiments.run_meta_training` uses."""

    real_frames: int
    """Real environment transitions consumed so far."""

    @property
    def updates(self) -> int:
        """Gradient updates of the policy (or meta-policy) so far."""
        ...

    def pretrain(self, *, progress: bool = False) -> None:
        """Work before the first iteration (initial data, model pretraining); idempotent."""

    def evaluate(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """Meta-test: the last episode of each task is the post-adaptation one."""
        ...

    def evaluate_prior(self, tasks: TaskSet, *, seed: int = 0) -> AdaptationResult:
        """The policy before adapting to the task."""
        ...

    def close(self) -> None:
        """Releases what outlives the trainer's memory (worker processes); idempotent."""
