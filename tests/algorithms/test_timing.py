"""Phase timing: seconds add up per name, also when the timed work raises."""

from __future__ import annotations

import pytest

from metadreamer_rl.algorithms.timing import PhaseTimes, timed_call


def test_a_phase_adds_its_seconds_over_its_occurrences():
    times = PhaseTimes()
    with times.phase("a"):
        pass
    first = times["a"]
    with times.phase("a"), times.phase("b"):
        pass
    assert times["a"] >= first >= 0
    assert set(times) == {"a", "b"}
    assert times["b"] <= times["a"]  # b ran inside a's second occurrence


def test_timed_call_returns_the_result_and_times_even_a_failure():
    times = PhaseTimes()
    assert timed_call(times, "work", lambda: 7)() == 7
    assert times["work"] >= 0

    def failing():
        raise ArithmeticError("inside")

    with pytest.raises(ArithmeticError, match="inside"):
        timed_call(times, "failing", failing)()
    assert "failing" in times
