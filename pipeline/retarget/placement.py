"""The initial target trajectory: the target object put where the source object was.

The target keeps its real-world size (objects of the library are stored in metres; scaling one
would make an object the objects table does not hold). Its pose per frame is the source pose
composed with an offset expressed in the source object's frame,

    R_tgt(t) = R_src(t) Q^T,    t_tgt(t) = t_src(t) + R_src(t) delta(t),

where Q is the rigid rotation the correspondence found (source frame -> target frame) and delta(t)
makes the mapped contact points land where the source contacts were (the centres of the two
bounding boxes coincide when a frame has no contact; frames without contact hold the nearest
contact frame's offset, so an object at rest stays at rest). Then the stable-pose rule
(:func:`settle_on_stable_poses`): where the source is set down on one of its stable poses, the
target is turned onto one of its own (:func:`rest_pose_choice`; Q alone carries a chair's upright
pose onto a stool tilted by 8 to 80 degrees: two shapes' best rigid fit is not their upright poses'
match). Then the ground rule: in every frame where the source object rests on the ground, the
target rests on it too, and no frame leaves the target below the ground.

Shapes: T frames, C contacts, H hull points.
"""

from __future__ import annotations

from itertools import pairwise

import numpy as np
from scipy.ndimage import gaussian_filter1d

from .. import metrics
from ..metrics import FLOATING_HEIGHT
from ..objects import PreparedObject
from ..rotation import axis_angle_to_matrix, matrix_to_axis_angle, smallest_rotation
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
                      smooth_frames: float = 3.0, min_tipping: float = metrics.TIPPING_ANGLE
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Initial target pose (R (T, 3, 3), t (T, 3)) from the source pose R, t and the contacts, and
    the up direction (T, 3) the target must keep where it is set down (NaN rows elsewhere:
    :func:`settle_on_stable_poses`)."""
    R_s, t_s = np.asarray(obj_R, float), np.asarray(obj_t, float)
    T = len(R_s)
    Q = np.asarray(Q, dtype=np.float64)
    if not contacts.count:
        return centred_placement(R_s, t_s, source, target, Q, min_tipping)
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
    # the stable-pose turn is about the mapped contacts' mean, one point of the target (a pivot
    # that moved over the target from frame to frame would move an object at rest)
    R0, t0, up = settle_on_stable_poses(R0, t0, mapped.points.mean(0), R_s, t_s, source, target, min_tipping)
    return R0, seat_on_ground(R0, t0, source, target, R_s, t_s), up


def centred_placement(obj_R: np.ndarray, obj_t: np.ndarray, source: PreparedObject, target: PreparedObject,
                      Q: np.ndarray, min_tipping: float = metrics.TIPPING_ANGLE
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The target in the source pose turned by Q, its bounding-box centre on the source's, set on
    its stable poses (turned about that centre) and seated by the ground rule: the placement
    without contacts. Returns R (T, 3, 3), t (T, 3) and the kept up directions (T, 3) as
    :func:`initial_placement`."""
    R_s, t_s = np.asarray(obj_R, float), np.asarray(obj_t, float)
    Q = np.asarray(Q, dtype=np.float64)
    centre_s = (source.vertices.min(0) + source.vertices.max(0)) / 2.0
    centre_t = (target.vertices.min(0) + target.vertices.max(0)) / 2.0
    R0 = R_s @ Q.T
    t0 = t_s + np.einsum("tij,j->ti", R_s, centre_s - Q.T @ centre_t)
    R0, t0, up = settle_on_stable_poses(R0, t0, centre_t, R_s, t_s, source, target, min_tipping)
    return R0, seat_on_ground(R0, t0, source, target, R_s, t_s), up


def standing_ups(obj: PreparedObject, min_tipping: float = metrics.TIPPING_ANGLE) -> np.ndarray:
    """The up directions (S, 3, mesh frame) of the stable poses ``obj`` can be left in
    (:meth:`~pipeline.metrics.StablePoses.standing`); (0, 3) when it has none."""
    poses = metrics.stable_poses(*obj.solid)
    return poses.up[poses.standing(min_tipping)] if len(poses.up) else np.zeros((0, 3))


def stable_rest_frames(source: PreparedObject, obj_R: np.ndarray, obj_t: np.ndarray,
                       min_tipping: float = metrics.TIPPING_ANGLE) -> np.ndarray:
    """(T,) bool: the frames where the source object rests on the ground (:func:`resting_frames`)
    within ``metrics.REST_ANGLE`` degrees of a stable pose it can be left in
    (:meth:`~pipeline.metrics.StablePoses.standing`): set down, not tipped on an edge by a hand."""
    rest, _ = resting_frames(source, obj_R, obj_t)
    standing = standing_ups(source, min_tipping)
    if not rest.any() or not len(standing):
        return np.zeros(len(rest), dtype=bool)
    up = np.asarray(obj_R, dtype=np.float64)[:, 1, :]
    near = np.degrees(np.arccos(np.clip(up @ standing.T, -1.0, 1.0))).min(1) <= metrics.REST_ANGLE
    return rest & near


