"""The report command: markdown from records, and `table1` runs that write docs/results.*."""

from __future__ import annotations

import json
import math

import pytest

from metadreamer_rl.evaluation import report
from metadreamer_rl.evaluation.report import METRICS, main, render_markdown

COMMAND = "python -m metadreamer_rl.evaluation.report table1 --seeds 2"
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


class TestTable1Command:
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
        assert first["commands"] == {
            "table1": "python -m metadreamer_rl.evaluation.report " + " ".join(argv)
        }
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
        monkeypatch.setattr(report, "run_table1", lambda args: (new, {}))
        main([*ARGV, "--runs", str(tmp_path / "runs")])
        results = json.loads((tmp_path / "docs" / "results.json").read_text())
        assert results["records"] == old + new
        assert results["commands"]["other"] == "x"
        assert "| cartpole | 2 |" in (tmp_path / "docs" / "results.md").read_text()
