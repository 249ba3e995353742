"""Mergeable per-feature statistics (count, mean, M2, min, max) for normalisation.

Merging uses Chan et al.'s pairwise update, so statistics of shards computed apart combine into
exactly those of the whole (up to float64 rounding)."""

from __future__ import annotations

import numpy as np

from schemas.manifest import FeatureStats

STAT_FEATURES = {"joints": 156, "hand_rot": 30, "obj_rot6d": 6, "obj_trans": 3}


def compute(values: np.ndarray) -> FeatureStats:
    """Statistics of (N, D) values."""
    v = np.asarray(values, dtype=np.float64)
    if v.ndim != 2:
        raise ValueError(f"values: expected shape (N, D), got {v.shape}")
    if len(v) == 0:
        z = [0.0] * v.shape[1]
        return FeatureStats(0, z, z, [float("inf")] * v.shape[1], [float("-inf")] * v.shape[1])
    mean = v.mean(0)
    return FeatureStats(len(v), mean.tolist(), ((v - mean) ** 2).sum(0).tolist(), v.min(0).tolist(), v.max(0).tolist())


def merge(a: FeatureStats, b: FeatureStats) -> FeatureStats:
    if a.count == 0:
        return b
    if b.count == 0:
        return a
    n = a.count + b.count
    ma, mb = np.array(a.mean), np.array(b.mean)
    delta = mb - ma
    mean = ma + delta * (b.count / n)
    m2 = np.array(a.m2) + np.array(b.m2) + delta**2 * (a.count * b.count / n)
    return FeatureStats(n, mean.tolist(), m2.tolist(), np.minimum(a.min, b.min).tolist(),
                        np.maximum(a.max, b.max).tolist())


def std(s: FeatureStats) -> np.ndarray:
    """Population standard deviation (D,)."""
    return np.sqrt(np.array(s.m2) / max(s.count, 1))
