"""A fixed thread count for a block of numeric work: results of reductions can depend on the
thread count (torch's intra-op pool, and the BLAS under numpy), and tasks that run side by side
must not oversubscribe the cores.

torch keeps its count per calling thread (OpenMP's setting is thread-local), so blocks running in
the threads of a thread-pool task runner do not disturb each other's torch work. The BLAS limit
(threadpoolctl) is process-wide: blocks that overlap in threads of one process share one limit,
set by the first to enter and restored by the last to leave (a block that restored it on its own
way out would lift it under a neighbour still running)."""

from __future__ import annotations

import contextlib
import threading

_LOCK = threading.Lock()
_HELD: dict = {"users": 0, "limits": None, "n": None}


@contextlib.contextmanager
def blas_threads(n: int):
    """At most ``n`` BLAS threads in this process while the block runs (shared with overlapping
    blocks of the same ``n`` in other threads; a block asking for another count nests its own)."""
    from threadpoolctl import threadpool_limits

    n = max(1, int(n))
    with _LOCK:
        shared = _HELD["users"] == 0 or _HELD["n"] == n
        if shared:
            if _HELD["users"] == 0:
                _HELD["limits"], _HELD["n"] = threadpool_limits(limits=n), n
            _HELD["users"] += 1
    if not shared:
        with threadpool_limits(limits=n):
            yield
        return
    try:
        yield
    finally:
        with _LOCK:
            _HELD["users"] -= 1
            if _HELD["users"] == 0:
                _HELD["limits"].restore_original_limits()
                _HELD["limits"] = _HELD["n"] = None


@contextlib.contextmanager
def torch_threads(n: int):
    """Run with ``n`` torch intra-op threads and at most ``n`` BLAS threads; restore afterwards."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        with blas_threads(n):
            yield
    finally:
        torch.set_num_threads(old)
