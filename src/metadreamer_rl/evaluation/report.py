"""The report command: runs the paper's tables and writes docs/results.md and docs/results.json.

    python -m metadreamer_rl.evaluation.report table1 --families navigation2d cartpole --seeds 3

Every number in docs/results.md comes from docs/results.json, one record per (table, family,
seed, variant, metric), and each section names the command that produced it. Runs are resumable:
rerunning the command reuses finished runs and resumes interrupted ones.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from collections import defaultdict
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from metadreamer_rl.experiments import EncoderDecoderRunConfig, run_encoder_decoder

__all__ = ["main", "render_markdown"]

DOCS = Path("docs")
RESULTS_JSON = DOCS / "results.json"
RESULTS_MD = DOCS / "results.md"
FIGURES = DOCS / "figures"

# Table 1 of the paper (mean, std), for side-by-side reading; None where it reports none.
PAPER_TABLE1 = {
    "navigation2d": {
        "disentanglement_score": (0.984, 0.005),
        "intra_cluster_variance": (0.27, 0.15),
        "reconstruction_error": (0.11, 0.06),
        "sfi_error": (0.13, 0.05),
        "sci_error": (0.36, 0.14),
    },
    "cartpole": {
        "disentanglement_score": (0.963, 0.007),
        "intra_cluster_variance": (0.31, 0.23),
        "reconstruction_error": (0.13, 0.14),
        "sfi_error": None,
        "sci_error": (0.53, 0.21),
    },
}
# The paper's ablation table (Navigation-2D rows of its appendix), same metrics.
PAPER_ABLATION = {
    "metadreamer": (0.983, 0.36, 0.08, 0.41, 0.47),
    "beta1": (0.431, 1.91, 0.053, 0.27, 1.68),
    "no_physics": (0.922, 0.72, 1.024, 0.73, 0.95),
    "mlp_encoder": (0.943, 0.38, 0.10, 0.62, 0.73),
    "attention_encoder": (0.937, 0.40, 0.09, 0.42, 0.43),
    "no_intra": (0.927, 0.73, 0.08, 0.48, 0.71),
    "no_inter": (0.724, 0.41, 0.24, 0.42, 0.45),
    "no_cluster": (0.680, 0.84, 0.21, 0.51, 0.76),
}
METRICS = (
    "disentanglement_score",
    "intra_cluster_variance",
    "reconstruction_error",
    "sfi_error",
    "sci_error",
)
ABLATIONS = tuple(PAPER_ABLATION)


def _finished(config_dict: dict[str, Any], run_dir: str) -> dict[str, Any] | None:
    """The metrics of a finished run of exactly this config, else None."""
    done, saved = Path(run_dir) / "metrics.json", Path(run_dir) / "config.json"
    if done.exists() and saved.exists() and json.loads(saved.read_text()) == config_dict:
        return json.loads(done.read_text())
    return None


def _run_one(job: tuple[dict[str, Any], str]) -> dict[str, Any]:
    torch.set_num_threads(1)  # one run per core
    config_dict, run_dir = job
    config = EncoderDecoderRunConfig.from_dict(config_dict)
    print(f"running {config.run_name()} in {run_dir}", flush=True)
    return run_encoder_decoder(config, run_dir, progress=False)


def _records(table: str, config: EncoderDecoderRunConfig, metrics: dict[str, Any]) -> list[dict]:
    return [
        {
            "table": table,
            "family": config.family,
            "variant": config.variant,
            "seed": config.seed,
            "metric": name,
            "value": value,
        }
        for name, value in metrics.items()
        if isinstance(value, (int, float)) or value is None
    ]


def run_table1(args: argparse.Namespace) -> tuple[list[dict], dict[str, dict]]:
    """Runs (or reuses) every run of Table 1 and the ablations; returns records and configs."""
    jobs, tables = [], []
    for family in args.families:
        variants = ["metadreamer"]
        if args.ablations and family == "navigation2d":
            variants = list(ABLATIONS)
        for variant in variants:
            for seed in range(args.seeds):
                overrides = {"num_steps": args.steps} if args.steps else {}
                config = EncoderDecoderRunConfig.for_family(
                    family, variant=variant, seed=seed, logger="csv", **overrides
                )
                run_dir = Path(args.runs) / config.run_name()
                jobs.append((asdict(config), str(run_dir)))
                tables.append("table1" if variant == "metadreamer" else "ablation")
    results = [_finished(*job) for job in jobs]
    todo = [job for job, result in zip(jobs, results, strict=True) if result is None]
    if todo:
        with ProcessPoolExecutor(max_workers=args.jobs) as pool:
            fresh = iter(pool.map(_run_one, todo))
        results = [result if result is not None else next(fresh) for result in results]
    records, configs = [], {}
    for (config_dict, run_dir), table, metrics in zip(jobs, tables, results, strict=True):
        config = EncoderDecoderRunConfig.from_dict(config_dict)
        records += _records(table, config, metrics)
        configs[config.run_name()] = config_dict
        if config.seed == 0:
            _copy_figures(Path(run_dir), config)
    return records, configs


def _copy_figures(run_dir: Path, config: EncoderDecoderRunConfig) -> None:
    FIGURES.mkdir(parents=True, exist_ok=True)
    for figure in run_dir.glob("*.png"):
        shutil.copy(figure, FIGURES / f"{config.family}__{config.variant}__{figure.name}")


def _mean_std(values: Sequence[float]) -> tuple[float, float]:
    values = [v for v in values if v is not None and math.isfinite(v)]
    if not values:
        return math.nan, math.nan
    mean = sum(values) / len(values)
    var = sum((v - mean) ** 2 for v in values) / max(len(values) - 1, 1)
    return mean, math.sqrt(var)


def _cell(name: str, mean: float, std: float | None = None) -> str:
    if math.isnan(mean):
        return "-"
    percent = name == "disentanglement_score"
    value = f"{100 * mean:.1f}" if percent else f"{mean:.3f}"
    if std is not None:
        value += f" ± {100 * std:.1f}" if percent else f" ± {std:.3f}"
    return value + ("%" if percent else "")


def _setup_lines(configs: dict[str, dict]) -> list[str]:
    """One line per family: the settings of its seed-0 MetaDreamer run, read from its config."""
    lines = []
    for name, c in sorted(configs.items()):
        if not name.endswith("__metadreamer__0"):
            continue
        model = EncoderDecoderRunConfig.from_dict(c).model_config()
        lines.append(
            f"- {c['family']}: {c['num_train_tasks']} uniform meta-training tasks, "
            f"{c['rollouts_per_task']} '{c['exploration']}' exploration rollouts of a horizon "
            f"each; {c['num_steps']} steps; Z = {model.latent_dim}, L = {model.context_length}, "
            f"encoder {model.encoder}, physics {model.physics}, beta = {model.beta}, "
            f"alpha_T = {model.alpha_transition}, alpha_R = {model.alpha_reward}, "
            f"alpha_c1 = {model.alpha_intra}, alpha_c2 = {model.alpha_inter}, "
            f"sigma = {model.sigma}; evaluation overrides {c['evaluation'] or 'none'}"
        )
    return lines


def render_markdown(
    records: list[dict], commands: dict[str, str], configs: dict[str, dict] | None = None
) -> str:
    """docs/results.md from the records and run configs (nothing else goes into it)."""
    by_key: dict[tuple, list] = defaultdict(list)
    seeds: dict[tuple, set] = defaultdict(set)
    for r in records:
        by_key[(r["table"], r["family"], r["variant"], r["metric"])].append(r["value"])
        seeds[(r["table"], r["family"], r["variant"])].add(r["seed"])

    def measured_row(label: str, table: str, family: str, variant: str) -> str:
        cells = [_cell(m, *_mean_std(by_key[(table, family, variant, m)])) for m in METRICS]
        n = len(seeds[(table, family, variant)])
        return f"| {label} | {n} | " + " | ".join(cells) + " |"

    lines = ["# Results", "", "Generated from `docs/results.json`; do not edit by hand.", ""]
    rule = "|---" * (len(METRICS) + 2) + "|"
    table1_families = sorted({r["family"] for r in records if r["table"] == "table1"})
    if table1_families:
        lines += [
            "## Encoder-generative model (paper Table 1)",
            "",
            f"Command: `{commands.get('table1', '')}`",
            "",
            "Mean ± std over seeds. Lower is better for every metric but the disentanglement",
            "score. The paper's numbers are the `paper` rows. Settings:",
            "",
            *_setup_lines(configs or {}),
            "",
            "| family | seeds | " + " | ".join(METRICS) + " |",
            rule,
        ]
        for family in table1_families:
            lines.append(measured_row(family, "table1", family, "metadreamer"))
            paper = PAPER_TABLE1.get(family, {})
            cells = [_cell(m, *paper[m]) if paper.get(m) else "-" for m in METRICS]
            lines.append(f"| {family} (paper) | | " + " | ".join(cells) + " |")
        lines += ["", "SFI error per factor (absolute, in the factor's unit):", ""]
        for family in table1_families:
            parts = sorted(
                {
                    r["metric"]
                    for r in records
                    if r["metric"].startswith("sfi_error/")
                    and r["family"] == family
                    and r["table"] == "table1"
                }
            )
            cells = []
            for part in parts:
                mean, std = _mean_std(by_key[("table1", family, "metadreamer", part)])
                cells.append(f"{part.split('/', 1)[1]} {_cell(part, mean, std)}")
            lines.append(f"- {family}: " + ", ".join(cells))
        lines.append("")
    if any(r["table"] == "ablation" for r in records):
        lines += [
            "## Ablations on Navigation-2D (paper's appendix ablation table)",
            "",
            f"Command: `{commands.get('table1', '')}`",
            "",
            "| variant | seeds | " + " | ".join(METRICS) + " |",
            rule,
        ]
        for variant in ABLATIONS:
            table = "table1" if variant == "metadreamer" else "ablation"
            if not seeds[(table, "navigation2d", variant)]:
                continue
            lines.append(measured_row(variant, table, "navigation2d", variant))
            cells = [_cell(m, v) for m, v in zip(METRICS, PAPER_ABLATION[variant], strict=True)]
            lines.append(f"| {variant} (paper, mean) | | " + " | ".join(cells) + " |")
        lines.append("")
    figures = sorted(FIGURES.glob("*.png")) if FIGURES.exists() else []
    if figures:
        lines += ["## Figures (seed 0)", ""]
        lines += [f"![{f.stem}](figures/{f.name})" for f in figures]
        lines.append("")
    return "\n".join(lines)


def _load() -> dict[str, Any]:
    if RESULTS_JSON.exists():
        return json.loads(RESULTS_JSON.read_text())
    return {"commands": {}, "records": []}


def main(argv: list[str] | None = None) -> None:
    """Entry point of ``python -m metadreamer_rl.evaluation.report``."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True)
    table1 = sub.add_parser("table1", help="encoder-decoder metrics (Table 1) and ablations")
    table1.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    table1.add_argument("--seeds", type=int, default=3)
    table1.add_argument("--no-ablations", dest="ablations", action="store_false")
    table1.add_argument("--steps", type=int, default=None, help="override num_steps")
    table1.add_argument("--jobs", type=int, default=2, help="runs in parallel (one per core)")
    table1.add_argument("--runs", default="runs/report", help="folder of the run directories")
    args = parser.parse_args(argv)

    command = "python -m metadreamer_rl.evaluation.report " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    results = _load()
    new, configs = run_table1(args)
    results.setdefault("configs", {}).update(configs)
    tables = {r["table"] for r in new}
    families = {r["family"] for r in new}
    kept = [r for r in results["records"] if not (r["table"] in tables and r["family"] in families)]
    results["records"] = kept + new
    results["commands"]["table1"] = command
    DOCS.mkdir(exist_ok=True)
    RESULTS_JSON.write_text(json.dumps(results, indent=1))
    RESULTS_MD.write_text(
        render_markdown(results["records"], results["commands"], results["configs"])
    )
    print(f"wrote {RESULTS_MD} and {RESULTS_JSON}")


if __name__ == "__main__":
    main()