UP = np.array([0.0, 1.0, 0.0])


def upright_pose(standing: np.ndarray) -> int | None:
    """Index of the standing pose (ups (S, 3), mesh frame) within ``metrics.REST_ANGLE`` of the
    mesh's +y, the library's up (ingest turns every mesh y-up as its library says), or None."""
    if not len(standing):
        return None
    k = int(np.argmax(standing @ UP))
    return k if np.degrees(np.arccos(np.clip(standing[k] @ UP, -1.0, 1.0))) <= metrics.REST_ANGLE else None


def rest_pose_choice(source_up: np.ndarray, carried_up: np.ndarray, standing: np.ndarray,
                     across_categories: bool) -> int:
    """Which of the target's standing poses (ups (S, 3), its mesh frame) it is set down in where
    the source rests with ``source_up`` (3,) up (the source's mesh frame): the pose nearest
    ``carried_up`` (3,), the source's up carried by the correspondence's rotation Q -- except
    ``across_categories`` where the source stands upright and the target can (both within
    ``metrics.REST_ANGLE`` of their library's up): then upright. A chair set down on its legs
    becomes a stool set down on its legs whatever the two shapes' rigid fit says (across categories
    it tilts by up to 80 degrees and would turn the stool over), while within a category Q knows
    which face of a box matches which (a box's library up says nothing of the sort)."""
    k = upright_pose(standing) if across_categories else None
    if k is not None and np.degrees(np.arccos(np.clip(source_up @ UP / max(np.linalg.norm(source_up), 1e-12),
                                                      -1.0, 1.0))) <= metrics.REST_ANGLE:
        return k
    return int(np.argmax(standing @ carried_up))


def settle_on_stable_poses(R0: np.ndarray, t0: np.ndarray, pivot: np.ndarray, src_R: np.ndarray,
                           src_t: np.ndarray, source: PreparedObject, target: PreparedObject,
                           min_tipping: float = metrics.TIPPING_ANGLE
                           ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Turn the target's trajectory R0 (T, 3, 3), t0 (T, 3) so that wherever the source is set
    down on a stable pose (:func:`stable_rest_frames`) the target stands on one of its own: per
    run of such frames, the standing pose :func:`rest_pose_choice` picks, reached by the
    smallest world rotation (its heading kept), about ``pivot`` (3,), a point of the target (its
    mesh frame: a trajectory at rest stays at rest). Frames between two runs take a turn
    interpolated between theirs (axis-angle, in time), frames before the first or after the last
    the nearest run's. Returns the turned R (T, 3, 3), t (T, 3) and, per frame,
    the object-frame up direction (T, 3) the target must keep: the chosen pose's in those runs,
    NaN elsewhere. Nothing changes where the source never rests so, or the target has no pose it
    can be left in."""
    R0, t0 = np.asarray(R0, dtype=np.float64), np.asarray(t0, dtype=np.float64)
    T = len(R0)
    up = np.full((T, 3), np.nan)
    stable = stable_rest_frames(source, src_R, src_t, min_tipping)
    standing = standing_ups(target, min_tipping)
    if not stable.any() or not len(standing):
        return R0, t0, up
    # runs of stable frames: [start, end)
    edges = np.flatnonzero(np.diff(np.concatenate([[0], stable.astype(np.int8), [0]])))
    runs = list(zip(edges[::2], edges[1::2]))
    turn = np.zeros((T, 3))  # axis-angle of each frame's world turn
    src_up = np.asarray(src_R, dtype=np.float64)[:, 1, :]
    for a, b in runs:
        pose = standing[rest_pose_choice(src_up[a:b].mean(0), R0[a:b, 1, :].mean(0), standing,
                                         source.category != target.category)]
        up[a:b] = pose
        # the pose's up direction, now in the world (R0 @ pose), onto the world's up
        turn[a:b] = matrix_to_axis_angle(smallest_rotation(np.einsum("tij,j->ti", R0[a:b], pose), UP))
    frames = np.arange(T)
    for (_, b0), (a1, _) in pairwise(runs):  # between two runs
        w = ((frames[b0:a1] - (b0 - 1)) / (a1 - (b0 - 1)))[:, None]
        turn[b0:a1] = (1.0 - w) * turn[b0 - 1] + w * turn[a1]
    turn[: runs[0][0]] = turn[runs[0][0]]
    turn[runs[-1][1]:] = turn[runs[-1][1] - 1]
    C = axis_angle_to_matrix(turn)  # (T, 3, 3)
    p = np.einsum("tij,j->ti", R0, np.asarray(pivot, dtype=np.float64)) + t0  # the pivot in the world
    return C @ R0, p + np.einsum("tij,tj->ti", C, t0 - p), up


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
