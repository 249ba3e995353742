"""Skeleton-consistent joints after sampling (``light-hoi sample --skeleton-fit OUT``): the raw
joints moved as little as possible (least squares over every joint of every frame) so that each
bone has one given length in every frame, as a joints-to-body fit holds a sampled motion to one
body. The raw samples stay what the model made; the fitted ones are a second dataset, evaluated
beside them.

The fit is exact in the bone lengths by construction: the joints are written as the root's
position plus, down the tree, each bone's length times a unit direction, and what moves are the
root positions and the directions (from the raw joints' own: forward kinematics with the given
lengths, already exact, not yet closest). Each frame is its own problem of 3 + 3 (J - 1)
numbers, solved by damped Newton steps (Levenberg-Marquardt) with the Jacobian written out: a
joint moves with the root and with every bone on its path to the root, so all frames' normal
equations are built and solved at once, each frame with its own damping and its own stop. A
frame's fit is the same whatever other frames or motions are fitted with it. Gauss-Newton alone
converges slowly here (the residuals are not small against the finger bones); the full Newton
term, kept where it adds curvature, makes it converge in tens of steps to the optimum L-BFGS
reaches in hundreds.

Shapes: T frames, J joints (52 for SMPL-H, :data:`pipeline.skeleton.PARENTS`), J - 1 bones in the
order of :data:`pipeline.skeleton.BONES` (bone j - 1 joins joint j to its parent).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from pipeline.skeleton import PARENTS


@dataclass(frozen=True)
class SkeletonFit:
    joints: np.ndarray  # (T, J, 3) float32: every bone of the given length in every frame
    lengths: np.ndarray  # (T, J - 1) the bone lengths held (metres)
    moved_mean: float  # mean distance a joint moved (metres)
    moved_max: float  # largest distance a joint moved (metres)
    iterations: int  # damped Newton steps of the slowest frame
    converged: bool  # every frame stopped by the tolerance, not by the cap on iterations


def _check(joints: np.ndarray, lengths: np.ndarray | None, parents: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    parents = np.asarray(parents, dtype=np.int64)
    J = len(parents)
    if parents.ndim != 1 or J < 2 or parents[0] != -1 or not all(0 <= parents[j] < j for j in range(1, J)):
        raise ValueError("parents: expected (J,) with parents[0] = -1 and 0 <= parents[j] < j")
    joints = np.asarray(joints, dtype=np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (J, 3) or len(joints) == 0:
        raise ValueError(f"joints: expected shape (T, {J}, 3) with T >= 1, got {joints.shape}")
    if not np.isfinite(joints).all():
        raise ValueError("joints: not finite")
    bones = np.linalg.norm(joints[:, 1:] - joints[:, parents[1:]], axis=-1)  # (T, J - 1)
    if lengths is None:
        lengths = np.median(bones, axis=0)
    lengths = np.asarray(lengths, dtype=np.float64)
    if lengths.shape == (J - 1,):
        lengths = np.broadcast_to(lengths, bones.shape)
    if lengths.shape != bones.shape:
        raise ValueError(f"lengths: expected shape ({J - 1},) or ({len(joints)}, {J - 1}), got {lengths.shape}")
    if not (np.isfinite(lengths).all() and (lengths > 0).all()):
        raise ValueError("lengths: every bone length must be finite and > 0")
    return joints, np.array(lengths)  # a writable copy


def _forward(root: np.ndarray, unit: np.ndarray, lengths: np.ndarray, parents: np.ndarray) -> np.ndarray:
    """Joints (T, J, 3) from root positions (T, 3), unit bone directions (T, J - 1, 3) and bone
    lengths (T, J - 1), parents before children."""
    offsets = unit * lengths[..., None]
    out = [root]
    for j in range(1, len(parents)):
        out.append(out[parents[j]] + offsets[:, j - 1])
    return np.stack(out, axis=1)


def _on_path(parents: np.ndarray) -> np.ndarray:
    """(J, J - 1) 0/1: whether bone b (joint b + 1 to its parent) lies on joint j's path to the root."""
    J = len(parents)
    M = np.zeros((J, J - 1))
    for j in range(1, J):
        M[j] = M[parents[j]]
        M[j, j - 1] = 1.0
    return M


