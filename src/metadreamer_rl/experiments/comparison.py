"""The side-by-side comparison: MetaDreamer variants and the baselines on the same tasks.

Every method is named ``{Method}-{variant}``: ``MetaDreamer-R8I8`` (any MetaDreamer data
variant), ``PEARL-R8``, ``PEARL-R16``, ``MAML-R8``, ``RecurrentSAC-R8``. All train on the
variant's real tasks (``family.grid([4, 2])`` for R8, ``[4, 4]`` for R16) with the same seeds
and are tested on the same held-out tasks (`held_out_splits`); each runs its own default budget
(iterations and data per iteration), which the run configs record. `run_comparison` runs (or
reuses, or resumes) every run and returns, per family, the learning curves and the
data-efficiency table of `metadreamer_rl.evaluation.comparison.data_efficiency`.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import torch

from metadreamer_rl.config import check_count
from metadreamer_rl.evaluation.comparison import (
    data_efficiency,
    plot_comparison,
    render_data_efficiency,
)
from metadreamer_rl.experiments.baselines import (
    BASELINE_VARIANTS,
    BaselineRunConfig,
    run_baseline,
)
from metadreamer_rl.experiments.family_hooks import EPISODE_METRICS_PREFIX
from metadreamer_rl.experiments.jobs import map_jobs
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig, run_metadreamer
from metadreamer_rl.experiments.run_dirs import check_run_dirs
from metadreamer_rl.experiments.runner import read_learning_curve
from metadreamer_rl.experiments.variants import VARIANTS
from metadreamer_rl.plotting import save_figure

__all__ = [
    "BASELINES",
    "DEFAULT_METHODS",
    "REFERENCE",
    "ComparisonRun",
    "comparison_reference",
    "comparison_runs",
    "method_names",
    "parse_method",
    "parse_overrides",
    "run_comparison",
    "save_comparison",
]

DEFAULT_METHODS = (
    "PEARL-R8",
    "PEARL-R16",
    "MetaDreamer-R8IR8",
    "MetaDreamer-R8I8",
    "MetaDreamer-R16I8",
    "MAML-R8",
)
BASELINES = ("PEARL-R8", "PEARL-R16", "MAML-R8")
"""The methods whose best final return sets the threshold."""
REFERENCE = "PEARL-R8"
"""The method every ratio is relative to."""
# The policy-free references every run measures on the interpolation tasks (the fastest fall
# only in a family with a `MetaEnv.fall_action`; lengths only in runs that log them).
REFERENCE_KEYS = ("random_return", "random_length", "fall_return", "fall_length")
_METHODS = {
    "MetaDreamer": "metadreamer",
    "PEARL": "pearl",
    "MAML": "maml",
    "RecurrentSAC": "recurrent_sac",
}


def parse_overrides(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["pearl.algo.iterations=256"]`` -> ``{"pearl": {"algo": {"iterations": 256}}}``.

    Each item is ``METHOD.FIELD[.FIELD...]=VALUE`` with METHOD one of "metadreamer", "pearl",
    "maml" and VALUE read as JSON (``256``, ``0.5``, ``true``, ``"mean"``) or else kept as a
    string; raises ValueError naming a malformed item. The run configs validate the fields.
    """
    out: dict[str, dict[str, Any]] = {}
    for item in items:
        path, sep, raw = item.partition("=")
        method, *fields = path.split(".")
        if not sep or method not in _METHODS.values() or not fields or not all(fields):
            raise ValueError(
                f"override {item!r} must be METHOD.FIELD=VALUE with METHOD one of "
                f"{sorted(_METHODS.values())} (e.g. 'pearl.algo.iterations=256')"
            )
        try:
            value = json.loads(raw)
        except json.JSONDecodeError:
            value = raw
        node = out.setdefault(method, {})
        for name in fields[:-1]:
            node = node.setdefault(name, {})
            if not isinstance(node, dict):
                raise ValueError(f"override {item!r}: {name!r} is already set to a value")
        node[fields[-1]] = value
    return out


