"""Per-task replay: transitions stored by task, sampled as context windows or uniformly.

Each task gets its own TorchRL `TensorDictReplayBuffer` over a `LazyTensorStorage`. Context
windows are contiguous slices of a task's transition stream drawn by TorchRL's `SliceSampler`;
a window may span an episode boundary, which is harmless: every tuple in it is evidence about
the same task.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from metadreamer_rl import keys

__all__ = ["TaskReplay"]


class TaskReplay:
    """Transitions of many tasks, kept apart by ``"task_id"``.

    Args:
        capacity_per_task: transitions kept per task (oldest dropped first).
        context_length: length L of the windows `sample_context` returns.
        device: where sampled batches are put.

    Example:
        >>> replay = TaskReplay(capacity_per_task=10_000, context_length=32)
        >>> replay.extend(env.rollout(100, break_when_any_done=False))  # [B, T]
        >>> replay.sample_context(8).shape  # [tasks, windows per task, L]
        torch.Size([8, 8, 32])
    """

    def __init__(
        self,
        *,
        capacity_per_task: int,
        context_length: int,
        device: torch.device | str = "cpu",
    ) -> None:
        if capacity_per_task < context_length or context_length < 1:
            raise ValueError(
                f"need 1 <= context_length ({context_length}) <= capacity_per_task "
                f"({capacity_per_task})"
            )
        self.capacity_per_task = capacity_per_task
        self.context_length = context_length
        self.device = torch.device(device)
        self._buffers: dict[int, TensorDictReplayBuffer] = {}

    @property
    def task_ids(self) -> list[int]:
        """Ids of the tasks with data, sorted."""
        return sorted(self._buffers)

    def num_transitions(self, task_id: int) -> int:
        """Transitions stored for ``task_id``."""
        return len(self._buffers[task_id]) if task_id in self._buffers else 0

    def __len__(self) -> int:
        return sum(len(b) for b in self._buffers.values())

    def _buffer(self, task_id: int) -> TensorDictReplayBuffer:
        if task_id not in self._buffers:
            self._buffers[task_id] = TensorDictReplayBuffer(
                storage=LazyTensorStorage(self.capacity_per_task),
                sampler=SliceSampler(
                    slice_len=self.context_length, traj_key=keys.TASK_ID, strict_length=True
                ),
            )
        return self._buffers[task_id]

    def extend(self, transitions: TensorDictBase) -> None:
        """Adds transitions of any batch shape whose first dimension indexes env rows.

        Rows with the same ``"task_id"`` go to the same task, in time order.
        """
        if keys.TASK_ID not in transitions:
            raise KeyError(f"transitions need {keys.TASK_ID!r} to be sorted by task")
        task_id = transitions.get(keys.TASK_ID)
        flat = transitions.reshape(-1)
        flat_ids = task_id.reshape(-1)
        for tid in torch.unique(flat_ids).tolist():
            self._buffer(tid).extend(flat[flat_ids == tid].cpu())

    def sample_context(
        self, windows_per_task: int, task_ids: Sequence[int] | None = None
    ) -> TensorDictBase:
        """``windows_per_task`` context windows of length L from each task: ``[N, M, L]``."""
        task_ids = self.task_ids if task_ids is None else list(task_ids)
        missing = [t for t in task_ids if self.num_transitions(t) < self.context_length]
        if missing:
            raise ValueError(
                f"tasks {missing} hold fewer than context_length={self.context_length} "
                f"transitions; collect more before sampling context"
            )
        L = self.context_length
        windows = [
            self._buffers[t].sample(windows_per_task * L).reshape(windows_per_task, L)
            for t in task_ids
        ]
        return torch.stack(windows).to(self.device)

    def transitions(self, task_id: int) -> TensorDictBase:
        """Every stored transition of ``task_id``, oldest first (a copy), ``[n]``."""
        n = self.num_transitions(task_id)
        if n == 0:
            raise KeyError(f"no transitions stored for task {task_id}")
        buffer = self._buffers[task_id]
        # Once full, the circular storage's oldest entry sits where the next write goes.
        start = buffer.write_count % n if n == self.capacity_per_task else 0
        order = (torch.arange(n) + start) % n
        return buffer.storage[order].to(self.device)

    def sample(self, batch_size: int, task_ids: Sequence[int] | None = None) -> TensorDictBase:
        """``batch_size`` transitions drawn uniformly over the chosen tasks' transitions."""
        task_ids = self.task_ids if task_ids is None else list(task_ids)
        sizes = torch.tensor([self.num_transitions(t) for t in task_ids], dtype=torch.float)
        if sizes.sum() == 0:
            raise ValueError("the replay is empty")
        counts = torch.bincount(
            torch.multinomial(sizes, batch_size, replacement=True), minlength=len(task_ids)
        ).tolist()
        parts = [
            self._buffers[t].storage[torch.randint(self.num_transitions(t), (n,))]
            for t, n in zip(task_ids, counts, strict=True)
            if n > 0
        ]
        return torch.cat(parts).to(self.device)

    def sample_per_task(
        self,
        batch_size: int,
        task_ids: Sequence[int],
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """``batch_size`` transitions drawn uniformly from each task's own: ``[N, batch_size]``.

        Unlike `sample_context`'s windows, the draws are independent, which is what a
        permutation-invariant encoder's context (PEARL) and a per-task RL batch need.
        """
        task_ids = list(task_ids)
        empty = [t for t in task_ids if self.num_transitions(t) == 0]
        if empty:
            raise ValueError(f"tasks {empty} hold no transitions; collect before sampling")
        parts = [
            self._buffers[t].storage[
                torch.randint(self.num_transitions(t), (batch_size,), generator=generator)
            ]
            for t in task_ids
        ]
        return torch.stack(parts).to(self.device)

    def clear(self, task_id: int) -> None:
        """Forgets every transition of ``task_id`` (PEARL refreshes its encoder data this way)."""
        self._buffers.pop(task_id, None)

    def state_dict(self) -> dict[str, Any]:
        """Every task's stored transitions and buffer state (for checkpoints)."""
        return {
            "capacity_per_task": self.capacity_per_task,
            "context_length": self.context_length,
            "buffers": {tid: buffer.state_dict() for tid, buffer in self._buffers.items()},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a `state_dict`, replacing what is stored; the sizes must match."""
        saved = (state["capacity_per_task"], state["context_length"])
        if saved != (self.capacity_per_task, self.context_length):
            raise ValueError(
                f"replay state has (capacity_per_task, context_length) = {saved}, this replay "
                f"{(self.capacity_per_task, self.context_length)}"
            )
        self._buffers = {}
        for tid, buffer_state in state["buffers"].items():
            buffer = self._buffer(int(tid))
            buffer.load_state_dict(buffer_state)
            if len(buffer) == self.capacity_per_task:
                # The storage's state leaves out where the last write ended, which
                # `SliceSampler` treats as the end of a trajectory: windows of a full
                # (circular) buffer would cross from the newest into the oldest data after a
                # resume, and sampling would differ from the uninterrupted run's. Rewriting
                # the newest transition in place marks it again (only when full: a write
                # counts towards the storage's length, which a full one caps).
                last = (buffer.write_count - 1) % self.capacity_per_task
                buffer.storage.set(last, buffer.storage[last])
