"""The one loop that drives every trainer: iterations up to a total, with hooks on a schedule.

The meta-RL runs (MetaDreamer, PEARL, MAML: one iteration of collection and updates) and the
encoder-decoder study (one gradient step) differ only in what an iteration is and in what runs
between iterations (logging, learning-curve points, checkpoints), so both go through
`train_until` with their own `Every` hooks.
"""

from __future__ import annotations

import contextlib
import signal
import sys
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from metadreamer_rl.config import check_positive_int

__all__ = ["Every", "TrainingStopped", "train_until"]

Hook = Callable[[int, TensorDictBase], None]
"""``hook(position, metrics)``: after an iteration, with the counter and what it returned."""


@dataclass(frozen=True)
class Every:
    """``hook`` after every ``interval``-th iteration, and after the last if ``at_end``."""

    interval: int
    hook: Hook
    at_end: bool = True
    on_stop: bool = False
    """Also after the iteration at which Ctrl-C stops the loop (a checkpoint: nothing is lost)."""

    def __post_init__(self) -> None:
        check_positive_int("interval", self.interval)

    def due(self, position: int, total: int) -> bool:
        """Whether the hook runs after the iteration that brought the counter to ``position``."""
        return position % self.interval == 0 or (self.at_end and position == total)


class TrainingStopped(KeyboardInterrupt):
    """Ctrl-C stopped a `train_until` loop between two iterations, after its ``on_stop`` hooks."""


# Ctrl-C presses seen by the outermost running loop; nested loops (a MetaDreamer iteration's
# encoder steps) leave them to it, so that a stop never falls inside an iteration.
_stop_requests: list[bool] = []
_depth = [0]


def _request_stop(signum: int, frame: object) -> None:
    if _stop_requests:  # the second press: at once, as Python's own handler would
        raise KeyboardInterrupt
    _stop_requests.append(True)
    print(
        "\nCtrl-C: stopping after this iteration (press again to stop at once)",
        file=sys.stderr,
        flush=True,
    )


@contextlib.contextmanager
def _stoppable() -> Iterator[bool]:
    """Yields whether this loop is the one that acts on Ctrl-C.

    That is the outermost loop in the main thread, while Python's default handler is in
    place; the handler is restored after it.
    """
    _depth[0] += 1
    owner = (
        _depth[0] == 1
        and threading.current_thread() is threading.main_thread()
        and signal.getsignal(signal.SIGINT) is signal.default_int_handler
    )
    previous = signal.signal(signal.SIGINT, _request_stop) if owner else None
    try:
        yield owner
    finally:
        _depth[0] -= 1
        if owner:
            signal.signal(signal.SIGINT, previous)
            _stop_requests.clear()


def train_until(
    advance: Callable[[], TensorDictBase],
    position: Callable[[], int],
    total: int,
    *,
    hooks: Sequence[Every] = (),
    progress: bool = True,
    desc: str | None = None,
    postfix: Callable[[int, TensorDictBase], dict[str, str] | None] | None = None,
) -> TensorDictBase:
    """Calls ``advance()`` until ``position() == total``; a resumed trainer continues.

    After each iteration the due ``hooks`` run in order. ``postfix(position, metrics)`` (None
    to leave it) is the progress bar's postfix.

    Ctrl-C (SIGINT) lets the current iteration finish: the ``on_stop`` hooks then run and
    `TrainingStopped` (a KeyboardInterrupt) is raised, saying where it stopped. A second
    Ctrl-C interrupts at once.

    Returns:
        The last iteration's metrics (empty if none ran).
    """
    metrics: TensorDictBase = TensorDict({}, [])
    bar = tqdm(total=total, initial=position(), desc=desc, disable=not progress)
    with _stoppable() as owner:
        while position() < total:
            metrics = advance()
            done = position()
            # Read once: a press during the hooks stops the loop after the next iteration, so
            # that the stop hooks always run before a stop.
            stopping = owner and bool(_stop_requests) and done < total
            for every in hooks:
                if every.due(done, total) or (stopping and every.on_stop):
                    every.hook(done, metrics)
            bar.update(1)
            shown = postfix(done, metrics) if postfix is not None else None
            if shown is not None:
                bar.set_postfix(shown)
            if stopping:
                bar.close()
                saved = any(every.on_stop for every in hooks)
                raise TrainingStopped(
                    f"{desc or 'training'} stopped at iteration {done} of {total}"
                    + ("; its checkpoint is saved: rerun to resume" if saved else "")
                )
    bar.close()
    return metrics