def method_names() -> tuple[str, ...]:
    """Every method name: MetaDreamer with each data variant, the baselines with theirs."""
    return tuple(
        f"{name}-{variant}"
        for name, method in _METHODS.items()
        for variant in (VARIANTS if method == "metadreamer" else BASELINE_VARIANTS)
    )


def comparison_reference(methods: Sequence[str], reference: str | None = None) -> str:
    """The method ratios are relative to.

    ``reference`` itself, else `REFERENCE` if among ``methods``, else the first method.

    Raises:
        ValueError: ``reference`` is not among ``methods``.
    """
    if reference is None:
        return REFERENCE if REFERENCE in methods else methods[0]
    if reference not in methods:
        raise ValueError(f"reference {reference!r} is not among the methods {list(methods)}")
    return reference


def parse_method(name: str) -> tuple[str, str]:
    """``"PEARL-R16"`` -> ``("pearl", "R16")``; raises ValueError naming a bad name."""
    method, _, variant = name.partition("-")
    if method not in _METHODS or not variant:
        raise ValueError(
            f"method {name!r} must be '{{Method}}-{{variant}}' with Method one of "
            f"{sorted(_METHODS)} (e.g. 'PEARL-R8', 'MetaDreamer-R8I8')"
        )
    return _METHODS[method], variant


class ComparisonRun:
    """One (method, family, seed) run: its config, run directory and runner."""

    def __init__(
        self,
        name: str,
        family: str,
        seed: int,
        runs_dir: str | Path,
        overrides: Mapping[str, Mapping[str, Any]] | None = None,
    ) -> None:
        method, variant = parse_method(name)
        extra = dict((overrides or {}).get(method, {}))
        self.name, self.family, self.seed, self.method = name, family, seed, method
        if method == "metadreamer":
            self.config = MetaDreamerRunConfig.for_family(
                family, variant=variant, seed=seed, **extra
            )
            # Beside the report's `policy` runs, so that identical runs are shared.
            self.run_dir = Path(runs_dir) / "policy" / self.config.run_name()
        else:
            self.config = BaselineRunConfig.for_family(
                method, family, variant=variant, seed=seed, **extra
            )
            self.run_dir = Path(runs_dir) / "baselines" / self.config.run_name()

    def job(self) -> tuple[str, dict[str, Any], str]:
        """What a worker process needs: method, config dict, run directory."""
        return self.method, self.config.to_dict(), str(self.run_dir)


def _run_job(job: tuple[str, dict[str, Any], str]) -> dict[str, Any]:
    """Runs one comparison job on one thread (one run per core)."""
    torch.set_num_threads(1)
    method, config_dict, run_dir = job
    print(f"running {method} in {run_dir}", flush=True)
    if method == "metadreamer":
        return run_metadreamer(MetaDreamerRunConfig.from_dict(config_dict), run_dir, progress=False)
    return run_baseline(BaselineRunConfig.from_dict(config_dict), run_dir, progress=False)


def comparison_runs(
    families: Sequence[str],
    methods: Sequence[str],
    seeds: Sequence[int],
    runs_dir: str | Path,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
) -> list[ComparisonRun]:
    """Every run of the comparison, configs validated before any work."""
    for name, values in (("families", families), ("methods", methods), ("seeds", seeds)):
        if not list(values):
            raise ValueError(f"{name} must name at least one, got {list(values)}")
    return [
        ComparisonRun(name, family, seed, runs_dir, overrides)
        for family in families
        for name in methods
        for seed in seeds
    ]


