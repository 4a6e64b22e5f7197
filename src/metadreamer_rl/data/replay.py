"""Per-task replay: transitions stored by task, sampled as context windows or uniformly.

Every task owns one row of a single ``[tasks, capacity_per_task]`` TensorDict, a circular
stream with its own write count, so that storing and sampling many tasks are a few indexing
operations rather than a loop over tasks. (TorchRL's storages keep one cursor each: one
buffer per task would bring that loop back.) Context windows are contiguous slices of a
task's stream, oldest to newest; a window may span an episode boundary, which is harmless:
every tuple in it is evidence about the same task.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import torch
from tensordict import TensorDict, TensorDictBase

from metadreamer_rl import keys
from metadreamer_rl.config import check_count

__all__ = ["TaskReplay"]


class TaskReplay:
    """Transitions of many tasks, kept apart by ``"task_id"``.

    Args:
        capacity_per_task: transitions kept per task (oldest dropped first).
        context_length: length L of the windows `sample_context` returns.
        device: where sampled batches are put (the transitions are stored on the CPU).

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
        self._clear_all()

    def _clear_all(self) -> None:
        self._set_slot_tasks(torch.empty(0, dtype=torch.long))
        self._written = torch.empty(0, dtype=torch.long)  # transitions ever written per row
        self._data: TensorDictBase | None = None  # [rows allocated, capacity_per_task]

    # -- bookkeeping ---------------------------------------------------------------------

    def _set_slot_tasks(self, slot_task: torch.Tensor) -> None:
        """The task id each row holds, and the sorted view `_slots` looks ids up in."""
        self._slot_task = slot_task
        self._sorted_ids, self._sorted_rows = torch.sort(slot_task)

    @property
    def task_ids(self) -> list[int]:
        """Ids of the tasks with data, sorted."""
        return sorted(self._slot_task[self._written > 0].tolist())

    def _sizes(self) -> torch.Tensor:
        return self._written.clamp_max(self.capacity_per_task)

    def _slots(self, task_ids: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Each id's row (0 where unknown) and whether it has one."""
        if len(self._slot_task) == 0:
            return torch.zeros_like(task_ids), torch.zeros_like(task_ids, dtype=torch.bool)
        sorted_ids = self._sorted_ids
        where = torch.searchsorted(sorted_ids, task_ids).clamp_max(len(sorted_ids) - 1)
        return self._sorted_rows[where], sorted_ids[where] == task_ids

    @property
    def entries(self) -> list:
        """The keys (nested ones as tuples) every stored transition has; empty before data."""
        return [] if self._data is None else list(self._data.keys(True, True))

    def num_transitions(self, task_id: int) -> int:
        """Transitions stored for ``task_id``."""
        slot, known = self._slots(torch.tensor([task_id]))
        return int(self._sizes()[slot[0]]) if known[0] else 0

    def __len__(self) -> int:
        return int(self._sizes().sum())

    def _rows(
        self, task_ids: Sequence[int] | None, *, at_least: int = 0, problem: str = ""
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows and sizes of ``task_ids`` (default: every task with data, sorted).

        Raises ``ValueError`` on an empty replay or task list, and naming the tasks with fewer
        than ``at_least`` transitions.
        """
        if task_ids is None:
            task_ids = self.task_ids
            if not task_ids:
                raise ValueError("the replay holds no transitions; extend it before sampling")
        ids = torch.tensor(list(task_ids), dtype=torch.long)
        if len(ids) == 0:
            raise ValueError("task_ids is empty; name at least one task to sample from")
        slots, known = self._slots(ids)
        sizes = torch.zeros_like(ids)
        sizes[known] = self._sizes()[slots[known]]
        short = ids[sizes < at_least].tolist()
        if short:
            raise ValueError(f"tasks {short} {problem}")
        return slots, sizes

    def _oldest(self, slots: torch.Tensor) -> torch.Tensor:
        """Where each row's oldest transition sits in its circular stream."""
        written = self._written[slots]
        return torch.where(written > self.capacity_per_task, written % self.capacity_per_task, 0)

    def _allocate(self, template: TensorDictBase, rows: int) -> None:
        """Makes room for ``rows`` tasks, keeping what is stored."""
        allocated = 0 if self._data is None else self._data.shape[0]
        if rows <= allocated:
            return
        rows = max(rows, 2 * allocated)  # doubling: growth costs O(1) per task on average
        grown = template[0].expand(rows, self.capacity_per_task).clone().zero_()
        if self._data is not None:
            grown[:allocated] = self._data
        self._data = grown

    # -- writing -------------------------------------------------------------------------

    def extend(self, transitions: TensorDictBase) -> None:
        """Adds transitions of any batch shape whose first dimension indexes env rows.

        Rows with the same ``"task_id"`` go to the same task, in time order. They must carry
        every entry stored so far; an entry new to the replay reads zero where earlier
        transitions were written.
        """
        if keys.TASK_ID not in transitions:
            raise KeyError(f"transitions need {keys.TASK_ID!r} to be sorted by task")
        flat = transitions.reshape(-1).cpu()
        if flat.shape[0] == 0:  # (TensorDict.numel() is at least 1)
            return
        if self._data is not None:
            self._check_keys(flat)
        ids = flat.get(keys.TASK_ID).reshape(-1).long()
        new = torch.unique(ids[~self._slots(ids)[1]])
        if len(new):
            self._set_slot_tasks(torch.cat([self._slot_task, new]))
            self._written = torch.cat([self._written, torch.zeros_like(new)])
            self._allocate(flat, len(self._slot_task))
        slots = self._slots(ids)[0]
        # Each transition's rank among this batch's transitions of its task, in time order.
        order = torch.sort(slots, stable=True).indices
        counts = torch.bincount(slots, minlength=len(self._slot_task))
        first = torch.cumsum(counts, 0) - counts
        rank = torch.empty_like(slots)
        rank[order] = torch.arange(len(slots)) - first[slots[order]]
        # Only the newest capacity_per_task of a task's batch survive; writing the rest would
        # put two transitions on one position in an undefined order.
        keep = rank >= counts[slots] - self.capacity_per_task
        position = (self._written[slots] + rank) % self.capacity_per_task
        self._data[slots[keep], position[keep]] = flat[keep]
        self._written += counts

    def _check_keys(self, transitions: TensorDictBase) -> None:
        """Refuses transitions that lack a stored entry: its old values would stay there."""
        missing = set(self._data.keys(True, True)) - set(transitions.keys(True, True))
        if missing:
            raise ValueError(
                f"transitions lack the stored entries {sorted(missing, key=str)}; every extend "
                f"must carry what earlier ones did"
            )

    def clear(self, task_ids: int | Sequence[int]) -> None:
        """Forgets every transition of these tasks (PEARL refreshes its encoder data this way).

        Unknown ids are ignored.
        """
        slots, known = self._slots(torch.tensor(task_ids, dtype=torch.long).reshape(-1))
        self._written[slots[known]] = 0

    # -- reading -------------------------------------------------------------------------

    def gather(
        self, rows: torch.Tensor, positions: torch.Tensor, entries: Sequence | None = None
    ) -> TensorDictBase:
        """The stored transitions at ``rows`` and ``positions``, broadcast together.

        As `sample_positions` gives them; only ``entries`` where given.
        """
        data = self._data if entries is None else self._data.select(*entries)
        return data[rows.expand_as(positions), positions].to(self.device)

    def episode_starts(
        self, rows: torch.Tensor, positions: torch.Tensor, steps: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Where each transition's episode begins, counted from its task's oldest transition.

        Negative where the circular buffer has dropped the episode's first transitions.
        ``steps``: the transitions' step counts where the caller has gathered them already.
        """
        if steps is None:
            steps = self.gather(rows, positions, [keys.STEP_COUNT]).get(keys.STEP_COUNT)
        offsets = (positions - self._oldest(rows)) % self.capacity_per_task
        return offsets - steps.reshape(offsets.shape).to(offsets.device)

    def episode_lengths(self, rows: torch.Tensor, starts: torch.Tensor) -> torch.Tensor:
        """Stored transitions of the episodes that begin at ``starts`` (`episode_starts`).

        An episode runs while the step counts go 0, 1, 2, ... from its start; the one still
        being collected counts up to its task's newest transition. Found by bisection on the
        step counts, so the cost follows the episodes asked about, not the replay.
        """
        steps = self._data.get(keys.STEP_COUNT)
        steps = steps.reshape(*steps.shape[:2])
        oldest = self._oldest(rows)
        low = torch.ones_like(starts)  # the episode holds at least `low` transitions ...
        high = self._sizes()[rows] - starts  # ... and at most `high`
        while bool((low < high).any()):
            middle = (low + high + 1) // 2
            position = (oldest + starts + middle - 1) % self.capacity_per_task
            inside = steps[rows, position].to(middle.dtype) == middle - 1
            low, high = torch.where(inside, middle, low), torch.where(inside, high, middle - 1)
        return low

    def sample_in_episodes(
        self, rows: torch.Tensor, starts: torch.Tensor, batch_size: int
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows and positions of ``batch_size`` draws from the given episodes ``[E]``.

        Each draw picks one of the episodes uniformly, then one of its stored transitions
        (`episode_lengths`) uniformly.
        """
        check_count("batch_size", batch_size)
        lengths = self.episode_lengths(rows, starts)
        episode = torch.randint(len(rows), (batch_size,))
        offset = (torch.rand(batch_size) * lengths[episode]).long()
        offset = torch.minimum(offset, lengths[episode] - 1)  # rand() may round up to 1
        rows = rows[episode]
        return rows, (self._oldest(rows) + starts[episode] + offset) % self.capacity_per_task

    def episode_prefixes(
        self,
        rows: torch.Tensor,
        starts: torch.Tensor,
        length: int,
        entries: Sequence | None = None,
    ) -> TensorDictBase:
        """The ``length`` transitions from each ``starts`` (`episode_starts`) on: ``[E, length]``.

        A prefix that would run past its task's newest transition repeats that one (the
        encoders are causal: no step of an episode reads the padding).
        """
        last = (self._sizes()[rows] - 1)[:, None]
        offsets = (starts[:, None] + torch.arange(length)).clamp(max=last)
        positions = (self._oldest(rows)[:, None] + offsets) % self.capacity_per_task
        return self.gather(rows[:, None], positions, entries)

    def sample_context(
        self,
        windows_per_task: int,
        task_ids: Sequence[int] | None = None,
        *,
        generator: torch.Generator | None = None,
    ) -> TensorDictBase:
        """``windows_per_task`` context windows of length L from each task: ``[N, M, L]``.

        A window starts uniformly among the positions that leave L transitions after it in
        the task's stream (drawn with ``generator``, a CPU one; None: torch's global one).
        """
        check_count("windows_per_task", windows_per_task)
        L = self.context_length
        slots, sizes = self._rows(
            task_ids,
            at_least=L,
            problem=f"hold fewer than context_length={L} transitions; collect more before "
            f"sampling context",
        )
        starts = torch.rand(len(slots), windows_per_task, generator=generator)
        starts = starts * (sizes - L + 1)[:, None]
        offsets = starts.long()[..., None] + torch.arange(L)
        positions = (self._oldest(slots)[:, None, None] + offsets) % self.capacity_per_task
        return self.gather(slots[:, None, None], positions)

    def transitions(self, task_id: int) -> TensorDictBase:
        """Every stored transition of ``task_id``, oldest first (a copy), ``[n]``."""
        return self.gather(*self.task_positions(task_id))

    def task_positions(self, task_id: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows and buffer positions of every stored transition of ``task_id``, oldest first."""
        n = self.num_transitions(task_id)
        if n == 0:
            raise KeyError(f"no transitions stored for task {task_id}")
        slot = self._slots(torch.tensor([task_id]))[0]
        positions = (self._oldest(slot) + torch.arange(n)) % self.capacity_per_task
        return slot.expand(n), positions

    def sample(self, batch_size: int, task_ids: Sequence[int] | None = None) -> TensorDictBase:
        """``batch_size`` transitions drawn uniformly over the chosen tasks' transitions."""
        return self.gather(*self.sample_positions(batch_size, task_ids))

    def sample_positions(
        self, batch_size: int, task_ids: Sequence[int] | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Rows and buffer positions of `sample`'s draws, for `gather` and `episode_starts`."""
        check_count("batch_size", batch_size)
        slots, sizes = self._rows(task_ids)
        if sizes.sum() == 0:
            raise ValueError(f"tasks {task_ids} hold no transitions; collect before sampling")
        # One draw over all stored transitions: a task is chosen in proportion to its size.
        flat = torch.randint(int(sizes.sum()), (batch_size,))
        ends = torch.cumsum(sizes, 0)
        task = torch.searchsorted(ends, flat, right=True)
        return slots[task], flat - (ends - sizes)[task]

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
        check_count("batch_size", batch_size)
        slots, sizes = self._rows(
            task_ids, at_least=1, problem="hold no transitions; collect before sampling"
        )
        draws = torch.rand(len(slots), batch_size, generator=generator)
        return self.gather(slots[:, None], (draws * sizes[:, None]).long())

    # -- checkpoints ---------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        """Every task's stored transitions and write counts (for checkpoints)."""
        rows = len(self._slot_task)
        return {
            "capacity_per_task": self.capacity_per_task,
            "context_length": self.context_length,
            "task_ids": self._slot_task.clone(),
            "written": self._written.clone(),
            # Plain tensors, which a weights-only load reads back.
            "data": None if self._data is None else self._data[:rows].to_dict(),
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restores a `state_dict`, replacing what is stored; the sizes must match."""
        saved = (state["capacity_per_task"], state["context_length"])
        if saved != (self.capacity_per_task, self.context_length):
            raise ValueError(
                f"replay state has (capacity_per_task, context_length) = {saved}, this replay "
                f"{(self.capacity_per_task, self.context_length)}"
            )
        missing = sorted({"task_ids", "written", "data"} - set(state))
        if missing:
            raise KeyError(
                f"replay state lacks {missing}: it was saved by an older TaskReplay (one TorchRL "
                f"buffer per task), whose checkpoints this version cannot read"
            )
        self._clear_all()
        self._set_slot_tasks(torch.as_tensor(state["task_ids"], dtype=torch.long).clone())
        self._written = torch.as_tensor(state["written"], dtype=torch.long).clone()
        if state["data"] is not None:
            rows = (len(self._slot_task), self.capacity_per_task)
            self._data = TensorDict(state["data"], batch_size=rows).clone()
