"""The encoder-decoder sections: Table 1, the ablations and Highway-Merging-v0's profiles."""

from __future__ import annotations

import argparse
import json
import math
import shutil
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import fields
from pathlib import Path
from typing import Any

from metadreamer_rl.evaluation.rear_profiles import DEFAULT_P_VALUES, profile_agreement
from metadreamer_rl.evaluation.statistics import mean_std
from metadreamer_rl.experiments import EncoderDecoderRunConfig, run_encoder_decoder
from metadreamer_rl.experiments.encoder_decoder import FAMILY_METRIC_PREFIX
from metadreamer_rl.families import get_env_class
from metadreamer_rl.families.highway_merge.analysis import PROFILES_FILE, PROFILES_PLOT
from metadreamer_rl.plotting import plot_rear_acceleration_profiles, save_figure
from metadreamer_rl.reports import store
from metadreamer_rl.reports.cells import metric_cell
from metadreamer_rl.reports.paper import (
    ABLATION_FAMILY,
    ABLATIONS,
    METRICS,
    PAPER_ABLATION,
    PAPER_TABLE1,
    PROFILES_FAMILY,
)
from metadreamer_rl.reports.runs import Job, run_job, run_or_reuse

__all__ = [
    "FIGURE_VARIANTS",
    "PROFILES_FIGURE",
    "PROFILE_PANELS",
    "run_table1",
    "table1_lines",
    "write_profiles_figure",
]

# Variants table1 also runs (seed 0, as "ablation" records) for a family's figure: the paper's
# interpolated-tasks figure sets MetaDreamer beside beta = 1 and no physics on Highway-Merging-v0.
FIGURE_VARIANTS: dict[str, tuple[str, ...]] = {PROFILES_FAMILY: ("beta1", "no_physics")}
PROFILES_FIGURE = f"{PROFILES_FAMILY}__rear_acceleration_profiles.png"
PROFILES_TABLE = "profiles"
PROFILE_PANELS = {
    "metadreamer": "MetaDreamer",
    "beta1": "beta = 1 (VAE)",
    "no_physics": "no physics",
}


def _run_one(job: Job) -> dict[str, Any]:
    return run_job(EncoderDecoderRunConfig, run_encoder_decoder, job)


def _records(table: str, config: EncoderDecoderRunConfig, metrics: dict[str, Any]) -> list[dict]:
    return [
        store.record(table, config, name, value)
        for name, value in metrics.items()
        if isinstance(value, (int, float)) or value is None
    ]


def run_table1(args: argparse.Namespace) -> tuple[list[dict], dict[str, dict]]:
    """Runs (or reuses) every run of Table 1 and the ablations; returns records and configs."""
    jobs, tables = [], []
    for family in args.families:
        variants = ["metadreamer"]
        if args.ablations and family == ABLATION_FAMILY:
            variants = list(ABLATIONS)
        elif args.ablations:
            variants += FIGURE_VARIANTS.get(family, ())
        for variant in variants:
            figure_only = variant in FIGURE_VARIANTS.get(family, ())  # seed 0 is enough
            for seed in range(1 if figure_only else args.seeds):
                overrides = {"num_steps": args.steps} if args.steps else {}
                config = EncoderDecoderRunConfig.for_family(
                    family, variant=variant, seed=seed, logger="csv", **overrides
                )
                run_dir = Path(args.runs) / config.run_name()
                jobs.append((config.to_dict(), str(run_dir)))
                tables.append("table1" if variant == "metadreamer" else "ablation")
    results = run_or_reuse(
        EncoderDecoderRunConfig,
        jobs,
        _run_one,
        args.jobs,
        engine=args.engine,
        address=args.ray_address,
    )
    records, configs = [], {}
    for (config_dict, run_dir), table, metrics in zip(jobs, tables, results, strict=True):
        config = EncoderDecoderRunConfig.from_dict(config_dict)
        records += _records(table, config, metrics)
        configs[config.run_name()] = config_dict
        if config.seed == 0:
            _copy_figures(Path(run_dir), config)
    if PROFILES_FAMILY in args.families and args.ablations:
        run_dirs = {Path(run_dir).name: Path(run_dir) for _, run_dir in jobs}
        write_profiles_figure(run_dirs)
        records += _profile_records(run_dirs, configs)
    return records, configs


