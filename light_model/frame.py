"""The 195-number frame of the model (FACTS §1), its parts and its tokens: the one home of the layout.

A frame is body (the first 22 joints, 66 numbers) | hand (the 30 finger joints, 90 numbers, then
the 30 hand rotation scalars) | object (its 6D rotation, the first two columns of R, 6 numbers,
then its translation, 3): LIGHT's three tokens of 66 / 120 / 9 numbers (:data:`SEPARATE`), or
two when the body and hand are one human token (:data:`MERGED`, the ablation's).

Shapes: T frames, 52 joints.
"""

from __future__ import annotations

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
