"""Chamfer distance between point clouds (torch, batched)."""

from __future__ import annotations

import torch


def chamfer(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Symmetric chamfer distance: mean nearest squared distance a->b plus b->a.

    a (N, P, 3), b (N, Q, 3) -> (N,)."""
    if a.ndim != 3 or b.ndim != 3 or a.shape[-1] != 3 or b.shape[-1] != 3 or a.shape[0] != b.shape[0]:
        raise ValueError(f"chamfer: expected (N, P, 3) and (N, Q, 3), got {tuple(a.shape)} and {tuple(b.shape)}")
    d = torch.cdist(a, b).square()  # (N, P, Q)
    return d.min(dim=2).values.mean(dim=1) + d.min(dim=1).values.mean(dim=1)
