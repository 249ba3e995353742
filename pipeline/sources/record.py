"""What every sequence reader returns, and the conversions every reader applies on ingest:
resampling to the canonical 30 fps and z-up to y-up (DESIGN §3). A source's up axis is data
(``sources[i].up_axis``): "y", "z", or "auto", found from the motion itself (:func:`detect_up_axis`)."""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ..rotation import Z_UP_TO_Y_UP, matrix_to_quat, quat_to_matrix
from ..skeleton import JOINT_INDEX, NUM_JOINTS

CANONICAL_FPS = 30.0
UP_AXES = ("y", "z", "auto")
# auto: the body's mean pelvis->head direction must lie within this angle of +y or +z
AUTO_UP_MAX_DEGREES = 40.0
_UP_CANDIDATES = {"y": np.array([0.0, 1.0, 0.0]), "z": np.array([0.0, 0.0, 1.0])}


@dataclass(frozen=True)
class MeshRef:
    """The object of a read sequence when it is not in an object library: a mesh file."""

    path: str
    category: str
    scale: float = 1.0  # multiply the file's coordinates (unit conversion, OMOMO obj_scale)


@dataclass(frozen=True)
class RawSequence:
    """One sequence as read, before contacts, ids and splits. T frames.

    ``object_name`` names an object of a library in the recipe; ``mesh`` gives the sequence's own
    object instead (readers of real data). Exactly one of them is set.
    """

    origin: str  # where it came from (file path, generator index): for messages, never for keys
    dataset: str
    joints: np.ndarray  # (T, 52, 3) metres, y up
    obj_R: np.ndarray  # (T, 3, 3)
    obj_t: np.ndarray  # (T, 3)
    fps: float = CANONICAL_FPS
    texts: tuple[str, ...] = ()
    betas: np.ndarray | None = None  # (B,)
    gender: str | None = None
    hand_rot: np.ndarray | None = None  # (T, 30)
    object_name: str | None = None
    mesh: MeshRef | None = None
    extra: dict = field(default_factory=dict)
    # SMPL-H parameters the joints came from, when the reader has them: poses (T, 156) axis-angle,
    # trans (T, 3). Kept only where no conversion touches the motion (y up and 30 fps already).
    body_poses: np.ndarray | None = None
    body_trans: np.ndarray | None = None


def validate_raw(seq: RawSequence) -> None:
    """Raise ValueError naming the bad field of a read sequence."""
    T = seq.joints.shape[0] if seq.joints.ndim == 3 else -1
    if seq.joints.shape != (T, NUM_JOINTS, 3) or T < 2:
        raise ValueError(f"joints: expected shape (T, 52, 3) with T >= 2, got {seq.joints.shape}")
    if seq.obj_R.shape != (T, 3, 3):
        raise ValueError(f"obj_rot: expected shape ({T}, 3, 3), got {seq.obj_R.shape}")
    if seq.obj_t.shape != (T, 3):
        raise ValueError(f"obj_trans: expected shape ({T}, 3), got {seq.obj_t.shape}")
    if seq.hand_rot is not None and seq.hand_rot.shape != (T, 30):
        raise ValueError(f"hand_rot: expected shape ({T}, 30), got {seq.hand_rot.shape}")
    for name, arr in (("joints", seq.joints), ("obj_rot", seq.obj_R), ("obj_trans", seq.obj_t)):
        bad = ~np.isfinite(arr.reshape(T, -1)).all(1)
        if bad.any():
            frames = np.flatnonzero(bad)
            shown = ", ".join(str(int(f)) for f in frames[:5]) + (", ..." if len(frames) > 5 else "")
            raise ValueError(f"{name}: NaN or inf in {len(frames)} of {T} frames (frame {shown})")
    ortho = np.abs(np.einsum("tji,tjk->tik", seq.obj_R, seq.obj_R) - np.eye(3)).max()
    if ortho > 1e-3 or (np.linalg.det(seq.obj_R) < 0).any():
        raise ValueError(f"obj_rot: not rotation matrices (max |R^T R - I| = {ortho:.2g})")
    if not seq.fps > 0:
        raise ValueError(f"fps: must be positive, got {seq.fps}")
    if (seq.object_name is None) == (seq.mesh is None):
        raise ValueError("object: exactly one of a library object name or a mesh must be given")


def z_up_to_y_up(seq: RawSequence) -> RawSequence:
    """Rotate a z-up sequence into the y-up world (the object's mesh frame is unchanged)."""
    Z = Z_UP_TO_Y_UP
    return replace(seq, joints=seq.joints @ Z.T, obj_R=Z @ seq.obj_R, obj_t=seq.obj_t @ Z.T)


