"""The shared training loop: iterations to a total, hooks on schedule, resumption."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl.algorithms.loop import Every, train_until


class Counter:
    """A trainer whose iteration returns its new count."""

    def __init__(self, start: int = 0) -> None:
        self.iteration = start

    def train_iteration(self) -> TensorDict:
        self.iteration += 1
        return TensorDict({"count": torch.tensor(float(self.iteration))}, [])


def _run(trainer: Counter, total: int, *specs: tuple[int, bool]) -> list[tuple[str, int]]:
    calls: list[tuple[str, int]] = []

    def hook(name: str):
        def record(position: int, metrics: TensorDict) -> None:
            assert metrics["count"].item() == position  # the iteration's own metrics
            calls.append((name, position))

        return record

    hooks = [Every(n, hook(f"every{n}"), at_end=end) for n, end in specs]
    train_until(
        trainer.train_iteration, lambda: trainer.iteration, total, hooks=hooks, progress=False
    )
    return calls


def test_hooks_run_on_their_schedule_in_order_and_at_the_end():
    calls = _run(Counter(), 7, (1, True), (3, True), (3, False))
    expected = []
    for i in range(1, 8):
        expected.append(("every1", i))
        if i % 3 == 0:
            expected += [("every3", i), ("every3", i)]
        elif i == 7:
            expected.append(("every3", i))  # only the at_end one
    assert calls == expected


def test_a_resumed_trainer_continues_to_the_total_and_a_finished_one_does_nothing():
    trainer = Counter(start=4)
    assert _run(trainer, 6, (1, True)) == [("every1", 5), ("every1", 6)]
    assert trainer.iteration == 6
    assert _run(trainer, 6, (1, True)) == []


def test_returns_the_last_iterations_metrics_or_empty_when_none_ran():
    trainer = Counter()
    out = train_until(trainer.train_iteration, lambda: trainer.iteration, 3, progress=False)
    assert out["count"].item() == 3
    out = train_until(trainer.train_iteration, lambda: trainer.iteration, 3, progress=False)
    assert out.is_empty()


@pytest.mark.parametrize("interval", [0, -2])
def test_a_non_positive_interval_is_named(interval):
    with pytest.raises(
        ValueError, match=rf"interval must be a positive integer \(1 or more\), got {interval}"
    ):
        Every(interval, lambda *_: None)
