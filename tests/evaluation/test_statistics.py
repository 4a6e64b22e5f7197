"""Seed statistics: mean ± std over finite values, curves averaged at the iterations all share."""

from __future__ import annotations

import math

import pytest

from metadreamer_rl.evaluation.statistics import first_reaching, mean_curve, mean_std


def test_mean_std_is_the_sample_std_of_the_finite_values():
    assert mean_std([1.0, 3.0, None, math.nan]) == pytest.approx((2.0, math.sqrt(2.0)))
    assert mean_std([5.0]) == (5.0, 0.0)
    assert all(math.isnan(v) for v in mean_std([None, math.inf]))


def test_mean_curve_averages_only_the_iterations_every_run_has():
    short = [{"iteration": 0, "real_frames": 10, "r": -100.0}]
    long = [*short, {"iteration": 5, "real_frames": 60, "r": -50.0}]
    other = [
        {"iteration": 0, "real_frames": 10, "r": -80.0},
        {"iteration": 5, "real_frames": 60, "r": -30.0},
    ]
    assert mean_curve([long, other], column="r") == [
        (10.0, -90.0, pytest.approx(math.sqrt(200))),
        (60.0, -40.0, pytest.approx(math.sqrt(200))),
    ]
    assert [p[0] for p in mean_curve([short, long, []], column="r")] == [10.0]  # empty ignored
    assert mean_curve([]) == []


def test_first_reaching_is_the_first_mean_at_or_above_the_target():
    points = [(10.0, -90.0, 1.0), (60.0, -40.0, 1.0), (110.0, -30.0, 1.0)]
    assert first_reaching(points, -40.0) == 60.0
    assert first_reaching(points, -10.0) is None
