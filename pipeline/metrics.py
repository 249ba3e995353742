"""The one home of the HOI quality metrics (FACTS §2).

Sign convention: signed distances are negative inside the object. All lengths in metres.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from schemas.recipe import QualitySpec

from .skeleton import FOOT_JOINTS, HAND_JOINTS, LEFT_HAND, RIGHT_HAND, bone_lengths

GROUND_CONTACT_HEIGHT = 0.05  # FACTS §2: foot height for ground contact
SKATING_SPEED = 0.025  # FACTS §2 (GMD): metres per frame
FLOATING_HEIGHT = 0.02  # an object whose lowest point is higher is off the ground
HOLD_DISTANCE = 0.05  # a hand joint this close to the object holds it (evaluation threshold)
REST_ANGLE = 10.0  # degrees: an object at rest may stand this far from one of its stable poses
# degrees: the least tilt a stable pose must bear before its centre of mass leaves the support
TIPPING_ANGLE = QualitySpec().min_tipping_angle
REST_POSE_RULES = QualitySpec.REST_POSES  # quality.rest_pose: any stable pose, or the source's (or one alike)
ROLL_ANGLE = 30.0  # degrees: a stable pose with an alike one nearer than this is a facet of a curved side: it rolls
SETTLE_FRAMES = 6  # frames (0.2 s at 30 fps) after a release or before a grasp that are not rest yet


def penetration_joints(distances: np.ndarray, drop_last: int = 0) -> float:
    """Public-code penetration: mean over frames x joints of |min(sdf, 0)|, the joints measured
    against the object's signed distance (negative inside).

    distances: (T, J) signed distances of the joints to the object surface. ``drop_last`` frames at
    the end are left out (the public code drops 4)."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"distances: expected shape (T, J), got {d.shape}")
    if drop_last > 0 and len(d) > drop_last:
        d = d[:-drop_last]
    return float(np.maximum(-d, 0.0).mean()) if d.size else 0.0


def capsule_depths(points: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, joints: np.ndarray,
                   capsules: np.ndarray | None = None, pair_chunk: int = 2048) -> np.ndarray:
    """How deep each of ``points`` (N, 3, the object's mesh frame) lies inside the body's capsules
    (:mod:`pipeline.body`) per frame: (T, N), 0 outside. The object is posed by obj_R (T, 3, 3),
    obj_t (T, 3); joints (T, 52, 3); ``capsules``: indices of the capsules counted (None: all).
    Each capsule is brought into the object's frame and only the points within its reach are
    measured: those within a ball around a piece of its segment (a long capsule is cut into pieces
    about as long as it is wide, so the balls hug it), found by one k-d tree query of
    ``pair_chunk`` pieces against the points at a time."""
    from scipy.spatial import cKDTree

    from .body import CAPSULE_JOINTS, capsule_radii

    p = np.asarray(points, dtype=np.float64)
    J = np.asarray(joints, dtype=np.float64)
    T = len(J)
    if p.ndim != 2 or p.shape[1] != 3 or J.shape != (T, 52, 3) or np.shape(obj_R) != (T, 3, 3) \
            or np.shape(obj_t) != (T, 3):
        raise ValueError(f"points (N, 3), obj_R (T, 3, 3), obj_t (T, 3), joints (T, 52, 3) expected, got "
                         f"{p.shape}, {np.shape(obj_R)}, {np.shape(obj_t)}, {J.shape}")
    depth = np.zeros((T, len(p)))
    if T == 0 or len(p) == 0:
        return depth
    ends = CAPSULE_JOINTS if capsules is None else CAPSULE_JOINTS[capsules]
    r = capsule_radii(J) if capsules is None else capsule_radii(J)[capsules]
    local = np.einsum("tji,tkj->tki", obj_R, J - np.asarray(obj_t)[:, None])  # joints in the mesh frame
    a, b = local[:, ends[:, 0]], local[:, ends[:, 1]]  # (T, K, 3)
    length = np.linalg.norm(b - a, axis=-1)  # (T, K)
    lo, hi = p.min(0), p.max(0)
    mid = (a + b) / 2
    t_idx, k_idx = np.nonzero(np.linalg.norm(mid - np.clip(mid, lo, hi), axis=-1) < length / 2 + r)
    if not len(t_idx):
        return depth
    # piece j of n along the segment; every point of the capsule within r of the segment is within
    # length / (2 n) + r of the middle of the piece its nearest segment point lies on
    n = np.clip(np.ceil(length[t_idx, k_idx] / (2 * r[k_idx])), 1, 16).astype(np.int64)
    first = np.cumsum(n) - n
    pair = np.repeat(np.arange(len(n)), n)
    frac = (np.arange(len(pair)) - first[pair] + 0.5) / n[pair]
    tp, kp = t_idx[pair], k_idx[pair]
    centre = a[tp, kp] + frac[:, None] * (b[tp, kp] - a[tp, kp])
    reach = length[tp, kp] / (2 * n[pair]) + r[kp]
    near = np.linalg.norm(centre - np.clip(centre, lo, hi), axis=-1) < reach  # pieces that reach the box
    tp, kp, centre, reach = tp[near], kp[near], centre[near], reach[near]
    tree = cKDTree(p)
    order = np.argsort(reach, kind="stable")  # chunks of similar reach: one distance bound each
    for s in range(0, len(order), pair_chunk):  # bounded memory for long motions on dense meshes
        idx = order[s:s + pair_chunk]
        close = cKDTree(centre[idx]).sparse_distance_matrix(tree, float(reach[idx].max()), output_type="ndarray")
        close = close[close["v"] < reach[idx][close["i"]]]
        if not len(close):
            continue
        which, pts = idx[close["i"]], close["j"].astype(np.int64)
        tt, kk = tp[which], kp[which]
        ta, ab = a[tt, kk], b[tt, kk] - a[tt, kk]
        q = p[pts] - ta
        f = np.clip(np.einsum("ij,ij->i", q, ab) / np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-12), 0.0, 1.0)
        q -= f[:, None] * ab  # from the nearest point of the segment
        d2 = np.einsum("ij,ij->i", q, q)
        inside = d2 < r[kk] ** 2
        if inside.any():
            np.maximum.at(depth, (tt[inside], pts[inside]), r[kk[inside]] - np.sqrt(d2[inside]))
    return depth


