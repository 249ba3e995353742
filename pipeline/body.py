"""The body proxy: capsules on the 52-joint skeleton, with a differentiable signed distance.

No SMPL files are needed: each capsule is the segment between two joints (or a sphere, when both
ends are the same joint) inflated by a radius. Radii are those of an adult of average build, in
metres; :func:`capsule_radii` scales them with the skeleton's size. The signed distance of a point
to the body is the minimum over capsules of (distance to the segment - radius): negative inside.

Shapes: K capsules, T frames, P points, J = 52 joints.
"""

from __future__ import annotations

import numpy as np

from .skeleton import JOINT_INDEX, NUM_JOINTS, bone_lengths

_J = JOINT_INDEX
# (name, joint a, joint b, radius in metres for a body of standing height REFERENCE_HEIGHT)
_CAPSULES = [
    ("pelvis", "pelvis", "spine1", 0.12),
    ("belly", "spine1", "spine2", 0.12),
    ("chest", "spine2", "spine3", 0.13),
    ("upper_chest", "spine3", "neck", 0.11),
    ("neck", "neck", "head", 0.055),
    ("head", "head", "head", 0.10),
    ("left_hip", "pelvis", "left_hip", 0.09),
    ("right_hip", "pelvis", "right_hip", 0.09),
    ("left_thigh", "left_hip", "left_knee", 0.075),
    ("right_thigh", "right_hip", "right_knee", 0.075),
    ("left_shank", "left_knee", "left_ankle", 0.05),
    ("right_shank", "right_knee", "right_ankle", 0.05),
    ("left_foot", "left_ankle", "left_foot", 0.035),
    ("right_foot", "right_ankle", "right_foot", 0.035),
    ("left_collar", "left_collar", "left_shoulder", 0.05),
    ("right_collar", "right_collar", "right_shoulder", 0.05),
    ("left_upper_arm", "left_shoulder", "left_elbow", 0.045),
    ("right_upper_arm", "right_shoulder", "right_elbow", 0.045),
    ("left_forearm", "left_elbow", "left_wrist", 0.035),
    ("right_forearm", "right_elbow", "right_wrist", 0.035),
    ("left_palm", "left_wrist", "left_middle1", 0.02),
    ("right_palm", "right_wrist", "right_middle1", 0.02),
] + [
    (f"{side}_{finger}{k}", f"{side}_{finger}{k}", f"{side}_{finger}{k + 1}", 0.008)
    for side in ("left", "right") for finger in ("index", "middle", "pinky", "ring", "thumb") for k in (1, 2)
]

CAPSULE_NAMES: tuple[str, ...] = tuple(c[0] for c in _CAPSULES)
CAPSULE_JOINTS: np.ndarray = np.array([(_J[a], _J[b]) for _, a, b, _ in _CAPSULES], dtype=np.int64)  # (K, 2)
CAPSULE_RADII: np.ndarray = np.array([c[3] for c in _CAPSULES])  # (K,)
NUM_CAPSULES = len(_CAPSULES)
# the capsules of the body without the hands (palms and fingers): (K',) indices
BODY_CAPSULES: np.ndarray = np.array([i for i, c in enumerate(_CAPSULES) if "palm" not in c[0] and c[3] > 0.01])
REFERENCE_HEIGHT = 1.70
# thigh + shank of the reference body (FACTS §1 proportions), to scale radii to a skeleton
_REFERENCE_LEG = (0.245 + 0.246) * REFERENCE_HEIGHT


def capsule_radii(joints: np.ndarray) -> np.ndarray:
    """Radii (K,) scaled with the skeleton's leg length. joints (T, 52, 3) or (52, 3)."""
    j = np.asarray(joints, dtype=np.float64).reshape(-1, NUM_JOINTS, 3)
    bl = bone_lengths(j).mean(0)
    leg = bl[_J["left_knee"] - 1] + bl[_J["left_ankle"] - 1]  # bones are indexed by child - 1
    scale = float(np.clip(leg / _REFERENCE_LEG, 0.6, 1.4)) if np.isfinite(leg) and leg > 0 else 1.0
    return CAPSULE_RADII * scale


