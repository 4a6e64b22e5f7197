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

import ast
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from typing import Any

from tqdm.auto import tqdm

from metadreamer_rl.config import check_count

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
    progress: bool = False,
    desc: str = "runs",
) -> list[Any]:
    """``[function(job) for job in jobs]``, run by ``workers`` at a time on ``engine``.

    With the process engine one worker runs them in this process; more, or Ray, need
    ``function`` and the jobs to pickle. Results come in the order of ``jobs``. ``address``:
    a running Ray cluster's (then the cluster's CPUs set how many run at once). ``progress``:
    a bar of finished jobs, ``desc`` its label.

    A failing job, or Ctrl-C, cancels the jobs not yet started; those running finish first
    (a run stops at its next iteration and saves its checkpoint, see `train_until`).

    Worker processes start by "spawn" once TorchRL is imported (it sets that start method),
    and a spawned worker re-runs the calling script: a script that calls this with more than
    one worker must keep its work under ``if __name__ == "__main__":``. One without the guard
    is refused (RuntimeError) before any worker starts.
    """
    check_count("workers", workers)
    check_count("cpus_per_job", cpus_per_job)
    check_engine(engine, address)
    if not jobs:
        return []
    if engine == "process" and workers > 1:
        _check_main_guard(workers)
    with tqdm(total=len(jobs), desc=desc, unit="run", disable=not progress) as bar:
        if engine == "ray":
            return _ray_map(function, jobs, workers, address, cpus_per_job, bar)
        if workers == 1:
            results = []
            for job in jobs:
                results.append(function(job))
                bar.update(1)
            return results
        return _pool_map(function, jobs, workers, bar)


def _pool_map(function: Callable[[Any], Any], jobs: Sequence[Any], workers: int, bar: tqdm) -> list:
    with ProcessPoolExecutor(
        max_workers=workers, initializer=_die_with_parent, initargs=(os.getpid(),)
    ) as pool:
        futures = [pool.submit(function, job) for job in jobs]
        try:
            for future in as_completed(futures):
                future.result()  # the first failure to happen, at once
                bar.update(1)
        except BaseException:
            # Without this the pool would start every job not yet begun before exiting.
            pool.shutdown(wait=True, cancel_futures=True)
            raise
        return [future.result() for future in futures]


def _check_main_guard(workers: int) -> None:
    """Refuses to start workers that would re-run an unguarded ``__main__`` script."""
    method = multiprocessing.get_start_method(allow_none=True)
    if (method or multiprocessing.get_all_start_methods()[0]) == "fork":
        return  # forked workers do not import the script
    script = _unguarded_main_script()
    if script is not None:
        raise RuntimeError(
            f"map_jobs with workers={workers} starts processes by {method!r}, and each would "
            f"run {script} again: its top-level code has no 'if __name__ == \"__main__\":' "
            "guard. Put the script's work under that guard, or use one worker"
        )


def _unguarded_main_script() -> str | None:
    """The ``__main__`` script a spawned worker would re-run unguarded, else None.

    As `multiprocessing.spawn` does it: a module run with ``-m`` is re-imported by name
    unless it is a package's ``__main__``; a script by its path, as ``"__mp_main__"``. It is
    unguarded when it has top-level calls but no ``if __name__ == "__main__":``.
    """
    main = sys.modules.get("__main__")
    module = getattr(getattr(main, "__spec__", None), "name", None) or ""
    if module.rpartition(".")[2] == "__main__":
        return None
    path = getattr(main, "__file__", None)
    if path is None or not os.path.exists(path):
        return None  # an interactive session or python -c: nothing to re-run
    with open(path, encoding="utf-8") as source:
        try:
            body = ast.parse(source.read()).body
        except SyntaxError:
            return None
    if any(_is_main_guard(statement) for statement in body):
        return None
    definitions = (ast.Import, ast.ImportFrom, ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)
    work = any(
        not isinstance(statement, definitions)
        and any(isinstance(node, ast.Call) for node in ast.walk(statement))
        for statement in body
    )
    return path if work else None


def _is_main_guard(statement: ast.stmt) -> bool:
    """Whether ``statement`` is ``if __name__ == "__main__":`` (either side of the ``==``)."""
    if not isinstance(statement, ast.If) or not isinstance(statement.test, ast.Compare):
        return False
    sides = [statement.test.left, *statement.test.comparators]
    names = any(isinstance(side, ast.Name) and side.id == "__name__" for side in sides)
    main = any(isinstance(side, ast.Constant) and side.value == "__main__" for side in sides)
    return names and main


def _apply(function: Callable[[Any], Any], job: Any) -> Any:
    """A Ray task's body: any callable (a builtin, a partial) as a plain function of a job."""
    return function(job)


def _ray_map(
    function: Callable[[Any], Any],
    jobs: Sequence[Any],
    workers: int,
    address: str | None,
    cpus_per_job: int,
    bar: tqdm,
) -> list[Any]:
    import ray

    started = not ray.is_initialized()
    if started:
        cpus = None if address is not None else workers * cpus_per_job
        ray.init(address=address, num_cpus=cpus, include_dashboard=False)
    try:
        task = ray.remote(num_cpus=cpus_per_job)(_apply)
        refs = [task.remote(function, job) for job in jobs]
        pending = list(refs)
        while pending:
            done, pending = ray.wait(pending)
            ray.get(done)  # a failure at once
            bar.update(len(done))
        return ray.get(refs)
    finally:
        if started:
            ray.shutdown()