def fit_skeleton(joints: np.ndarray, lengths: np.ndarray | None = None, parents: np.ndarray = PARENTS,
                 iterations: int = 100, tolerance: float = 1e-7) -> SkeletonFit:
    """The joints closest to ``joints`` (T, J, 3; metres) in the sum of squared distances whose
    bone j - 1 (joint j to ``parents[j]``) has length ``lengths[..., j - 1]`` in every frame.
    ``lengths``: (J - 1,) for every frame, (T, J - 1) per frame, or None for each bone's median
    over the frames. A frame stops when its step moves no joint more than ``tolerance`` metres,
    or after ``iterations`` steps; the lengths are exact wherever it stops. ValueError naming a
    bad input."""
    raw, L = _check(joints, lengths, parents)
    parents = np.asarray(parents, dtype=np.int64)
    T, J, _ = raw.shape
    B = J - 1
    M = _on_path(parents)  # (J, B)
    shared = M.T @ M  # (B, B): joints below both bones
    below = shared.diagonal().copy()  # (B,): joints below each bone
    shared3 = np.kron(shared, np.ones((3, 3)))  # (3B, 3B)
    block = 3 * np.arange(B)[:, None, None]
    rows, cols = block + np.arange(3)[:, None], block + np.arange(3)[None, :]  # (B, 3, 3): bone b's own block
    d = raw[:, 1:] - raw[:, parents[1:]]
    norm = np.linalg.norm(d, axis=-1, keepdims=True)
    flat = norm[..., 0] < 1e-12  # a bone of no length has no direction: any will do
    d[flat], norm[flat] = (0.0, 1.0, 0.0), 1.0
    unit, root = d / norm, raw[:, 0].copy()
    X = _forward(root, unit, L, parents)
    cost = 0.5 * ((X - raw) ** 2).sum(axis=(1, 2))
    damping = np.full(T, 1e-3)
    active = np.ones(T, dtype=bool)
    eye3 = np.eye(3)
    steps = np.zeros(T, dtype=np.int64)
    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if not len(idx):
            break
        u, r, lt = unit[idx], X[idx] - raw[idx], L[idx]
        n = len(idx)
        # d(joint j) / d(root) = I; d(joint j) / d(turn e of bone b) = L_b (I - u_b u_b^T) when b is on
        # j's path. The normal equations of half the squared residuals, H step = -g, in the order
        # (root, bone 0, ..., bone B - 1):
        along = u[..., :, None] * u[..., None, :]  # (n, B, 3, 3)
        P = lt[..., None, None] * (eye3 - along)  # (n, B, 3, 3), symmetric
        R = np.matmul(M.T, r)  # (n, B, 3): the residuals of the joints below each bone, summed
        H = np.empty((n, 3 + 3 * B, 3 + 3 * B))
        H[:, :3, :3] = J * eye3
        H[:, 3:, :3] = (below[None, :, None, None] * P).reshape(n, 3 * B, 3)
        H[:, :3, 3:] = H[:, 3:, :3].transpose(0, 2, 1)
        Pv = P.reshape(n, 3 * B, 3)
        dd = np.matmul(Pv, Pv.transpose(0, 2, 1)) * shared3  # block (b, c): shared_bc P_b P_c
        # Newton's term where it adds curvature: a turned direction leaves the sphere to second order
        # (u -> u + e - |e|^2 u / 2), which the residuals pulling back along the bone weigh (where
        # they pull outward the term would take curvature away, and Gauss-Newton's is kept: a
        # descent step and the basin plain least squares finds). Along its own bone a direction's
        # change does nothing (it is made unit again): that is held at 0.
        bend = np.maximum(-lt * (u * R).sum(-1), 0)  # (n, B)
        dd[:, rows, cols] += bend[..., None, None] * (eye3 - along) + (below * lt ** 2)[..., None, None] * along
        H[:, 3:, 3:] = dd
        g = np.concatenate([r.sum(1), np.matmul(P, R[..., None])[..., 0].reshape(n, 3 * B)], axis=1)
        A = H.copy()
        ii = np.arange(3 + 3 * B)
        A[:, ii, ii] *= 1 + damping[idx, None]  # Levenberg-Marquardt, scaled by the diagonal
        step = -np.linalg.solve(A, g[..., None])[..., 0]
        new_root = root[idx] + step[:, :3]
        turned = u + step[:, 3:].reshape(n, B, 3)
        turned /= np.linalg.norm(turned, axis=-1, keepdims=True)
        newX = _forward(new_root, turned, lt, parents)
        new_cost = 0.5 * ((newX - raw[idx]) ** 2).sum(axis=(1, 2))
        better = new_cost <= cost[idx]
        moved = np.linalg.norm(newX - X[idx], axis=-1).max(axis=1)
        keep = idx[better]
        root[keep], unit[keep], X[keep], cost[keep] = new_root[better], turned[better], newX[better], new_cost[better]
        damping[idx] = np.where(better, damping[idx] / 3, damping[idx] * 4)
        steps[idx] += 1
        active[idx[better & (moved <= tolerance)]] = False
        active[idx[~better & (damping[idx] > 1e8)]] = False  # no step downhill is left: at the optimum
    fitted = _forward(root, unit, L, parents)
    moved = np.linalg.norm(fitted - raw, axis=-1)
    return SkeletonFit(fitted.astype(np.float32), L.copy(), float(moved.mean()), float(moved.max()),
                       int(steps.max()), not bool(active.any()))
