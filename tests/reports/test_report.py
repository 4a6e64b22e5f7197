"""The report command: markdown from records; `table1` and `policy` write docs/results.*."""

from __future__ import annotations

import argparse
import contextlib
import csv
import json
import math
from collections import defaultdict
from pathlib import Path

import matplotlib.pyplot as plt
import pytest

from metadreamer_rl.algorithms import EncoderDecoderConfig
from metadreamer_rl.experiments import (
    METADREAMER_VARIANTS,
    EncoderDecoderRunConfig,
    MetaDreamerRunConfig,
)
from metadreamer_rl.experiments.metadreamer import CURVE_FIELDS
from metadreamer_rl.families.highway_merge import outcomes
from metadreamer_rl.families.highway_merge.analysis import PROFILES_FILE
from metadreamer_rl.reports import METRICS, cli, decoder_tables, main, render_markdown, store
from metadreamer_rl.reports import policy as policy_section
from metadreamer_rl.reports import runs as report_runs
from metadreamer_rl.reports import table1 as table1_section
from metadreamer_rl.reports.paper import ABLATIONS

COMMAND = "python -m metadreamer_rl.reports table1 --seeds 2"
# Synthetic values: (family, variant) -> metric -> one value per seed (0, 1).
VALUES = {
    ("navigation2d", "metadreamer"): {
        "disentanglement_score": (0.9, 0.95),
        "intra_cluster_variance": (0.2, 0.4),
        "reconstruction_error": (0.1, 0.3),
        "sfi_error": (1.0, 2.0),
        "sci_error": (0.5, 0.5),
    },
    ("cartpole", "metadreamer"): {
        "disentanglement_score": (0.8, 0.6),
        "intra_cluster_variance": (0.1, 0.1),
        "reconstruction_error": (0.05, 0.15),
        "sfi_error": (3.0, 1.0),
        "sci_error": (None, None),
    },
    ("navigation2d", "beta1"): {
        "disentanglement_score": (0.5, 0.7),
        "intra_cluster_variance": (1.0, 3.0),
        "reconstruction_error": (0.2, 0.2),
        "sfi_error": (0.4, 0.6),
        "sci_error": (1.0, None),
    },
    ("navigation2d", "no_physics"): dict.fromkeys(METRICS, (0.25, 0.75)),
}


def _records() -> list[dict]:
    return [
        {
            "table": "table1" if variant == "metadreamer" else "ablation",
            "family": family,
            "variant": variant,
            "seed": seed,
            "metric": metric,
            "value": value,
        }
        for (family, variant), metrics in VALUES.items()
        for metric, values in metrics.items()
        for seed, value in enumerate(values)
    ]


def _row(markdown: str, first_cell: str) -> list[str]:
    rows = [line for line in markdown.splitlines() if line.startswith(f"| {first_cell} |")]
    assert len(rows) == 1, (first_cell, rows)
    return [cell.strip() for cell in rows[0].strip("|").split("|")]


@pytest.fixture
def markdown(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)  # docs/figures is read relative to the working directory
    return render_markdown(_records(), {"table1": COMMAND})


