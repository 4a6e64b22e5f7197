"""The data-efficiency table: crossings, the threshold, ratios, the markdown and the figure."""

from __future__ import annotations

import math
import re

import matplotlib.pyplot as plt
import pytest

from metadreamer_rl.evaluation.comparison import (
    data_efficiency,
    first_crossing,
    plot_comparison,
    render_data_efficiency,
    threshold_return,
)
from metadreamer_rl.evaluation.statistics import mean_curve
from metadreamer_rl.experiments.comparison import (
    comparison_reference,
    comparison_runs,
    method_names,
    parse_method,
    parse_overrides,
)
from metadreamer_rl.reports import main, render_markdown


def _curve(points: list[tuple[float, float]]) -> list[dict[str, float]]:
    return [
        {"iteration": i, "real_frames": x, "interpolation_return": y}
        for i, (x, y) in enumerate(points)
    ]


# Returns rise from -160 (random about -165) towards each method's final value.
CURVES = {
    "PEARL-R8": {
        0: _curve([(1_000, -160), (10_000, -120), (20_000, -100)]),
        1: _curve([(1_000, -160), (10_000, -140), (20_000, -110)]),
    },
    "MAML-R8": {0: _curve([(0, -160), (100_000, -130)]), 1: _curve([(0, -160), (100_000, -140)])},
    "MetaDreamer-R8I8": {
        0: _curve([(3_000, -150), (5_000, -110), (9_000, -105)]),
        1: _curve([(3_000, -150), (5_000, -130), (9_000, -125)]),
    },
}
RANDOM = -165.0


class TestFirstCrossing:
    def test_first_point_at_or_above_the_threshold(self):
        curve = _curve([(1, -200), (2, -150), (3, -120), (4, -160)])
        assert first_crossing(curve, -150) == 2
        assert first_crossing(curve, -120) == 3
        assert first_crossing(curve, -100) is None


class TestThreshold:
    def test_fraction_of_the_way_from_random_to_the_best_baseline_final(self):
        threshold, best = threshold_return(
            CURVES, RANDOM, fraction=0.8, baselines=("PEARL-R8", "MAML-R8")
        )
        assert best == "PEARL-R8"  # final mean -105 beats MAML's -135
        assert threshold == pytest.approx(-165 + 0.8 * (-105 + 165))

    def test_bad_fraction_and_missing_baselines_are_named(self):
        with pytest.raises(ValueError, match="fraction"):
            threshold_return(CURVES, RANDOM, fraction=1.5, baselines=("PEARL-R8",))
        with pytest.raises(ValueError, match="no baseline"):
            threshold_return(CURVES, RANDOM, fraction=0.5, baselines=("PEARL-R16",))


