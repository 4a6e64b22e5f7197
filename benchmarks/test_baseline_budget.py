"""Budget of the baselines: a default Navigation-2D run of PEARL and of MAML under 15 minutes.

One iteration of each method at its library defaults (`BaselineRunConfig.for_family`) is timed
on one thread, after pretraining; the projected run time is that times the run's iterations
plus its evaluations (a learning-curve point every ``eval_every`` iterations, and the final
test on two held-out sets). MetaDreamer's default iteration is timed in the same run as the
reference. The finished runs' own ``train_seconds`` (docs/results.md) are the full measurement.

    .venv/bin/python -m pytest benchmarks/test_baseline_budget.py --torch-threads 1
"""

from __future__ import annotations

import time

import pytest

from metadreamer_rl.experiments.baselines import BaselineRunConfig
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig, held_out_splits
from metadreamer_rl.families.navigation2d import NAVIGATION2D

# A sibling in benchmarks/: the report's group name and the budget it checks.
from report import BUDGET_GROUP, BUDGET_SECONDS

FAMILY = "navigation2d"


def _trainer_and_iterations(method: str):
    if method == "metadreamer":
        config = MetaDreamerRunConfig.for_family(FAMILY, variant="R8")
        return config.make_trainer(), config.loop_config().iterations, config.eval_every
    config = BaselineRunConfig.for_family(method, FAMILY)
    return config.make_trainer(), config.algo_config().iterations, config.eval_every


@pytest.mark.parametrize("method", ["metadreamer", "pearl", "maml"])
def test_default_run_fits_the_budget(benchmark, method: str) -> None:
    trainer, iterations, eval_every = _trainer_and_iterations(method)
    trainer.pretrain()
    tasks = held_out_splits(NAVIGATION2D, 0).interpolation
    start = time.perf_counter()
    trainer.evaluate(tasks)
    trainer.evaluate_prior(tasks)
    evaluation_seconds = time.perf_counter() - start

    benchmark.group = BUDGET_GROUP
    benchmark.pedantic(trainer.train_iteration, rounds=1, iterations=1, warmup_rounds=0)
    iteration_seconds = benchmark.stats.stats.mean
    # Curve points after pretraining, every eval_every iterations, and at the end; then the
    # interpolation and extrapolation tests (each about one curve point's work, plus random).
    evaluations = 1 + iterations // eval_every + 2
    projected = iteration_seconds * iterations + evaluation_seconds * evaluations
    benchmark.extra_info.update(
        method=method,
        family=FAMILY,
        iterations=iterations,
        iteration_seconds=iteration_seconds,
        evaluation_seconds=evaluation_seconds,
        projected_run_seconds=projected,
        reference=method == "metadreamer",
    )
    if method != "metadreamer":
        assert projected < BUDGET_SECONDS, f"{method}: projected {projected:.0f} s"
