"""Generative factors, task families, task sets and the meta-train / test splits."""

from __future__ import annotations

import json
import math
import re

import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from metadreamer_rl.families.cartpole import CARTPOLE
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.tasks import GenerativeFactor, TaskFamily, TaskSet, TaskSplits, make_splits

FAMILIES = [NAVIGATION2D, CARTPOLE]
FAMILY_IDS = [f.name for f in FAMILIES]
SPLIT_CONFIGS = (
    {"train_grid": [4, 2]},
    {"train_grid": [3, 5], "num_interpolation": 40, "num_extrapolation": 40},
    {"num_train": 12, "num_interpolation": 30, "num_extrapolation": 30},
)


def _assert_same_taskset(a: TaskSet, b: TaskSet) -> None:
    assert a.family is b.family
    assert a.split == b.split
    assert a.allow_extrapolation == b.allow_extrapolation
    assert a.seed == b.seed
    assert a.factors.dtype == b.factors.dtype == torch.float32
    assert torch.equal(a.factors, b.factors)
    assert torch.equal(a.task_ids, b.task_ids)


def _tight_family() -> TaskFamily:
    """A family whose physical range leaves little or no room outside the training range."""
    return TaskFamily(
        name="tight",
        factors=(
            GenerativeFactor("a", 0.0, 1.0, "u", physical_low=-0.01, physical_high=1.01),
            GenerativeFactor("b", 0.0, 1.0, "u", physical_low=0.0, physical_high=5.0),
        ),
    )


class TestGenerativeFactor:
    @pytest.mark.parametrize(
        ("low", "high"), [(1.0, 1.0), (2.0, 1.0), (-math.inf, 1.0), (0.0, math.nan)]
    )
    def test_bad_range_raises(self, low, high):
        with pytest.raises(ValueError, match=r"'g'.*low < high"):
            GenerativeFactor("g", low, high, "m")

    def test_range_outside_physical_raises(self):
        with pytest.raises(ValueError, match=r"'g'.*physical range"):
            GenerativeFactor("g", -1.0, 1.0, "m", physical_low=0.0)
        with pytest.raises(ValueError, match=r"'g'.*physical range"):
            GenerativeFactor("g", -1.0, 1.0, "m", physical_high=0.5)

    @pytest.mark.parametrize("default", [-1.5, 1.5])
    def test_default_outside_range_raises(self, default):
        with pytest.raises(ValueError, match=r"'g'.*default .* outside"):
            GenerativeFactor("g", -1.0, 1.0, "m", default=default)

    def test_width_and_default_value(self):
        factor = GenerativeFactor("g", -1.0, 3.0, "m")
        assert factor.width == 4.0
        assert factor.default_value == 1.0
        assert GenerativeFactor("g", -1.0, 3.0, "m", default=-0.5).default_value == -0.5

    def test_paper_ranges(self):
        gravity, force = CARTPOLE.factors
        assert (gravity.low, gravity.high) == pytest.approx((0.98, 19.6))
        assert (force.low, force.high) == (5.0, 15.0)
        assert (gravity.default_value, force.default_value) == (9.8, 10.0)
        assert NAVIGATION2D.factor_names == ("x_goal", "y_goal")
        assert [(f.low, f.high) for f in NAVIGATION2D.factors] == [(-2.0, 2.0), (0.0, 2.0)]


