"""The initial target trajectory: the target object put where the source object was.

The target keeps its real-world size (objects of the library are stored in metres; scaling one
would make an object the objects table does not hold). Its pose per frame is the source pose
composed with an offset expressed in the source object's frame,

    R_tgt(t) = R_src(t) Q^T,    t_tgt(t) = t_src(t) + R_src(t) delta(t),

where Q is the rigid rotation the correspondence found (source frame -> target frame) and delta(t)
makes the mapped contact points land where the source contacts were (the centres of the two
bounding boxes coincide when a frame has no contact; frames without contact hold the nearest
contact frame's offset, so an object at rest stays at rest). Then the ground rule: in every frame
where the source object rests on the ground, the target rests on it too, and no frame leaves the
target below the ground.

Shapes: T frames, C contacts, H hull points.
"""

from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter1d

from ..metrics import FLOATING_HEIGHT
from ..objects import PreparedObject
from .contacts import MappedContacts, SourceContacts


def hull_points(vertices: np.ndarray) -> np.ndarray:
    """The convex-hull vertices (H, 3) of a mesh: its lowest point in any pose is one of them."""
    from scipy.spatial import ConvexHull

    v = np.asarray(vertices, dtype=np.float64)
    try:
        return v[ConvexHull(v).vertices]
    except Exception:  # noqa: BLE001 -- flat or degenerate point sets: keep every vertex
        return v


def lowest(points: np.ndarray, R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Height of the lowest of ``points`` (H, 3) per frame under poses R (T, 3, 3), t (T, 3) -> (T,)."""
    return (R[:, 1, :] @ points.T).min(1) + t[:, 1]


def resting_frames(source: PreparedObject, obj_R: np.ndarray, obj_t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Frames where the source object rests on the ground, and its lowest height (T,) per frame."""
    low = lowest(hull_points(source.vertices), obj_R, obj_t)
    return low < FLOATING_HEIGHT, low


def _fill_nearest(values: np.ndarray, have: np.ndarray) -> np.ndarray:
    """Rows of ``values`` (T, D) where ``have`` is False take the nearest row where it is True."""
    idx = np.flatnonzero(have)
    T = len(values)
    pos = np.searchsorted(idx, np.arange(T)).clip(0, len(idx) - 1)
    prev = idx[(pos - 1).clip(0)]
    nxt = idx[pos]
    choose = np.where(np.abs(np.arange(T) - prev) <= np.abs(nxt - np.arange(T)), prev, nxt)
    return values[choose]


def initial_placement(obj_R: np.ndarray, obj_t: np.ndarray, source: PreparedObject, target: PreparedObject,
                      Q: np.ndarray, contacts: SourceContacts, mapped: MappedContacts,
                      smooth_frames: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """Initial target pose (R (T, 3, 3), t (T, 3)) from the source pose R, t and the contacts."""
    R_s, t_s = np.asarray(obj_R, float), np.asarray(obj_t, float)
    T = len(R_s)
    Q = np.asarray(Q, dtype=np.float64)
    if not contacts.count:
        return centred_placement(R_s, t_s, source, target, Q)
    # per contact: where the target point must sit, in the source frame, minus where it would
    off = contacts.points - mapped.points @ Q  # (C, 3) = p_src - Q^T p_tgt
    sums = np.zeros((T, 3))
    np.add.at(sums, contacts.frames, off)
    counts = np.bincount(contacts.frames, minlength=T).astype(float)
    have = counts > 0
    per_frame = sums / np.maximum(counts, 1)[:, None]
    delta = _fill_nearest(per_frame, have)
    if smooth_frames > 0 and T > 1:
        delta = gaussian_filter1d(delta, smooth_frames, axis=0, mode="nearest")
    R0 = R_s @ Q.T
    t0 = t_s + np.einsum("tij,tj->ti", R_s, delta)
    return R0, seat_on_ground(R0, t0, source, target, R_s, t_s)


def centred_placement(obj_R: np.ndarray, obj_t: np.ndarray, source: PreparedObject, target: PreparedObject,
                      Q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The target in the source pose turned by Q, its bounding-box centre on the source's, seated
    by the ground rule: the placement without contacts. Returns R (T, 3, 3), t (T, 3)."""
    R_s, t_s = np.asarray(obj_R, float), np.asarray(obj_t, float)
    Q = np.asarray(Q, dtype=np.float64)
    centre_s = (source.vertices.min(0) + source.vertices.max(0)) / 2.0
    centre_t = (target.vertices.min(0) + target.vertices.max(0)) / 2.0
    R0 = R_s @ Q.T
    t0 = t_s + np.einsum("tij,j->ti", R_s, centre_s - Q.T @ centre_t)
    return R0, seat_on_ground(R0, t0, source, target, R_s, t_s)


def seat_on_ground(R0: np.ndarray, t0: np.ndarray, source: PreparedObject, target: PreparedObject,
                   src_R: np.ndarray, src_t: np.ndarray) -> np.ndarray:
    """Vertical correction of the target translation t0 (T, 3): where the source rests, the target's
    lowest point takes the source's lowest height; between resting frames the correction is
    interpolated (an object picked up and put down keeps its offset to the hands); no frame is left
    below the ground. Returns the corrected (T, 3)."""
    rest, src_low = resting_frames(source, src_R, src_t)
    tgt_low = lowest(hull_points(target.vertices), R0, t0)
    T = len(t0)
    corr = np.zeros(T)
    if rest.any():
        frames = np.flatnonzero(rest)
        corr = np.interp(np.arange(T), frames, (src_low - tgt_low)[frames])
    out = np.array(t0, dtype=np.float64)
    out[:, 1] += corr
    below = lowest(hull_points(target.vertices), R0, out)
    out[:, 1] += np.maximum(-below, 0.0)
    return out
