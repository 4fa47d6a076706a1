"""The pose stage's threads: its compiled loops release the GIL (numba ``nogil``), so a frame's
work is shared among a few threads of one process, with no threading runtime of numba's own
(whose layers here are either not thread-safe or not fork-safe).

The number of threads is OpenCV's (``cv2.setNumThreads``), the stage's one knob: its OpenCV
calls follow it too. Each piece of work (a start's fit, a detection's search) is computed alone,
so the results are the same in any number of threads. The helper threads are made per process
on first use: a child forked from a process that has them makes its own.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import ThreadPoolExecutor

import cv2
import numpy as np

_POOLS: dict = {}
_POOLS_LOCK = threading.Lock()


def stage_threads() -> int:
    """Threads the stage shares its work among: OpenCV's (``cv2.setNumThreads``; 1 when
    OpenCV's threading is off)."""
    return max(1, int(cv2.getNumThreads()))


def _pool(workers: int) -> ThreadPoolExecutor:
    key = (os.getpid(), workers)
    with _POOLS_LOCK:
        pool = _POOLS.get(key)
        if pool is None:
            for old in [k for k in _POOLS if k[0] != key[0]]:  # a parent's, after a fork
                _POOLS.pop(old)
            pool = _POOLS[key] = ThreadPoolExecutor(workers, thread_name_prefix="loop-pose")
        return pool


def in_parallel(run_share, count: int, min_share: int = 2) -> None:
    """``run_share(a, b)`` over ``[0, count)`` split into at most :func:`stage_threads`
    contiguous shares of at least ``min_share`` items: the last share in the calling thread,
    the others in helper threads (an exception in any is raised here)."""
    shares = min(stage_threads(), count // max(min_share, 1))
    if shares <= 1 or threading.current_thread().name.startswith("loop-pose"):
        run_share(0, count)  # one share, or already inside a share: no nesting
        return
    edges = np.linspace(0, count, shares + 1).round().astype(int)
    pool = _pool(shares - 1)
    pending = [pool.submit(run_share, int(a), int(b)) for a, b in zip(edges[:-2], edges[1:-1])]
    run_share(int(edges[-2]), int(edges[-1]))
    for future in pending:
        future.result()


def parallel_map(func, items: list, min_share: int = 1) -> list:
    """``[func(x) for x in items]``, the items shared as :func:`in_parallel` shares them."""
    out = [None] * len(items)

    def run_share(a: int, b: int) -> None:
        for i in range(a, b):
            out[i] = func(items[i])

    in_parallel(run_share, len(items), min_share)
    return out
