"""Speed benchmark: per-task replay sampling, `TaskReplay` against one TorchRL buffer per task.

The reference is the design `TaskReplay` replaced: a `TensorDictReplayBuffer` over a
`LazyTensorStorage` per task, context windows drawn by TorchRL's `SliceSampler` and uniform
per-task batches by indexing each storage, in a Python loop over the tasks. Both hold the same
Navigation-2D transitions and draw the batches MetaDreamer (context windows) and PEARL (per-task
uniform batches) draw.
"""

from __future__ import annotations

import functools

import pytest
import torch
from tensordict import TensorDictBase
from torchrl.data import LazyTensorStorage, SliceSampler, TensorDictReplayBuffer

from metadreamer_rl import keys
from metadreamer_rl.data import TaskReplay, collect_transitions
from metadreamer_rl.families import Navigation2DEnv

# A sibling in benchmarks/: the report's group name.
from report import REPLAY_GROUP

TASK_COUNTS = (8, 64)
ROLLOUTS_PER_TASK = 4
CONTEXT_LENGTH = 32
WINDOWS_PER_TASK = 8  # MetaDreamer's posterior windows
PER_TASK_BATCH = 256  # PEARL's RL batch per task
ROUNDS, WARMUP_ROUNDS = 30, 3


class PerTaskBuffers:
    """The reference: one TorchRL replay buffer per task, sampled task by task."""

    def __init__(self, transitions: TensorDictBase, capacity: int, context_length: int) -> None:
        flat = transitions.reshape(-1)
        ids = flat.get(keys.TASK_ID)
        self.context_length = context_length
        self.buffers = {}
        for task_id in torch.unique(ids).tolist():
            buffer = TensorDictReplayBuffer(
                storage=LazyTensorStorage(capacity),
                sampler=SliceSampler(
                    slice_len=context_length, traj_key=keys.TASK_ID, strict_length=True
                ),
            )
            buffer.extend(flat[ids == task_id])
            self.buffers[task_id] = buffer

    def sample_context(self, windows_per_task: int) -> TensorDictBase:
        L = self.context_length
        windows = [b.sample(windows_per_task * L) for b in self.buffers.values()]
        return torch.stack([w.reshape(windows_per_task, L) for w in windows])

    def sample_per_task(self, batch_size: int, task_ids: list[int]) -> TensorDictBase:
        buffers = [self.buffers[t] for t in task_ids]
        return torch.stack([b.storage[torch.randint(len(b), (batch_size,))] for b in buffers])


@functools.cache
def _replays(num_tasks: int) -> dict[str, object]:
    tasks = Navigation2DEnv.family.sample_uniform(num_tasks, seed=0)
    data = collect_transitions(tasks, rollouts_per_task=ROLLOUTS_PER_TASK, seed=0)
    capacity = ROLLOUTS_PER_TASK * Navigation2DEnv.horizon
    replay = TaskReplay(capacity_per_task=capacity, context_length=CONTEXT_LENGTH)
    replay.extend(data)
    return {
        "task_replay": replay,
        "per_task_torchrl": PerTaskBuffers(data, capacity, CONTEXT_LENGTH),
    }


def _draw(source, operation: str, num_tasks: int) -> TensorDictBase:
    if operation == "sample_context":
        return source.sample_context(WINDOWS_PER_TASK)
    return source.sample_per_task(PER_TASK_BATCH, list(range(num_tasks)))


@pytest.mark.parametrize("subject", ["per_task_torchrl", "task_replay"])
@pytest.mark.parametrize("num_tasks", TASK_COUNTS, ids=lambda n: f"N{n}")
@pytest.mark.parametrize("operation", ["sample_context", "sample_per_task"])
def test_replay_sampling(benchmark, operation: str, num_tasks: int, subject: str) -> None:
    source = _replays(num_tasks)[subject]
    benchmark.group = REPLAY_GROUP
    benchmark.extra_info.update(
        operation=operation,
        num_tasks=num_tasks,
        subject=subject,
        reference=subject == "per_task_torchrl",
        batch=WINDOWS_PER_TASK * CONTEXT_LENGTH
        if operation == "sample_context"
        else PER_TASK_BATCH,
    )
    torch.manual_seed(0)
    batch = benchmark.pedantic(
        _draw, args=(source, operation, num_tasks), rounds=ROUNDS, warmup_rounds=WARMUP_ROUNDS
    )

    # Outside the timing: one row per task, each holding only its own task's transitions.
    assert batch.shape[0] == num_tasks
    task_id = batch.get(keys.TASK_ID).reshape(num_tasks, -1)
    assert bool((task_id == task_id[:, :1]).all())
    assert len(torch.unique(task_id[:, 0])) == num_tasks
