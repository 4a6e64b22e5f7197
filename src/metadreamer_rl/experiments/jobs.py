"""Independent runs in parallel: the one job runner of every multi-run command.

Two engines. ``"process"`` (the default) runs them in a local process pool, one process each,
ending when the process that started them does: `concurrent.futures.ProcessPoolExecutor`
workers outlive a parent that is killed (``kill``, an out-of-memory kill, a closed terminal)
and keep writing into run directories that a restarted command then also writes into, so on
Linux each worker asks the kernel for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``).
``"ray"`` (``pip install 'metadreamer-rl[ray]'``) runs each job as a Ray task with its CPU count,
on a local Ray instance of ``workers`` jobs' CPUs or, given an ``address``, on a running Ray
cluster (every node needs the project installed, and the run directories on a shared disk).
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

__all__ = ["ENGINES", "check_engine", "map_jobs"]

ENGINES = ("process", "ray")

_PR_SET_PDEATHSIG = 1  # from <sys/prctl.h>


def _die_with_parent(parent: int) -> None:
    """Pool initializer: SIGTERM to this worker once ``parent`` is gone."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def check_engine(engine: str, address: str | None = None) -> None:
    """Raises ValueError on an unknown engine or an address without Ray; ImportError without ray."""
    if engine not in ENGINES:
        raise ValueError(f"engine must be one of {ENGINES}, got {engine!r}")
    if address is not None and engine != "ray":
        raise ValueError(f"a Ray address ({address!r}) needs engine='ray', got {engine!r}")
    if engine == "ray":
        try:
            import ray  # noqa: F401
        except ImportError:
            raise ImportError("engine='ray' needs ray: pip install 'metadreamer-rl[ray]'") from None


def map_jobs(
    function: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    *,
    engine: str = "process",
    address: str | None = None,
    cpus_per_job: int = 1,
) -> list[Any]:
    """``[function(job) for job in jobs]``, run by ``workers`` at a time on ``engine``.

    With the process engine one worker runs them in this process; more, or Ray, need
    ``function`` and the jobs to pickle. Results come in the order of ``jobs``. ``address``:
    a running Ray cluster's (then the cluster's CPUs set how many run at once).
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if cpus_per_job < 1:
        raise ValueError(f"cpus_per_job must be at least 1, got {cpus_per_job}")
    check_engine(engine, address)
    if not jobs:
        return []
    if engine == "ray":
        return _ray_map(function, jobs, workers, address, cpus_per_job)
    if workers == 1:
        return [function(job) for job in jobs]
    with ProcessPoolExecutor(
        max_workers=workers, initializer=_die_with_parent, initargs=(os.getpid(),)
    ) as pool:
        return list(pool.map(function, jobs))


def _apply(function: Callable[[Any], Any], job: Any) -> Any:
    """A Ray task's body: any callable (a builtin, a partial) as a plain function of a job."""
    return function(job)


def _ray_map(
    function: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    address: str | None,
    cpus_per_job: int,
) -> list[Any]:
    import ray

    started = not ray.is_initialized()
    if started:
        cpus = None if address is not None else workers * cpus_per_job
        ray.init(address=address, num_cpus=cpus, include_dashboard=False)
    try:
        task = ray.remote(num_cpus=cpus_per_job)(_apply)
        return ray.get([task.remote(function, job) for job in jobs])
    finally:
        if started:
            ray.shutdown()
