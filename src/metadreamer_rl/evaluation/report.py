"""The report command: runs the paper's tables and writes docs/results.md and docs/results.json.

    python -m metadreamer_rl.evaluation.report table1 --families navigation2d cartpole --seeds 3
    python -m metadreamer_rl.evaluation.report policy --families navigation2d cartpole --seeds 3
    python -m metadreamer_rl.evaluation.report compare --families navigation2d cartpole --seeds 3

Every number in docs/results.md comes from docs/results.json, one record per (table, family,
seed, variant, metric), and each section names the command that produced it. Runs are resumable:
rerunning the command reuses finished runs and resumes interrupted ones.

docs/results.json holds ``commands`` (subcommand -> the command line that last ran it; for
table1 also ``table1:{family}`` -> the last one that ran that family),
``records`` (the list of records), ``configs`` (run name -> the run's config.json) and
``curves`` (run name -> the rows of a `policy` run's learning_curve.csv) and ``comparison``
(family -> the `compare` command's learning curves and data-efficiency table). A command
replaces the records of what it ran (table1: its tables of the families it ran; policy: the
variants of the families it ran; compare: the families it ran) and keeps every other record.
"""

from __future__ import annotations

import argparse
import json
import math
import shutil
import sys
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import torch

from metadreamer_rl.evaluation.comparison import plot_comparison, render_data_efficiency
from metadreamer_rl.evaluation.rear_profiles import DEFAULT_P_VALUES
from metadreamer_rl.evaluation.statistics import first_reaching, mean_curve, mean_std
from metadreamer_rl.experiments import (
    METADREAMER_VARIANTS,
    EncoderDecoderRunConfig,
    MetaDreamerRunConfig,
    run_encoder_decoder,
    run_metadreamer,
)
from metadreamer_rl.experiments.comparison import (
    DEFAULT_METHODS,
    parse_overrides,
    run_comparison,
)
from metadreamer_rl.experiments.encoder_decoder import PROFILES_FILE, PROFILES_PLOT
from metadreamer_rl.experiments.jobs import map_jobs
from metadreamer_rl.experiments.runner import finished_metrics, read_learning_curve
from metadreamer_rl.families.highway_merge.outcomes import outcome_tables, render_outcomes
from metadreamer_rl.plotting import (
    plot_learning_curves,
    plot_rear_acceleration_profiles,
    save_figure,
)

