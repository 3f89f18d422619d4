"""Compiled calls in threads: how many at once, and the calls themselves.

XLA:CPU runs one of granjax's small programs (a fit's start, a chunk of a batch, a posterior's
chain) on one core, and the call releases the GIL, so independent calls in threads use the other
cores; each is the same program on the same inputs as in a loop, so the results are bit for bit
the loop's. (Own code, not dask: a thread pool of the standard library is all it takes.)
"""

from __future__ import annotations

import os

__all__ = ["calls", "workers"]


def workers(n_calls: int, *, mesh=None) -> int:
    """How many compiled calls run at once: on a CPU (one device), as many as there are cores
    (and calls). With a ``mesh`` (several devices, see ``granjax.scene._driver._mesh``) or on an
    accelerator, one at a time."""
    import jax

    if mesh is not None or jax.default_backend() != "cpu":
        return 1
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)
    return max(1, min(cores, n_calls))


def calls(fn, items, n_workers: int):
    """``fn(item)`` for every item, in order, yielded as they come; ``n_workers`` at once in
    threads where it is more than 1. On Ctrl-C (or any error) the calls not yet started are
    dropped, not waited for."""
    if n_workers <= 1:
        yield from map(fn, items)
        return
    from concurrent.futures import ThreadPoolExecutor

    pool = ThreadPoolExecutor(n_workers, thread_name_prefix="granjax-call")
    try:
        yield from pool.map(fn, items)
    finally:
        pool.shutdown(wait=True, cancel_futures=True)