def run_comparison(
    families: Sequence[str],
    *,
    methods: Sequence[str] = DEFAULT_METHODS,
    seeds: Sequence[int] = (0, 1, 2),
    runs_dir: str | Path = "runs/compare",
    jobs: int = 1,
    fractions: Sequence[float] = (0.8,),
    reference: str | None = None,
    overrides: Mapping[str, Mapping[str, Any]] | None = None,
    engine: str = "process",
    address: str | None = None,
) -> dict[str, dict[str, Any]]:
    """Runs every method on every family and seed; returns per family its comparison.

    Args:
        families: task family names.
        methods: method names (see the module docstring).
        seeds: seeds of every method.
        runs_dir: where the runs live (``policy/`` for MetaDreamer, ``baselines/`` for others);
            finished runs are reused and interrupted ones resumed.
        jobs: runs in parallel, one process and one thread each.
        fractions: threshold fractions (see `data_efficiency`), one table each: the first is
            the main one, the others go to ``"more_efficiency"``.
        reference: the method ratios are relative to (`comparison_reference`).
        overrides: method ("metadreamer", "pearl", "maml") -> run-config fields, e.g.
            ``{"pearl": {"algo": {"iterations": 10}}}``.
        engine: where the runs execute, "process" or "ray" (`map_jobs`).
        address: a running Ray cluster's address (engine "ray"; None: a local Ray).

    Returns:
        family -> ``{"curves": method -> seed -> curve rows, "random_return": ...,
        "efficiency": data_efficiency(...), "more_efficiency": [...], "configs": run name ->
        config}``.
    """
    if not fractions:
        raise ValueError("fractions must hold at least one threshold fraction")
    check_count("jobs", jobs)
    reference = comparison_reference(methods, reference)
    runs = comparison_runs(families, methods, seeds, runs_dir, overrides)
    check_run_dirs((run.config, run.run_dir) for run in runs)  # before any work
    todo = [run.job() for run in runs]
    metrics = map_jobs(_run_job, todo, jobs, engine=engine, address=address, progress=True)
    baselines = [name for name in BASELINES if name in methods]
    out: dict[str, dict[str, Any]] = {}
    for family in families:
        curves: dict[str, dict[int, list]] = {}
        seconds: dict[str, list[float]] = {}
        references: dict[str, list[float]] = {}
        own: dict[str, dict[str, list[float]]] = {}  # method -> the family's episode metrics
        configs = {}
        for run, run_metrics in zip(runs, metrics, strict=True):
            if run.family != family:
                continue
            curves.setdefault(run.name, {})[run.seed] = read_learning_curve(run.run_dir)
            seconds.setdefault(run.name, []).append(run_metrics["train_seconds"])
            for key in REFERENCE_KEYS:
                value = run_metrics["interpolation"].get(key)
                if value is not None:
                    references.setdefault(key, []).append(value)
            for key, value in run_metrics["interpolation"].items():
                if key.startswith(EPISODE_METRICS_PREFIX) and value is not None:
                    name = key.removeprefix(EPISODE_METRICS_PREFIX)
                    own.setdefault(run.name, {}).setdefault(name, []).append(value)
            configs[run.config.run_name()] = run.config.to_dict()
        means = {key: sum(values) / len(values) for key, values in references.items()}
        random_return = means["random_return"]
        tables = [
            data_efficiency(
                curves,
                random_return,
                fraction=f,
                reference=reference,
                baselines=baselines or list(methods),
            )
            for f in fractions
        ]
        for table in tables:
            table["references"] = means
            for row in table["rows"]:  # wall time of training, evaluation excluded
                row["train_seconds"] = sum(seconds[row["method"]]) / len(seconds[row["method"]])
                if row["method"] in own:
                    row["episode_metrics"] = {
                        name: sum(values) / len(values)
                        for name, values in own[row["method"]].items()
                    }
        out[family] = {
            "curves": curves,
            "random_return": random_return,
            "efficiency": tables[0],
            "more_efficiency": tables[1:],
            "configs": configs,
        }
    return out


def save_comparison(family: str, comparison: Mapping[str, Any], out_dir: str | Path) -> list[Path]:
    """Writes ``{family}__comparison.json`` / ``.md`` / ``.png`` into ``out_dir``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    efficiency = comparison["efficiency"]
    figure = save_figure(
        plot_comparison(
            comparison["curves"],
            efficiency["threshold"],
            title=f"{family}: mean ± std over seeds",
        ),
        out_dir / f"{family}__comparison.png",
    )
    table = out_dir / f"{family}__comparison.md"
    table.write_text("\n".join([f"# {family}", "", *render_data_efficiency(efficiency), ""]))
    data = out_dir / f"{family}__comparison.json"
    data.write_text(json.dumps(comparison, indent=1))
    return [data, table, figure]
