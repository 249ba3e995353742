"""The evaluator's motion representation (FACTS §2, the paper's appendix "Evaluator
representation"): per frame the 52 joints, the object's 6D rotation and translation, and a
128-point BPS of the object moving with it — 156 + 9 + 384 = 549 numbers.

Canonical frame: the whole motion is moved so that the first frame's pelvis stands over the origin
(x = z = 0, height kept) and the first frame faces +z (the facing is the horizontal normal of the
hips' and shoulders' left-to-right line); joints, the object's rotation and its translation are
all expressed in that frame, so the evaluator sees where a motion goes, not where it started.

Dynamic BPS: a fixed set of 128 basis points (the first 128 of :func:`pipeline.objects.bps_basis`,
radius 1 m) centred each frame on the object's posed centroid, axes of the canonical world (they
do not turn with the object, so the deltas carry its rotation); each basis point's delta to the
nearest posed surface point. Computed with one k-d tree in the object's own frame.

Shapes: T frames, 52 joints, P surface points, 549 feature width (``FEATURES``).
"""

from __future__ import annotations

import numpy as np

from pipeline.objects import bps_basis
from pipeline.rotation import matrix_to_rot6d, rotation_about_y
from pipeline.skeleton import JOINT_INDEX

BPS_POINTS = 128
SURFACE_POINTS = 1024  # of the object's stored surface samples (an even subsample)
FEATURES = 52 * 3 + 9 + BPS_POINTS * 3
LAYOUT = {"features": FEATURES, "joints": 52, "object": "rot6d+trans", "bps_points": BPS_POINTS,
          "bps_radius": 1.0, "bps_basis": "pipeline.objects.bps_basis[:128]", "surface_points": SURFACE_POINTS,
          "canonical": "first-frame pelvis over the origin, facing +z", "version": 1}

_LR = [(JOINT_INDEX["left_hip"], JOINT_INDEX["right_hip"]), (JOINT_INDEX["left_shoulder"], JOINT_INDEX["right_shoulder"])]


def canonical_transform(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(Ry (3, 3), offset (3,)) with canonical = Ry (world - offset): the first frame's pelvis
    over the origin, facing +z. joints (T, 52, 3)."""
    first = np.asarray(joints[0], np.float64)
    across = sum(first[r] - first[l] for l, r in _LR)  # left to right
    forward = np.cross([0.0, 1.0, 0.0], across)  # up x (left to right) = facing (SMPL: +z at rest)
    forward[1] = 0.0
    n = np.linalg.norm(forward)
    angle = 0.0 if n < 1e-9 else np.arctan2(forward[0], forward[2])  # heading from +z towards +x
    Ry = rotation_about_y(np.array(-angle))
    offset = np.array([first[0, 0], 0.0, first[0, 2]])
    return np.asarray(Ry, np.float64).reshape(3, 3), offset


def motion_features(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, surface_points: np.ndarray) -> np.ndarray:
    """The (T, 549) float32 evaluator features of one motion. joints (T, 52, 3) world; obj_R
    (T, 3, 3), obj_t (T, 3) the object's pose; surface_points (P, 3) in the object's own frame."""
    from scipy.spatial import cKDTree

    J = np.asarray(joints, np.float64)
    T = len(J)
    if J.ndim != 3 or J.shape[1:] != (52, 3) or T == 0:
        raise ValueError(f"joints: expected shape (T, 52, 3) with T >= 1, got {J.shape}")
    R, t = np.asarray(obj_R, np.float64), np.asarray(obj_t, np.float64)
    if R.shape != (T, 3, 3) or t.shape != (T, 3):
        raise ValueError(f"obj_R, obj_t: expected shapes ({T}, 3, 3), ({T}, 3), got {R.shape}, {t.shape}")
    P = np.asarray(surface_points, np.float64)
    if P.ndim != 2 or P.shape[1] != 3 or len(P) == 0:
        raise ValueError(f"surface_points: expected shape (P, 3) with P > 0, got {P.shape}")
    if len(P) > SURFACE_POINTS:
        P = P[np.linspace(0, len(P) - 1, SURFACE_POINTS).round().astype(int)]
    Ry, off = canonical_transform(J)
    Jc = (J - off) @ Ry.T
    Rc = np.einsum("ij,tjk->tik", Ry, R)
    tc = (t - off) @ Ry.T
    centre = P.mean(0)
    basis = bps_basis()[:BPS_POINTS]
    world_basis = (Rc @ centre + tc)[:, None, :] + basis[None]  # (T, B, 3), canonical world
    local = np.einsum("tji,tbj->tbi", Rc, world_basis - tc[:, None])  # into the object's frame
    _, idx = cKDTree(P).query(local.reshape(-1, 3))
    nearest = np.einsum("tij,tbj->tbi", Rc, P[idx].reshape(T, BPS_POINTS, 3)) + tc[:, None]
    deltas = nearest - world_basis
    return np.concatenate([Jc.reshape(T, 156), matrix_to_rot6d(Rc), tc, deltas.reshape(T, -1)], 1).astype(np.float32)
