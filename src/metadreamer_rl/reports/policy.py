"""The meta-policy section: MetaDreamer per data variant, beside the oracle and the baselines."""

from __future__ import annotations

import argparse
from collections import defaultdict
from pathlib import Path
from typing import Any

from metadreamer_rl.evaluation.statistics import first_reaching, mean_curve, mean_std
from metadreamer_rl.experiments import METADREAMER_VARIANTS, MetaDreamerRunConfig, run_metadreamer
from metadreamer_rl.experiments.family_hooks import EPISODE_METRICS_PREFIX
from metadreamer_rl.experiments.runner import read_learning_curve
from metadreamer_rl.plotting import plot_learning_curves, save_figure
from metadreamer_rl.reports import store
from metadreamer_rl.reports.cells import number, table_row
from metadreamer_rl.reports.decoder_tables import BETWEEN_TASKS, between_lines
from metadreamer_rl.reports.episode_tables import SPLITS, episode_metric_lines, length_lines
from metadreamer_rl.reports.runs import Job, run_job, run_or_reuse
from metadreamer_rl.reports.store import policy_run_name

__all__ = [
    "MAIN_VARIANT",
    "ORACLE_LABEL",
    "POLICY_FIGURE",
    "POLICY_METRICS",
    "POLICY_VARIANTS",
    "policy_curves",
    "policy_lines",
    "run_policy",
    "write_policy_figures",
]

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
# Recorded where a run has them: episode lengths (runs before they were logged have none) and
# the fastest fall (families with a `MetaEnv.fall_action`).
OPTIONAL_POLICY_METRICS = (
    ("interpolation/post_adaptation_length", "interpolation", "post_adaptation_length"),
    ("interpolation/random_length", "interpolation", "random_length"),
    ("interpolation/fall_return", "interpolation", "fall_return"),
    ("interpolation/fall_length", "interpolation", "fall_length"),
    ("extrapolation/post_adaptation_length", "extrapolation", "post_adaptation_length"),
    ("extrapolation/fall_return", "extrapolation", "fall_return"),
)
MAIN_VARIANT = "R8I8"
"""MetaDreamer's own variant: its runs give the baselines' rows first."""
ORACLE_LABEL = "oracle SAC (true factors)"
POLICY_FIGURE = "__policy_learning_curves.png"
"""Suffix of ``docs/figures/{family}__policy_learning_curves.png``."""


def _label(variant: str) -> str:
    """A variant's row label in the tables."""
    return ORACLE_LABEL if variant == "oracle" else variant


def _run_policy_one(job: Job) -> dict[str, Any]:
    # run_metadreamer is looked up at call time, so that tests can replace it.
    return run_job(MetaDreamerRunConfig, run_metadreamer, job)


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
    results = run_or_reuse(
        MetaDreamerRunConfig,
        jobs,
        _run_policy_one,
        args.jobs,
        engine=args.engine,
        address=args.ray_address,
    )
    records, configs, curves = [], {}, {}
    for (config_dict, run_dir), metrics in zip(jobs, results, strict=True):
        config = MetaDreamerRunConfig.from_dict(config_dict)
        for name, split, key in POLICY_METRICS:
            value = (metrics[split] if split else metrics)[key]
            records.append(store.record("policy", config, name, value))
        for name, split, key in OPTIONAL_POLICY_METRICS:
            if metrics[split].get(key) is not None:
                records.append(store.record("policy", config, name, metrics[split][key]))
        for key, value in metrics.get(BETWEEN_TASKS, {}).items():  # runs since it was measured
            records.append(store.record("policy", config, f"{BETWEEN_TASKS}/{key}", value))
        for split in SPLITS:  # the family's episode_metrics hook
            for key, value in metrics[split].items():
                if key.startswith(EPISODE_METRICS_PREFIX) and value is not None:
                    records.append(store.record("policy", config, f"{split}/{key}", value))
        configs[config.run_name()] = config_dict
        curves[config.run_name()] = read_learning_curve(run_dir)
    return records, configs, curves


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
            runs = [curves.get(policy_run_name(family, variant, s)) for s in seeds]
            runs = [rows for rows in runs if rows]
            out[family][variant] = (len(runs), mean_curve(runs))
    return out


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
policy with z fixed at the prior mean (z = 0), one episode of uniformly random actions and,
where episodes can end early, the fastest fall (one episode of the constant action that ends
them soonest, `MetaEnv.fall_action`), with a table of episode lengths.
Cells are mean ± std over seeds (sample std); real transitions and train time are per run.
The families named test_* are a user's own, defined in `tests/families/own_families.py` and
given to the command with `--family-module`: they set no run defaults and give no reward
model, so their runs show what the library's defaults do on a new family. test_polar_goal is
Navigation-2D's dynamics with the goal given by a bearing in [0, pi] and a distance in
[1, 2.5] m (the tasks differ in their rewards only); test_steer_gain has a fixed goal and
dynamics that differ by task: the commanded velocity is turned by a steer in [-2.4, 2.4] rad
and scaled by a gain in [0.5, 1.5] (no physics prior).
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


