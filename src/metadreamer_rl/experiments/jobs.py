"""Independent runs in parallel, one process each, ending when the process that started them does.

`concurrent.futures.ProcessPoolExecutor` workers outlive a parent that is killed (``kill``,
an out-of-memory kill, a closed terminal): they keep training, and keep writing into the run
directories that a restarted command then also writes into. On Linux each worker here asks the
kernel for SIGTERM when its parent dies (``prctl(PR_SET_PDEATHSIG)``); elsewhere the pool
behaves as the standard one.
"""

from __future__ import annotations

import ctypes
import os
import signal
import sys
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor
from typing import Any

__all__ = ["map_jobs"]

_PR_SET_PDEATHSIG = 1  # from <sys/prctl.h>


def _die_with_parent(parent: int) -> None:
    """Pool initializer: SIGTERM to this worker once ``parent`` is gone."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    if os.getppid() != parent:  # the parent died before the request was made
        os._exit(1)


def map_jobs(function: Callable[[Any], Any], jobs: Sequence[Any], workers: int) -> list[Any]:
    """``[function(job) for job in jobs]``, run by ``workers`` processes.

    One worker runs them in this process; more need ``function`` and the jobs to pickle.
    Results come in the order of ``jobs``.
    """
    if workers < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    if workers == 1:
        return [function(job) for job in jobs]
    with ProcessPoolExecutor(
        max_workers=workers, initializer=_die_with_parent, initargs=(os.getpid(),)
    ) as pool:
        return list(pool.map(function, jobs))