def _profile_records(run_dirs: dict[str, Path], configs: dict[str, dict]) -> list[dict]:
    """``profiles`` records: `profile_agreement` of each seed-0 model of `PROFILE_PANELS`."""
    records = []
    for variant, profiles in _seed0_profiles(run_dirs).items():
        config = EncoderDecoderRunConfig.from_dict(configs[f"{PROFILES_FAMILY}__{variant}__0"])
        agreement = profile_agreement(profiles)
        records += [store.record(PROFILES_TABLE, config, m, v) for m, v in agreement.items()]
    return records


def _seed0_profiles(run_dirs: dict[str, Path]) -> dict[str, dict]:
    """The stored profiles of each `PROFILE_PANELS` variant's seed-0 run, where it has them."""
    profiles = {}
    for variant in PROFILE_PANELS:
        run_dir = run_dirs.get(f"{PROFILES_FAMILY}__{variant}__0")
        if run_dir is not None and (run_dir / PROFILES_FILE).exists():
            profiles[variant] = json.loads((run_dir / PROFILES_FILE).read_text())
    return profiles


def write_profiles_figure(run_dirs: dict[str, Path]) -> Path | None:
    """Highway-Merging-v0's rear-acceleration profiles of the seed-0 runs of `PROFILE_PANELS`."""
    profiles = {PROFILE_PANELS[v]: data for v, data in _seed0_profiles(run_dirs).items()}
    if not profiles:
        return None
    figure = plot_rear_acceleration_profiles(profiles)
    return save_figure(figure, store.FIGURES / PROFILES_FIGURE)


def _copy_figures(run_dir: Path, config: EncoderDecoderRunConfig) -> None:
    store.FIGURES.mkdir(parents=True, exist_ok=True)
    for figure in run_dir.glob("*.png"):
        if figure.name == PROFILES_PLOT:  # combined by write_profiles_figure
            continue
        shutil.copy(figure, store.FIGURES / f"{config.family}__{config.variant}__{figure.name}")


def _setup_lines(configs: dict[str, dict]) -> list[str]:
    """One line per family: the settings of its seed-0 MetaDreamer run, read from its config."""
    lines = []
    for name, c in sorted(configs.items()):
        if not name.endswith("__metadreamer__0"):
            continue
        model = EncoderDecoderRunConfig.from_dict(c).model_config()
        weights = get_env_class(c["family"]).exploration_action_weights
        skew = f" (action weights {weights})" if weights and c["exploration"] == "random" else ""
        lines.append(
            f"- {c['family']}: {c['num_train_tasks']} uniform meta-training tasks, "
            f"{c['rollouts_per_task']} '{c['exploration']}'{skew} exploration rollouts of a "
            f"horizon each; {c['num_steps']} steps; Z = {model.latent_dim}, "
            f"L = {model.context_length}, encoder {model.encoder}, physics {model.physics}, "
            f"beta = {model.beta}, "
            f"alpha_T = {model.alpha_transition}, alpha_R = {model.alpha_reward}, "
            f"alpha_c1 = {model.alpha_intra}, alpha_c2 = {model.alpha_inter}, "
            f"sigma = {model.sigma}, grad clip {model.grad_clip}{_switched(model)}; "
            f"evaluation overrides {c['evaluation'] or 'none'}"
        )
    return lines


def _switched(model: Any) -> str:
    """``", F off, G on"``: the boolean model fields away from their default (not physics)."""
    changed = [
        f"{f.name} {'on' if getattr(model, f.name) else 'off'}"
        for f in fields(model)
        if f.name != "physics"
        and isinstance(f.default, bool)
        and getattr(model, f.name) != f.default
    ]
    return "".join(f", {entry}" for entry in changed)


