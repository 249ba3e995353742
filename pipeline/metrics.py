"""The one home of the HOI quality metrics (FACTS §2).

Sign convention: signed distances are negative inside the object. All lengths in metres.
"""

from __future__ import annotations

import numpy as np

from .skeleton import FOOT_JOINTS, HAND_JOINTS, bone_lengths

GROUND_CONTACT_HEIGHT = 0.05  # FACTS §2: foot height for ground contact
SKATING_SPEED = 0.025  # FACTS §2 (GMD): metres per frame
FLOATING_HEIGHT = 0.02  # an object whose lowest point is higher is off the ground
HOLD_DISTANCE = 0.05  # a hand joint this close to the object holds it (evaluation threshold)


def penetration_joints(distances: np.ndarray) -> float:
    """Public-code penetration: mean over frames x joints of |min(sdf, 0)|.

    distances: (T, J) signed distances of the joints to the object surface."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"distances: expected shape (T, J), got {d.shape}")
    return float(np.maximum(-d, 0.0).mean())


def floating(lowest_point: np.ndarray, hand_distances: np.ndarray) -> float:
    """Fraction of frames where the object is off the ground and no hand holds it.

    lowest_point: (T,) height of the object's lowest point; hand_distances: (T, H) signed
    distances of the hand joints (wrists and fingers) to the object."""
    low = np.asarray(lowest_point, dtype=np.float64)
    held = (np.asarray(hand_distances) < HOLD_DISTANCE).any(1)
    return float(((low > FLOATING_HEIGHT) & ~held).mean())


def bone_length_error(joints: np.ndarray) -> float:
    """Largest deviation of any bone's length from its mean over the sequence. joints (T, 52, 3)."""
    bl = bone_lengths(joints)
    return float(np.abs(bl - bl.mean(0)).max())


def jitter(joints: np.ndarray, fps: float) -> float:
    """Mean joint jerk magnitude (m/s^3). joints (T, J, 3); 0 for T < 4."""
    if len(joints) < 4:
        return 0.0
    jerk = np.diff(joints, n=3, axis=0) * fps**3
    return float(np.linalg.norm(jerk, axis=-1).mean())


def foot_skating(joints: np.ndarray) -> float:
    """Paper's foot-skating ratio: among frames where a foot joint is below 0.05 m, the fraction
    whose planar speed exceeds 0.025 m per frame. joints (T, 52, 3); 0 when no foot is down."""
    feet = joints[:, FOOT_JOINTS]
    if len(feet) < 2:
        return 0.0
    speed = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=0), axis=-1)  # (T-1, 4)
    down = feet[1:, :, 1] < GROUND_CONTACT_HEIGHT
    if not down.any():
        return 0.0
    return float((speed[down] > SKATING_SPEED).mean())


def lowest_point(vertices: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray) -> np.ndarray:
    """Height of the object's lowest vertex per frame. vertices (V, 3), R (T, 3, 3), t (T, 3) -> (T,)."""
    return (np.asarray(obj_R)[:, 1, :] @ np.asarray(vertices, dtype=np.float64).T).min(1) + np.asarray(obj_t)[:, 1]


def hand_distances(distances: np.ndarray) -> np.ndarray:
    """Columns of the hands (wrists and the 30 finger joints) of (T, 52) distances -> (T, 32)."""
    return np.asarray(distances)[:, np.concatenate([[20, 21], HAND_JOINTS])]