def capsule_radii_torch(joints, mask):
    """:func:`capsule_radii` of a batch on torch tensors: joints (N, T, 52, 3), mask (N, T) the
    real frames (1/0 or bool) -> radii (N, K), each sample's leg length the mean over its real
    frames (a sample with none keeps the reference radii)."""
    m = mask.to(joints.dtype)
    bone = lambda a, b: (joints[..., _J[a], :] - joints[..., _J[b], :]).norm(dim=-1)  # noqa: E731  (N, T)
    leg = ((bone("left_knee", "left_hip") + bone("left_ankle", "left_knee")) * m).sum(1) / m.sum(1).clamp_min(1)
    scale = (leg / _REFERENCE_LEG).clamp(0.6, 1.4)
    scale = scale.where((m.sum(1) > 0) & (leg > 0), scale.new_ones(()))
    return scale[:, None] * joints.new_tensor(CAPSULE_RADII)[None]


def capsule_depths_torch(points, joints, radii, capsules: np.ndarray | None = None):
    """How deep each point lies inside the body's capsules, differentiable in points and joints:
    the maximum over the capsules of (radius - distance to its segment), 0 outside every one (the
    depth :func:`pipeline.metrics.capsule_depths` measures). points (..., P, 3) and joints
    (..., 52, 3) in one frame, radii (..., K) of all K capsules (:func:`capsule_radii_torch`);
    ``capsules``: indices of the capsules counted (None: all). Returns (..., P)."""
    ends = CAPSULE_JOINTS if capsules is None else CAPSULE_JOINTS[capsules]
    r = radii if capsules is None else radii[..., capsules]
    a, b = joints[..., ends[:, 0], :], joints[..., ends[:, 1], :]  # (..., K, 3)
    d = segment_distance_torch(points[..., :, None, :], a[..., None, :, :], b[..., None, :, :])  # (..., P, K)
    return (r[..., None, :] - d).clamp_min(0).amax(-1)


def joint_capsules(joint: int) -> np.ndarray:
    """Indices of the capsules that have ``joint`` as an end."""
    return np.flatnonzero((CAPSULE_JOINTS == joint).any(1))


def segment_distance(points: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Distance of points to segments, numpy. points (..., 3), a/b (..., 3) broadcast -> (...)."""
    ab = b - a
    denom = np.maximum(np.sum(ab * ab, -1), 1e-12)
    s = np.clip(np.sum((points - a) * ab, -1) / denom, 0.0, 1.0)
    return np.linalg.norm(points - (a + s[..., None] * ab), axis=-1)


def segment_distance_torch(points, a, b):
    """Differentiable :func:`segment_distance` on torch tensors (broadcasting, (..., 3) -> (...))."""
    ab = b - a
    denom = (ab * ab).sum(-1).clamp_min(1e-12)
    s = (((points - a) * ab).sum(-1) / denom).clamp(0.0, 1.0)
    d = points - (a + s[..., None] * ab)
    return (d * d).sum(-1).clamp_min(1e-12).sqrt()


def body_signed_distance(points: np.ndarray, joints: np.ndarray, radii: np.ndarray | None = None,
                         chunk: int = 64) -> np.ndarray:
    """Signed distance of points to the capsule body, per frame. points (T, P, 3), joints (T, 52, 3)
    -> (T, P); negative inside. ``radii`` (K,) defaults to :func:`capsule_radii` of ``joints``."""
    pts = np.asarray(points, dtype=np.float64)
    J = np.asarray(joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {J.shape}")
    if pts.ndim != 3 or pts.shape[0] != J.shape[0] or pts.shape[2] != 3:
        raise ValueError(f"points: expected shape (T, P, 3) with T = {J.shape[0]}, got {pts.shape}")
    r = capsule_radii(J) if radii is None else np.asarray(radii, dtype=np.float64)
    a, b = J[:, CAPSULE_JOINTS[:, 0]], J[:, CAPSULE_JOINTS[:, 1]]  # (T, K, 3)
    out = np.empty(pts.shape[:2])
    for s in range(0, pts.shape[1], chunk):
        p = pts[:, s:s + chunk, None, :]  # (T, c, 1, 3)
        d = segment_distance(p, a[:, None], b[:, None]) - r  # (T, c, K)
        out[:, s:s + chunk] = d.min(-1)
    return out