def _latent_lines(
    family: str, variants: dict[str, list[int]], curves: dict[str, list[dict]]
) -> list[str]:
    """The latent-quality table of one family (none where no run logged it)."""
    rows = []
    for variant, seeds in variants.items():
        finals = [curves.get(policy_run_name(family, variant, seed)) for seed in seeds]
        finals = [curve[-1] for curve in finals if curve]
        columns = [[row[c] for row in finals if row.get(c) is not None] for c in _LATENT_COLUMNS]
        if all(columns):
            cells = " | ".join(number(*mean_std(v), digits=2) for v in columns)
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
            cells.append(f"{number(*(100 * v for v in mean_std(fractions)))}%")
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
                    f"| {variant} final (n = {n[variant]}) | {number(final)} at "
                    f"{number(frames, digits=0)} real transitions |"
                )
        if main in points:
            difference = points[main][-1][1] - base_final
            lines.append(f"| {main} final − {base} final | {difference:+.1f} |")
        for variant in (with_ir, base):
            if variant in points:
                reached = first_reaching(points[variant], base_final)
                value = "not reached" if reached is None else number(reached, digits=0)
                lines.append(
                    f"| real transitions for {variant} (n = {n[variant]}) to reach {base}'s "
                    f"final return | {value} |"
                )
    if not lines:
        return []
    return [*_CURVE_TEXT.splitlines(), "", "| quantity | value |", "|---|---|", *lines, ""]


def policy_lines(
    records: list[dict],
    commands: dict[str, str],
    configs: dict[str, dict],
    curves: dict[str, list[dict]],
) -> list[str]:
    """The section: per family its command, settings, tables, comparisons and figure."""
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
        names = [policy_run_name(family, variant, 0) for variant in variants]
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
            lines.append(table_row(_label(variant), len(seeds), returns, costs))
        baselines = [(f"prior z = 0 ({v} runs)", v, "prior") for v in (MAIN_VARIANT, "R8")]
        source = MAIN_VARIANT if MAIN_VARIANT in variants else next(iter(variants))
        baselines.append((f"uniformly random actions ({source} runs)", source, "random"))
        baselines.append((f"fastest fall: a constant action ({source} runs)", source, "fall"))
        for label, variant, kind in baselines:
            if column(variant, f"interpolation/{kind}_return"):
                returns = [
                    column(variant, f"interpolation/{kind}_return"),
                    None,  # the baselines record no first-episode return
                    column(variant, f"extrapolation/{kind}_return"),
                ]
                lines.append(table_row(label, len(variants[variant]), returns))
        lines += ["", *_gap_lines(family, variants, records)]
        lines += length_lines(variants, column, source, _label)
        lines += episode_metric_lines(family, variants, values, _label)
        lines += _latent_lines(family, variants, curves)
        lines += between_lines(family, variants, values)
        lines += [*_comparison_lines(mean_curves[family])]
        figure = store.FIGURES / f"{family}{POLICY_FIGURE}"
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
        paths.append(save_figure(fig, store.FIGURES / f"{family}{POLICY_FIGURE}"))
    return paths