class TestRenderMarkdown:
    def test_names_the_command_and_the_sections(self, markdown):
        assert markdown.startswith("# Results\n")
        assert "## Encoder-generative model (paper Table 1)" in markdown
        assert "## Ablations on Navigation-2D" in markdown
        assert markdown.count(f"Command: `{COMMAND}`") == 2
        assert "## Figures" not in markdown
        header = "| family | seeds | " + " | ".join(METRICS) + " |"
        assert header in markdown

    def test_cells_are_mean_and_sample_std_over_seeds(self, markdown):
        # disentanglement (0.9, 0.95): mean 0.925, std sqrt(2 * 0.025**2 / 1) = 0.0354
        assert _row(markdown, "navigation2d") == [
            "navigation2d",
            "2",
            "92.5 ± 3.5%",
            "0.300 ± 0.141",
            "0.200 ± 0.141",
            "1.500 ± 0.707",
            "0.500 ± 0.000",
        ]

    def test_a_metric_without_values_is_a_dash(self, markdown):
        row = _row(markdown, "cartpole")
        assert row[2] == "70.0 ± 14.1%"
        assert row[-1] == "-"

    def test_a_single_finite_value_has_zero_std(self, markdown):
        assert _row(markdown, "beta1")[-1] == "1.000 ± 0.000"

    def test_disentanglement_is_a_percentage_and_the_rest_are_not(self, markdown):
        for first_cell in ("navigation2d", "cartpole", "no_physics"):
            row = _row(markdown, first_cell)
            assert row[2].endswith("%")
            assert not any(cell.endswith("%") for cell in row[3:])

    def test_shows_the_paper_rows(self, markdown):
        nav = _row(markdown, "navigation2d (paper)")
        expected = ["98.4 ± 0.5%", "0.270 ± 0.150", "0.110 ± 0.060", "0.130 ± 0.050"]
        assert nav[2:] == [*expected, "0.360 ± 0.140"]
        cartpole = _row(markdown, "cartpole (paper)")
        assert cartpole[2] == "96.3 ± 0.7%"
        assert cartpole[5] == "-"  # the paper reports no SFI error on CartPole
        beta1 = _row(markdown, "beta1 (paper, mean)")
        assert beta1[2:] == ["43.1%", "1.910", "0.053", "0.270", "1.680"]

    def test_per_factor_and_family_metrics_are_listed_only_where_recorded(
        self, tmp_path, monkeypatch
    ):
        monkeypatch.chdir(tmp_path)
        extra = [
            {**r, "metric": name, "value": value + r["seed"]}
            for r in _records()
            if r["family"] == "navigation2d" and r["metric"] == "sci_error"
            for name, value in (("sfi_error/x_goal", 0.5), ("family/rear_acc_error", 1.0))
        ]
        lines = render_markdown(_records() + extra, {"table1": COMMAND}).splitlines()
        assert "- navigation2d: x_goal 1.000 ± 0.707" in lines
        assert "- cartpole: " in lines  # every family has an SFI line, empty without records
        own = lines.index("The families' own metrics (their `encoder_decoder_metrics` hooks):")
        assert lines[own + 2] == "- navigation2d: rear_acc_error 1.500 ± 0.707"
        assert not any(line.startswith("- cartpole") for line in lines[own:])

    def test_without_family_metrics_there_is_no_such_list(self, markdown):
        assert "own metrics" not in markdown

    def test_ablation_table_lists_only_variants_with_runs_in_paper_order(self, markdown):
        ablation = markdown.split("## Ablations")[1]
        rows = [line.split("|")[1].strip() for line in ablation.splitlines() if "| 2 |" in line]
        assert rows == ["metadreamer", "beta1", "no_physics"]
        assert "mlp_encoder" not in ablation

    def test_without_ablation_records_there_is_no_ablation_section(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        records = [r for r in _records() if r["table"] == "table1"]
        text = render_markdown(records, {})
        assert "## Ablations" not in text
        assert "| navigation2d | 2 |" in text
        assert "Command: ``" in text

    def test_lists_the_figures(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        (tmp_path / "docs" / "figures").mkdir(parents=True)
        (tmp_path / "docs" / "figures" / "navigation2d__metadreamer__a.png").write_bytes(b"")
        text = render_markdown(_records(), {"table1": COMMAND})
        assert "## Figures (seed 0)" in text
        assert "![navigation2d__metadreamer__a](figures/navigation2d__metadreamer__a.png)" in text


ARGV = ["table1", "--families", "navigation2d", "--seeds", "1", "--steps", "10"]
ARGV += ["--no-ablations", "--jobs", "1"]


class TestRefusedArguments:
    """Counts below 1 are refused by argparse, naming the option, before any run or write."""

    @pytest.mark.parametrize(
        ("argv", "option", "value"),
        [
            (["table1", "--seeds", "0"], "--seeds", "0"),
            (["table1", "--seeds", "-2"], "--seeds", "-2"),
            (["table1", "--jobs", "0"], "--jobs", "0"),
            (["table1", "--steps", "0"], "--steps", "0"),
            (["policy", "--seeds", "0"], "--seeds", "0"),
            (["policy", "--jobs", "0"], "--jobs", "0"),
            (["compare", "--seeds", "0"], "--seeds", "0"),
            (["compare", "--jobs", "0"], "--jobs", "0"),
            (["compare", "--jobs", "two"], "--jobs", "two"),
            (["outcomes", "--starts", "0"], "--starts", "0"),
            (["outcomes", "--information-starts", "0"], "--information-starts", "0"),
        ],
    )
    def test_a_count_below_one_is_named(self, tmp_path, monkeypatch, capsys, argv, option, value):
        # `table1 --seeds 0` once exited 0 and wrote empty docs/results.md and .json.
        monkeypatch.chdir(tmp_path)
        with pytest.raises(SystemExit) as stop:
            main(argv)
        assert stop.value.code == 2
        expected = f"argument {option}: must be a positive integer (1 or more), got '{value}'"
        assert expected in capsys.readouterr().err
        assert not (tmp_path / "docs").exists()

    def test_a_command_that_produced_nothing_writes_nothing(self, tmp_path, monkeypatch, capsys):
        monkeypatch.chdir(tmp_path)
        monkeypatch.setattr(cli, "run_table1", lambda args: ([], {}))
        with pytest.raises(SystemExit) as stop:
            main(ARGV)
        assert stop.value.code == 2
        assert "table1 produced no results; docs was left as it was" in capsys.readouterr().err
        assert not (tmp_path / "docs").exists()


class TestTable1Command:
    def test_out_writes_everything_into_that_folder(self, tmp_path, monkeypatch):
        # reports used to write ./docs/results.* whatever the caller wanted.
        monkeypatch.chdir(tmp_path)
        out = tmp_path / "study" / "results"
        main([*ARGV, "--runs", str(tmp_path / "runs"), "--out", str(out)])
        assert not (tmp_path / "docs").exists()
        assert json.loads((out / "results.json").read_text())["records"]
        assert f"Generated from `{out / 'results.json'}`" in (out / "results.md").read_text()
        assert list((out / "figures").glob("navigation2d__metadreamer__*.png"))
        assert Path("docs") / "results.json" == store.RESULTS_JSON  # restored after the command

    def test_writes_results_and_reuses_finished_runs(self, tmp_path, monkeypatch, capfd):
        monkeypatch.chdir(tmp_path)
        argv = [*ARGV, "--runs", str(tmp_path / "runs")]
        run_dir = tmp_path / "runs" / "navigation2d__metadreamer__0"
        main(argv)
        assert "running navigation2d__metadreamer__0" in capfd.readouterr().out
        first = json.loads((tmp_path / "docs" / "results.json").read_text())
        markdown = (tmp_path / "docs" / "results.md").read_text()
        written = {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()}
        main(argv)
        assert "running" not in capfd.readouterr().out
        assert {p.name: p.stat().st_mtime_ns for p in run_dir.iterdir() if p.is_file()} == written

        assert (run_dir / "metrics.json").is_file()
        config = json.loads((run_dir / "config.json").read_text())
        assert config["num_steps"] == 10
        assert config["logger"] == "csv"
        command = "python -m metadreamer_rl.reports " + " ".join(argv)
        assert first["commands"] == {"table1": command, "table1:navigation2d": command}
        records = first["records"]
        keys = [(r["table"], r["family"], r["variant"], r["seed"], r["metric"]) for r in records]
        assert len(keys) == len(set(keys))  # one record per metric
        assert {(r["table"], r["family"], r["variant"], r["seed"]) for r in records} == {
            ("table1", "navigation2d", "metadreamer", 0)
        }
        by_metric = {r["metric"]: r["value"] for r in records}
        assert set(METRICS) <= set(by_metric)
        metrics = json.loads((run_dir / "metrics.json").read_text())
        assert by_metric == {k: v for k, v in metrics.items() if k in by_metric}
        assert math.isfinite(by_metric["disentanglement_score"])

        assert f"Command: `{first['commands']['table1']}`" in markdown
        cell = f"{100 * by_metric['disentanglement_score']:.1f} ± 0.0%"
        assert _row(markdown, "navigation2d")[2] == cell
        assert (
            tmp_path / "docs" / "figures" / "navigation2d__metadreamer__reward_sweeps.png"
        ).is_file()
        assert "figures/navigation2d__metadreamer__latents_vs_factors.png" in markdown

        assert json.loads((tmp_path / "docs" / "results.json").read_text()) == first
        assert (tmp_path / "docs" / "results.md").read_text() == markdown
        # the settings line is rendered from the stored run config
        assert "- navigation2d: 32 uniform meta-training tasks" in markdown
        assert "navigation2d__metadreamer__0" in first["configs"]

    def test_keeps_the_records_of_other_families(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        (tmp_path / "docs").mkdir()
        old = [r for r in _records() if r["family"] == "cartpole"]
        stale = [{**r, "family": "navigation2d"} for r in old]
        (tmp_path / "docs" / "results.json").write_text(
            json.dumps({"commands": {"other": "x"}, "records": old + stale})
        )
        new = [{**r, "family": "navigation2d", "value": 0.0} for r in old]
        monkeypatch.setattr(cli, "run_table1", lambda args: (new, {}))
        main([*ARGV, "--runs", str(tmp_path / "runs")])
        results = json.loads((tmp_path / "docs" / "results.json").read_text())
        assert results["records"] == old + new
        assert results["commands"]["other"] == "x"
        assert "| cartpole | 2 |" in (tmp_path / "docs" / "results.md").read_text()

    def test_each_family_keeps_the_command_that_ran_it(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        (tmp_path / "docs").mkdir()
        old = [r for r in _records() if r["family"] == "navigation2d"]
        (tmp_path / "docs" / "results.json").write_text(
            json.dumps({"commands": {"table1": COMMAND}, "records": old})
        )
        new = [{**r, "family": "cartpole"} for r in _records() if r["family"] == "cartpole"]
        monkeypatch.setattr(cli, "run_table1", lambda args: (new, {}))
        argv = ["table1", "--families", "cartpole", "--runs", str(tmp_path / "runs")]
        main(argv)
        commands = json.loads((tmp_path / "docs" / "results.json").read_text())["commands"]
        command = "python -m metadreamer_rl.reports " + " ".join(argv)
        assert commands["table1:navigation2d"] == COMMAND
        assert commands["table1:cartpole"] == command
        markdown = (tmp_path / "docs" / "results.md").read_text()
        assert f"- cartpole: `{command}`" in markdown
        assert f"- navigation2d: `{COMMAND}`" in markdown

    def test_highway_v0_runs_its_figure_models_at_seed_0(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        ran = []

        def finished(config_class, job):
            config_dict, _ = job
            ran.append((config_dict["variant"], config_dict["seed"]))
            return {"disentanglement_score": 1.0}

        monkeypatch.setattr(report_runs, "finished", finished)
        args = argparse.Namespace(
            families=["highway_merge_v0", "highway_merge_v1"],
            seeds=2,
            ablations=True,
            steps=None,
            jobs=1,
            engine="process",
            ray_address=None,
            runs=str(tmp_path / "runs"),
        )
        records, _ = table1_section.run_table1(args)
        assert ran == [
            ("metadreamer", 0),
            ("metadreamer", 1),
            ("beta1", 0),
            ("no_physics", 0),
            ("metadreamer", 0),
            ("metadreamer", 1),
        ]
        tables = {(r["family"], r["variant"]): r["table"] for r in records}
        assert tables[("highway_merge_v0", "beta1")] == "ablation"
        assert tables[("highway_merge_v1", "metadreamer")] == "table1"

    def test_profiles_figure_combines_the_three_models(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        profile = {
            "ego_acc": [-1.5, 1.5],
            "p": [-1.0, 1.0],
            "true": [[1.5, -1.5], [-1.5, 1.5]],
            "real": [[1.0, -1.0], [-1.0, 1.0]],
            "p_between": [0.0],
            "imagined": [[0.0, 0.0]],
        }
        run_dirs = {}
        for variant in ("metadreamer", "no_physics"):
            run_dir = tmp_path / "runs" / f"highway_merge_v0__{variant}__0"
            run_dir.mkdir(parents=True)
            (run_dir / PROFILES_FILE).write_text(json.dumps(profile))
            run_dirs[run_dir.name] = run_dir
        path = table1_section.write_profiles_figure(run_dirs)
        assert path == store.FIGURES / table1_section.PROFILES_FIGURE
        assert path.is_file()
        assert table1_section.write_profiles_figure({}) is None
        records = [
            {**r, "family": "highway_merge_v0", "seed": 0}
            for r in _records()
            if r["family"] == "navigation2d" and r["seed"] == 0
        ]
        markdown = render_markdown(records, {"table1": COMMAND})
        assert "## Highway-Merging-v0: rear-vehicle acceleration" in markdown
        assert f"figures/{table1_section.PROFILES_FIGURE}" in markdown
        assert _row(markdown, "MetaDreamer")[2] == "90.0%"
        assert _row(markdown, "no physics")[1] == "1"
        # the combined figure is not listed again with the seed-0 figures
        assert markdown.count(table1_section.PROFILES_FIGURE) == 1
        # no paper row for a family the paper's Table 1 does not report
        assert "highway_merge_v0 (paper)" not in markdown
        assert "dashed between neighbours" not in markdown  # no profiles records

        configs = {
            f"highway_merge_v0__{v}__0": EncoderDecoderRunConfig.for_family(
                "highway_merge_v0", variant=v
            ).to_dict()
            for v in ("metadreamer", "no_physics")
        }
        agreement = table1_section._profile_records(run_dirs, configs)
        assert {(r["table"], r["variant"]) for r in agreement} == {
            ("profiles", "metadreamer"),
            ("profiles", "no_physics"),
        }
        markdown = render_markdown(records + agreement, {"table1": COMMAND})
        # real curves 1 against true 1.5: 0.5; the midpoint 0 against p_mid * a_ego = 0: 0
        assert "| MetaDreamer | 0.500 | 0.000 | 100% |" in markdown
        assert "| no physics | 0.500 | 0.000 | 100% |" in markdown


# ---- the policy section ----------------------------------------------------------------------
POLICY_COMMAND = "python -m metadreamer_rl.reports policy --seeds 2"
# Seed s of a metric is mean - 10 (s = 0) or mean + 10 (s = 1): sample std 14.142.
POLICY_BASE = {
    ("navigation2d", "R8"): -210.0,
    ("navigation2d", "R8I8"): -155.0,
    ("navigation2d", "R8IR8"): -180.0,
    ("navigation2d", "R16"): -170.0,
    ("navigation2d", "oracle"): -100.0,
    ("navigation2d", "R8x"): -200.0,
    ("navigation2d", "R16x"): -160.0,
    ("navigation2d", "R8I8x"): -130.0,
    ("navigation2d", "R8IR8x"): -170.0,
    ("cartpole", "R8I8"): 150.0,
}
POLICY_OFFSET = {
    "interpolation/post_adaptation_return": 0.0,
    "interpolation/first_episode_return": -50.0,
    "interpolation/prior_return": -100.0,
    "interpolation/random_return": -150.0,
    "extrapolation/post_adaptation_return": -20.0,
    "extrapolation/prior_return": -120.0,
    "extrapolation/random_return": -170.0,
}
# Mean over seeds of the interpolation return at iterations 0, 5, 10 (1000, 2000, 3000 real
# transitions); seed s is mean - 5 (s = 0) or mean + 5 (s = 1).
POLICY_CURVES = {
    ("navigation2d", "R8"): (-300.0, -240.0, -200.0),
    ("navigation2d", "R8I8"): (-290.0, -220.0, -180.0),
    ("navigation2d", "R8IR8"): (-280.0, -200.0, -190.0),  # reaches R8's final at 2000
    ("navigation2d", "R16"): (-280.0, -210.0, -170.0),
    ("navigation2d", "oracle"): (-150.0, -120.0, -100.0),
    ("navigation2d", "R8x"): (-300.0, -230.0, -190.0),
    ("navigation2d", "R16x"): (-280.0, -200.0, -160.0),
    ("navigation2d", "R8I8x"): (-290.0, -190.0, -130.0),
    ("navigation2d", "R8IR8x"): (-280.0, -190.0, -170.0),  # reaches R8x's final at 2000
    ("cartpole", "R8I8"): (50.0, 100.0, 140.0),
}


def _policy_value(family: str, variant: str, seed: int, metric: str) -> float:
    if metric == "real_frames":
        return 4000
    if metric == "train_seconds":
        return 100.0 + 20.0 * seed
    return POLICY_BASE[(family, variant)] + POLICY_OFFSET[metric] + (20.0 * seed - 10.0)


# The curve columns a fake trainer (without latent_quality, PEARL's diagnostics or episode
# lengths) leaves empty.
EMPTY_FOR_FAKES = (
    "interpolation_length",
    "readout_error",
    "readout_error_mean",
    "latent_gap",
    "train_stored_return",
    "train_adapted_return",
    "train_task_identification",
    "interpolation_prior_context_return",
)


def _curve_rows(means: tuple[float, ...], seed: int) -> list[dict]:
    return [
        {
            "iteration": 5 * i,
            "real_frames": 1000 * (i + 1),
            "updates": 250 * 5 * i,
            "interpolation_return": mean + (10.0 * seed - 5.0),
            "interpolation_first_episode": mean - 30.0,
            "prior_return": mean - 60.0,
            **dict.fromkeys(EMPTY_FOR_FAKES),
        }
        for i, mean in enumerate(means)
    ]


def _policy_records() -> list[dict]:
    return [
        {
            "table": "policy",
            "family": family,
            "variant": variant,
            "seed": seed,
            "metric": name,
            "value": _policy_value(family, variant, seed, name),
        }
        for family, variant in POLICY_BASE
        for seed in (0, 1)
        for name, _, _ in policy_section.POLICY_METRICS
    ]


def _policy_curves(curves: dict | None = None) -> dict[str, list[dict]]:
    return {
        f"{family}__{variant}__{seed}": _curve_rows(means, seed)
        for (family, variant), means in (curves or POLICY_CURVES).items()
        for seed in (0, 1)
    }


def _section(markdown: str, family: str) -> str:
    policy = markdown.split("## Meta-policy")[1]
    return policy.split(f"### {family}\n")[1].split("### ")[0]


@pytest.fixture
def policy_markdown(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    commands = {"table1": COMMAND, "policy": POLICY_COMMAND}
    return render_markdown(_records() + _policy_records(), commands, {}, _policy_curves())


class TestRenderPolicy:
    def test_names_the_command_and_keeps_the_table1_sections_unchanged(
        self, policy_markdown, tmp_path
    ):
        assert policy_markdown.count("## Meta-policy: adaptation to held-out tasks") == 1
        # Under each family (neither names its own "policy:<family>" command here).
        assert policy_markdown.count(f"Command: `{POLICY_COMMAND}`") == 2
        table1_only = render_markdown(_records(), {"table1": COMMAND})
        assert policy_markdown.startswith(table1_only)
        assert policy_markdown.index("### cartpole") < policy_markdown.index("### navigation2d")

    def test_a_row_per_variant_is_mean_and_std_over_seeds(self, policy_markdown):
        nav = _section(policy_markdown, "navigation2d")
        header = (
            "| policy | seeds | interpolation: post-adaptation | interpolation: first episode | "
            "extrapolation: post-adaptation | real transitions | train time [s] |"
        )
        assert header in nav
        returns = nav.split("Fraction of the gap")[0]  # the return table, before the gap one
        assert _row(returns, "R8") == [
            "R8",
            "2",
            "-210.0 ± 14.1",
            "-260.0 ± 14.1",
            "-230.0 ± 14.1",
            "4000 ± 0",
            "110 ± 14",
        ]
        assert _row(returns, "R8I8")[2:5] == ["-155.0 ± 14.1", "-205.0 ± 14.1", "-175.0 ± 14.1"]
        assert _row(returns, "oracle SAC (true factors)")[2] == "-100.0 ± 14.1"
        assert "| oracle |" not in nav
        rows = [line.split("|")[1].strip() for line in returns.splitlines() if "| 2 |" in line]
        variants = ["R8", "R16", "R8IR8", "R8I8", "R8x", "R16x", "R8IR8x", "R8I8x"]
        assert rows[:9] == [*variants, "oracle SAC (true factors)"]

    def test_baseline_rows_come_from_the_same_runs(self, policy_markdown):
        nav = _section(policy_markdown, "navigation2d")
        assert _row(nav, "prior z = 0 (R8I8 runs)") == [
            "prior z = 0 (R8I8 runs)",
            "2",
            "-255.0 ± 14.1",
            "-",
            "-275.0 ± 14.1",
            "-",
            "-",
        ]
        assert _row(nav, "prior z = 0 (R8 runs)")[2:5] == ["-310.0 ± 14.1", "-", "-330.0 ± 14.1"]
        random = _row(nav, "uniformly random actions (R8I8 runs)")
        assert random[2:5] == ["-305.0 ± 14.1", "-", "-325.0 ± 14.1"]

    def test_no_fall_rows_or_length_table_without_a_fall_reference(self, policy_markdown):
        assert "| fastest fall" not in policy_markdown
        assert "steps |" not in policy_markdown
        assert "The family's own metrics" not in policy_markdown

    def test_a_family_with_a_fall_reference_shows_it_and_episode_lengths(self, tmp_path):
        def record(variant: str, seed: int, metric: str, value: float) -> dict:
            where = {"table": "policy", "family": "cartpole", "variant": variant, "seed": seed}
            return where | {"metric": metric, "value": value}

        extra = [
            record("R8I8", seed, metric, value + seed)
            for seed in (0, 1)
            for metric, value in (
                ("interpolation/fall_return", -44.0),
                ("extrapolation/fall_return", -50.0),
                ("interpolation/fall_length", 6.0),
                ("interpolation/random_length", 21.0),
                ("interpolation/post_adaptation_length", 900.0),
                ("extrapolation/post_adaptation_length", 700.0),
                ("interpolation/episode/success_rate", 0.25),
            )
        ]
        with contextlib.chdir(tmp_path):
            text = render_markdown(_policy_records() + extra, {}, {}, _policy_curves())
        cartpole = _section(text, "cartpole")
        fall = _row(cartpole, "fastest fall: a constant action (R8I8 runs)")
        assert fall[2:5] == ["-43.5 ± 0.7", "-", "-49.5 ± 0.7"]
        steps = cartpole.split("Mean episode length")[1].split("The family's own metrics")[0]
        assert _row(steps, "R8I8") == ["R8I8", "900.5 ± 0.7", "700.5 ± 0.7"]
        assert _row(steps, "fastest fall (R8I8 runs)") == [
            "fastest fall (R8I8 runs)",
            "6.5 ± 0.7",
            "-",
        ]
        assert _row(steps, "uniformly random actions (R8I8 runs)")[1] == "21.5 ± 0.7"
        own = cartpole.split("The family's own metrics")[1]
        assert "| policy | interpolation/success_rate | extrapolation/success_rate |" in own
        assert _row(own, "R8I8") == ["R8I8", "0.750 ± 0.707", "-"]

    def test_gap_closed_per_seed_against_the_oracle_of_that_seed(self, policy_markdown):
        gap = _section(policy_markdown, "navigation2d").split("Fraction of the gap")[1]
        # R8I8x, seed 0: (-140 - -290) / (-110 - -290); seed 1: (-120 - -270) / (-90 - -270).
        assert "| R8I8x | 2 | 83.3 ± 0.0% | 83.3 ± 0.0% |" in gap
        assert "| R8 | 2 | 57.7 ± 0.0% | 57.7 ± 0.0% |" in gap
        assert "| oracle |" not in gap

    def test_curve_comparisons_within_each_protocol(self, policy_markdown):
        nav = _section(policy_markdown, "navigation2d")
        assert "| R8I8x final − R8x final | +60.0 |" in nav
        reach = "to reach R8x's final return |"
        assert f"| real transitions for R8IR8x (n = 2) {reach} 2000 |" in nav

    def test_curve_comparisons(self, policy_markdown):
        nav = _section(policy_markdown, "navigation2d")
        assert "| R8 final (n = 2) | -200.0 at 3000 real transitions |" in nav
        assert "| R8I8 final (n = 2) | -180.0 at 3000 real transitions |" in nav
        assert "| R8I8 final − R8 final | +20.0 |" in nav
        reach = "to reach R8's final return |"
        assert f"| real transitions for R8IR8 (n = 2) {reach} 2000 |" in nav
        assert f"| real transitions for R8 (n = 2) {reach} 3000 |" in nav

    def test_a_variant_that_never_reaches_r8s_final_return(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        curves = {**POLICY_CURVES, ("navigation2d", "R8IR8"): (-280.0, -210.0, -205.0)}
        text = render_markdown(_policy_records(), {}, {}, _policy_curves(curves))
        nav = _section(text, "navigation2d")
        assert (
            "| real transitions for R8IR8 (n = 2) to reach R8's final return | not reached |" in nav
        )

    def test_curve_means_use_the_points_every_seed_has(self):
        curves = _policy_curves()
        curves["navigation2d__R8__1"] = curves["navigation2d__R8__1"][:2]  # seed 1 stopped early
        by_variant = policy_section.policy_curves(_policy_records(), curves)["navigation2d"]
        assert by_variant["R8"][0] == 2
        assert by_variant["R8"][1] == [
            (1000.0, -300.0, pytest.approx(math.sqrt(50))),
            (2000.0, -240.0, pytest.approx(math.sqrt(50))),
        ]

    def test_a_family_without_r8_has_no_comparisons(self, policy_markdown):
        cartpole = _section(policy_markdown, "cartpole")
        assert _row(cartpole, "R8I8")[2] == "150.0 ± 14.1"
        assert "prior z = 0 (R8I8 runs)" in cartpole
        assert "R8 runs" not in cartpole
        assert "| quantity | value |" not in cartpole

    def test_settings_come_from_the_seed0_config_and_curve(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        configs = {"navigation2d__R8__0": {"eval_every": 5, "device": "cpu"}}
        text = render_markdown(_policy_records(), {}, configs, _policy_curves())
        nav = _section(text, "navigation2d")
        assert "Settings (seed 0): 10 meta-training iterations after pretraining, 2500 SAC" in nav
        assert "a learning-curve point every 5 iterations; device cpu." in nav

    def test_only_sections_with_records_are_rendered(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        text = render_markdown(_policy_records(), {"policy": POLICY_COMMAND}, {}, {})
        assert "## Encoder-generative model" not in text
        assert "## Ablations" not in text
        assert "## Meta-policy" in text
        assert "| quantity | value |" not in text  # no curves, no comparisons
        assert "## Meta-policy" not in render_markdown(_records(), {"table1": COMMAND})

    def test_figures_show_each_variant_and_the_oracle_as_a_dashed_line(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        drawn = {}
        draw = lambda fig, path: drawn.setdefault(path, fig)  # noqa: E731
        monkeypatch.setattr(policy_section, "save_figure", draw)
        policy_section.write_policy_figures(_policy_records(), _policy_curves())
        for fig in drawn.values():
            plt.close(fig)  # its artists stay readable
        nav = drawn[store.FIGURES / "navigation2d__policy_learning_curves.png"].axes[0]
        labels = [line.get_label() for line in nav.get_lines()]
        variants = ["R8", "R16", "R8IR8", "R8I8", "R8x", "R16x", "R8IR8x", "R8I8x"]
        assert labels == [*variants, "oracle SAC (true factors), final"]
        assert nav.get_lines()[0].get_xydata().tolist() == [
            [1000.0, -300.0],
            [2000.0, -240.0],
            [3000.0, -200.0],
        ]
        assert nav.get_lines()[-1].get_linestyle() == "--"
        assert list(nav.get_lines()[-1].get_ydata()) == [-100.0, -100.0]
        assert len(nav.collections) == len(variants)  # the std bands
        cartpole = drawn[store.FIGURES / "cartpole__policy_learning_curves.png"].axes[0]
        assert [line.get_label() for line in cartpole.get_lines()] == ["R8I8"]

    def test_the_figures_are_shown_in_the_policy_section(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        paths = policy_section.write_policy_figures(_policy_records(), _policy_curves())
        assert sorted(p.name for p in paths) == [
            "cartpole__policy_learning_curves.png",
            "navigation2d__policy_learning_curves.png",
        ]
        assert all(p.read_bytes()[:4] == b"\x89PNG" for p in paths)
        text = render_markdown(_records() + _policy_records(), {}, {}, _policy_curves())
        name = "navigation2d__policy_learning_curves"
        link = f"![{name}](figures/{name}.png)"
        assert link in _section(text, "navigation2d")
        assert text.count(link) == 1
        assert "## Figures (seed 0)" not in text  # the policy figures are in their section


def test_the_settings_line_names_the_boolean_model_options_set_away_from_default():
    assert table1_section._switched(EncoderDecoderConfig()) == ""
    changed = EncoderDecoderConfig(context_features=True, reward_trains_latent=False)
    assert table1_section._switched(changed) == ", context_features on, reward_trains_latent off"
    assert table1_section._switched(EncoderDecoderConfig(physics=False)) == ""  # its own entry


def test_run_names_of_the_two_commands_do_not_collide():
    # results.json keys both commands' configs by run name
    assert set(METADREAMER_VARIANTS).isdisjoint(ABLATIONS)


class FakeRuns:
    """Stands in for `run_metadreamer`: writes a finished run's files, trains nothing."""

    def __init__(self):
        self.calls = []

    def __call__(self, config, run_dir, *, progress=True):
        self.calls.append(config.run_name())
        run_dir = Path(run_dir)
        run_dir.mkdir(parents=True, exist_ok=True)
        family, variant, seed = config.family, config.variant, config.seed
        metrics = {"family": family, "variant": variant, "seed": seed, "iterations": 10}
        for split in ("interpolation", "extrapolation"):
            metrics[split] = {
                key: _policy_value(family, variant, seed, name)
                for name, part, key in policy_section.POLICY_METRICS
                if part == split
            }
            metrics[split]["per_task"] = []
        metrics["real_frames"] = _policy_value(family, variant, seed, "real_frames")
        metrics["train_seconds"] = _policy_value(family, variant, seed, "train_seconds")
        means = POLICY_CURVES.get((family, variant), (0.0, 1.0, 2.0))
        with (run_dir / "learning_curve.csv").open("w", newline="") as handle:
            writer = csv.DictWriter(handle, fieldnames=CURVE_FIELDS)
            writer.writeheader()
            writer.writerows(_curve_rows(means, seed))
        (run_dir / "config.json").write_text(json.dumps(config.to_dict()))
        (run_dir / "resolved_config.json").write_text(json.dumps(config.resolved_configs()))
        (run_dir / "metrics.json").write_text(json.dumps(metrics))
        return metrics


@pytest.fixture
def fake_runs(monkeypatch):
    fake = FakeRuns()
    monkeypatch.setattr(policy_section, "run_metadreamer", fake)
    return fake


POLICY_ARGV = ["policy", "--families", "navigation2d", "--seeds", "2"]
POLICY_ARGV += ["--variants", "R8", "R8IR8", "--jobs", "1"]


class TestPolicyCommand:
    def test_runs_records_and_reuses_finished_runs(self, tmp_path, monkeypatch, fake_runs, capfd):
        monkeypatch.chdir(tmp_path)
        argv = [*POLICY_ARGV, "--runs", str(tmp_path / "runs")]
        main(argv)
        names = ["navigation2d__R8__0", "navigation2d__R8__1"]
        names += ["navigation2d__R8IR8__0", "navigation2d__R8IR8__1"]
        assert fake_runs.calls == names
        assert "running navigation2d__R8__0" in capfd.readouterr().out
        for name in names:
            assert (tmp_path / "runs" / "policy" / name / "metrics.json").is_file()
        results = json.loads((tmp_path / "docs" / "results.json").read_text())
        markdown = (tmp_path / "docs" / "results.md").read_text()

        main(argv)  # finished: reused, nothing runs
        assert fake_runs.calls == names
        assert "running" not in capfd.readouterr().out
        assert json.loads((tmp_path / "docs" / "results.json").read_text()) == results
        assert (tmp_path / "docs" / "results.md").read_text() == markdown

        command = "python -m metadreamer_rl.reports " + " ".join(argv)
        assert results["commands"] == {"policy": command, "policy:navigation2d": command}
        records = results["records"]
        keys = [(r["table"], r["family"], r["variant"], r["seed"], r["metric"]) for r in records]
        assert len(keys) == len(set(keys)) == 4 * len(policy_section.POLICY_METRICS)
        for r in records:
            assert r["table"] == "policy"
            assert r["value"] == _policy_value(r["family"], r["variant"], r["seed"], r["metric"])
        assert {r["metric"] for r in records} == {m for m, _, _ in policy_section.POLICY_METRICS}
        assert list(results["curves"]) == names
        rows = results["curves"]["navigation2d__R8__1"]
        assert rows == _curve_rows(POLICY_CURVES[("navigation2d", "R8")], 1)
        assert isinstance(rows[0]["real_frames"], int)
        for name in names:
            family, variant, seed = name.split("__")
            config = MetaDreamerRunConfig.for_family(family, variant=variant, seed=int(seed))
            assert results["configs"][name] == config.to_dict()

        nav = _section(markdown, "navigation2d")
        assert f"Command: `{command}`" in nav
        assert _row(nav, "R8")[2] == "-210.0 ± 14.1"
        assert "| real transitions for R8IR8 (n = 2) to reach R8's final return | 2000 |" in nav
        assert "Settings (seed 0): 10 meta-training iterations" in nav
        assert (
            tmp_path / "docs" / "figures" / "navigation2d__policy_learning_curves.png"
        ).is_file()

    def test_default_variants_per_family(self, tmp_path, monkeypatch, fake_runs):
        monkeypatch.chdir(tmp_path)
        main(["policy", "--seeds", "1", "--jobs", "1", "--runs", str(tmp_path / "runs")])
        assert fake_runs.calls == [
            "navigation2d__R8x__0",
            "navigation2d__R16x__0",
            "navigation2d__R8I8x__0",
            "navigation2d__R8IR8x__0",
            "navigation2d__R8__0",
            "navigation2d__R8I8__0",
            "navigation2d__oracle__0",
            "cartpole__R8I8__0",
        ]
        assert (tmp_path / "runs" / "policy" / "cartpole__R8I8__0" / "config.json").is_file()
        markdown = (tmp_path / "docs" / "results.md").read_text()
        assert "oracle SAC (true factors)" in _section(markdown, "navigation2d")
        assert "### cartpole" in markdown

    def test_the_parser_refuses_unknown_variants(self, tmp_path, monkeypatch, fake_runs):
        monkeypatch.chdir(tmp_path)
        with pytest.raises(SystemExit):
            main(["policy", "--variants", "R99"])
        assert fake_runs.calls == []

    def test_keeps_table1_records_and_replaces_only_the_variants_it_ran(
        self, tmp_path, monkeypatch, fake_runs
    ):
        monkeypatch.chdir(tmp_path)
        (tmp_path / "docs").mkdir()
        config = EncoderDecoderRunConfig.for_family("navigation2d", logger="csv")
        table1 = {config.run_name(): config.to_dict()}
        (tmp_path / "docs" / "results.json").write_text(
            json.dumps({"commands": {"table1": COMMAND}, "records": _records(), "configs": table1})
        )
        runs = ["--runs", str(tmp_path / "runs")]
        main([*POLICY_ARGV, *runs])
        # R8 again with one seed: its seed-1 records and curve go, R8IR8's stay
        main(["policy", "--families", "navigation2d", "--seeds", "1", "--variants", "R8", *runs])
        assert len(fake_runs.calls) == 4  # R8 seed 0 was finished
        results = json.loads((tmp_path / "docs" / "results.json").read_text())
        assert results["records"][: len(_records())] == _records()
        policy = {(r["variant"], r["seed"]) for r in results["records"] if r["table"] == "policy"}
        assert policy == {("R8", 0), ("R8IR8", 0), ("R8IR8", 1)}
        assert set(results["curves"]) == {
            "navigation2d__R8__0",
            "navigation2d__R8IR8__0",
            "navigation2d__R8IR8__1",
        }
        assert set(results["commands"]) == {"table1", "policy", "policy:navigation2d"}
        assert results["commands"]["table1"] == COMMAND
        assert "navigation2d__metadreamer__0" in results["configs"]
        assert "navigation2d__R8__1" in results["configs"]  # configs are only ever added
        markdown = (tmp_path / "docs" / "results.md").read_text()
        assert "- navigation2d: 32 uniform meta-training tasks" in markdown
        assert f"Command: `{COMMAND}`" in markdown
        assert "## Meta-policy" in markdown
        assert _row(_section(markdown, "navigation2d"), "R8")[1] == "1"

    def test_table1_keeps_the_policy_records_and_curves(self, tmp_path, monkeypatch):
        monkeypatch.chdir(tmp_path)
        (tmp_path / "docs").mkdir()
        before = {
            "commands": {"policy": POLICY_COMMAND},
            "records": _policy_records(),
            "curves": _policy_curves(),
        }
        (tmp_path / "docs" / "results.json").write_text(json.dumps(before))
        new = [r for r in _records() if r["table"] == "table1"]
        monkeypatch.setattr(cli, "run_table1", lambda args: (new, {}))
        main([*ARGV, "--runs", str(tmp_path / "runs")])
        results = json.loads((tmp_path / "docs" / "results.json").read_text())
        assert results["records"] == _policy_records() + new
        assert results["curves"] == _policy_curves()
        assert set(results["commands"]) == {"table1", "table1:navigation2d", "policy"}
        markdown = (tmp_path / "docs" / "results.md").read_text()
        assert "## Encoder-generative model" in markdown
        assert "| R8I8 final − R8 final | +20.0 |" in markdown


def test_policy_section_reports_the_latent_quality_of_the_last_curve_point():

    def curve(readout, mean, gap):
        early = {"readout_error": 9.0, "readout_error_mean": 9.0, "latent_gap": 9.0}
        return [early, {"readout_error": readout, "readout_error_mean": mean, "latent_gap": gap}]

    curves = {
        "navigation2d__R8I8__0": curve(0.4, 0.7, 0.2),
        "navigation2d__R8I8__1": curve(0.6, 0.7, 0.4),
        "navigation2d__oracle__0": [{"readout_error": None}],
    }
    lines = policy_section._latent_lines("navigation2d", {"R8I8": [0, 1], "oracle": [0]}, curves)
    rows = [line for line in lines if line.startswith("| R8I8")]
    assert rows == ["| R8I8 | 2 | 0.50 ± 0.14 | 0.70 ± 0.00 | 0.30 ± 0.14 |"]
    assert not any(line.startswith("| oracle") for line in lines)  # it logs no latent
    assert policy_section._latent_lines("navigation2d", {"oracle": [0]}, curves) == []


def test_policy_section_reports_the_decoder_between_tasks_of_the_runs_that_measured_it():
    keys = [key for _, key in decoder_tables.BETWEEN_COLUMNS]
    values = defaultdict(list)
    for scale in (1.0, 3.0):  # two seeds: 1x and 3x 0.1, 0.2, ...
        for i, key in enumerate(keys):
            metric = f"between_tasks/between_{key}"
            values[("polar", "R8I8x", metric)].append(scale * 0.1 * (i + 1))
    for key in keys:  # a run recorded before the policy's states were measured
        if key != "reward_error_policy":
            values[("polar", "R8x", f"between_tasks/between_{key}")].append(0.5)
    variants = {"R8I8x": [0, 1], "R8x": [0], "oracle": [0, 1]}  # the oracle has no decoder
    lines = decoder_tables.between_lines("polar", variants, values)
    rows = [line for line in lines if line.startswith("| ")]
    assert rows[0].startswith("| policy | seeds | reward: interpolated z |")
    assert rows[1] == (
        "| R8I8x | 2 | 0.200 ± 0.141 | 0.400 ± 0.283 | 0.600 ± 0.424 | 0.800 ± 0.566 "
        "| 1.000 ± 0.707 | 1.200 ± 0.849 | 1.400 ± 0.990 |"
    )
    assert rows[2] == "| R8x | 1 | 0.500 ± 0.000 | - |" + " 0.500 ± 0.000 |" * 5
    assert len(rows) == 3
    assert decoder_tables.between_lines("polar", {"oracle": [0]}, values) == []


def test_each_policy_family_names_the_command_that_ran_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    commands = {
        "table1": COMMAND,
        "policy": "the latest",
        "policy:navigation2d": "ran navigation2d",
        "policy:cartpole": "ran cartpole",
    }
    markdown = render_markdown(_records() + _policy_records(), commands, {}, _policy_curves())
    assert "Command: `ran navigation2d`" in _section(markdown, "navigation2d")
    assert "Command: `ran cartpole`" in _section(markdown, "cartpole")
    assert "the latest" not in markdown


def test_commands_recorded_under_the_former_module_name_read_under_the_current_one(tmp_path):
    former = "python -m metadreamer_rl.evaluation.report policy --seeds 2"
    other = "python other.py"
    path = tmp_path / "results.json"
    path.write_text(
        json.dumps(
            {
                "commands": {"policy": former, "x": other},
                "comparison": {"navigation2d": {"command": former}},
            }
        )
    )
    results = store.load_results(path)
    current = "python -m metadreamer_rl.reports policy --seeds 2"
    assert results["commands"] == {"policy": current, "x": other}
    assert results["comparison"]["navigation2d"]["command"] == current
    assert results["records"] == []
    assert results["outcomes"] == {}


def test_outcomes_command_writes_the_outcome_and_information_tables(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(outcomes, "RULES", outcomes.RULES[:3])  # quick: three rules
    argv = ["outcomes", "--families", "highway_merge_v1", "--starts", "2"]
    main([*argv, "--information-starts", "1"])
    results = json.loads((tmp_path / "docs" / "results.json").read_text())
    table = results["outcomes"]["highway_merge_v1"]
    assert (table["starts"], table["information"]["starts"]) == (2, 1)
    assert len(table["information"]["tasks"]) == 16
    markdown = (tmp_path / "docs" / "results.md").read_text()
    assert "### Value of knowing the task" in markdown
    assert f"Command: `python -m metadreamer_rl.reports {' '.join(argv)}" in markdown
