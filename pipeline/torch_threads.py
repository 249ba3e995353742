"""A fixed thread count for a block of numeric work: results of reductions can depend on the
thread count (torch's intra-op pool, and the BLAS under numpy), and tasks that run side by side
must not oversubscribe the cores.

torch keeps its count per calling thread (OpenMP's setting is thread-local), so blocks running in
the threads of a thread-pool task runner do not disturb each other's torch work; the BLAS limit
(threadpoolctl) is process-wide and only ever lowered to the same value by such blocks."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def torch_threads(n: int):
    """Run with ``n`` torch intra-op threads and at most ``n`` BLAS threads; restore afterwards."""
    import torch
    from threadpoolctl import threadpool_limits

    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        with threadpool_limits(limits=max(1, int(n))):
            yield
    finally:
        torch.set_num_threads(old)