class TestTaskFamily:
    def test_duplicate_or_missing_factor_names_raise(self):
        g = GenerativeFactor("g", 0.0, 1.0, "m")
        with pytest.raises(ValueError, match=r"unique"):
            TaskFamily("dup", (g, g))
        with pytest.raises(ValueError, match=r"unique"):
            TaskFamily("empty", ())

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_low_high_and_names(self, family):
        assert family.num_factors == len(family.factors) == 2
        assert family.low().shape == family.high().shape == (family.num_factors,)
        assert torch.equal(family.low(), torch.tensor([f.low for f in family.factors]))
        assert torch.equal(family.high(), torch.tensor([f.high for f in family.factors]))
        assert (family.low() < family.high()).all()

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_validate_returns_float32_bk(self, family):
        factors = ((family.low() + family.high()) / 2).double().expand(5, -1)
        out = family.validate(factors.tolist())
        assert out.dtype == torch.float32
        assert out.shape == (5, family.num_factors)
        assert torch.equal(out, factors.float())

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("shape", [(2,), (3, 3), (3, 1), (1, 2, 2), ()])
    def test_validate_wrong_shape_raises(self, family, shape):
        with pytest.raises(ValueError, match=r"shape \[B, 2\]"):
            family.validate(torch.zeros(shape))

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_validate_batch_mismatch_raises(self, family):
        factors = family.low().expand(3, -1)
        assert family.validate(factors, batch_size=3).shape == (3, 2)
        with pytest.raises(ValueError, match=r"3 tasks but the env batch size is 4"):
            family.validate(factors, batch_size=4)

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("k", [0, 1])
    @pytest.mark.parametrize("value", [math.nan, math.inf, -math.inf])
    def test_validate_non_finite_raises(self, family, k, value):
        factors = family.low().expand(3, -1).clone()
        factors[1, k] = value
        name = family.factors[k].name
        with pytest.raises(ValueError, match=rf"factor '{name}' is not finite in row 1"):
            family.validate(factors)
        with pytest.raises(ValueError, match=rf"factor '{name}' is not finite"):
            family.validate(factors, allow_extrapolation=True)

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("k", [0, 1])
    @pytest.mark.parametrize("side", ["below", "above"])
    def test_validate_outside_range(self, family, k, side):
        factor = family.factors[k]
        factors = ((family.low() + family.high()) / 2).expand(4, -1).clone()
        # Outside the meta-training range but inside the physical range.
        factors[2, k] = factor.low - 0.01 * factor.width if side == "below" else factor.high + 0.5
        with pytest.raises(ValueError, match=rf"'{factor.name}' = .* \(row 2\) is outside.*"):
            family.validate(factors)
        with pytest.raises(ValueError, match=r"allow_extrapolation=True"):
            family.validate(factors)
        out = family.validate(factors, allow_extrapolation=True)
        assert torch.equal(out, factors)
        # Outside the physical range: rejected even for extrapolation.
        factors[2, k] = factor.physical_low - 1.0 if side == "below" else factor.physical_high + 1.0
        with pytest.raises(ValueError, match=rf"'{factor.name}'.*outside the physically valid"):
            family.validate(factors, allow_extrapolation=True)

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_validate_accepts_range_ends(self, family):
        ends = torch.stack([family.low(), family.high()])
        assert torch.equal(family.validate(ends), ends)

    @settings(max_examples=40, deadline=None)
    @given(data=st.data())
    def test_validate_property(self, data):
        family = data.draw(st.sampled_from(FAMILIES))
        rows = data.draw(st.integers(1, 4))
        values = [
            [data.draw(st.floats(f.low, f.high)) for f in family.factors] for _ in range(rows)
        ]
        out = family.validate(values)
        assert out.shape == (rows, 2)
        assert torch.equal(out, torch.tensor(values, dtype=torch.float32))
        k = data.draw(st.integers(0, 1))
        factor = family.factors[k]
        excess = data.draw(st.floats(1e-3, 10.0))
        values[0][k] = factor.high + excess * factor.width
        with pytest.raises(ValueError, match=factor.name):
            family.validate(values)


class TestGrid:
    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("points", [[1, 1], [2, 3], [4, 2], [5, 1], [1, 7]])
    def test_counts_and_values(self, family, points):
        tasks = family.grid(points)
        assert len(tasks) == points[0] * points[1]
        assert tasks.factors.shape == (len(tasks), 2)
        assert torch.equal(tasks.task_ids, torch.arange(len(tasks)))
        assert tasks.split == "train"
        assert not tasks.allow_extrapolation
        # Every combination exactly once.
        assert len(torch.unique(tasks.factors, dim=0)) == len(tasks)
        for k, (factor, n) in enumerate(zip(family.factors, points, strict=True)):
            values = torch.unique(tasks.factors[:, k])
            assert len(values) == n
            if n == 1:
                assert values.item() == pytest.approx((factor.low + factor.high) / 2)
            else:
                assert values[0].item() == pytest.approx(factor.low)
                assert values[-1].item() == pytest.approx(factor.high)
                expected = torch.linspace(factor.low, factor.high, n)
                torch.testing.assert_close(values, expected)
                steps = values.diff()
                torch.testing.assert_close(steps, torch.full_like(steps, factor.width / (n - 1)))

    def test_navigation_grid_example(self):
        tasks = NAVIGATION2D.grid([3, 2])
        expected = torch.tensor(
            [[-2.0, 0.0], [-2.0, 2.0], [0.0, 0.0], [0.0, 2.0], [2.0, 0.0], [2.0, 2.0]]
        )
        assert torch.equal(tasks.factors, expected)

    @pytest.mark.parametrize("points", [[2], [2, 2, 2], [0, 2], [2, -1]])
    def test_bad_counts_raise(self, points):
        with pytest.raises(ValueError, match=r"points_per_factor needs 2 positive counts"):
            NAVIGATION2D.grid(points)


