"""Rigid frames for point clouds: PCA frames, the rotation group of the cube, Kabsch alignment,
and the symmetry groups of the embedded categories (used to score "modulo symmetry")."""

from __future__ import annotations

import itertools

import numpy as np

from ..rotation import rotation_about_axis, rotation_about_y


def _check_cloud(name: str, points: np.ndarray, min_points: int = 4) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise ValueError(f"{name}: expected shape (P, 3), got {p.shape}")
    if len(p) < min_points:
        raise ValueError(f"{name}: needs at least {min_points} points, got {len(p)}")
    if not np.isfinite(p).all():
        raise ValueError(f"{name}: contains NaN or inf")
    return p


def pca_frame(points: np.ndarray) -> np.ndarray:
    """Rotation F (3, 3) taking a cloud (P, 3) into its principal frame: rows are the principal axes
    by decreasing variance, each signed so that the cloud's third moment along it is positive, the
    last fixed by det(F) = +1. Equivariant: pca_frame(p @ R.T) = pca_frame(p) @ R.T wherever the
    axes and signs are well defined. Raises ValueError for a degenerate (collinear) cloud."""
    p = _check_cloud("points", points)
    c = p - p.mean(0)
    cov = c.T @ c / len(c)
    w, v = np.linalg.eigh(cov)
    if w[1] < 1e-10 * max(w[2], 1e-300):
        raise ValueError("points: degenerate cloud (all points on a line)")
    axes = v[:, ::-1].T.copy()  # rows, decreasing variance
    for k in range(2):
        skew = np.mean((c @ axes[k]) ** 3)
        if skew < 0:
            axes[k] = -axes[k]
    axes[2] = np.cross(axes[0], axes[1])
    return axes


def cube_rotations() -> np.ndarray:
    """The 24 proper rotations of the cube (signed permutation matrices with det +1): (24, 3, 3)."""
    out = []
    for perm in itertools.permutations(range(3)):
        for signs in itertools.product((1, -1), repeat=3):
            m = np.zeros((3, 3))
            for i, j in enumerate(perm):
                m[i, j] = signs[i]
            if np.linalg.det(m) > 0:
                out.append(m)
    return np.stack(out)


def kabsch(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares rotation R and translation t with b ~ a @ R.T + t. a, b (P, 3)."""
    ca, cb = a.mean(0), b.mean(0)
    h = (a - ca).T @ (b - cb)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    R = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    return R, cb - ca @ R.T


def rotation_angle(R: np.ndarray) -> np.ndarray:
    """Angle (radians) of rotation matrices (..., 3, 3)."""
    tr = np.trace(R, axis1=-2, axis2=-1)
    return np.arccos(np.clip((tr - 1) / 2, -1.0, 1.0))


def symmetry_group(category: str, shape_params: str | None = None) -> np.ndarray:  # noqa: ARG001
    """Rotations (K, 3, 3) mapping an embedded object of ``category`` (in its normalised mesh frame:
    y up, centred) onto itself, at least approximately. The identity comes first."""
    ident = np.eye(3)[None]
    quarter = rotation_about_y(np.arange(4) * np.pi / 2)
    half_y = rotation_about_y(np.array([0.0, np.pi]))
    if category == "box":
        return np.stack([np.eye(3), rotation_about_axis(np.array([1.0, 0, 0]), np.pi),
                         rotation_about_y(np.pi), rotation_about_axis(np.array([0, 0, 1.0]), np.pi)])
    if category == "bottle":
        return rotation_about_y(np.arange(24) * np.pi / 12)
    if category == "stool":
        return quarter
    if category == "table":
        return half_y
    return ident  # chair, mug and anything unknown: no symmetry assumed
