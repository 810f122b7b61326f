"""A batch of windows computed as shards, one thread each: the training's gradient steps and the
evaluations' predictions use a second core when one is free.

torch releases the GIL inside its operators, and a recurrent pass is one operator call, so two
threads each running half of a batch's windows overlap on two cores. The shard count is a setting
of the calling thread (:func:`threads`, a context manager; 1 outside it), so a training run uses it
and nothing else in the process does (the service's decision threads never see it). Each worker
thread keeps one torch intra-op thread: intra-op threads spin under contention, plain threads wait.

A shard's result goes into a list in shard order, and a sum of per-shard gradients into a parameter
is exact in either order for two shards (float addition commutes), so what a run computes depends on
the shard count, never on which thread finishes first or on the machine's load.
"""

from __future__ import annotations

import concurrent.futures
import threading
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from typing import TypeVar

import torch

T = TypeVar("T")

_local = threading.local()
_pool: concurrent.futures.ThreadPoolExecutor | None = None
_pool_lock = threading.Lock()
MAX_SHARDS = 8


def count() -> int:
    """The calling thread's shard count (1 unless inside :func:`threads`)."""
    return getattr(_local, "n", 1)


@contextmanager
def threads(n: int | None) -> Iterator[None]:
    """Within the block, split batches into ``n`` shards (1 or None: no split) in this thread."""
    k = 1 if n is None else int(n)
    if not 1 <= k <= MAX_SHARDS:
        raise ValueError(f"shard threads must be 1..{MAX_SHARDS}, got {n}")
    before = count()
    _local.n = k
    try:
        yield
    finally:
        _local.n = before


def _workers() -> concurrent.futures.ThreadPoolExecutor:
    global _pool
    with _pool_lock:
        if _pool is None:
            _pool = concurrent.futures.ThreadPoolExecutor(
                MAX_SHARDS - 1, thread_name_prefix="modnn-shard", initializer=torch.set_num_threads, initargs=(1,))
        return _pool


def parts(total: int, n: int | None = None) -> list[slice]:
    """``total`` items as at most ``n`` (default :func:`count`) contiguous, non-empty, near-equal slices."""
    n = min(n or count(), total)
    return [slice(i * total // n, (i + 1) * total // n) for i in range(n)]


def map_parts(fn: Callable[[slice], T], total: int) -> list[T]:
    """``[fn(part) for part in parts(total)]``, the first part in the calling thread and the others in
    worker threads at the same time (in the caller's grad mode); the results in part order."""
    ps = parts(total)
    if len(ps) <= 1:
        return [fn(p) for p in ps]
    grad = torch.is_grad_enabled()  # torch's grad mode is per thread: the workers take the caller's

    def in_worker(part: slice) -> T:
        with torch.set_grad_enabled(grad):
            return fn(part)

    futures = [_workers().submit(in_worker, p) for p in ps[1:]]
    try:
        first = fn(ps[0])
    finally:
        concurrent.futures.wait(futures)  # no shard outlives the call, even when the first raised
    return [first, *(f.result() for f in futures)]