class TestSampleUniform:
    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_inside_ranges_and_spread(self, family):
        tasks = family.sample_uniform(2000, seed=3)
        assert tasks.factors.shape == (2000, 2)
        assert tasks.seed == 3
        assert tasks.split == "train"
        assert (tasks.factors >= family.low()).all()
        assert (tasks.factors <= family.high()).all()
        width = family.high() - family.low()
        # 2000 uniform draws come within 1% of both ends of every range.
        assert (tasks.factors.min(0).values < family.low() + 0.01 * width).all()
        assert (tasks.factors.max(0).values > family.high() - 0.01 * width).all()

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_seeding(self, family):
        a = family.sample_uniform(8, seed=11)
        b = family.sample_uniform(8, seed=11)
        c = family.sample_uniform(8, seed=12)
        _assert_same_taskset(a, b)
        assert not torch.equal(a.factors, c.factors)

    def test_split_name(self):
        assert CARTPOLE.sample_uniform(3, seed=0, split="probe").split == "probe"


class TestMakeSplits:
    @pytest.mark.parametrize(
        ("arguments", "message"),
        [
            ({"num_train": 0}, "num_train must be a positive integer (1 or more), got 0"),
            ({"num_train": 2.5}, "num_train must be a positive integer (1 or more), got 2.5"),
            (
                {"train_grid": [4, 2], "num_interpolation": -1},
                "num_interpolation must be a non-negative integer (0 or more), got -1",
            ),
            (
                {"train_grid": [4, 2], "num_extrapolation": -1},
                "num_extrapolation must be a non-negative integer (0 or more), got -1",
            ),
        ],
    )
    def test_a_bad_count_is_named_with_what_is_allowed(self, arguments, message):
        with pytest.raises(ValueError, match=re.escape(message)):
            make_splits(NAVIGATION2D, **arguments)

    def test_empty_held_out_sets_are_allowed(self):
        splits = make_splits(NAVIGATION2D, num_train=1, num_interpolation=0, num_extrapolation=0)
        assert (len(splits.train), len(splits.interpolation), len(splits.extrapolation)) == (
            1,
            0,
            0,
        )

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("config", SPLIT_CONFIGS)
    @pytest.mark.parametrize("seed", [0, 7])
    def test_sizes_names_and_ids(self, family, config, seed):
        splits = make_splits(family, seed=seed, **config)
        n_train = (
            config["num_train"]
            if "num_train" in config
            else config["train_grid"][0] * config["train_grid"][1]
        )
        assert len(splits.train) == n_train
        assert len(splits.interpolation) == config.get("num_interpolation", 16)
        assert len(splits.extrapolation) == config.get("num_extrapolation", 16)
        assert (splits.train.split, splits.interpolation.split, splits.extrapolation.split) == (
            "train",
            "interpolation",
            "extrapolation",
        )
        assert not splits.train.allow_extrapolation
        assert not splits.interpolation.allow_extrapolation
        assert splits.extrapolation.allow_extrapolation
        ids = torch.cat(
            [s.task_ids for s in (splits.train, splits.interpolation, splits.extrapolation)]
        )
        assert len(torch.unique(ids)) == len(ids)
        assert all(
            s.seed == seed for s in (splits.train, splits.interpolation, splits.extrapolation)
        )

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("config", SPLIT_CONFIGS)
    @pytest.mark.parametrize("seed", [0, 7])
    def test_interpolation_between_training_values(self, family, config, seed):
        splits = make_splits(family, seed=seed, **config)
        train, interp = splits.train.factors, splits.interpolation.factors
        for k in range(family.num_factors):
            values = torch.unique(train[:, k])  # sorted
            column = interp[:, k]
            assert (column > values[0]).all()
            assert (column < values[-1]).all()
            # Strictly between two neighbouring training values: never on one.
            upper = torch.searchsorted(values, column.contiguous(), right=True)
            assert (upper >= 1).all()
            assert (upper < len(values)).all()
            assert (values[upper - 1] < column).all()
            assert (column < values[upper]).all()
            assert not torch.isin(column, values).any()

    def test_interpolation_fraction_between_neighbours(self):
        # Grid steps along x_goal are 4/3; the fraction along the step lies in [0.1, 0.9].
        splits = make_splits(NAVIGATION2D, train_grid=[4, 2], num_interpolation=200, seed=1)
        values = torch.unique(splits.train.factors[:, 0])
        column = splits.interpolation.factors[:, 0]
        upper = torch.searchsorted(values, column.contiguous(), right=True)
        lam = (column - values[upper - 1]) / (values[upper] - values[upper - 1])
        assert (lam >= 0.1 - 1e-5).all()
        assert (lam <= 0.9 + 1e-5).all()
        # Every pair of neighbours is used.
        assert set(upper.tolist()) == {1, 2, 3}

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    def test_single_point_factor_held(self, family):
        splits = make_splits(family, train_grid=[3, 1], seed=0)
        middle = (family.factors[1].low + family.factors[1].high) / 2
        assert torch.equal(
            splits.interpolation.factors[:, 1], torch.full((16,), middle, dtype=torch.float32)
        )

    @pytest.mark.parametrize("family", [*FAMILIES, _tight_family()], ids=[*FAMILY_IDS, "tight"])
    @pytest.mark.parametrize("config", SPLIT_CONFIGS)
    @pytest.mark.parametrize("seed", [0, 7])
    @pytest.mark.parametrize("margin", [0.25, 0.6])
    def test_extrapolation_outside_training_inside_physical(self, family, config, seed, margin):
        splits = make_splits(family, seed=seed, extrapolation_margin=margin, **config)
        extra = splits.extrapolation.factors
        low, high = family.low(), family.high()
        physical_low = torch.tensor([f.physical_low for f in family.factors])
        physical_high = torch.tensor([f.physical_high for f in family.factors])
        outside = (extra < low) | (extra > high)
        # Exactly one factor per task leaves the training range ...
        assert torch.equal(outside.sum(-1), torch.ones(len(extra), dtype=torch.int64))
        # ... and every factor stays physically valid.
        assert (extra >= physical_low).all()
        assert (extra <= physical_high).all()

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("margin", [0.25, 0.5])
    def test_extrapolation_distance(self, family, margin):
        splits = make_splits(
            family, train_grid=[3, 3], num_extrapolation=200, extrapolation_margin=margin, seed=4
        )
        extra = splits.extrapolation.factors
        width = family.high() - family.low()
        excess = (family.low() - extra).clamp_min(0) + (extra - family.high()).clamp_min(0)
        # One factor per task is outside, by 5% to `margin` of its range's width.
        fraction = (excess / width).max(-1).values
        assert (fraction >= 0.05 - 1e-5).all()
        assert (fraction <= margin + 1e-5).all()

    def test_extrapolation_tight_physical_ranges(self):
        family = _tight_family()
        splits = make_splits(family, train_grid=[2, 2], num_extrapolation=100, seed=0)
        extra = splits.extrapolation.factors
        a, b = extra[:, 0], extra[:, 1]
        # Factor a: both sides have 0.01 of room, less than the 5% minimum: half the room is used.
        a_out = (a < 0) | (a > 1)
        torch.testing.assert_close(
            torch.minimum((a[a_out] - 1).abs(), a[a_out].abs()),
            torch.full((int(a_out.sum()),), 0.005),
        )
        # Factor b: no room below, so it always leaves the range above.
        b_out = (b < 0) | (b > 1)
        assert b_out.any()
        assert (b[b_out] > 1).all()
        assert a_out.any()

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("config", SPLIT_CONFIGS)
    def test_seeding(self, family, config):
        a = make_splits(family, seed=5, **config)
        b = make_splits(family, seed=5, **config)
        c = make_splits(family, seed=6, **config)
        for name in ("train", "interpolation", "extrapolation"):
            _assert_same_taskset(getattr(a, name), getattr(b, name))
        assert not torch.equal(a.interpolation.factors, c.interpolation.factors)
        assert not torch.equal(a.extrapolation.factors, c.extrapolation.factors)
        if "num_train" in config:
            assert not torch.equal(a.train.factors, c.train.factors)
        else:
            assert torch.equal(a.train.factors, c.train.factors)

    def test_documented_example(self):
        splits = make_splits(NAVIGATION2D, train_grid=[4, 2], seed=0)
        assert (len(splits.train), len(splits.interpolation), len(splits.extrapolation)) == (
            8,
            16,
            16,
        )
        assert torch.equal(splits.interpolation.task_ids, torch.arange(8, 24))
        assert torch.equal(splits.extrapolation.task_ids, torch.arange(24, 40))

    @pytest.mark.parametrize(
        "kwargs", [{}, {"train_grid": [2, 2], "num_train": 4}], ids=["neither", "both"]
    )
    def test_train_spec_exactly_one(self, kwargs):
        with pytest.raises(ValueError, match=r"exactly one of train_grid"):
            make_splits(NAVIGATION2D, **kwargs)

    @pytest.mark.parametrize("margin", [0.05, 0.0, -1.0])
    def test_bad_margin_raises(self, margin):
        with pytest.raises(ValueError, match=r"extrapolation_margin must exceed 0.05"):
            make_splits(NAVIGATION2D, train_grid=[2, 2], extrapolation_margin=margin)


