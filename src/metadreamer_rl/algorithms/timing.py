"""Wall-clock time of an iteration's phases, to say where a run's time goes."""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable, Iterator
from typing import TypeVar

__all__ = ["PhaseTimes", "timed_call"]

T = TypeVar("T")


class PhaseTimes(dict[str, float]):
    """Seconds per named phase, summed over the phase's occurrences."""

    @contextlib.contextmanager
    def phase(self, name: str) -> Iterator[None]:
        """Adds the block's wall-clock seconds to ``name``."""
        start = time.perf_counter()
        try:
            yield
        finally:
            self[name] = self.get(name, 0.0) + time.perf_counter() - start


def timed_call(times: PhaseTimes, name: str, work: Callable[[], T]) -> Callable[[], T]:
    """``work`` that adds its own seconds to ``times[name]`` when called (e.g. on a thread)."""

    def timed() -> T:
        with times.phase(name):
            return work()

    return timed
