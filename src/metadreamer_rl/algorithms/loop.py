"""The one loop that drives every trainer: iterations up to a total, with hooks on a schedule.

The meta-RL runs (MetaDreamer, PEARL, MAML: one iteration of collection and updates) and the
encoder-decoder study (one gradient step) differ only in what an iteration is and in what runs
between iterations (logging, learning-curve points, checkpoints), so both go through
`train_until` with their own `Every` hooks.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

from tensordict import TensorDict, TensorDictBase
from tqdm.auto import tqdm

from metadreamer_rl.config import check_positive_int

__all__ = ["Every", "train_until"]

Hook = Callable[[int, TensorDictBase], None]
"""``hook(position, metrics)``: after an iteration, with the counter and what it returned."""


@dataclass(frozen=True)
class Every:
    """``hook`` after every ``interval``-th iteration, and after the last if ``at_end``."""

    interval: int
    hook: Hook
    at_end: bool = True

    def __post_init__(self) -> None:
        check_positive_int("interval", self.interval)

    def due(self, position: int, total: int) -> bool:
        """Whether the hook runs after the iteration that brought the counter to ``position``."""
        return position % self.interval == 0 or (self.at_end and position == total)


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

    Returns:
        The last iteration's metrics (empty if none ran).
    """
    metrics: TensorDictBase = TensorDict({}, [])
    bar = tqdm(total=total, initial=position(), desc=desc, disable=not progress)
    while position() < total:
        metrics = advance()
        done = position()
        for every in hooks:
            if every.due(done, total):
                every.hook(done, metrics)
        bar.update(1)
        shown = postfix(done, metrics) if postfix is not None else None
        if shown is not None:
            bar.set_postfix(shown)
    bar.close()
    return metrics