class TestTaskSet:
    @pytest.mark.parametrize(
        ("factors", "message"),
        [
            (
                [[9.8, "heavy"]],
                "cartpole: factor 'force_mag' must be a number, got 'heavy' (row 0)",
            ),
            ([[9.8, 10.0], [None, 10.0]], "factor 'gravity' must be a number, got None (row 1)"),
            ([["9.8", "10"]], "factor 'gravity' must be a number, got '9.8' (row 0)"),
            ([9.8, "x"], "factors must be numbers, got 'x' at index [1]"),
        ],
    )
    def test_a_factor_that_is_not_a_number_is_named(self, factors, message):
        # A string once failed inside torch: "too many dimensions 'str'".
        with pytest.raises(ValueError, match=re.escape(message)):
            TaskSet(CARTPOLE, factors)

    def test_default_and_custom_ids(self):
        factors = NAVIGATION2D.grid([2, 2]).factors
        assert torch.equal(TaskSet(NAVIGATION2D, factors).task_ids, torch.arange(4))
        ids = torch.tensor([7, 3, 9, 1])
        tasks = TaskSet(NAVIGATION2D, factors, task_ids=ids)
        assert torch.equal(tasks.task_ids, ids)
        assert tasks.task_ids.dtype == torch.int64
        assert tasks.split == "custom"

    @pytest.mark.parametrize("ids", [[0, 0, 1, 2], [0, 1, 2], [[0, 1, 2, 3]]])
    def test_bad_ids_raise(self, ids):
        with pytest.raises(ValueError, match=r"task_ids must be 4 unique integers"):
            TaskSet(NAVIGATION2D, NAVIGATION2D.grid([2, 2]).factors, task_ids=torch.tensor(ids))

    def test_validates_factors(self):
        with pytest.raises(ValueError, match=r"'y_goal' = -1 m .* is outside"):
            TaskSet(NAVIGATION2D, torch.tensor([[0.0, -1.0]]))
        tasks = TaskSet(NAVIGATION2D, torch.tensor([[0.0, -1.0]]), allow_extrapolation=True)
        assert tasks.factors.tolist() == [[0.0, -1.0]]
        with pytest.raises(ValueError, match=r"'y_goal'.*physically valid"):
            TaskSet(NAVIGATION2D, torch.tensor([[0.0, -5.0]]), allow_extrapolation=True)
        with pytest.raises(ValueError, match=r"shape"):
            TaskSet(NAVIGATION2D, torch.zeros(3))

    @pytest.mark.parametrize(
        ("index", "expected"),
        [
            (2, [2]),
            (slice(1, 3), [1, 2]),
            (torch.tensor([3, 0]), [3, 0]),
            ([True, False] * 2, [0, 2]),
        ],
    )
    def test_getitem_keeps_metadata(self, index, expected):
        splits = make_splits(NAVIGATION2D, train_grid=[2, 2], num_extrapolation=4, seed=3)
        tasks = splits.extrapolation
        sub = tasks[index]
        assert torch.equal(sub.factors, tasks.factors[expected])
        assert torch.equal(sub.task_ids, tasks.task_ids[expected])
        assert sub.split == "extrapolation"
        assert sub.allow_extrapolation
        assert sub.seed == 3

    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("split", ["train", "interpolation", "extrapolation"])
    def test_dict_round_trip(self, family, split):
        tasks = getattr(make_splits(family, num_train=6, seed=9), split)
        data = tasks.to_dict()
        assert data["family"] == family.name
        assert data["factor_names"] == list(family.factor_names)
        _assert_same_taskset(TaskSet.from_dict(data), tasks)
        _assert_same_taskset(TaskSet.from_dict(json.loads(json.dumps(data))), tasks)
        _assert_same_taskset(TaskSet.from_dict(data, family=family), tasks)

    def test_dict_round_trip_unseeded(self):
        tasks = CARTPOLE.grid([3, 2], split="probe")
        data = json.loads(json.dumps(tasks.to_dict()))
        assert data["seed"] is None
        _assert_same_taskset(TaskSet.from_dict(data), tasks)

    def test_from_dict_minimal(self):
        tasks = TaskSet.from_dict({"family": "navigation2d", "factors": [[0.5, 1.0]]})
        assert tasks.factors.tolist() == [[0.5, 1.0]]
        assert tasks.task_ids.tolist() == [0]
        assert (tasks.split, tasks.allow_extrapolation, tasks.seed) == ("custom", False, None)

    def test_from_dict_wrong_factor_names_raises(self):
        data = NAVIGATION2D.grid([2, 2]).to_dict()
        data["factor_names"] = ["y_goal", "x_goal"]
        with pytest.raises(ValueError, match=r"written for factors \['y_goal', 'x_goal'\]"):
            TaskSet.from_dict(data)
        data = CARTPOLE.grid([2, 2]).to_dict()
        with pytest.raises(ValueError, match=r"family 'navigation2d' has"):
            TaskSet.from_dict(data, family=NAVIGATION2D)

    @pytest.mark.parametrize("key", ["family", "factors"])
    def test_from_dict_missing_key_raises(self, key):
        data = NAVIGATION2D.grid([2, 2]).to_dict()
        del data[key]
        with pytest.raises(KeyError, match=rf"lacks.*{key}"):
            TaskSet.from_dict(data)

    def test_from_dict_unknown_family_raises(self):
        data = NAVIGATION2D.grid([2, 2]).to_dict()
        data["family"] = "mujoco_ant"
        with pytest.raises(KeyError, match=r"unknown task family 'mujoco_ant'"):
            TaskSet.from_dict(data)

    def test_from_dict_revalidates(self):
        data = NAVIGATION2D.grid([2, 2]).to_dict()
        data["factors"][0][0] = 3.0
        with pytest.raises(ValueError, match=r"'x_goal' = 3"):
            TaskSet.from_dict(data)
        data["allow_extrapolation"] = True
        assert TaskSet.from_dict(data).factors[0, 0].item() == 3.0

    def test_table(self):
        tasks = TaskSet(CARTPOLE, torch.tensor([[9.8, 10.0], [1.5, 5.0]]), task_ids=[4, 12])
        lines = tasks.table().splitlines()
        assert len(lines) == 3
        assert lines[0].split() == ["task_id", "gravity", "[m/s^2]", "force_mag", "[N]"]
        assert lines[1].split() == ["4", "9.800", "10.000"]
        assert lines[2].split() == ["12", "1.500", "5.000"]


