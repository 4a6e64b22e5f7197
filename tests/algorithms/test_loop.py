"""The shared training loop: iterations to a total, hooks on schedule, resumption."""

from __future__ import annotations

import os
import signal

import pytest
import torch
from tensordict import TensorDict

from metadreamer_rl.algorithms.loop import Every, TrainingStopped, train_until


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


class TestCtrlC:
    """Ctrl-C stops the loop between iterations, after its on_stop hooks (a checkpoint)."""

    @pytest.fixture(autouse=True)
    def default_handler(self, monkeypatch):
        # As in a terminal; a test runner's worker may start with its own handler.
        previous = signal.signal(signal.SIGINT, signal.default_int_handler)
        yield
        signal.signal(signal.SIGINT, previous)

    @staticmethod
    def _interrupted_at(trainer: Counter, iteration: int, presses: int = 1):
        def advance() -> TensorDict:
            if trainer.iteration + 1 == iteration:
                for _ in range(presses):
                    os.kill(os.getpid(), signal.SIGINT)  # mid-iteration, as a user would
            return trainer.train_iteration()

        return advance

    def test_the_iteration_finishes_the_stop_hooks_run_and_the_stop_is_named(self):
        trainer, calls = Counter(), []
        hooks = [
            Every(5, lambda p, m: calls.append(("checkpoint", p)), on_stop=True),
            Every(5, lambda p, m: calls.append(("curve", p))),
        ]
        advance = self._interrupted_at(trainer, 3)
        with pytest.raises(TrainingStopped) as stop:
            train_until(advance, lambda: trainer.iteration, 10, hooks=hooks, progress=False)
        assert trainer.iteration == 3  # no iteration after the press, none cut short
        assert calls == [("checkpoint", 3)]  # the checkpoint, not an off-schedule curve point
        message = "training stopped at iteration 3 of 10; its checkpoint is saved: rerun to resume"
        assert str(stop.value) == message
        assert isinstance(stop.value, KeyboardInterrupt)
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # restored

    def test_a_resumed_loop_runs_to_the_end(self):
        trainer = Counter()
        with pytest.raises(TrainingStopped):
            train_until(
                self._interrupted_at(trainer, 2), lambda: trainer.iteration, 4, progress=False
            )
        train_until(trainer.train_iteration, lambda: trainer.iteration, 4, progress=False)
        assert trainer.iteration == 4

    def test_a_second_press_interrupts_at_once(self):
        trainer = Counter()
        advance = self._interrupted_at(trainer, 2, presses=2)
        with pytest.raises(KeyboardInterrupt) as stop:
            train_until(advance, lambda: trainer.iteration, 4, progress=False)
        assert not isinstance(stop.value, TrainingStopped)
        assert trainer.iteration == 1  # iteration 2 never ran

    def test_a_nested_loop_leaves_the_stop_to_the_outer_one(self):
        outer, inner = Counter(), Counter()

        def advance() -> TensorDict:
            if outer.iteration == 1:
                os.kill(os.getpid(), signal.SIGINT)
            target = inner.iteration + 3
            train_until(inner.train_iteration, lambda: inner.iteration, target, progress=False)
            return outer.train_iteration()

        with pytest.raises(TrainingStopped, match="iteration 2 of 5"):
            train_until(advance, lambda: outer.iteration, 5, progress=False)
        assert inner.iteration == 6  # the inner loop of iteration 2 ran whole
