"""Distribution metrics on evaluator embeddings (Guo et al. 2022, as used by the paper): FID,
R-precision, MM-Dist, Diversity, Multimodality. Pure numpy; every random choice takes a
``numpy.random.Generator``.

Embeddings are the evaluator's unit-length latents (it is trained on cosine similarities), so
every distance here is Euclidean between unit vectors (0 to 2), a monotone function of the cosine
the evaluator was trained on.

Shapes: N motions (and their N texts), D embedding width.
"""

from __future__ import annotations

import numpy as np


def _check(name: str, a: np.ndarray, n: int | None = None) -> np.ndarray:
    a = np.asarray(a, np.float64)
    if a.ndim != 2 or (n is not None and len(a) != n):
        want = f"({n}, D)" if n is not None else "(N, D)"
        raise ValueError(f"{name}: expected shape {want}, got {a.shape}")
    return a


def fid(real: np.ndarray, fake: np.ndarray) -> float:
    """Fréchet distance between Gaussians fitted to ``real`` (N, D) and ``fake`` (M, D):
    |mu_r - mu_f|^2 + tr(S_r + S_f - 2 (S_r S_f)^(1/2)). The trace of the square root is taken
    as the sum of the square roots of the eigenvalues of S_r^(1/2) S_f S_r^(1/2) (symmetric, the
    same eigenvalues as S_r S_f), so covariances of fewer motions than dimensions (singular) need
    no ridge."""
    a, b = _check("real", real), _check("fake", fake)
    if a.shape[1] != b.shape[1]:
        raise ValueError(f"fake: expected width {a.shape[1]}, got {b.shape[1]}")
    if len(a) < 2 or len(b) < 2:
        raise ValueError(f"FID needs at least 2 motions on each side, got {len(a)} and {len(b)}")
    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    w, V = np.linalg.eigh(s1)
    r1 = (V * np.sqrt(np.clip(w, 0, None))) @ V.T
    root_trace = np.sqrt(np.clip(np.linalg.eigvalsh(r1 @ s2 @ r1), 0, None)).sum()
    return float(max(((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * root_trace, 0.0))


def distances(motion: np.ndarray, text: np.ndarray) -> np.ndarray:
    """(N, M) Euclidean distances between motion (N, D) and text (M, D) embeddings."""
    a, b = _check("motion", motion), _check("text", text)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None] - 2 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def r_precision(motion: np.ndarray, text: np.ndarray, captions: list[str], batch_size: int,
                rng: np.random.Generator, top_k: int = 3) -> np.ndarray:
    """R-precision top-1..``top_k``: the motions, shuffled, in batches of ``batch_size`` (a last
    partial batch is left out); a motion scores at k when its own text is among the k nearest of
    the batch's texts. Texts of the batch whose caption equals the motion's own count as its own
    (a batch may hold two sequences with one caption; which of them ranks first is chance).

    motion, text (N, D) matched row by row; captions (N,). Returns (top_k,). ValueError when N <
    batch_size."""
    a = _check("motion", motion)
    b = _check("text", text, len(a))
    if len(captions) != len(a):
        raise ValueError(f"captions: expected {len(a)}, got {len(captions)}")
    if not isinstance(batch_size, int) or batch_size < 2:
        raise ValueError(f"batch_size: must be an integer >= 2, got {batch_size!r}")
    if len(a) < batch_size:
        raise ValueError(f"R-precision at batch size {batch_size} needs at least {batch_size} motions, got {len(a)}")
    order = rng.permutation(len(a))
    hits, count = np.zeros(top_k), 0
    caps = np.asarray(captions, dtype=object)
    for s in range(0, len(order) - batch_size + 1, batch_size):
        idx = order[s:s + batch_size]
        d = distances(a[idx], b[idx])
        own = np.diag(d)
        same = caps[idx][:, None] == caps[idx][None, :]
        better = ((d < own[:, None]) & ~same).sum(1)  # other captions strictly nearer than its own
        for k in range(top_k):
            hits[k] += (better <= k).sum()
        count += len(idx)
    return hits / count


def mm_dist(motion: np.ndarray, text: np.ndarray) -> float:
    """Mean distance between each motion (N, D) and its own text (N, D)."""
    a = _check("motion", motion)
    b = _check("text", text, len(a))
    return float(np.linalg.norm(a - b, axis=1).mean())


def diversity(embeddings: np.ndarray, rng: np.random.Generator, pairs: int = 300) -> float:
    """Mean distance over ``pairs`` random pairs of distinct motions (N, D) (drawn with
    replacement: sets smaller than ``pairs`` still give ``pairs`` pairs)."""
    e = _check("embeddings", embeddings)
    if len(e) < 2:
        raise ValueError(f"diversity needs at least 2 motions, got {len(e)}")
    i = rng.integers(0, len(e), pairs)
    j = (i + rng.integers(1, len(e), pairs)) % len(e)  # never i itself
    return float(np.linalg.norm(e[i] - e[j], axis=1).mean())


def multimodality(embeddings: np.ndarray, groups: list, rng: np.random.Generator, pairs: int = 10) -> float | None:
    """Mean distance between samples made for the same prompt (reference): per group with at
    least 2 samples, ``pairs`` random pairs of distinct members. embeddings (N, D); groups (N,)
    the group key of each row. None when no group has two samples."""
    e = _check("embeddings", embeddings)
    if len(groups) != len(e):
        raise ValueError(f"groups: expected {len(e)}, got {len(groups)}")
    by: dict = {}
    for n, g in enumerate(groups):
        by.setdefault(g, []).append(n)
    out = []
    for g in sorted(by, key=str):
        m = np.asarray(by[g])
        if len(m) < 2:
            continue
        i = rng.integers(0, len(m), pairs)
        j = (i + rng.integers(1, len(m), pairs)) % len(m)
        out.append(np.linalg.norm(e[m[i]] - e[m[j]], axis=1))
    return float(np.concatenate(out).mean()) if out else None