class TestTaskSplits:
    @pytest.mark.parametrize("family", FAMILIES, ids=FAMILY_IDS)
    @pytest.mark.parametrize("config", SPLIT_CONFIGS)
    def test_dict_round_trip(self, family, config):
        splits = make_splits(family, seed=2, **config)
        data = splits.to_dict()
        assert set(data) == {"train", "interpolation", "extrapolation"}
        for restored in (
            TaskSplits.from_dict(data),
            TaskSplits.from_dict(json.loads(json.dumps(data))),
        ):
            for name in ("train", "interpolation", "extrapolation"):
                _assert_same_taskset(getattr(restored, name), getattr(splits, name))

    @pytest.mark.parametrize("missing", ["train", "interpolation", "extrapolation"])
    def test_from_dict_missing_split_raises(self, missing):
        data = make_splits(NAVIGATION2D, train_grid=[2, 2], seed=0).to_dict()
        del data[missing]
        with pytest.raises(KeyError, match=rf"lacks.*{missing}"):
            TaskSplits.from_dict(data)

    def test_from_dict_wrong_factor_names_raises(self):
        data = make_splits(CARTPOLE, train_grid=[2, 2], seed=0).to_dict()
        data["extrapolation"]["factor_names"] = ["gravity", "mass"]
        with pytest.raises(ValueError, match=r"written for factors"):
            TaskSplits.from_dict(data)