class TestDataEfficiency:
    def test_rows_count_the_seeds_that_reach_and_ratio_to_the_reference(self):
        result = data_efficiency(
            CURVES, RANDOM, fraction=0.8, reference="PEARL-R8", baselines=("PEARL-R8", "MAML-R8")
        )
        rows = {row["method"]: row for row in result["rows"]}
        # Threshold -117: both PEARL seeds first reach it at 20k (-100 and -110); MetaDreamer's
        # seed 0 at 5k (-110), its seed 1 never (-125 at best); MAML never.
        assert result["threshold"] == pytest.approx(-117.0)
        assert rows["PEARL-R8"]["reached"] == 2
        assert rows["PEARL-R8"]["transitions"] == 20_000
        assert rows["MetaDreamer-R8I8"]["reached"] == 1
        assert rows["MetaDreamer-R8I8"]["transitions"] == 5_000
        assert rows["MetaDreamer-R8I8"]["ratio_to_reference"] == pytest.approx(0.25)
        assert rows["MAML-R8"]["transitions"] is None
        assert rows["MAML-R8"]["ratio_to_reference"] is None
        assert rows["MAML-R8"]["final_return"] == pytest.approx(-135)
        assert rows["MAML-R8"]["final_transitions"] == 100_000

    def test_a_reference_that_never_reaches_bounds_the_ratio_by_its_budget(self):
        slow = {**CURVES, "PEARL-R8": {0: _curve([(1_000, -160), (40_000, -150)])}}
        result = data_efficiency(slow, RANDOM, fraction=0.8, baselines=("PEARL-R8", "MAML-R8"))
        rows = {row["method"]: row for row in result["rows"]}
        # Threshold from MAML's final -135: -141; PEARL (-150 after 40k) never reaches it.
        assert result["threshold_from"] == "MAML-R8"
        assert rows["PEARL-R8"]["reached"] == 0
        assert rows["MetaDreamer-R8I8"]["transitions"] == 5_000
        assert rows["MetaDreamer-R8I8"]["ratio_to_reference"] is None
        assert rows["MetaDreamer-R8I8"]["ratio_bound"] == pytest.approx(5_000 / 40_000)
        assert rows["MAML-R8"]["ratio_bound"] == pytest.approx(100_000 / 40_000)
        text = "\n".join(render_data_efficiency(result))
        assert "| MetaDreamer-R8I8 | 2 / 2 | 5,000 ± 0 | < 0.125 |" in text
        reached = data_efficiency(CURVES, RANDOM, baselines=("PEARL-R8", "MAML-R8"))
        assert all(row["ratio_bound"] is None for row in reached["rows"])

    def test_no_threshold_where_no_baseline_beats_random(self):
        # Baselines that end below random (-165): a threshold between the two would lie below
        # random, where any method "reaches" it by chance.
        worse = {
            "PEARL-R8": {0: _curve([(1_000, -160), (40_000, -180)])},
            "MetaDreamer-R8I8": {0: _curve([(3_000, -150), (9_000, -166)])},
        }
        result = data_efficiency(worse, RANDOM, baselines=("PEARL-R8",))
        assert result["threshold"] is None
        assert result["baseline_final"] == -180.0
        for row in result["rows"]:
            assert (row["reached"], row["transitions"]) == (0, None)
            assert (row["ratio_to_reference"], row["ratio_bound"]) == (None, None)
        text = "\n".join(render_data_efficiency(result))
        assert "No threshold: the best baseline, PEARL-R8, ends at -180.0, not above random" in text
        assert "| MetaDreamer-R8I8 | 0 / 1 | not reached | - | -166.0 |" in text
        fig = plot_comparison(worse, result["threshold"], title="test")
        assert "threshold" not in fig.axes[0].get_legend_handles_labels()[1]
        plt.close(fig)

    def test_the_references_plateau_is_its_mean_curves_best_and_last_half_range(self):
        result = data_efficiency(CURVES, RANDOM, baselines=("PEARL-R8", "MAML-R8"))
        # PEARL's mean curve: -160 at 1k, -130 at 10k, -105 at 20k; the last half starts at 10k.
        assert result["reference_plateau"] == {
            "best": -105.0,
            "best_at": 20_000.0,
            "from_transitions": 10_000.0,
            "low": -130.0,
            "high": -105.0,
        }
        text = "\n".join(render_data_efficiency(result))
        assert (
            "PEARL-R8's own curve (mean over seeds): best -105.0 at 20,000 real transitions; "
            "over the second half of its budget (from 10,000 real transitions) it stays within "
            "-130.0 to -105.0." in text
        )
        absent = data_efficiency(CURVES, RANDOM, reference="PEARL-R16", baselines=("MAML-R8",))
        assert absent["reference_plateau"] is None
        stored = {k: v for k, v in result.items() if k != "reference_plateau"}
        assert "own curve" not in "\n".join(render_data_efficiency(stored))

    def test_markdown_names_the_threshold_and_unreached_methods(self):
        result = data_efficiency(CURVES, RANDOM, baselines=("PEARL-R8", "MAML-R8"))
        text = "\n".join(render_data_efficiency(result))
        assert "ratio to PEARL-R8" in text
        assert "| MAML-R8 | 0 / 2 | not reached | - |" in text
        assert "PEARL-R8 final" in text

    def test_references_and_episode_lengths_where_runs_logged_them(self):
        with_lengths = {
            name: {
                seed: [{**row, "interpolation_length": 20.0 * (seed + 1)} for row in curve]
                for seed, curve in runs.items()
            }
            for name, runs in CURVES.items()
        }
        result = data_efficiency(with_lengths, RANDOM, baselines=("PEARL-R8", "MAML-R8"))
        assert {row["final_length"] for row in result["rows"]} == {30.0}  # mean of 20 and 40
        result["references"] = {
            "random_return": RANDOM,
            "random_length": 21.0,
            "fall_return": -44.8,
            "fall_length": 6.0,
        }
        text = "\n".join(render_data_efficiency(result))
        assert "uniformly random actions -165.0 (21 steps per episode)" in text
        assert "fastest fall -44.8 (6 steps per episode)" in text
        assert "| steps per episode at the end |" in text
        assert "| 30 |" in text
        assert "episode_metrics" not in text  # no method has a family's own metrics
        result["rows"][0]["episode_metrics"] = {"velocity_error": 0.4321, "settled_share": None}
        text = "\n".join(render_data_efficiency(result))
        assert "| method | settled_share | velocity_error |" in text
        assert f"| {result['rows'][0]['method']} | - | 0.432 |" in text
        # PEARL's training-task columns: a table of their final values, mean over seeds.
        diagnosed = {
            seed: [{**row, "train_stored_return": -10.0 * (seed + 1)} for row in curve]
            for seed, curve in CURVES["PEARL-R8"].items()
        }
        result = data_efficiency({**CURVES, "PEARL-R8": diagnosed}, RANDOM)
        text = "\n".join(render_data_efficiency(result))
        assert "| method | train_stored_return |" in text
        assert "| PEARL-R8 | -15 |" in text
        assert "| MAML-R8 | -" not in text.split("train_stored_return")[1]
        # Curves without lengths (written before they were logged): no such column.
        plain = "\n".join(render_data_efficiency(data_efficiency(CURVES, RANDOM)))
        assert "steps per episode" not in plain
        assert "References" not in plain

    def test_methods_against_the_oracle_where_the_comparison_has_one(self):
        oracle = {
            0: _curve([(1_000, -150), (20_000, -20)]),
            1: _curve([(1_000, -150), (20_000, -30)]),
        }
        result = data_efficiency({**CURVES, "MetaDreamer-oracle_ref": oracle}, RANDOM)
        text = "\n".join(render_data_efficiency(result))
        assert "Against MetaDreamer-oracle_ref's final return, -25.0" in text
        # PEARL-R8 ends at -105: (-105 + 165) / (-25 + 165) of the gap, 320% short of -25.
        assert f"| PEARL-R8 | {100 * 60 / 140:.1f}% | 320.0% |" in text
        assert "| MetaDreamer-oracle_ref | " not in text.split("shortfall")[1]
        assert "shortfall" not in "\n".join(render_data_efficiency(data_efficiency(CURVES, RANDOM)))

    def test_report_renders_the_section_with_its_command(self):
        result = data_efficiency(CURVES, RANDOM, baselines=("PEARL-R8", "MAML-R8"))
        lower = data_efficiency(CURVES, RANDOM, fraction=0.5, baselines=("PEARL-R8", "MAML-R8"))
        text = render_markdown(
            [],
            {"compare": "python -m metadreamer_rl.reports compare"},
            comparison={"navigation2d": {"efficiency": result, "more_efficiency": [lower]}},
        )
        assert "With threshold fraction 0.5:" in text
        assert "## Data efficiency" in text
        assert "Command: `python -m metadreamer_rl.reports compare`" in text
        own = {"navigation2d": {"efficiency": result, "command": "its own command"}}
        assert "Command: `its own command`" in render_markdown([], {}, comparison=own)
        assert "figures/navigation2d__comparison.png" in text