def penetration_body(vertices: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, joints: np.ndarray) -> float:
    """The paper's penetration: (1/T) sum_t sum_i |min(sdf_body_t(v_i), 0)|, the object's vertices
    against the body, here the capsule proxy of :mod:`pipeline.body` (no SMPL mesh needed).

    vertices: (V, 3) in the object's mesh frame, posed by obj_R (T, 3, 3), obj_t (T, 3);
    joints: (T, 52, 3). It grows with the mesh's vertex count: :func:`body_penetration` does not."""
    if len(joints) == 0:
        return 0.0
    return float(capsule_depths(vertices, obj_R, obj_t, joints).sum() / len(joints))


BODY_SAMPLES = 1024  # object surface samples of the resolution-independent body collision measure


def body_penetration(points: np.ndarray, area: float, obj_R: np.ndarray, obj_t: np.ndarray,
                     joints: np.ndarray, with_hands: bool = False) -> tuple[float, float]:
    """Body-object collision that does not depend on the mesh's resolution: the integral of the
    penetration depth over the part of the object's surface inside the body (the capsule proxy of
    :mod:`pipeline.body`), about the volume of the overlap for shallow overlaps, in m^3, mean over
    frames; and the deepest penetration (m) of any surface point in any frame.

    points: (N, 3) area-uniform surface samples in the object's mesh frame (each stands for
    ``area`` / N of the surface, ``area`` in m^2), posed by obj_R (T, 3, 3), obj_t (T, 3);
    joints (T, 52, 3). The hands' capsules (palms, fingers) are left out unless ``with_hands``:
    holding an object is contact, judged by the contact metrics, and the proxy's finger capsules
    always overlap a surface the finger joints touch."""
    from .body import BODY_CAPSULES

    depth = capsule_depths(points, obj_R, obj_t, joints, None if with_hands else BODY_CAPSULES)
    if depth.size == 0:
        return 0.0, 0.0
    return float(depth.sum(1).mean() * area / len(depth[0])), float(depth.max())


