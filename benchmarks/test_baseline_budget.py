"""Budget of the baselines: a default Navigation-2D run of PEARL and of MAML under 15 minutes,
and what one PEARL update costs beside a SAC update on the same networks and batch.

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
import torch

from metadreamer_rl import keys
from metadreamer_rl.experiments.baselines import BaselineRunConfig
from metadreamer_rl.experiments.metadreamer import MetaDreamerRunConfig, held_out_splits
from metadreamer_rl.families.navigation2d import NAVIGATION2D
from metadreamer_rl.modules.actor_critic import make_sac_agent, make_sac_loss, make_value_network

# A sibling in benchmarks/: the report's group names and the budget it checks.
from report import BUDGET_GROUP, BUDGET_SECONDS, PEARL_LONG_ITERATIONS, PEARL_UPDATE_GROUP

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


# ---- what one PEARL update costs ----------------------------------------------------------------
PEARL_ROUNDS, PEARL_WARMUP_ROUNDS = 30, 3


def _pearl_trainer():
    """PEARL at its Navigation-2D defaults, after pretraining and one iteration's collection."""
    trainer = BaselineRunConfig.for_family("pearl", FAMILY).make_trainer()
    trainer.pretrain()
    trainer.collect()
    return trainer


def _sac_update(trainer, value: bool, hidden_dim: int, num_layers: int):
    """One SAC update on PEARL's batch, z given (no encoder, no per-task draws)."""
    c = trainer.config
    nets = {"latent_dim": c.latent_dim, "hidden_dim": hidden_dim, "num_layers": num_layers}
    actor, qvalue = make_sac_agent(trainer.env_class, **nets)
    extra = {"value_network": make_value_network(trainer.env_class, **nets)} if value else {}
    objective = make_sac_loss(
        actor, qvalue, discrete=False, gamma=c.gamma, alpha_init=1.0, fixed_alpha=True, **extra
    )
    loss = objective.loss
    task_ids = trainer.tasks.task_ids.tolist() * (c.meta_batch // len(trainer.tasks))
    batch = trainer.rl_replay.sample_per_task(c.batch_size_per_task, task_ids)
    batch = batch.reshape(-1)
    batch.set(keys.LATENT_SAMPLE, torch.randn(batch.shape[0], c.latent_dim))
    batch.set((keys.NEXT, keys.LATENT_SAMPLE), batch.get(keys.LATENT_SAMPLE))
    optimizer = torch.optim.Adam(loss.parameters(), lr=c.lr)

    def update() -> None:
        out = loss(batch)
        total = sum(v for k, v in out.items() if k.startswith("loss_"))
        optimizer.zero_grad()
        total.backward()
        optimizer.step()
        objective.target_updater.step()

    return update, batch.shape[0]


@pytest.mark.parametrize("subject", ["sac", "sac+value", "pearl", "metadreamer-sac"])
def test_pearl_update(benchmark, subject: str) -> None:
    trainer = _pearl_trainer()
    c = trainer.config
    hidden_dim, num_layers = c.hidden_dim, c.num_layers
    if subject == "metadreamer-sac":  # MetaDreamer's SAC networks, for scale
        loop = MetaDreamerRunConfig.for_family(FAMILY, variant="R8").loop_config()
        hidden_dim, num_layers = loop.hidden_dim, loop.num_layers
    if subject == "pearl":
        update, batch_size = trainer.update, c.meta_batch * c.batch_size_per_task
    else:
        update, batch_size = _sac_update(trainer, subject == "sac+value", hidden_dim, num_layers)
    benchmark.group = PEARL_UPDATE_GROUP
    benchmark.extra_info.update(
        subject=subject,
        family=FAMILY,
        batch_size=batch_size,
        context_transitions=c.meta_batch * c.embedding_batch_size if subject == "pearl" else 0,
        hidden_dim=hidden_dim,
        num_layers=num_layers,
        # Updates of a run of PEARL_LONG_ITERATIONS iterations, for the report's projection.
        long_run_updates=PEARL_LONG_ITERATIONS * c.train_steps_per_iteration,
        long_run_iterations=PEARL_LONG_ITERATIONS,
        reference=subject == "sac",
    )
    benchmark.pedantic(update, rounds=PEARL_ROUNDS, warmup_rounds=PEARL_WARMUP_ROUNDS)
