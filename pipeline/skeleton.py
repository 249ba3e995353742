"""The 52-joint SMPL-H skeleton (FACTS §1): names, parents, joint groups, proportions."""

from __future__ import annotations

import numpy as np

_BODY = [
    ("pelvis", -1), ("left_hip", 0), ("right_hip", 0), ("spine1", 0), ("left_knee", 1),
    ("right_knee", 2), ("spine2", 3), ("left_ankle", 4), ("right_ankle", 5), ("spine3", 6),
    ("left_foot", 7), ("right_foot", 8), ("neck", 9), ("left_collar", 9), ("right_collar", 9),
    ("head", 12), ("left_shoulder", 13), ("right_shoulder", 14), ("left_elbow", 16),
    ("right_elbow", 17), ("left_wrist", 18), ("right_wrist", 19),
]
FINGERS = ("index", "middle", "pinky", "ring", "thumb")


def _hand(side: str, wrist: int, first: int) -> list[tuple[str, int]]:
    out = []
    for f, finger in enumerate(FINGERS):
        base = first + 3 * f
        out += [(f"{side}_{finger}1", wrist), (f"{side}_{finger}2", base), (f"{side}_{finger}3", base + 1)]
    return out


_ALL = _BODY + _hand("left", 20, 22) + _hand("right", 21, 37)
JOINT_NAMES: tuple[str, ...] = tuple(n for n, _ in _ALL)
PARENTS: np.ndarray = np.array([p for _, p in _ALL], dtype=np.int64)
NUM_JOINTS = 52
# genders of body models, in the order of the body-shape one-hot (light_model) and of SMPL-H files
GENDERS = ("neutral", "male", "female")
JOINT_INDEX = {n: i for i, n in enumerate(JOINT_NAMES)}

LEFT_HAND = np.arange(22, 37)
RIGHT_HAND = np.arange(37, 52)
HAND_JOINTS = np.arange(22, 52)
LEFT_WRIST, RIGHT_WRIST = 20, 21
# HumanML3D foot convention: left = [7, 10], right = [8, 11]; stored in this order.
FOOT_JOINTS = np.array([7, 10, 8, 11])

# Bones as (child, parent) pairs, all joints but the root.
BONES = np.array([(j, int(PARENTS[j])) for j in range(1, NUM_JOINTS)], dtype=np.int64)

# Drillis & Contini segment lengths as fractions of standing height (FACTS §1).
PROPORTIONS = {
    "shoulder_height": 0.818, "shoulder_width": 0.259, "hip_width": 0.191, "hip_height": 0.530,
    "knee_height": 0.285, "ankle_height": 0.039, "upper_arm": 0.186, "forearm": 0.146,
    "hand": 0.108, "thigh": 0.245, "shank": 0.246, "foot_length": 0.152, "foot_width": 0.055,
    "head": 0.130,
}


def bone_vectors(joints):
    """joints (..., 52, 3), numpy or torch -> (..., 51, 3): p_child - p_parent of each bone of
    :data:`BONES`, in its order."""
    return joints[..., BONES[:, 0], :] - joints[..., BONES[:, 1], :]


def bone_lengths(joints: np.ndarray) -> np.ndarray:
    """Per-frame bone lengths.

    joints: (..., 52, 3) positions. Returns (..., 51) lengths, in the order of :data:`BONES`.
    """
    joints = np.asarray(joints)
    if joints.shape[-2:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints: expected shape (..., 52, 3), got {joints.shape}")
    return np.linalg.norm(bone_vectors(joints), axis=-1)


def hand_rotation_scalars(joints: np.ndarray) -> np.ndarray:
    """The 30 hand "rotation scalars" (FACTS §1) estimated from joint positions.

    joints (T, 52, 3) -> (T, 30): for each finger joint, the flexion angle between its parent bone
    and its own bone; the third joint of each finger, whose child is not a joint, takes 0.7 of the
    second's angle (the coupling of distal and middle flexion).
    """
    T = joints.shape[0]
    out = np.zeros((T, 30))
    for h, first in enumerate((22, 37)):
        for f in range(5):
            j1, j2, j3 = first + 3 * f, first + 3 * f + 1, first + 3 * f + 2
            wrist = PARENTS[j1]
            for k, (a, b, c) in enumerate([(wrist, j1, j2), (j1, j2, j3)]):
                u = joints[:, b] - joints[:, a]
                v = joints[:, c] - joints[:, b]
                cos = np.sum(u * v, -1) / np.maximum(np.linalg.norm(u, axis=-1) * np.linalg.norm(v, axis=-1), 1e-9)
                out[:, 15 * h + 3 * f + k] = np.arccos(np.clip(cos, -1, 1))
            out[:, 15 * h + 3 * f + 2] = 0.7 * out[:, 15 * h + 3 * f + 1]
    return out
