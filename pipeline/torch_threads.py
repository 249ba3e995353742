"""A fixed intra-op thread count for a block of torch work: results of reductions can depend on
the thread count, and tasks that run side by side must not oversubscribe the cores."""

from __future__ import annotations

import contextlib


@contextlib.contextmanager
def torch_threads(n: int):
    """Run with ``n`` intra-op threads, restoring the previous count afterwards."""
    import torch

    old = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(old)