class TestCurvesAndFigure:
    def test_mean_curve_over_seeds(self):
        points = mean_curve(CURVES["MetaDreamer-R8I8"].values())
        assert [p[0] for p in points] == [3_000, 5_000, 9_000]
        assert points[1][1] == pytest.approx(-120)
        assert points[1][2] == pytest.approx(math.sqrt(200))

    def test_figure_has_one_line_per_method_and_the_threshold(self):
        fig = plot_comparison(CURVES, -117.0, title="test")
        labels = fig.axes[0].get_legend_handles_labels()[1]
        assert set(labels) == {*CURVES, "threshold"}
        assert fig.axes[0].get_xscale() == "log"
        plt.close(fig)


class TestMethodNames:
    @pytest.mark.parametrize(
        ("name", "parsed"),
        [
            ("PEARL-R16", ("pearl", "R16")),
            ("MetaDreamer-R8IR8", ("metadreamer", "R8IR8")),
            ("MAML-R8", ("maml", "R8")),
        ],
    )
    def test_names_split_into_method_and_variant(self, name, parsed):
        assert parse_method(name) == parsed

    @pytest.mark.parametrize("name", ["SAC-R8", "PEARL", "pearl-R8"])
    def test_bad_names_are_named(self, name):
        with pytest.raises(ValueError, match=name):
            parse_method(name)


