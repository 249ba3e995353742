"""The 195-number frame of the model (FACTS §1), its parts and its tokens: the one home of the layout.

A frame is body (the first 22 joints, 66 numbers) | hand (the 30 finger joints, 90 numbers, then
the 30 hand rotation scalars) | object (its 6D rotation, the first two columns of R, 6 numbers,
then its translation, 3): LIGHT's three tokens of 66 / 120 / 9 numbers (:data:`SEPARATE`), or
two when the body and hand are one human token (:data:`MERGED`, the ablation's).

Shapes: T frames, 52 joints.
"""

from __future__ import annotations

import functools

import numpy as np
import torch

FRAME = 195
JOINTS = slice(0, 156)  # the 52 joints, (x, y, z) each
BODY = slice(0, 66)  # token 1: the 22 body joints
HAND = slice(66, 186)  # token 2: the 30 finger joints, then the hand scalars
HAND_ROT = slice(156, 186)  # the 30 hand rotation scalars (norms: >= 0)
OBJECT = slice(186, 195)  # token 3: rotation, then translation
OBJ_ROT6D = slice(186, 192)
OBJ_TRANS = slice(192, 195)
MODALITIES = {"body": BODY, "hand": HAND, "object": OBJECT}
SEPARATE = ((0, 66), (66, 186), (186, 195))  # the token columns of a frame: body, hand, object
MERGED = ((0, 186), (186, 195))  # human, object


def frame_features(joints: np.ndarray, hand_rot: np.ndarray, obj_rot6d: np.ndarray, obj_trans: np.ndarray) -> np.ndarray:
    """The frames (T, 195) float32 of a motion: joints (T, 52, 3) or (T, 156), hand_rot (T, 30),
    obj_rot6d (T, 6), obj_trans (T, 3). ValueError naming a part of another shape."""
    J = np.asarray(joints, dtype=np.float32).reshape(len(joints), 52 * 3)
    parts = [J[:, :66], J[:, 66:], np.asarray(hand_rot, np.float32), np.asarray(obj_rot6d, np.float32),
             np.asarray(obj_trans, np.float32)]
    for name, p, w in zip(("joints", "joints", "hand_rot", "obj_rot6d", "obj_trans"), parts, (66, 90, 30, 6, 3),
                          strict=True):
        if p.shape != (len(J), w):
            raise ValueError(f"{name}: expected {len(J)} frames of width {w}, got {p.shape}")
    return np.concatenate(parts, 1)