__all__ = [
    "main",
    "policy_curves",
    "render_markdown",
    "run_policy",
    "write_comparison_figures",
    "write_policy_figures",
    "write_profiles_figure",
]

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
    # Footnote [2]: the paper's Walker-2D SFI is on v_goal only (gravity not speculated).
    "walker2d": {
        "disentanglement_score": (0.907, 0.047),
        "intra_cluster_variance": (0.41, 0.17),
        "reconstruction_error": (1.22, 0.17),
        "sfi_error": (0.25, 0.14),
        "sci_error": (0.44, 0.18),
    },
    "pick_place": {
        "disentanglement_score": (0.934, 0.053),
        "intra_cluster_variance": (0.38, 0.22),
        "reconstruction_error": (1.09, 0.08),
        "sfi_error": (0.31, 0.20),
        "sci_error": (0.72, 0.25),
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
# Variants table1 also runs (seed 0, as "ablation" records) for a family's figure: the paper's
# interpolated-tasks figure sets MetaDreamer beside beta = 1 and no physics on Highway-Merging-v0.
FIGURE_VARIANTS: dict[str, tuple[str, ...]] = {"highway_merge_v0": ("beta1", "no_physics")}
PROFILES_FIGURE = "highway_merge_v0__rear_acceleration_profiles.png"
PROFILE_PANELS = {
    "metadreamer": "MetaDreamer",
    "beta1": "beta = 1 (VAE)",
    "no_physics": "no physics",
}

# The `policy` command: MetaDreamer data variants run per family by default.
POLICY_VARIANTS: dict[str, tuple[str, ...]] = {
    "navigation2d": ("R8x", "R16x", "R8I8x", "R8IR8x", "R8", "R8I8", "oracle"),
    "cartpole": ("R8I8",),
}
# The metrics.json values it records: (record metric, split or None, key).
POLICY_METRICS = (
    ("interpolation/post_adaptation_return", "interpolation", "post_adaptation_return"),
    ("interpolation/first_episode_return", "interpolation", "first_episode_return"),
    ("interpolation/prior_return", "interpolation", "prior_return"),
    ("interpolation/random_return", "interpolation", "random_return"),
    ("extrapolation/post_adaptation_return", "extrapolation", "post_adaptation_return"),
    ("extrapolation/prior_return", "extrapolation", "prior_return"),
    ("extrapolation/random_return", "extrapolation", "random_return"),
    ("real_frames", None, "real_frames"),
    ("train_seconds", None, "train_seconds"),
)
MAIN_VARIANT = "R8I8"
"""MetaDreamer's own variant: its runs give the baselines' rows first."""
ORACLE_LABEL = "oracle SAC (true factors)"
POLICY_FIGURE = "__policy_learning_curves.png"
"""Suffix of ``docs/figures/{family}__policy_learning_curves.png``."""
COMPARISON_FIGURE = "__comparison.png"
"""Suffix of ``docs/figures/{family}__comparison.png``."""
_COMPARISON_TEXT = """\
MetaDreamer variants, PEARL and MAML trained on the same real tasks (R8 = the 4 x 2 grid, R16 =
4 x 4) with the same seeds, tested on the same held-out interpolation tasks. Each method runs
its library-default budget (recorded in the run configs in docs/results.json). A run reaches
the threshold at its first learning-curve point (post-adaptation return on the interpolation
tasks) at or above it; "real transitions to threshold" is the mean over the seeds that reached
it, and the ratio is that over PEARL-R8's (< 1: fewer real transitions than PEARL). The paper
reports 100-1000x fewer real transitions than PEARL on its driving task; the numbers below are
what these runs measure on these families."""


def _finished(config_class, job: tuple[dict[str, Any], str]) -> dict[str, Any] | None:
    """The metrics of a finished run of exactly this config, defaults included, else None."""
    config_dict, run_dir = job
    resolved = config_class.from_dict(config_dict).resolved_configs()
    return finished_metrics(run_dir, config_dict, resolved)


def _run_job(config_class, run, job: tuple[dict[str, Any], str]) -> dict[str, Any]:
    """One run of a worker: ``run(config_class.from_dict(config), run_dir)``, on one thread."""
    torch.set_num_threads(1)  # one run per core
    config_dict, run_dir = job
    config = config_class.from_dict(config_dict)
    print(f"running {config.run_name()} in {run_dir}", flush=True)
    return run(config, run_dir, progress=False)


def _run_one(job: tuple[dict[str, Any], str]) -> dict[str, Any]:
    return _run_job(EncoderDecoderRunConfig, run_encoder_decoder, job)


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
                jobs.append((asdict(config), str(run_dir)))
                tables.append("table1" if variant == "metadreamer" else "ablation")
    results = [_finished(EncoderDecoderRunConfig, job) for job in jobs]
    todo = [job for job, result in zip(jobs, results, strict=True) if result is None]
    if todo:
        fresh = iter(map_jobs(_run_one, todo, args.jobs))
        results = [result if result is not None else next(fresh) for result in results]
    records, configs = [], {}
    for (config_dict, run_dir), table, metrics in zip(jobs, tables, results, strict=True):
        config = EncoderDecoderRunConfig.from_dict(config_dict)
        records += _records(table, config, metrics)
        configs[config.run_name()] = config_dict
        if config.seed == 0:
            _copy_figures(Path(run_dir), config)
    if "highway_merge_v0" in args.families and args.ablations:
        write_profiles_figure({Path(run_dir).name: Path(run_dir) for _, run_dir in jobs})
    return records, configs


def write_profiles_figure(run_dirs: dict[str, Path]) -> Path | None:
    """Highway-Merging-v0's rear-acceleration profiles of the seed-0 runs of `PROFILE_PANELS`."""
    profiles = {}
    for variant, title in PROFILE_PANELS.items():
        run_dir = run_dirs.get(f"highway_merge_v0__{variant}__0")
        if run_dir is not None and (run_dir / PROFILES_FILE).exists():
            profiles[title] = json.loads((run_dir / PROFILES_FILE).read_text())
    if not profiles:
        return None
    return save_figure(plot_rear_acceleration_profiles(profiles), FIGURES / PROFILES_FIGURE)


def _run_policy_one(job: tuple[dict[str, Any], str]) -> dict[str, Any]:
    # run_metadreamer is looked up at call time, so that tests can replace it.
    return _run_job(MetaDreamerRunConfig, run_metadreamer, job)


def _policy_run_name(family: str, variant: str, seed: int) -> str:
    """`MetaDreamerRunConfig.run_name` of a record's run."""
    return f"{family}__{variant}__{seed}"


def run_policy(
    args: argparse.Namespace,
) -> tuple[list[dict], dict[str, dict], dict[str, list[dict]]]:
    """Runs (or reuses) every MetaDreamer run of the policy section.

    Returns its records, configs and learning curves (run name -> the rows of the run's
    learning_curve.csv).
    """
    jobs = []
    for family in args.families:
        for variant in args.variants or POLICY_VARIANTS.get(family, (MAIN_VARIANT,)):
            for seed in range(args.seeds):
                config = MetaDreamerRunConfig.for_family(family, variant=variant, seed=seed)
                run_dir = Path(args.runs) / "policy" / config.run_name()
                jobs.append((config.to_dict(), str(run_dir)))
    results = [_finished(MetaDreamerRunConfig, job) for job in jobs]
    todo = [job for job, result in zip(jobs, results, strict=True) if result is None]
    fresh = iter(map_jobs(_run_policy_one, todo, args.jobs))
    results = [result if result is not None else next(fresh) for result in results]
    records, configs, curves = [], {}, {}
    for (config_dict, run_dir), metrics in zip(jobs, results, strict=True):
        config = MetaDreamerRunConfig.from_dict(config_dict)
        for name, split, key in POLICY_METRICS:
            value = (metrics[split] if split else metrics)[key]
            records.append(
                {
                    "table": "policy",
                    "family": config.family,
                    "variant": config.variant,
                    "seed": config.seed,
                    "metric": name,
                    "value": value,
                }
            )
        configs[config.run_name()] = config_dict
        curves[config.run_name()] = read_learning_curve(run_dir)
    return records, configs, curves


def _copy_figures(run_dir: Path, config: EncoderDecoderRunConfig) -> None:
    FIGURES.mkdir(parents=True, exist_ok=True)
    for figure in run_dir.glob("*.png"):
        if figure.name == PROFILES_PLOT:  # combined by write_profiles_figure
            continue
        shutil.copy(figure, FIGURES / f"{config.family}__{config.variant}__{figure.name}")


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


# ---- the policy section --------------------------------------------------------------------------
def _policy_runs(records: list[dict]) -> dict[str, dict[str, list[int]]]:
    """Maps family -> variant -> seeds of the policy records, variants in `VARIANTS` order."""
    seeds: dict[str, dict[str, set]] = defaultdict(lambda: defaultdict(set))
    for r in records:
        if r["table"] == "policy":
            seeds[r["family"]][r["variant"]].add(r["seed"])
    order = {variant: i for i, variant in enumerate(METADREAMER_VARIANTS)}
    return {
        family: {
            variant: sorted(by_variant[variant])
            for variant in sorted(by_variant, key=lambda v: (order.get(v, len(order)), v))
        }
        for family, by_variant in seeds.items()
    }


def policy_curves(
    records: list[dict], curves: dict[str, list[dict]]
) -> dict[str, dict[str, tuple[int, list[tuple[float, float, float]]]]]:
    """Maps family -> variant -> (runs with a curve, `mean_curve` of their curves)."""
    out: dict[str, dict[str, tuple[int, list]]] = {}
    for family, variants in _policy_runs(records).items():
        out[family] = {}
        for variant, seeds in variants.items():
            runs = [curves.get(_policy_run_name(family, variant, s)) for s in seeds]
            runs = [rows for rows in runs if rows]
            out[family][variant] = (len(runs), mean_curve(runs))
    return out


def _number(mean: float, std: float | None = None, digits: int = 1) -> str:
    if math.isnan(mean):
        return "-"
    return f"{mean:.{digits}f}" + ("" if std is None else f" ± {std:.{digits}f}")


_POLICY_COLUMNS = (  # header, split, key of a policy's row
    ("interpolation: post-adaptation", "interpolation", "post_adaptation_return"),
    ("interpolation: first episode", "interpolation", "first_episode_return"),
    ("extrapolation: post-adaptation", "extrapolation", "post_adaptation_return"),
)
_POLICY_TEXT = """\
One MetaDreamer run per family, data variant and seed, with the library's defaults
(`MetaDreamerRunConfig.for_family`). Every variant of a seed is tested on the same held-out
tasks: the interpolation-test and extrapolation-test sets of
`make_splits(family, train_grid=[4, 2], seed=seed)`. Post-adaptation return: the mean over those
tasks of the last meta-test episode's undiscounted return, z inferred under the run's meta-test
protocol (`MetaDreamerConfig.protocol`; by default each episode's own posterior, updated online,
which is also how training collects its real episodes) from the task's own transitions (the
oracle is given the normalised true factors instead); first episode: the first meta-test
episode's. Variants ending in "x" run explore-then-exploit: the first episode takes uniformly
random actions (the kind of data the encoder is pretrained on), the later ones act on the
posterior of its first context window, held; training collects one such exploration episode
per task and iteration besides the policy's (twice the real transitions of its twin) and
labels real transitions with their task's current z. Baselines, on the same tasks: the runs'
policy with z fixed at the prior mean (z = 0), and one episode of uniformly random actions.
Cells are mean ± std over seeds (sample std); real transitions and train time are per run.
"""
_LATENT_TEXT = """\
The latent's quality on the interpolation-test tasks at the last learning-curve point
(`evaluation.latent_quality`): read-out error, the mean error in normalised factor units of an
affine read-out of the factors from z fitted on the training tasks, applied to meta-test's z;
beside it the error of predicting the training tasks' mean (a read-out above it knows nothing of
the held-out tasks); latent gap, the distance from meta-test's z to the task's own z (its
posterior of random-policy episodes) over the mean distance between training tasks' z.
"""
_LATENT_COLUMNS = ("readout_error", "readout_error_mean", "latent_gap")
_CURVE_TEXT = """\
From the learning curves: the interpolation-test post-adaptation return against real
transitions, mean over seeds at each curve point; final: the last point.
"""


def _policy_row(
    label: str, seeds: int, returns: Sequence[list | None], costs: Sequence[list] = ()
) -> str:
    """A row of a policy table: each return column's and cost column's values over seeds.

    A return column without values (None) is "-", and so are the cost columns (real transitions,
    train time) of a row without them.
    """
    cells = [_number(*mean_std(v)) if v is not None else "-" for v in returns]
    cells += [_number(*mean_std(v), digits=0) for v in costs] or ["-", "-"]
    return f"| {label} | {seeds} | " + " | ".join(cells) + " |"


def _latent_lines(
    family: str, variants: dict[str, list[int]], curves: dict[str, list[dict]]
) -> list[str]:
    """The latent-quality table of one family (none where no run logged it)."""
    rows = []
    for variant, seeds in variants.items():
        finals = [curves.get(_policy_run_name(family, variant, seed)) for seed in seeds]
        finals = [curve[-1] for curve in finals if curve]
        columns = [[row[c] for row in finals if row.get(c) is not None] for c in _LATENT_COLUMNS]
        if all(columns):
            cells = " | ".join(_number(*mean_std(v), digits=2) for v in columns)
            rows.append(f"| {variant} | {len(columns[0])} | {cells} |")
    if not rows:
        return []
    header = "| policy | seeds | read-out error | mean-predictor error | latent gap |"
    return [*_LATENT_TEXT.splitlines(), "", header, "|---|---|---|---|---|", *rows, ""]


_GAP_TEXT = """\
Fraction of the gap from uniformly random actions to the oracle that each policy closes, per
seed on the same held-out tasks: (policy - random) / (oracle - random), the random return from
the policy's own run and the oracle's from the oracle run of that seed; mean ± std over seeds.
"""


def _gap_lines(family: str, variants: dict[str, list[int]], records: list[dict]) -> list:
    """The gap-closed table of one family (none without an oracle run)."""
    if "oracle" not in variants:
        return []
    # Keyed by seed: a policy's seed pairs with the oracle's, whatever order records came in.
    seeded: dict[tuple, dict[int, float]] = defaultdict(dict)
    for r in records:
        if r["table"] == "policy" and r["family"] == family:
            seeded[(r["variant"], r["metric"])][r["seed"]] = r["value"]

    rows = []
    for variant in variants:
        if variant == "oracle":
            continue
        cells = []
        for split in ("interpolation", "extrapolation"):
            policy = seeded[(variant, f"{split}/post_adaptation_return")]
            random = seeded[(variant, f"{split}/random_return")]
            oracle = seeded[("oracle", f"{split}/post_adaptation_return")]
            fractions = [
                (policy[s] - random[s]) / (oracle[s] - random[s])
                for s in sorted(set(policy) & set(oracle))
            ]
            cells.append(f"{_number(*(100 * v for v in mean_std(fractions)))}%")
        rows.append(f"| {variant} | {len(variants[variant])} | {' | '.join(cells)} |")
    header = "| policy | seeds | interpolation: gap closed | extrapolation: gap closed |"
    return [*_GAP_TEXT.splitlines(), "", header, "|---|---|---|---|", *rows, ""]


def _comparison_lines(curve: dict[str, tuple[int, list]]) -> list[str]:
    """The curve-derived comparisons of one family, per protocol whose R8 twin has a curve.

    Variants compare with their twins of the same meta-test protocol (suffix ``x``: random
    exploration, then exploit): R8I8 against R8, R8IR8 to R8's final return.
    """
    points = {variant: pts for variant, (_, pts) in curve.items() if pts}
    n = {variant: runs for variant, (runs, _) in curve.items()}
    lines = []
    for suffix in ("", "x"):
        base, main, with_ir = (f"{v}{suffix}" for v in ("R8", MAIN_VARIANT, "R8IR8"))
        if base not in points:
            continue
        base_final = points[base][-1][1]
        for variant in (base, main):
            if variant in points:
                frames, final, _ = points[variant][-1]
                lines.append(
                    f"| {variant} final (n = {n[variant]}) | {_number(final)} at "
                    f"{_number(frames, digits=0)} real transitions |"
                )
        if main in points:
            difference = points[main][-1][1] - base_final
            lines.append(f"| {main} final − {base} final | {difference:+.1f} |")
        for variant in (with_ir, base):
            if variant in points:
                reached = first_reaching(points[variant], base_final)
                value = "not reached" if reached is None else _number(reached, digits=0)
                lines.append(
                    f"| real transitions for {variant} (n = {n[variant]}) to reach {base}'s "
                    f"final return | {value} |"
                )
    if not lines:
        return []
    return [*_CURVE_TEXT.splitlines(), "", "| quantity | value |", "|---|---|", *lines, ""]


def _policy_lines(
    records: list[dict],
    commands: dict[str, str],
    configs: dict[str, dict],
    curves: dict[str, list[dict]],
) -> list[str]:
    values: dict[tuple, list] = defaultdict(list)
    for r in records:
        if r["table"] == "policy":
            values[(r["family"], r["variant"], r["metric"])].append(r["value"])
    lines = [
        "## Meta-policy: adaptation to held-out tasks",
        "",
        *_POLICY_TEXT.splitlines(),
        "",
    ]
    mean_curves = policy_curves(records, curves)
    header = " | ".join(c[0] for c in _POLICY_COLUMNS)
    for family, variants in sorted(_policy_runs(records).items()):
        command = commands.get(f"policy:{family}", commands.get("policy", ""))
        lines += [f"### {family}", "", f"Command: `{command}`", ""]
        names = [_policy_run_name(family, variant, 0) for variant in variants]
        seed0 = [(configs[n], curves[n][-1]) for n in names if n in configs and curves.get(n)]
        if seed0:
            config, final = seed0[0]
            lines += [
                f"Settings (seed 0): {final['iteration']} meta-training iterations after "
                f"pretraining, {final['updates']} SAC updates, a learning-curve point "
                f"every {config['eval_every']} iterations; device {config['device']}.",
                "",
            ]
        lines += [
            f"| policy | seeds | {header} | real transitions | train time [s] |",
            "|---" * (len(_POLICY_COLUMNS) + 4) + "|",
        ]

        def column(variant: str, metric: str, family: str = family) -> list:
            return values[(family, variant, metric)]

        for variant, seeds in variants.items():
            returns = [column(variant, f"{split}/{key}") for _, split, key in _POLICY_COLUMNS]
            costs = [column(variant, "real_frames"), column(variant, "train_seconds")]
            label = ORACLE_LABEL if variant == "oracle" else variant
            lines.append(_policy_row(label, len(seeds), returns, costs))
        baselines = [(f"prior z = 0 ({v} runs)", v, "prior") for v in (MAIN_VARIANT, "R8")]
        source = MAIN_VARIANT if MAIN_VARIANT in variants else next(iter(variants))
        baselines.append((f"uniformly random actions ({source} runs)", source, "random"))
        for label, variant, kind in baselines:
            if variant in variants:
                returns = [
                    column(variant, f"interpolation/{kind}_return"),
                    None,  # the baselines record no first-episode return
                    column(variant, f"extrapolation/{kind}_return"),
                ]
                lines.append(_policy_row(label, len(variants[variant]), returns))
        lines += ["", *_gap_lines(family, variants, records)]
        lines += _latent_lines(family, variants, curves)
        lines += [*_comparison_lines(mean_curves[family])]
        figure = FIGURES / f"{family}{POLICY_FIGURE}"
        if figure.exists():
            lines += [f"![{figure.stem}](figures/{figure.name})", ""]
    return lines


def write_policy_figures(records: list[dict], curves: dict[str, list[dict]]) -> list[Path]:
    """Writes ``docs/figures/{family}__policy_learning_curves.png`` per family with records.

    Mean ± std over seeds of each variant's curve; the oracle's final mean as a dashed line.
    """
    paths = []
    for family, by_variant in sorted(policy_curves(records, curves).items()):
        lines = {v: points for v, (_, points) in by_variant.items() if points and v != "oracle"}
        oracle = by_variant.get("oracle", (0, []))[1]
        hlines = {f"{ORACLE_LABEL}, final": oracle[-1][1]} if oracle else {}
        if not lines and not hlines:
            continue
        fig = plot_learning_curves(
            lines,
            hlines=hlines,
            ylabel="post-adaptation return, interpolation-test tasks",
            title=f"{family}: mean ± std over seeds",
        )
        paths.append(save_figure(fig, FIGURES / f"{family}{POLICY_FIGURE}"))
    return paths


def _data_efficiency_lines(comparison: dict[str, dict], commands: dict[str, str]) -> list[str]:
    lines = [
        "## Data efficiency: MetaDreamer against PEARL and MAML",
        "",
        *_COMPARISON_TEXT.splitlines(),
        "",
    ]
    for family, result in sorted(comparison.items()):
        command = result.get("command", commands.get("compare", ""))
        lines += [f"### {family}", "", f"Command: `{command}`", ""]
        lines += [*render_data_efficiency(result["efficiency"]), ""]
        for table in result.get("more_efficiency", []):
            lines += [f"With threshold fraction {table['fraction']:g}:", ""]
            lines += [*render_data_efficiency(table), ""]
        lines += [f"![{family} comparison](figures/{family}{COMPARISON_FIGURE})", ""]
    return lines


def write_comparison_figures(comparison: dict[str, dict]) -> list[Path]:
    """Writes ``docs/figures/{family}__comparison.png`` per family of the comparison."""
    return [
        save_figure(
            plot_comparison(
                result["curves"],
                result["efficiency"]["threshold"],
                title=f"{family}: mean ± std over seeds",
            ),
            FIGURES / f"{family}{COMPARISON_FIGURE}",
        )
        for family, result in sorted(comparison.items())
    ]


def render_markdown(
    records: list[dict],
    commands: dict[str, str],
    configs: dict[str, dict] | None = None,
    curves: dict[str, list[dict]] | None = None,
    comparison: dict[str, dict] | None = None,
    outcomes: dict[str, dict] | None = None,
) -> str:
    """docs/results.md from the records, run configs, learning curves and outcome tables.

    Nothing else goes into it but the names of the figures in docs/figures.
    """
    by_key: dict[tuple, list] = defaultdict(list)
    seeds: dict[tuple, set] = defaultdict(set)
    for r in records:
        by_key[(r["table"], r["family"], r["variant"], r["metric"])].append(r["value"])
        seeds[(r["table"], r["family"], r["variant"])].add(r["seed"])

    def measured_row(label: str, table: str, family: str, variant: str) -> str:
        cells = [_cell(m, *mean_std(by_key[(table, family, variant, m)])) for m in METRICS]
        n = len(seeds[(table, family, variant)])
        return f"| {label} | {n} | " + " | ".join(cells) + " |"

    lines = ["# Results", "", "Generated from `docs/results.json`; do not edit by hand.", ""]
    rule = "|---" * (len(METRICS) + 2) + "|"
    table1_families = sorted({r["family"] for r in records if r["table"] == "table1"})
    if table1_families:
        lines += [
            "## Encoder-generative model (paper Table 1)",
            "",
            *_table1_command_lines(commands, table1_families),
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
            if family in PAPER_TABLE1:  # the paper's Table 1 has no highway rows
                paper = PAPER_TABLE1[family]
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
                mean, std = mean_std(by_key[("table1", family, "metadreamer", part)])
                cells.append(f"{part.split('/', 1)[1]} {_cell(part, mean, std)}")
            lines.append(f"- {family}: " + ", ".join(cells))
        lines.append("")
    if any(r["table"] == "ablation" and r["family"] == "navigation2d" for r in records):
        lines += [
            "## Ablations on Navigation-2D (paper's appendix ablation table)",
            "",
            *_table1_command_lines(commands, ["navigation2d"]),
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
    if (FIGURES / PROFILES_FIGURE).exists():
        lines += _profiles_lines(records, commands)
    if any(r["table"] == "policy" for r in records):
        lines += _policy_lines(records, commands, configs or {}, curves or {})
    if comparison:
        lines += _data_efficiency_lines(comparison, commands)
    if outcomes:
        lines += render_outcomes(outcomes, commands.get("outcomes", ""))
    figures = sorted(FIGURES.glob("*.png")) if FIGURES.exists() else []
    # The policy and comparison figures are shown in their sections.
    figures = [
        f
        for f in figures
        if not f.name.endswith((POLICY_FIGURE, COMPARISON_FIGURE)) and f.name != PROFILES_FIGURE
    ]
    if figures:
        lines += ["## Figures (seed 0)", ""]
        lines += [f"![{f.stem}](figures/{f.name})" for f in figures]
        lines.append("")
    return "\n".join(lines)


def _table1_command_lines(commands: dict[str, str], families: Sequence[str]) -> list[str]:
    """The command of each family's table1 runs (``commands["table1:{family}"]``)."""
    by_command: dict[str, list[str]] = defaultdict(list)
    for family in families:
        by_command[commands.get(f"table1:{family}", commands.get("table1", ""))].append(family)
    if len(by_command) == 1:
        return [f"Command: `{next(iter(by_command))}`"]
    return ["Commands:", ""] + [
        f"- {', '.join(names)}: `{command}`" for command, names in by_command.items()
    ]


def _profiles_lines(records: list[dict], commands: dict[str, str]) -> list[str]:
    """The Highway-Merging-v0 interpolated-tasks section: its figure and its models' metrics."""
    lines = [
        "## Highway-Merging-v0: rear-vehicle acceleration of real and interpolated tasks",
        "",
        *_table1_command_lines(commands, ["highway_merge_v0"]),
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
        "| model | seeds | " + " | ".join(METRICS) + " |",
        "|---" * (len(METRICS) + 2) + "|",
    ]
    for variant, title in PROFILE_PANELS.items():
        table = "table1" if variant == "metadreamer" else "ablation"
        values = {
            r["metric"]: r["value"]
            for r in records
            if (r["table"], r["family"], r["variant"], r["seed"])
            == (table, "highway_merge_v0", variant, 0)
        }
        if values:
            cells = [_cell(m, values.get(m, math.nan)) for m in METRICS]
            lines.append(f"| {title} | 1 | " + " | ".join(cells) + " |")
    lines.append("")
    return lines


def _load() -> dict[str, Any]:
    results = json.loads(RESULTS_JSON.read_text()) if RESULTS_JSON.exists() else {}
    defaults = (("commands", {}), ("records", []), ("configs", {}), ("curves", {}))
    for key, empty in (*defaults, ("comparison", {}), ("outcomes", {})):
        results.setdefault(key, empty)
    return results


def _replace_key(record: dict) -> tuple:
    """What a command's records replace: table1 a table's family, policy a family's variant."""
    variant = record["variant"] if record["table"] == "policy" else None
    return record["table"], record["family"], variant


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
    policy = sub.add_parser("policy", help="MetaDreamer's meta-policy per data variant")
    policy.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    policy.add_argument("--seeds", type=int, default=3)
    policy.add_argument(
        "--variants",
        nargs="+",
        choices=list(METADREAMER_VARIANTS),
        default=None,
        help="variants of every family (default: POLICY_VARIANTS of each)",
    )
    policy.add_argument("--jobs", type=int, default=2, help="runs in parallel (one per core)")
    policy.add_argument(
        "--runs", default="runs/report", help="folder of the run directories (under policy/)"
    )
    compare = sub.add_parser("compare", help="data efficiency of MetaDreamer, PEARL and MAML")
    compare.add_argument("--families", nargs="+", default=["navigation2d", "cartpole"])
    compare.add_argument("--seeds", type=int, default=3)
    compare.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS))
    compare.add_argument(
        "--fractions",
        type=float,
        nargs="+",
        default=[0.8],
        help="threshold fractions, one table each (the first is the main one)",
    )
    compare.add_argument("--jobs", type=int, default=2, help="runs in parallel (one per core)")
    compare.add_argument(
        "--runs", default="runs/report", help="folder of the run directories (policy/, baselines/)"
    )
    compare.add_argument(
        "--set",
        dest="overrides",
        nargs="+",
        default=[],
        metavar="METHOD.FIELD=VALUE",
        help="run-config fields of one method's runs, e.g. pearl.algo.iterations=256",
    )
    outcomes = sub.add_parser("outcomes", help="Highway-Merging: scripted merges per factor value")
    outcomes.add_argument("--families", nargs="+", default=["highway_merge_v0", "highway_merge_v1"])
    outcomes.add_argument("--starts", type=int, default=512, help="start states per table row")
    args = parser.parse_args(argv)
    if args.command == "compare":
        try:  # before any run starts
            args.overrides = parse_overrides(args.overrides)
        except ValueError as error:
            parser.error(str(error))

    command = "python -m metadreamer_rl.evaluation.report " + " ".join(
        argv if argv is not None else sys.argv[1:]
    )
    if args.command == "table1":
        new, configs = run_table1(args)
        curves: dict[str, list[dict]] = {}
        tables, families = {r["table"] for r in new}, {r["family"] for r in new}
        ran = {(table, family, None) for table in tables for family in families}
    elif args.command == "policy":
        new, configs, curves = run_policy(args)
        ran = {_replace_key(r) for r in new}
        policy_families = {r["family"] for r in new}
    elif args.command == "outcomes":
        tables = outcome_tables(args.families, starts=args.starts)
        new, configs, curves, ran = [], {}, {}, set()
    else:
        comparison = run_comparison(
            args.families,
            methods=args.methods,
            seeds=range(args.seeds),
            runs_dir=args.runs,
            jobs=args.jobs,
            fractions=args.fractions,
            overrides=args.overrides,
        )
        configs = {k: v for result in comparison.values() for k, v in result["configs"].items()}
        new, curves, ran = [], {}, set()
    results = _load()  # after the runs, which take hours: keeps what others wrote meanwhile
    if args.command == "table1":
        # A family's table1 command is the last one that ran it (records of older commands
        # name the then-last "table1" command).
        for r in results["records"]:
            if r["table"] in ("table1", "ablation"):
                key = f"table1:{r['family']}"
                results["commands"].setdefault(key, results["commands"].get("table1", ""))
        results["commands"].update({f"table1:{family}": command for family in args.families})
    if args.command == "policy":
        # A family's policy command is the last one that ran any of its variants.
        results["commands"].update({f"policy:{family}": command for family in policy_families})
    results["configs"].update(configs)
    results["records"] = [r for r in results["records"] if _replace_key(r) not in ran] + new
    results["commands"][args.command] = command
    # the curves of the policy runs that have records, no others
    curves = {**results["curves"], **curves}
    results["curves"] = {
        name: curves[name]
        for r in results["records"]
        if r["table"] == "policy"
        and (name := _policy_run_name(r["family"], r["variant"], r["seed"])) in curves
    }
    if args.command == "outcomes":
        results["outcomes"].update(tables)
    if args.command == "compare":  # its configs are in "configs"
        for family, result in comparison.items():
            kept = {k: v for k, v in result.items() if k != "configs"}
            results["comparison"][family] = {**kept, "command": command}
    DOCS.mkdir(exist_ok=True)
    RESULTS_JSON.write_text(json.dumps(results, indent=1))
    if args.command == "policy":
        write_policy_figures(results["records"], results["curves"])
    if args.command == "compare":
        write_comparison_figures(results["comparison"])
    RESULTS_MD.write_text(
        render_markdown(
            results["records"],
            results["commands"],
            results["configs"],
            results["curves"],
            results["comparison"],
            results["outcomes"],
        )
    )
    print(f"wrote {RESULTS_MD} and {RESULTS_JSON}")


if __name__ == "__main__":
    main()