class TestOverrides:
    def test_items_nest_by_method_and_field_with_json_values(self):
        parsed = parse_overrides(
            ["pearl.algo.iterations=256", "pearl.eval_every=10", "maml.algo.note=fast"]
        )
        assert parsed == {
            "pearl": {"algo": {"iterations": 256}, "eval_every": 10},
            "maml": {"algo": {"note": "fast"}},
        }

    @pytest.mark.parametrize(
        "item", ["pearl.algo.iterations", "sac.algo.lr=1", "pearl=3", "pearl..lr=1"]
    )
    def test_malformed_items_are_named(self, item):
        with pytest.raises(ValueError, match=re.escape(item)):
            parse_overrides([item])

    def test_the_overrides_reach_the_run_configs(self, tmp_path):
        overrides = parse_overrides(["pearl.algo.iterations=256"])
        (run,) = comparison_runs(["navigation2d"], ["PEARL-R8"], [0], tmp_path, overrides)
        assert run.config.algo["iterations"] == 256
        assert run.config.algo_config().iterations == 256
        assert run.config.algo["reward_scale"] == 100.0  # the family's defaults kept

    def test_the_command_rejects_an_unknown_method_listing_the_known_ones(self, capsys):
        with pytest.raises(SystemExit):
            main(["compare", "--methods", "PEARL-R8", "SAC-R8"])
        error = capsys.readouterr().err
        assert "invalid choice: 'SAC-R8'" in error
        assert all(name in error for name in method_names())

    def test_the_reference_is_pearl_r8_or_the_first_method_and_must_be_compared(self, capsys):
        assert comparison_reference(["MAML-R8", "PEARL-R8"]) == "PEARL-R8"
        assert comparison_reference(["PEARL-Rref", "MetaDreamer-oracle_ref"]) == "PEARL-Rref"
        assert comparison_reference(["PEARL-R8", "MAML-R8"], "MAML-R8") == "MAML-R8"
        with pytest.raises(SystemExit):
            main(["compare", "--methods", "PEARL-R8", "--reference", "MAML-R8"])
        assert "reference 'MAML-R8' is not among the methods" in capsys.readouterr().err

    def test_the_command_rejects_a_bad_item_before_any_run(self, capsys):
        with pytest.raises(SystemExit):
            main(["compare", "--set", "pearl.iterations"])
        assert "pearl.iterations" in capsys.readouterr().err
