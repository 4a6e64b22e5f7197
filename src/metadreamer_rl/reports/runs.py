"""The runs behind a report section: reused when finished with the same config, else run."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import torch

from metadreamer_rl.experiments.jobs import map_jobs
from metadreamer_rl.experiments.run_dirs import check_run_dirs, finished_metrics

__all__ = ["Job", "finished", "run_job", "run_or_reuse"]

Job = tuple[dict[str, Any], str]
"""A run's config as a dict and its run directory."""


def finished(config_class, job: Job) -> dict[str, Any] | None:
    """The metrics of a finished run of exactly this config, defaults included, else None."""
    config_dict, run_dir = job
    resolved = config_class.from_dict(config_dict).resolved_configs()
    return finished_metrics(run_dir, config_dict, resolved, config_class.resolved_fields)


def run_job(config_class, run, job: Job) -> dict[str, Any]:
    """One run of a worker: ``run(config_class.from_dict(config), run_dir)``, on one thread."""
    torch.set_num_threads(1)  # one run per core
    config_dict, run_dir = job
    config = config_class.from_dict(config_dict)
    print(f"running {config.run_name()} in {run_dir}", flush=True)
    return run(config, run_dir, progress=False)


def run_or_reuse(
    config_class,
    jobs: list[Job],
    worker: Callable[[Job], dict[str, Any]],
    num_workers: int,
    *,
    engine: str = "process",
    address: str | None = None,
) -> list[dict[str, Any]]:
    """Every job's metrics: a finished run's where there is one, ``worker``'s for the rest.

    The rest run ``num_workers`` at a time on ``engine`` (`map_jobs`), once every one of their
    directories is known to hold no checkpoint of another config (`check_run_dirs`).
    """
    done = [finished(config_class, job) for job in jobs]
    todo = [job for job, result in zip(jobs, done, strict=True) if result is None]
    check_run_dirs((config_class.from_dict(config), run_dir) for config, run_dir in todo)
    if len(todo) < len(jobs):
        print(f"{len(jobs) - len(todo)} of {len(jobs)} runs are finished and reused", flush=True)
    fresh = iter(map_jobs(worker, todo, num_workers, engine=engine, address=address, progress=True))
    return [result if result is not None else next(fresh) for result in done]