def surface_samples(surface_points: np.ndarray, count: int = BODY_SAMPLES) -> np.ndarray:
    """A fixed, evenly strided subset of about ``count`` of an object's P area-uniform surface
    samples (P, 3) -> (min(P, count)-ish, 3): every ceil(P / count)-th."""
    pts = np.asarray(surface_points)
    step = max(1, -(-len(pts) // count))
    return pts[::step]


@dataclass(frozen=True)
class StablePoses:
    """The stable resting poses of a solid (the faces of its convex hull over which its
    centre of mass, uniform density, lies). S poses."""

    up: np.ndarray  # (S, 3) unit object-frame direction that points up in each pose
    com_height: np.ndarray  # (S,) height of the centre of mass above the ground, metres
    support_area: np.ndarray  # (S,) area of the support polygon, m^2
    size: float  # bounding-box diagonal, metres
    # (S,) degrees the object can tilt about the nearest edge of its support polygon before its
    # centre of mass passes over it: atan(distance of the centre of mass's foot to that edge / height)
    tipping: np.ndarray

    @functools.cached_property
    def roll(self) -> np.ndarray:
        """(S,) degrees to the nearest other pose alike (:meth:`equivalent`), 180 when there is
        none: 90 for a cube, 360 / n for an n-sided cylinder on its side (its facets: it rolls on)."""
        S = len(self.up)
        roll = np.full(S, 180.0)
        if S > 1:
            i, j = np.triu_indices(S, 1)
            alike = self.equivalent(i, j)
            angle = np.degrees(np.arccos(np.clip(np.einsum("nk,nk->n", self.up[i], self.up[j]), -1.0, 1.0)))
            for a, b, d in zip(i[alike], j[alike], angle[alike]):
                roll[a], roll[b] = min(roll[a], d), min(roll[b], d)
        return roll

    def standing(self, min_tipping: float = TIPPING_ANGLE, min_roll: float = ROLL_ANGLE) -> np.ndarray:
        """(S,) bool: the poses an object can be left in: it bears ``min_tipping`` degrees of tilt
        and does not roll (no pose alike lies within ``min_roll`` degrees: a flat side, not one
        facet of a curved one)."""
        return (self.tipping >= min_tipping) & (self.roll >= min_roll)

    def nearest(self, up: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For object-frame up directions (N, 3): the nearest pose's index (N,) and its angle (N,), degrees."""
        u = np.asarray(up, dtype=np.float64)
        u = u / np.maximum(np.linalg.norm(u, axis=-1, keepdims=True), 1e-12)
        cos = np.clip(u @ self.up.T, -1.0, 1.0)
        idx = cos.argmax(1)
        return idx, np.degrees(np.arccos(cos[np.arange(len(u)), idx]))

    def equivalent(self, i: np.ndarray, j: np.ndarray) -> np.ndarray:
        """Whether poses i and j (N,) look alike: the same one, or centre-of-mass heights within
        3% of the object's size and support areas within 10% (a turn by a symmetry)."""
        i, j = np.asarray(i), np.asarray(j)
        dh = np.abs(self.com_height[i] - self.com_height[j]) <= 0.03 * self.size
        area = np.maximum(self.support_area[i], self.support_area[j])
        da = np.abs(self.support_area[i] - self.support_area[j]) <= 0.1 * np.maximum(area, 1e-12)
        return (i == j) | (dh & da)


_STABLE_CACHE: dict[bytes, StablePoses] = {}


def solid_centroid(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """The centre of mass (3,) of the uniform solid a closed, outward-oriented surface bounds
    (vertices (V, 3), faces (F, 3)): the volume-weighted centroids of the tetrahedra each face
    makes with the origin. A zero-volume surface gives its vertices' mean."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    vol = np.einsum("fi,fi->f", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])) / 6.0  # signed, (F,)
    total = vol.sum()
    if abs(total) < 1e-15:
        return np.asarray(vertices, dtype=np.float64).mean(0)
    return (vol[:, None] * tri.sum(1)).sum(0) / (4.0 * total)


def stable_poses(solid_vertices: np.ndarray, solid_faces: np.ndarray) -> StablePoses:
    """The stable resting poses of the watertight solid (vertices (V, 3), faces (F, 3), mesh frame);
    cached per mesh. A pose per plane of the convex hull over whose face the centre of mass
    projects (the quasi-static sinks of trimesh's ``compute_stable_poses``, found directly: a
    face's triangles that share its plane are one pose)."""
    import hashlib

    from scipy.spatial import ConvexHull

    v = np.ascontiguousarray(solid_vertices, dtype=np.float64)
    f = np.ascontiguousarray(solid_faces, dtype=np.int64)
    key = hashlib.sha1(v.tobytes() + f.tobytes()).digest()
    cached = _STABLE_CACHE.get(key)  # one lookup: another thread may clear the cache meanwhile
    if cached is not None:
        return cached
    com = solid_centroid(v, f)
    size = float(np.linalg.norm(np.ptp(v, 0)))
    hull = ConvexHull(v)
    n, off = hull.equations[:, :3], hull.equations[:, 3]  # outward unit normals: n . x + off <= 0 inside
    depth = -(n @ com + off)  # (H,) the centre of mass's height over each hull plane
    tri = v[hull.simplices]  # (H, 3, 3)
    proj = com + depth[:, None] * n  # ... and its foot on each plane
    # barycentric coordinates of the foot in its triangle, by sub-triangle areas along the normal
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    area2 = np.einsum("hk,hk->h", np.cross(b - a, c - a), n)
    with np.errstate(divide="ignore", invalid="ignore"):
        bary = np.stack([np.einsum("hk,hk->h", np.cross(c - b, proj - b), n),
                         np.einsum("hk,hk->h", np.cross(a - c, proj - c), n),
                         np.einsum("hk,hk->h", np.cross(b - a, proj - a), n)], 1) / area2[:, None]
    # (simplices come in either orientation: the sign cancels)
    over = (np.abs(area2) > 1e-18) & (bary >= -1e-9).all(1)  # the foot inside (or on an edge of) the triangle
    ups, heights, areas, tipping = [], [], [], []
    for h in np.flatnonzero(over):
        up = -n[h]
        if any(float(u @ up) > 1.0 - 1e-6 for u in ups):  # another triangle of a face already found
            continue
        ups.append(up)
        heights.append(float(depth[h]))
        reach = v @ n[h]
        foot = v[reach > reach.max() - 1e-3 * size]
        e1 = np.cross(n[h], [1.0, 0.0, 0.0] if abs(n[h][0]) < 0.9 else [0.0, 1.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(n[h], e1)
        flat = np.stack([foot @ e1, foot @ e2], 1)
        try:
            support = ConvexHull(flat)
            areas.append(float(support.volume))  # a 2-D hull's volume is its area
            # the centre of mass's foot: its distance to the nearest support edge (inside: >= 0)
            inside = -(support.equations[:, :2] @ np.array([proj[h] @ e1, proj[h] @ e2]) + support.equations[:, 2])
            tipping.append(float(np.degrees(np.arctan2(max(float(inside.min()), 0.0), max(depth[h], 1e-12)))))
        except Exception:  # noqa: BLE001 -- fewer than 3 or collinear support points: no area, no margin
            areas.append(0.0)
            tipping.append(0.0)
    poses = StablePoses(np.asarray(ups, dtype=np.float64).reshape(-1, 3), np.asarray(heights), np.asarray(areas), size,
                        np.asarray(tipping))
    if len(_STABLE_CACHE) > 256:
        _STABLE_CACHE.clear()
    _STABLE_CACHE[key] = poses
    return poses


def rest_checks(solid_vertices: np.ndarray, solid_faces: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                hand_distances: np.ndarray, expected_up: np.ndarray | None = None, as_source: bool = False,
                max_angle: float = REST_ANGLE, settle: int = SETTLE_FRAMES, min_tipping: float = TIPPING_ANGLE
                ) -> tuple[float | None, float | None]:
    """Both resting measures in one pass: (:func:`implausible_rest`, :func:`rest_pose_changed`).
    ``as_source``: the first also counts the frames the second does (``quality.rest_pose:
    as_source``). Shapes as :func:`implausible_rest`'s."""
    R, t = np.asarray(obj_R, dtype=np.float64), np.asarray(obj_t, dtype=np.float64)
    v = np.asarray(solid_vertices, dtype=np.float64)
    low = (R[:, 1, :] @ v.T).min(1) + t[:, 1]
    held = (np.asarray(hand_distances) < HOLD_DISTANCE).any(1)
    if settle > 0 and held.any():  # frames just before a grasp or after a release: still settling
        from scipy.ndimage import binary_dilation

        held = binary_dilation(held, iterations=settle)
    rest = np.flatnonzero((low < FLOATING_HEIGHT) & ~held)
    if not len(rest):
        return None, None
    poses = stable_poses(v, solid_faces)
    up = R[rest, 1, :]  # world +y in the object's frame: row 1 of each R
    changed, known = np.zeros(len(rest), dtype=bool), np.zeros(len(rest), dtype=bool)
    if expected_up is not None and len(poses.up):
        e = np.asarray(expected_up, dtype=np.float64)[rest]
        known = np.isfinite(e).all(1)
        if known.any():
            idx, _ = poses.nearest(up[known])
            want, _ = poses.nearest(e[known])
            changed[known] = ~poses.equivalent(idx, want)
    pose_changed = float(changed[known].mean()) if known.any() else None
    standing = np.flatnonzero(poses.standing(min_tipping)) if len(poses.up) else np.zeros(0, int)
    if not len(standing):
        return 1.0, pose_changed
    u = up / np.maximum(np.linalg.norm(up, axis=-1, keepdims=True), 1e-12)
    bad = np.degrees(np.arccos(np.clip(u @ poses.up[standing].T, -1.0, 1.0))).min(1) > max_angle
    if as_source:
        bad |= changed
    return float(bad.mean()), pose_changed


def implausible_rest(solid_vertices: np.ndarray, solid_faces: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                     hand_distances: np.ndarray, expected_up: np.ndarray | None = None,
                     max_angle: float = REST_ANGLE, settle: int = SETTLE_FRAMES,
                     min_tipping: float = TIPPING_ANGLE) -> float | None:
    """Fraction of the frames where the object rests on the ground unheld (lowest point below
    ``FLOATING_HEIGHT``, no hand joint within ``HOLD_DISTANCE`` in this frame or the ``settle``
    frames before and after it: an object being set down or picked up is not at rest yet) in
    which its pose is not physically plausible: it stands more than ``max_angle`` degrees from
    every stable pose it can be left in (:func:`stable_poses`: its centre of mass over its support
    with at least ``min_tipping`` degrees of tilt to spare, on a side it does not roll off:
    :meth:`StablePoses.standing`) -- leaning on an edge or two legs, a cylinder on its side.
    With ``expected_up``, the object-frame up direction it should have (the source's, carried by
    the correspondence: ``quality.rest_pose: as_source``), a stable pose other than that one and
    not one alike (a turn by a symmetry: the same centre-of-mass height and support area) counts
    too (:func:`rest_pose_changed` measures that alone). Convention-free: it looks at the
    world's vertical and at the shape only, not at which mesh axis a library calls up. None when
    the object never rests unheld.

    solid_vertices (V, 3), solid_faces (F, 3): the watertight surface, mesh frame; obj_R (T, 3, 3),
    obj_t (T, 3); hand_distances (T, H) signed hand-joint distances to the object; expected_up
    (T, 3) or None, rows of NaN where no pose is expected."""
    return rest_checks(solid_vertices, solid_faces, obj_R, obj_t, hand_distances, expected_up,
                       expected_up is not None, max_angle, settle, min_tipping)[0]


def rest_pose_changed(solid_vertices: np.ndarray, solid_faces: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                      hand_distances: np.ndarray, expected_up: np.ndarray, settle: int = SETTLE_FRAMES
                      ) -> float | None:
    """Of the frames where the object rests unheld (as :func:`implausible_rest` finds them) and a
    pose is expected (``expected_up`` (T, 3), NaN rows where none is), the fraction in which it
    rests nearest another stable pose than the expected one, and not one alike: a tall box the
    source set down on its broad face, standing on its end. None when no such frame exists."""
    return rest_checks(solid_vertices, solid_faces, obj_R, obj_t, hand_distances, expected_up, settle=settle)[1]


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


PUBLIC_SKATING_FEET = (10, 11)  # left and right foot (toe-base) joints
PUBLIC_SKATING_SPEED = 0.5  # metres per second, planar


def foot_skating_public(joints: np.ndarray, fps: float) -> float:
    """Public-code foot-skating ratio (FACTS §2): a frame step t -> t+1 skates when both feet
    (joints 10 and 11) are below 0.05 m in both frames and their mean planar speed exceeds
    0.5 m/s; the ratio is over the T-1 steps of the real frames (the public code divides by the
    299 steps of its padded window instead, which makes short sequences look better).

    joints (T, 52, 3); 0 for T < 2."""
    J = np.asarray(joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (52, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {J.shape}")
    if len(J) < 2:
        return 0.0
    feet = J[:, list(PUBLIC_SKATING_FEET)]
    low = (feet[:, :, 1] < GROUND_CONTACT_HEIGHT).all(1)
    speed = np.linalg.norm(np.diff(feet[..., [0, 2]], axis=0), axis=-1).mean(1) * fps  # (T-1,)
    return float((low[:-1] & low[1:] & (speed > PUBLIC_SKATING_SPEED)).mean())


def contact_prf(reference_distances: np.ndarray, distances: np.ndarray, threshold: float = HOLD_DISTANCE,
                hands_only: bool = False) -> tuple[float, float, float]:
    """Frame-wise contact matching (C_prec, C_rec, C_F1) of a motion against a reference motion,
    each (T, 52) joint distances to its own object: contact is a distance below ``threshold``,
    micro-summed over frames x joints, or with ``hands_only`` per frame over the 30 finger joints
    (their minimum, the public code's hand variant)."""
    ref, res = np.asarray(reference_distances, float), np.asarray(distances, float)
    if ref.ndim != 2 or ref.shape[1] != 52:
        raise ValueError(f"reference_distances: expected shape (T, 52), got {ref.shape}")
    if res.shape != ref.shape:
        raise ValueError(f"distances: expected shape {ref.shape}, got {res.shape}")
    if hands_only:
        return precision_recall_f1(hand_contacts(ref, threshold, False), hand_contacts(res, threshold, False))
    return precision_recall_f1(ref < threshold, res < threshold)


def lowest_point(vertices: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray) -> np.ndarray:
    """Height of the object's lowest vertex per frame. vertices (V, 3), R (T, 3, 3), t (T, 3) -> (T,)."""
    return (np.asarray(obj_R)[:, 1, :] @ np.asarray(vertices, dtype=np.float64).T).min(1) + np.asarray(obj_t)[:, 1]


def hand_distances(distances: np.ndarray) -> np.ndarray:
    """Columns of the hands (wrists and the 30 finger joints) of (T, 52) distances -> (T, 32)."""
    return np.asarray(distances)[:, np.concatenate([[20, 21], HAND_JOINTS])]


def hand_contacts(distances: np.ndarray, threshold: float = HOLD_DISTANCE, per_hand: bool = True) -> np.ndarray:
    """Frame-wise hand contact from (T, 52) joint-object distances: a hand touches when one of its
    15 finger joints is within ``threshold``. Returns (T, 2) for left, right hand, or with
    ``per_hand`` False the public-code variant, (T, 1): the minimum over all 30 finger joints."""
    d = np.asarray(distances, dtype=np.float64)
    if d.ndim != 2 or d.shape[1] != 52:
        raise ValueError(f"distances: expected shape (T, 52), got {d.shape}")
    if not per_hand:
        return (d[:, HAND_JOINTS].min(1) < threshold)[:, None]
    return np.stack([d[:, LEFT_HAND].min(1) < threshold, d[:, RIGHT_HAND].min(1) < threshold], 1)


def precision_recall_f1(reference: np.ndarray, predicted: np.ndarray) -> tuple[float, float, float]:
    """Micro-summed precision, recall and F1 of boolean ``predicted`` against ``reference`` (same
    shape). No contact in both scores 1.0 (the public code's convention); precision with no
    predicted positives and recall with no reference positives are 1.0 as well."""
    ref, pred = np.asarray(reference, bool), np.asarray(predicted, bool)
    if ref.shape != pred.shape:
        raise ValueError(f"predicted: expected shape {ref.shape}, got {pred.shape}")
    tp = int((ref & pred).sum())
    fp = int((~ref & pred).sum())
    fn = int((ref & ~pred).sum())
    prec = tp / (tp + fp) if tp + fp else 1.0
    rec = tp / (tp + fn) if tp + fn else 1.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return prec, rec, f1


def hand_contact_prf(source_distances: np.ndarray, result_distances: np.ndarray,
                     threshold: float = HOLD_DISTANCE, per_hand: bool = True) -> tuple[float, float, float]:
    """CH_prec, CH_rec, CH_F1 of the paper's augmentation table: the result's frame-wise hand
    contacts against the source's. Both (T, 52) distances, each to its own object."""
    src = np.asarray(source_distances)
    res = np.asarray(result_distances)
    if res.shape != src.shape:
        raise ValueError(f"result_distances: expected shape {src.shape}, got {res.shape}")
    return precision_recall_f1(hand_contacts(src, threshold, per_hand), hand_contacts(res, threshold, per_hand))


def contact_distance_error(source_distances: np.ndarray, result_distances: np.ndarray,
                           source_contacts: np.ndarray) -> float:
    """Mean |d_result - max(d_source, 0)| over the source's contact (frame, joint) entries, metres;
    0 when the source has none. All (T, J).

    A source joint inside its object (captured fingers sink a few millimetres into what they hold)
    counts as touching the surface: the result is to touch the target there, not to copy the
    penetration (which ``penetration`` measures), so a result that lifts a sunken finger onto
    the surface has no error and one that keeps it sunken has its depth."""
    src, res = np.asarray(source_distances, float), np.asarray(result_distances, float)
    mask = np.asarray(source_contacts, bool)
    if not (src.shape == res.shape == mask.shape):
        raise ValueError(f"distances and contacts: shapes differ: {src.shape}, {res.shape}, {mask.shape}")
    return float(np.abs(res - np.maximum(src, 0.0))[mask].mean()) if mask.any() else 0.0


def contact_ratio(distances: np.ndarray, threshold: float = HOLD_DISTANCE) -> float:
    """Paper's contact ratio: mean over frames and joints of 1(d < threshold). distances (T, J)."""
    return float((np.asarray(distances) < threshold).mean())


def motion_quality(distances: np.ndarray, joints: np.ndarray, vertices: np.ndarray, obj_R: np.ndarray,
                   obj_t: np.ndarray, fps: float, obj=None, expected_up: np.ndarray | None = None,
                   rest_pose: str = "stable", min_tipping: float = TIPPING_ANGLE) -> dict[str, float | None]:
    """The quality metrics of one motion with its object: penetration (joints, the paper's vertex
    sum, and with ``obj`` the resolution-independent body measure), floating, bone-length error,
    jitter, foot skating, and with ``obj`` the resting-pose checks.

    distances: (T, 52) signed joint-object distances; joints (T, 52, 3); vertices (V, 3) in the
    object's mesh frame, posed by obj_R (T, 3, 3), obj_t (T, 3); obj: its
    :class:`~pipeline.objects.PreparedObject` (surface samples and solid), or None; expected_up
    (T, 3): the resting pose the source's carries over to it, or None. ``implausible_rest``
    judges physical plausibility alone with ``rest_pose = "stable"`` and also asks for the
    expected pose with ``"as_source"`` (:func:`implausible_rest`, ``min_tipping`` degrees);
    ``rest_pose_changed`` (:func:`rest_pose_changed`) is measured either way when a pose is expected."""
    if rest_pose not in REST_POSE_RULES:
        raise ValueError(f"rest_pose: expected one of {REST_POSE_RULES}, got {rest_pose!r}")
    out: dict[str, float | None] = {
        "penetration": penetration_joints(distances),
        "penetration_body": penetration_body(vertices, obj_R, obj_t, joints),
        "floating": floating(lowest_point(vertices, obj_R, obj_t), hand_distances(distances)),
        "bone_length_error": bone_length_error(joints),
        "jitter": jitter(joints, fps),
        "foot_skating": foot_skating(joints),
        "body_penetration": None, "body_penetration_max": None, "implausible_rest": None, "rest_pose_changed": None,
    }
    if obj is not None:
        sv, sf = obj.solid
        area = float(np.linalg.norm(np.cross(sv[sf[:, 1]] - sv[sf[:, 0]], sv[sf[:, 2]] - sv[sf[:, 0]]), axis=1).sum() / 2)
        out["body_penetration"], out["body_penetration_max"] = body_penetration(
            surface_samples(obj.surface_points), area, obj_R, obj_t, joints)
        out["implausible_rest"], out["rest_pose_changed"] = rest_checks(
            sv, sf, obj_R, obj_t, hand_distances(distances), expected_up, rest_pose == "as_source",
            min_tipping=min_tipping)
    return out


def tilt_degrees(source_R: np.ndarray, augmented_R: np.ndarray) -> float:
    """Mean angle (degrees, 0 to 90) between the two objects' vertical lines: the world
    directions of their mesh +y axes (the second column of each frame's rotation), taken as lines,
    so an object turned upside down (a box flipped by a symmetric canonical frame) counts 0 and
    one lying on its side 90; a turn about the vertical counts 0.

    source_R, augmented_R: (T, 3, 3) rotations; the frames both have are compared."""
    n = min(len(source_R), len(augmented_R))
    if n == 0:
        return float("nan")
    a, b = np.asarray(source_R[:n], float)[:, :, 1], np.asarray(augmented_R[:n], float)[:, :, 1]
    cos = np.abs(np.sum(a * b, axis=1)) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return float(np.degrees(np.arccos(np.clip(cos, 0.0, 1.0))).mean())
