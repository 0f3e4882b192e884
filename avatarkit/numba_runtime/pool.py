"""Worker threads for the numba kernels (rasterizer, training loss, voxel lookup), independent of OpenMP.

The kernels are plain ``nogil`` numba functions that pull work items from a shared
counter until none is left; this module runs one copy on the calling thread and one on
each pool thread. It replaces numba's ``parallel=True`` for three reasons measured on a
shared two-core machine:

- numba's OpenMP layer loads a second OpenMP runtime next to PyTorch's; whichever of
  the two spins waiting for work takes a core from the other, and sleeping instead
  (``OMP_WAIT_POLICY=PASSIVE``) makes every PyTorch op pay a wake-up;
- a parallel region ends at a barrier, so a worker that the operating system has not
  scheduled yet holds the whole call; here the caller does all the work itself and
  skips workers that had not started by then;
- numba's other layers are not safe to enter from two Python threads at once (the
  ``workqueue`` layer aborts the process), while this pool simply queues.
"""

from __future__ import annotations

import os
import threading
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any, Callable, Optional

import numpy as np

_pool: Optional[ThreadPoolExecutor] = None
_pool_size = 0
_pool_lock = threading.Lock()

PENDING, RUNNING, SKIPPED = 0, 1, 2


def usable_cores() -> int:
    """CPU cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not Linux
        return max(1, os.cpu_count() or 1)


def _get_pool(size: int) -> ThreadPoolExecutor:
    global _pool, _pool_size
    with _pool_lock:
        if _pool is None or _pool_size < size:
            if _pool is not None:
                _pool.shutdown(wait=False)
            _pool = ThreadPoolExecutor(max_workers=size, thread_name_prefix="avatarkit-numba")
            _pool_size = size
        return _pool


def _forget_pool() -> None:
    """In a forked child the pool's threads do not exist: start a new pool on demand."""
    global _pool, _pool_size
    _pool, _pool_size = None, 0


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_forget_pool)


def run_workers(kernel: Callable[..., Any], args: tuple, n_workers: int) -> None:
    """Runs ``kernel(counter, *args)`` on ``n_workers`` threads, the caller's included.

    ``counter`` is a fresh shared [1] int64 array the copies claim work items from
    (``jit.next_item``); the call returns once every item is done.

    Args:
        kernel: a ``nogil`` numba worker.
        args: its arguments after the counter.
        n_workers: threads to use; 1 runs ``kernel`` on the caller's thread only.
    """
    counter = np.zeros(1, np.int64)
    if n_workers <= 1:
        kernel(counter, *args)
        return
    state = [PENDING] * (n_workers - 1)
    lock = threading.Lock()

    def task(w: int) -> None:
        with lock:
            if state[w] == SKIPPED:
                return
            state[w] = RUNNING
        kernel(counter, *args)

    pool = _get_pool(n_workers - 1)
    futures: list[Future] = [pool.submit(task, w) for w in range(n_workers - 1)]
    try:
        kernel(counter, *args)
    finally:
        # Every item is claimed once the caller's copy returns: workers that have not
        # started have nothing left to do, and the ones running finish their last item.
        with lock:
            running = [w for w in range(n_workers - 1) if state[w] == RUNNING]
            state[:] = [SKIPPED if s == PENDING else s for s in state]
        for w in running:
            futures[w].result()