def detect_up_axis(joints: np.ndarray, max_degrees: float = AUTO_UP_MAX_DEGREES) -> str:
    """The up axis of a motion, found from the body alone: "y" or "z".

    joints: (T, 52, 3) world positions in the SMPL-H order (FACTS §1). The body's up direction is
    the mean over frames of the unit pelvis->head vector (joints 0 -> 15); the axis among +y and +z
    that it lies closest to is up, provided the angle is at most ``max_degrees`` *and* the direction
    is consistent over the sequence (the mean of unit vectors is shorter when it wanders: its
    projection on the axis must reach cos(max_degrees)). A lying, upside-down or tumbling body has
    no clear up axis: ValueError naming ``up_axis`` and the direction found (give the axis instead).
    """
    j = np.asarray(joints, dtype=np.float64)
    if j.ndim != 3 or j.shape[1:] != (NUM_JOINTS, 3) or len(j) < 1:
        raise ValueError(f"joints: expected shape (T, 52, 3), got {j.shape}")
    spine = j[:, JOINT_INDEX["head"]] - j[:, JOINT_INDEX["pelvis"]]
    length = np.linalg.norm(spine, axis=1)
    ok = np.isfinite(length) & (length > 1e-6)
    if not ok.any():
        raise ValueError("up_axis: auto cannot tell the up axis: the pelvis and head coincide in every frame")
    mean = (spine[ok] / length[ok, None]).mean(0)
    score = {axis: float(mean @ e) for axis, e in _UP_CANDIDATES.items()}
    best = max(score, key=score.get)
    if score[best] >= np.cos(np.radians(max_degrees)):
        return best
    norm = float(np.linalg.norm(mean))

    def angle(axis):
        return np.degrees(np.arccos(np.clip(score[axis] / norm, -1, 1))) if norm > 1e-9 else 90.0

    shown = ", ".join(f"{v:+.2f}" for v in mean / max(norm, 1e-12))
    raise ValueError(
        f"up_axis: auto found no clear up axis: the body's mean pelvis->head direction is ({shown}) "
        f"(consistency {norm:.2f}), {angle('y'):.0f} deg from +y and {angle('z'):.0f} deg from +z "
        f"(at most {max_degrees:g} deg needed); the body lies, is upside down or the axis is neither "
        "y nor z: give sources[i].up_axis as 'y' or 'z'")


def _slerp(q0: np.ndarray, q1: np.ndarray, w: np.ndarray) -> np.ndarray:
    dot = np.sum(q0 * q1, -1, keepdims=True)
    q1 = np.where(dot < 0, -q1, q1)
    dot = np.abs(dot)
    theta = np.arccos(np.clip(dot, -1, 1))
    s = np.sin(theta)
    small = theta < 1e-6
    a = np.where(small, 1 - w, np.sin((1 - w) * theta) / np.where(small, 1, s))
    b = np.where(small, w, np.sin(w * theta) / np.where(small, 1, s))
    q = a * q0 + b * q1
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def resample(seq: RawSequence, fps: float = CANONICAL_FPS) -> RawSequence:
    """Resample to ``fps``: positions linearly, object rotation by slerp. Same duration (the last
    output frame is at or before the last input frame)."""
    if abs(seq.fps - fps) < 1e-9:
        return seq
    T = seq.joints.shape[0]
    duration = (T - 1) / seq.fps
    n = int(np.floor(duration * fps + 1e-9)) + 1
    src = np.arange(n) * (seq.fps / fps)
    i0 = np.clip(np.floor(src).astype(int), 0, T - 1)
    i1 = np.clip(i0 + 1, 0, T - 1)
    w = (src - i0)[:, None]

    def lerp(x):
        flat = x.reshape(T, -1)
        return (flat[i0] * (1 - w) + flat[i1] * w).reshape((n,) + x.shape[1:])

    q = matrix_to_quat(seq.obj_R)
    R = quat_to_matrix(_slerp(q[i0], q[i1], w))
    return replace(seq, joints=lerp(seq.joints), obj_R=R, obj_t=lerp(seq.obj_t), fps=fps,
                   hand_rot=None if seq.hand_rot is None else lerp(seq.hand_rot))


def canonicalise(seq: RawSequence, up_axis: str) -> RawSequence:
    """The conversions every reader applies: validate, z-up -> y-up, resample to 30 fps.

    ``up_axis``: "y", "z" or "auto" (:func:`detect_up_axis` on the sequence's joints). Returns the
    sequence with joints (T', 52, 3), obj_R (T', 3, 3), obj_t (T', 3) in the y-up world at 30 fps;
    ValueError names the bad field."""
    if up_axis not in UP_AXES:
        raise ValueError(f"up_axis: must be one of {list(UP_AXES)}, got {up_axis!r}")
    validate_raw(seq)
    if up_axis == "auto":
        up_axis = detect_up_axis(seq.joints)
    if seq.body_poses is not None and (up_axis == "z" or abs(seq.fps - CANONICAL_FPS) > 1e-9):
        # turning or resampling SMPL-H parameters needs the model (the root turns about its rest
        # joint); the row keeps its joints only, and an smplh export fits them again
        seq = replace(seq, body_poses=None, body_trans=None)
    if up_axis == "z":
        seq = z_up_to_y_up(seq)
    out = resample(seq)
    if len(out.joints) < 2:
        raise ValueError(f"joints: {len(seq.joints)} frames at {seq.fps:g} fps last {(len(seq.joints) - 1) / seq.fps:.3f} s, "
                         f"{len(out.joints)} frame at {CANONICAL_FPS:g} fps; at least 2 are needed")
    return out
