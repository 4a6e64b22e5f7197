"""Work on the second core: beside the updates, and half of a loss's backward pass.

`beside` runs a piece of work (MetaDreamer's encoder steps) on a second thread while the
calling thread goes on (its SAC updates). `backward_concurrently` splits one loss whose terms
build separate graphs, meeting only at the parameters: PyTorch's CPU autograd runs each
backward on the thread that calls it, without the GIL, and accumulates into a shared ``.grad``
under a lock. With two contributions per parameter the sum does not depend on their order
(floating-point addition commutes): the gradients are those of the two passes one after the
other, bit for bit.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from concurrent.futures import Future, ThreadPoolExecutor, wait
from functools import partial
from typing import TypeVar

import torch
from tensordict import TensorDictBase

__all__ = ["backward_concurrently", "beside"]

T = TypeVar("T")

_pools: dict[str, ThreadPoolExecutor] = {}
_pools_lock = threading.Lock()


def _worker_pool(name: str) -> ThreadPoolExecutor:
    """One worker thread per use, made on first use and kept (a thread per call costs more).

    Separate pools, so that work running `beside` may itself use `backward_concurrently`.
    """
    with _pools_lock:
        if name not in _pools:
            _pools[name] = ThreadPoolExecutor(max_workers=1, thread_name_prefix=name)
        return _pools[name]


def _with_threads(work: Callable[[], T], threads: int) -> T:
    torch.set_num_threads(threads)  # a new thread starts at the machine's default
    return work()


@contextlib.contextmanager
def beside(work: Callable[[], T] | None) -> Iterator[Future[T] | None]:
    """Runs ``work()`` on a second thread while the ``with`` body runs on this one.

    Yields its `Future` (None for no work); leaving the block waits for it, whether the body
    finished or raised, so nothing of it outlives the block. ``future.result()`` gives what it
    returned or raises what it raised. ``work`` must touch nothing the body writes, and draw
    its random numbers from generators of its own.
    """
    if work is None:
        yield None
        return
    future = _worker_pool("beside").submit(_with_threads, work, torch.get_num_threads())
    try:
        yield future
    finally:
        wait([future])


def _terms_and_backward(other: Callable[[], TensorDictBase]) -> TensorDictBase:
    terms = other()
    loss_terms = [value for key, value in terms.items() if key.startswith("loss_")]
    if not loss_terms:
        names = list(terms.keys())
        raise ValueError(f"the second term's function returned no loss_* entry: {names}")
    sum(loss_terms).backward()
    return terms.detach()


def backward_concurrently(
    main: torch.Tensor, other: Callable[[], TensorDictBase] | None
) -> TensorDictBase | None:
    """``main.backward()`` here while a second thread computes ``other()`` and backpropagates it.

    ``other`` returns loss terms in TorchRL's way (a TensorDict whose ``loss_*`` entries are
    summed); what it returns comes back detached. Its graph must share no node with ``main``'s
    but the leaves (the parameters): it may read ``main``'s tensors only detached. Random draws
    in ``other`` are deterministic as long as this thread draws none meanwhile (a backward
    pass draws none). ``other`` None is a plain ``main.backward()`` (and returns None).
    """
    if main.ndim != 0:
        shape = tuple(main.shape)
        raise ValueError(f"backward_concurrently needs a scalar loss, got shape {shape}")
    if other is None:
        main.backward()
        return None
    pending = _worker_pool("backward").submit(
        _with_threads, partial(_terms_and_backward, other), torch.get_num_threads()
    )
    try:
        main.backward()
    finally:
        terms = pending.result()  # joins the worker, and raises what it raised
    return terms