def _command_lines(commands: dict[str, str], families: Sequence[str]) -> list[str]:
    """The command of each family's table1 runs (``commands["table1:{family}"]``)."""
    by_command: dict[str, list[str]] = defaultdict(list)
    for family in families:
        by_command[commands.get(f"table1:{family}", commands.get("table1", ""))].append(family)
    if len(by_command) == 1:
        return [f"Command: `{next(iter(by_command))}`"]
    return ["Commands:", ""] + [
        f"- {', '.join(names)}: `{command}`" for command, names in by_command.items()
    ]


def _header(first_column: str) -> list[str]:
    """A metrics table's header and rule."""
    return [
        f"| {first_column} | seeds | " + " | ".join(METRICS) + " |",
        "|---" * (len(METRICS) + 2) + "|",
    ]


def _paper_cells(row: dict) -> list[str]:
    return [metric_cell(m, *row[m]) if row.get(m) else "-" for m in METRICS]


def _prefixed_lines(
    records: list[dict],
    by_key: dict[tuple, list],
    families: Sequence[str],
    prefix: str,
    *,
    every_family: bool = False,
) -> list[str]:
    """``- family: name value, ...`` per family for its Table-1 metrics named ``prefix...``.

    Only the families with such metrics get a line, unless ``every_family``.
    """
    lines = []
    for family in families:
        names = sorted(
            {
                r["metric"]
                for r in records
                if r["metric"].startswith(prefix)
                and r["family"] == family
                and r["table"] == "table1"
            }
        )
        cells = []
        for name in names:
            mean, std = mean_std(by_key[("table1", family, "metadreamer", name)])
            cells.append(f"{name.removeprefix(prefix)} {metric_cell(name, mean, std)}")
        if cells or every_family:
            lines.append(f"- {family}: " + ", ".join(cells))
    return lines


def table1_lines(records: list[dict], commands: dict[str, str], configs: dict[str, dict]) -> list:
    """The Table 1, ablation and profiles sections (each only where it has records)."""
    by_key: dict[tuple, list] = defaultdict(list)
    seeds: dict[tuple, set] = defaultdict(set)
    for r in records:
        by_key[(r["table"], r["family"], r["variant"], r["metric"])].append(r["value"])
        seeds[(r["table"], r["family"], r["variant"])].add(r["seed"])

    def measured_row(label: str, table: str, family: str, variant: str) -> str:
        cells = [metric_cell(m, *mean_std(by_key[(table, family, variant, m)])) for m in METRICS]
        n = len(seeds[(table, family, variant)])
        return f"| {label} | {n} | " + " | ".join(cells) + " |"

    lines = []
    families = sorted({r["family"] for r in records if r["table"] == "table1"})
    if families:
        lines += [
            "## Encoder-generative model (paper Table 1)",
            "",
            *_command_lines(commands, families),
            "",
            "Mean ± std over seeds. Lower is better for every metric but the disentanglement",
            "score. The paper's numbers are the `paper` rows. Settings:",
            "",
            *_setup_lines(configs),
            "",
            *_header("family"),
        ]
        for family in families:
            lines.append(measured_row(family, "table1", family, "metadreamer"))
            if family in PAPER_TABLE1:  # the paper's Table 1 has no highway rows
                cells = _paper_cells(PAPER_TABLE1[family])
                lines.append(f"| {family} (paper) | | " + " | ".join(cells) + " |")
        lines += ["", "SFI error per factor (absolute, in the factor's unit):", ""]
        lines += _prefixed_lines(records, by_key, families, "sfi_error/", every_family=True)
        own = _prefixed_lines(records, by_key, families, FAMILY_METRIC_PREFIX)
        if own:
            lines += ["", "The families' own metrics (their `encoder_decoder_metrics` hooks):", ""]
            lines += own
        lines.append("")
    if any(r["table"] == "ablation" and r["family"] == ABLATION_FAMILY for r in records):
        lines += [
            "## Ablations on Navigation-2D (paper's appendix ablation table)",
            "",
            *_command_lines(commands, [ABLATION_FAMILY]),
            "",
            *_header("variant"),
        ]
        for variant in ABLATIONS:
            table = "table1" if variant == "metadreamer" else "ablation"
            if not seeds[(table, ABLATION_FAMILY, variant)]:
                continue
            lines.append(measured_row(variant, table, ABLATION_FAMILY, variant))
            cells = _paper_cells(PAPER_ABLATION[variant])
            lines.append(f"| {variant} (paper, mean) | | " + " | ".join(cells) + " |")
        lines.append("")
    if (store.FIGURES / PROFILES_FIGURE).exists():
        lines += _profiles_lines(records, commands)
    return lines