def frame_parts(frames: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The inverse of :func:`frame_features`: frames (T, 195) -> joints (T, 52, 3), hand_rot
    (T, 30), obj_rot6d (T, 6), obj_trans (T, 3), as they are (no projection onto valid values)."""
    f = np.asarray(frames)
    if f.ndim != 2 or f.shape[1] != FRAME:
        raise ValueError(f"frames: expected shape (T, {FRAME}), got {f.shape}")
    return f[:, JOINTS].reshape(len(f), 52, 3), f[:, HAND_ROT], f[:, OBJ_ROT6D], f[:, OBJ_TRANS]


def feature_levels(levels: torch.Tensor, slices: tuple[tuple[int, int], ...]) -> torch.Tensor:
    """Per-token values (N, L, M) -> the value of every frame feature (N, L, 195): a token's noise
    level (or flag) repeated over its columns ``slices``."""
    widths = torch.tensor([b - a for a, b in slices], device=levels.device)
    return torch.repeat_interleave(levels, widths, dim=-1)


# --------------------------------------------------------------------------- the joints' layout

# data.joints: which joints the model sees as their offset from another joint instead of their
# position: none (the paper's); every joint but the root from its parent (its bone); the 30 finger
# joints from their parents (each finger's first joint from its wrist, the body's 22 joints
# positions); the 30 finger joints each from its own wrist (``hand_local``: no chain along the
# finger, the body's 22 joints positions); or every body joint but the root from the root and the
# fingers as in ``hand_local`` (``root_relative``: the root's trajectory apart from the pose, as
# HumanML3D separates them; the wrists from the root, so each finger joint is two offsets from it)
JOINT_LAYOUTS = ("positions", "offsets", "finger_offsets", "hand_local", "root_relative")


def _references(joints: str) -> dict[int, int]:
    """{joint: the joint it is given relative to} of the layout ``joints``."""
    from pipeline.skeleton import HAND_JOINTS, LEFT_HAND, LEFT_WRIST, NUM_JOINTS, PARENTS, RIGHT_HAND, RIGHT_WRIST

    if joints not in JOINT_LAYOUTS:
        raise ValueError(f"joints: must be one of {JOINT_LAYOUTS}, got {joints!r}")
    if joints in ("hand_local", "root_relative"):
        hands = {**{int(j): LEFT_WRIST for j in LEFT_HAND}, **{int(j): RIGHT_WRIST for j in RIGHT_HAND}}
        body = {j: 0 for j in range(1, int(HAND_JOINTS[0]))} if joints == "root_relative" else {}  # 0: the root
        return {**body, **hands}
    relative = {"positions": (), "offsets": range(1, NUM_JOINTS), "finger_offsets": HAND_JOINTS}[joints]
    return {int(j): int(PARENTS[j]) for j in relative}


@functools.lru_cache(maxsize=None)
def _layout_matrices(joints: str) -> tuple[np.ndarray, np.ndarray]:
    """D, A (52, 52) of the layout ``joints``: model joints = D @ positions (row j of D is e_j, minus
    e_r for a joint given relative to joint r, an ancestor: its parent, its wrist, or the root) and
    positions = A @ model joints (A = D^-1: row j sums the joint's own and its references' entries,
    down to the first absolute one); both exact 0 / +-1 matrices."""
    D = np.eye(52)
    for j, r in _references(joints).items():
        D[j, r] -= 1.0
    return D, np.rint(np.linalg.inv(D))  # unitriangular with integer entries: its inverse is too


def _relayout(frames, joints: str, way: int):
    """frames (..., 195) numpy or torch with their 52 joints (..., 52, 3) multiplied by the layout's
    matrix ``way`` (0: D, to the layout; 1: A, back to positions); the other columns as they are."""
    if frames.shape[-1] != FRAME:
        raise ValueError(f"frames: expected (..., {FRAME}), got {tuple(frames.shape)}")
    if joints == "positions":
        return frames
    J = frames[..., JOINTS].reshape(*frames.shape[:-1], 52, 3)
    if isinstance(frames, np.ndarray):
        out = frames.copy()
        out[..., JOINTS] = (_layout_matrices(joints)[way].astype(frames.dtype) @ J).reshape(*frames.shape[:-1], 156)
        return out
    # einsum, not m @ J: the batched matmul of N * L (52, 52) @ (52, 3) products is ~6x slower on the CPU
    new = torch.einsum("jk,...kc->...jc", _matrix(joints, way, frames.dtype, frames.device), J)
    return torch.cat([frames[..., :JOINTS.start], new.reshape(*frames.shape[:-1], 156), frames[..., JOINTS.stop:]], -1)


@functools.lru_cache(maxsize=32)
def _matrix(joints: str, way: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """The layout's (52, 52) matrix ``way`` as a tensor of ``dtype`` on ``device``, made once."""
    return torch.as_tensor(_layout_matrices(joints)[way], dtype=dtype, device=device)


def to_layout(frames, joints: str):
    """Frames (..., 195) as stored (joint positions), numpy or torch, with the joints of the layout
    ``joints`` (:data:`JOINT_LAYOUTS`) written as offsets, p_j - p_r(j) (r(j) the joint's parent,
    or its wrist in ``hand_local``, or for a body joint the root in ``root_relative``); the rest
    unchanged (``positions``: the frames themselves). ValueError for another layout or frame width."""
    return _relayout(frames, joints, 0)


def from_layout(frames, joints: str):
    """The inverse of :func:`to_layout`: each relative joint the sum of its offset and its reference
    joint's position."""
    return _relayout(frames, joints, 1)


# --------------------------------------------------------------------------- the canonical frame

FRAMES_OF_REFERENCE = ("world", "canonical")  # data.frame: as stored, or each window turned to face +z


def facing_transform(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The turn about y and the shift that put a pose's root on the ground-plane origin, facing +z:
    p' = R (p - o). joints (52, 3) of one frame. Returns R (3, 3), o (3,) (o's height is 0, so the
    ground stays at y = 0). The facing is the horizontal normal of the line across the hips and the
    shoulders (HumanML3D's); a pose whose line is vertical keeps its heading."""
    from pipeline.skeleton import JOINT_INDEX as ix

    j = np.asarray(joints, np.float64)
    if j.shape != (52, 3):
        raise ValueError(f"joints: expected shape (52, 3), got {j.shape}")
    across = j[ix["left_hip"]] - j[ix["right_hip"]] + j[ix["left_shoulder"]] - j[ix["right_shoulder"]]
    forward = np.cross(across, [0.0, 1.0, 0.0])  # left x up: the way the body faces
    theta = np.arctan2(forward[0], forward[2]) if np.hypot(forward[0], forward[2]) > 1e-9 else 0.0
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])  # turns (sin theta, 0, cos theta) onto +z
    return R, np.array([j[0, 0], 0.0, j[0, 2]])


def transform_frames(frames: np.ndarray, R: np.ndarray, o: np.ndarray) -> np.ndarray:
    """Frames (T, 195) moved rigidly: every joint and the object's translation to R (p - o), the
    object's rotation to R R_obj (its two 6D columns turned by R); the hand scalars are unchanged."""
    f = np.asarray(frames)
    if f.ndim != 2 or f.shape[1] != FRAME:
        raise ValueError(f"frames: expected shape (T, {FRAME}), got {f.shape}")
    R, o = np.asarray(R, f.dtype), np.asarray(o, f.dtype)
    out = f.copy()
    out[:, JOINTS] = ((f[:, JOINTS].reshape(-1, 52, 3) - o) @ R.T).reshape(-1, 156)
    out[:, OBJ_ROT6D] = (f[:, OBJ_ROT6D].reshape(-1, 2, 3) @ R.T).reshape(-1, 6)
    out[:, OBJ_TRANS] = (f[:, OBJ_TRANS] - o) @ R.T
    return out


def untransform_frames(frames: np.ndarray, R: np.ndarray, o: np.ndarray) -> np.ndarray:
    """The inverse of :func:`transform_frames`: p = R^T p' + o."""
    R = np.asarray(R, np.float64)
    return transform_frames(frames, R.T, -(R @ np.asarray(o, np.float64)))