def _profiles_lines(records: list[dict], commands: dict[str, str]) -> list[str]:
    """The Highway-Merging-v0 interpolated-tasks section: its figure and its models' metrics."""
    lines = [
        "## Highway-Merging-v0: rear-vehicle acceleration of real and interpolated tasks",
        "",
        *_command_lines(commands, [PROFILES_FAMILY]),
        "",
        "The paper's interpolated-tasks figure, for the seed-0 models of the command above. Along",
        "one scripted ego trajectory from one start state (black: the ego's acceleration), each",
        "decoder is rolled out open-loop for the real tasks "
        f"p = {', '.join(f'{p:g}' for p in DEFAULT_P_VALUES)} (solid; the",
        "simulator's rear vehicle, dotted grey, accelerates p times the ego) and for latents",
        "midway between neighbouring real tasks' (dashed, coloured by the midpoint p).",
        "Decisions where the simulator's rear vehicle does not follow the rear model in every",
        "task are left out. `evaluation/rear_profiles.py` computes the curves.",
        "",
        f"![rear acceleration profiles](figures/{PROFILES_FIGURE})",
        "",
        "The three models' metrics (seed 0):",
        "",
        *_header("model"),
    ]
    for variant, title in PROFILE_PANELS.items():
        table = "table1" if variant == "metadreamer" else "ablation"
        values = _seed0_values(records, table, variant)
        if values:
            cells = [metric_cell(m, values.get(m, math.nan)) for m in METRICS]
            lines.append(f"| {title} | 1 | " + " | ".join(cells) + " |")
    lines.append("")
    return lines + _agreement_lines(records)


def _seed0_values(records: list[dict], table: str, variant: str) -> dict[str, Any]:
    """``{metric: value}`` of the seed-0 `PROFILES_FAMILY` run of ``variant`` in ``table``."""
    key = (table, PROFILES_FAMILY, variant, 0)
    return {
        r["metric"]: r["value"]
        for r in records
        if (r["table"], r["family"], r["variant"], r["seed"]) == key
    }


def _agreement_lines(records: list[dict]) -> list[str]:
    """The profiles' `profile_agreement` per model, where the command recorded it."""
    rows = []
    for variant, title in PROFILE_PANELS.items():
        values = _seed0_values(records, PROFILES_TABLE, variant)
        if values:
            rows.append(
                f"| {title} | {values['real_error']:.3f} | {values['interpolated_error']:.3f} | "
                f"{100 * values['interpolated_between']:.0f}% |"
            )
    if not rows:
        return []
    return [
        "How the curves follow the simulator (`profile_agreement`, the figure's decisions): the",
        "mean error of the solid curves against p x a_ego, of the dashed ones against the",
        "midpoint's p x a_ego, and the share of dashed points between their two neighbours.",
        "",
        "| model | solid error (m/s^2) | dashed error (m/s^2) | dashed between neighbours |",
        "|---|---:|---:|---:|",
        *rows,
        "",
    ]
