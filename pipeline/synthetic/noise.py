"""Capture noise for procedural sequences: what a motion-capture solve adds to clean motion.

Captured HOI motion is noisier than the procedural motion of :mod:`pipeline.synthetic.motion`.
:func:`add_capture_noise` adds three of its effects to a :class:`~pipeline.sources.record.RawSequence`
(a synthetic source's ``capture_noise`` recipe option, :class:`schemas.recipe.CaptureNoise`):

- **jitter**: every joint's marker noise after a capture solver, Gaussian noise low-pass filtered
  in time (a Gaussian kernel of ``jitter_frames`` frames), each coordinate with std ``jitter``;
- **foot slide**: while a foot is planted (low and slow, :func:`pipeline.contacts.foot_contacts`),
  its ankle and foot joints drift horizontally at ``foot_slide`` m/s along a slowly turning
  direction (so a long stance wanders within a few centimetres instead of sliding away), fading back
  over a few frames once the foot lifts;
- **hand depth**: in frames where a finger joint is in contact with the object (within
  :data:`~pipeline.contacts.CONTACT_THRESHOLD` of its surface), the finger joints are pushed
  inside the surface to a depth drawn per contact episode of the hand from ``hand_depth``
  (metres, e.g. 0 to 8 mm), eased in and out over :data:`RAMP_FRAMES` frames either side of the
  contact (a move of at most the threshold plus the depth, however far the joint is then). A depth
  is capped at :data:`WALL_FRACTION` of the local wall thickness, so a thin wall (a mug's) is never
  pushed through.

Real captured joints come from a body-model fit, so every bone keeps its length in every frame:
the noise moves joint *targets*, and the skeleton is re-posed down the kinematic tree towards them
(:func:`repose`). For the hand depth the hand first sinks as a whole (the arm following by two-bone
IK from the shoulder, the wrist no deeper than the fingers' depth), then the finger chains are
solved with the wrist held (:func:`push_fingers`).

The object's motion is left unchanged: an object's pose is a rigid fit to many surface points (far
less noisy than a body's joints), and its resting frames must stay on the ground, which the
floating and ground checks of the pipeline rely on.

Importing this module has no side effects. Shapes: T frames, J = 52 joints.
"""

from __future__ import annotations

from dataclasses import replace
from typing import TYPE_CHECKING

import numpy as np

from ..contacts import CONTACT_THRESHOLD, MeshQuery, foot_contacts, joint_object_distances, to_object_frame
from ..skeleton import BONES, FOOT_JOINTS, JOINT_INDEX, LEFT_HAND, LEFT_WRIST, NUM_JOINTS, RIGHT_HAND, RIGHT_WRIST
from ..skeleton import bone_lengths, hand_rotation_scalars
from ..sources.record import RawSequence
from .rig import two_bone

if TYPE_CHECKING:
    from schemas.recipe import CaptureNoise

RAMP_FRAMES = 6  # frames over which the hand depth and a foot's drift fade in and out
SOLVE_ITERATIONS = 30  # alternating projections of the hand-depth solve
WALL_FRACTION = 0.4  # a finger goes at most this fraction of the local wall thickness deep
SLIDE_TURN = (1.5, 3.0)  # rad/s, the range of the rate at which a planted foot's drift direction turns
_TAG = 0x6E6F6973  # "nois": keeps the noise streams apart from the generator's own


def noise_rng(source_seed: int, k: int, noise_seed: int = 0) -> np.random.Generator:
    """The generator of the capture noise of the ``k``-th sequence of a synthetic source: a
    function of (the source's seed, k, the option's seed) only, so builds are reproducible."""
    return np.random.default_rng(np.random.SeedSequence([int(source_seed), int(k), int(noise_seed), _TAG]))


# --------------------------------------------------------------------------- building blocks


def repose(targets: np.ndarray, lengths: np.ndarray, fallback: np.ndarray | None = None) -> np.ndarray:
    """The skeleton posed towards ``targets`` with the given bone lengths.

    targets (T, 52, 3); lengths (T, 51) in the order of :data:`~pipeline.skeleton.BONES`. The root
    goes to its target; every other joint (parents come before children) lies at its bone's length
    from its already placed parent, in the direction of its target. Where a target coincides with
    the placed parent, the direction of ``fallback`` (T, 52, 3; default ``targets``) is used.
    Returns (T, 52, 3).
    """
    targets = np.asarray(targets, dtype=np.float64)
    fallback = targets if fallback is None else np.asarray(fallback, dtype=np.float64)
    out = np.empty_like(targets)
    out[:, 0] = targets[:, 0]
    for b, (j, p) in enumerate(BONES):
        d = targets[:, j] - out[:, p]
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        f = fallback[:, j] - fallback[:, p]
        d = np.where(n > 1e-9, d, f)
        n = np.maximum(np.linalg.norm(d, axis=-1, keepdims=True), 1e-12)
        out[:, j] = out[:, p] + d / n * lengths[:, b, None]
    return out


def correlated_noise(rng: np.random.Generator, shape: tuple[int, ...], std: float, frames: float) -> np.ndarray:
    """Gaussian noise along the first axis (time), low-pass filtered by a Gaussian kernel of std
    ``frames`` frames (0: white), scaled so that every entry has std ``std``. Stationary: the
    kernel runs over padding drawn beyond both ends. Returns an array of ``shape``."""
    if frames <= 0:
        return rng.standard_normal(shape) * std
    r = int(np.ceil(4 * frames))
    k = np.exp(-0.5 * (np.arange(-r, r + 1) / frames) ** 2)
    k /= np.sqrt(np.sum(k**2))
    T = shape[0]
    white = rng.standard_normal((T + 2 * r,) + tuple(shape[1:]))
    out = np.zeros(shape)
    for i, w in enumerate(k):
        out += w * white[i:i + T]
    return out * std


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[start, end) of every run of True in a (T,) mask."""
    m = np.concatenate([[False], np.asarray(mask, bool), [False]])
    d = np.diff(m.astype(np.int8))
    return list(zip(np.flatnonzero(d == 1), np.flatnonzero(d == -1)))


def _close_gaps(mask: np.ndarray, gap: int) -> np.ndarray:
    """``mask`` (T,) with the False runs shorter than ``gap`` between two True runs filled."""
    out = np.asarray(mask, bool).copy()
    runs = _runs(out)
    for (_, b), (a, _) in zip(runs, runs[1:]):
        if a - b < gap:
            out[b:a] = True
    return out


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def contact_weight(mask: np.ndarray, ramp: int = RAMP_FRAMES) -> np.ndarray:
    """(T, ...) bool -> (T, ...) weights: 1 where ``mask`` holds, easing to 0 over ``ramp`` frames
    either side (a smoothstep of the distance in frames to the nearest True frame)."""
    mask = np.asarray(mask, bool)
    T = len(mask)
    idx = np.arange(T)
    dist = np.full(mask.shape, np.inf)
    for j in np.ndindex(mask.shape[1:]):
        col = np.flatnonzero(mask[(slice(None),) + j])
        if len(col):
            pos = np.searchsorted(col, idx)
            left = col[np.clip(pos - 1, 0, len(col) - 1)]
            right = col[np.clip(pos, 0, len(col) - 1)]
            dist[(slice(None),) + j] = np.minimum(np.abs(idx - left), np.abs(idx - right))
    return _smoothstep(1.0 - dist / (ramp + 1))


def foot_drift(planted: np.ndarray, fps: float, speed: float, rng: np.random.Generator,
               ramp: int = RAMP_FRAMES) -> np.ndarray:
    """Horizontal drift of one foot. planted (T,) bool -> (T, 2) offsets (x, z), metres.

    Stances closer than ``ramp`` frames are merged. Within a stance the offset starts at 0 and moves
    at ``speed`` m/s along a direction turning at a random rate of :data:`SLIDE_TURN` rad/s; after
    the stance it eases back to 0 over ``ramp`` frames (while the foot swings)."""
    T = len(planted)
    out = np.zeros((T, 2))
    runs = _runs(_close_gaps(planted, ramp + 1))
    for n, (a, b) in enumerate(runs):
        theta0 = rng.uniform(0, 2 * np.pi)
        omega = rng.uniform(*SLIDE_TURN) * rng.choice([-1.0, 1.0])
        theta = theta0 + omega * np.arange(b - a) / fps
        v = speed / fps * np.stack([np.cos(theta), np.sin(theta)], -1)
        d = np.concatenate([np.zeros((1, 2)), np.cumsum(v[:-1], 0)])  # (b - a, 2), 0 at the stance's start
        out[a:b] = d
        end = min(T, b + ramp, runs[n + 1][0] if n + 1 < len(runs) else T)
        fade = _smoothstep(1.0 - np.arange(1, end - b + 1) / (ramp + 1))
        out[b:end] = d[-1] * fade[:, None]
    return out


def _outward(query: MeshQuery, X: np.ndarray, sd: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Closest surface points (P, 3) and outward unit directions (P, 3) of points X (P, 3) with
    signed distances sd (P,)."""
    c, normals = query.closest(X)
    c = c.astype(np.float64)
    d = X - c
    n = np.linalg.norm(d, axis=-1, keepdims=True)
    sign = np.where(sd < 0, -1.0, 1.0)[:, None]
    out = np.where(n > 1e-6, d / np.maximum(n, 1e-12) * sign, normals.astype(np.float64))
    return c, out / np.maximum(np.linalg.norm(out, axis=-1, keepdims=True), 1e-12)


def push_fingers(X: np.ndarray, wrist: np.ndarray, lengths: np.ndarray, target_sd: np.ndarray,
                 constrained: np.ndarray, query: MeshQuery, iterations: int = SOLVE_ITERATIONS,
                 wall_fraction: float = WALL_FRACTION) -> np.ndarray:
    """Finger joints moved to target signed distances with their bone lengths kept, wrist held.

    All in the object's mesh frame. X (N, 15, 3) the finger joints of one hand in skeleton order
    (five chains of three, each hanging from the wrist); wrist (N, 3); lengths (N, 15): each finger
    joint's bone length (to its parent); target_sd (N, 15); constrained (N, 15) bool: the joints
    that have a target. A target inside the object is capped at ``wall_fraction`` of the local wall
    thickness (along the inward normal), so a thin wall (a mug's) is never pushed through. Alternates
    projecting the constrained joints onto their target level sets of the signed distance with
    re-posing each finger chain from the wrist (the last step), so bone lengths hold exactly and the
    targets to the solve's residual. Returns (N, 15, 3).
    """
    X = np.array(X, dtype=np.float64)
    sel = np.asarray(constrained, bool)
    if not sel.any():
        return X
    want = np.asarray(target_sd, dtype=np.float64)[sel]
    for _ in range(iterations):
        P = X[sel]
        sd = query.signed_distance(P).astype(np.float64)
        c, n = _outward(query, P, sd)
        thick = query.ray_distance(c - 1e-5 * n, -n).astype(np.float64)
        goal = np.maximum(want, -wall_fraction * np.where(np.isfinite(thick), thick, 0.0))
        X[sel] = c + n * goal[:, None]
        for f in range(5):
            parent = wrist
            for i in range(3 * f, 3 * f + 3):
                d = X[:, i] - parent
                norm = np.linalg.norm(d, axis=-1, keepdims=True)
                X[:, i] = parent + d / np.maximum(norm, 1e-12) * lengths[:, i, None]
                parent = X[:, i]
    return X


# --------------------------------------------------------------------------- the three effects


def _hand_depth(joints: np.ndarray, reference: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                query: MeshQuery, depth: tuple[float, float], rng: np.random.Generator,
                lengths: np.ndarray) -> np.ndarray:
    """joints (T, 52, 3) with contacting fingers pushed inside (see the module). reference (T, 52):
    the signed joint-object distances that decide contact; lengths (T, 51) in BONES order.

    Per frame, the hand first moves as a whole by the (weighted) mean of its joints' wanted moves,
    the arm following by two-bone IK from the shoulder (so a flat grip sinks in without changing
    its shape); then the fingers are solved with the wrist held (:func:`push_fingers`)."""
    out = joints.copy()
    T = len(joints)
    arms = ((LEFT_HAND, LEFT_WRIST, JOINT_INDEX["left_elbow"], JOINT_INDEX["left_shoulder"]),
            (RIGHT_HAND, RIGHT_WRIST, JOINT_INDEX["right_elbow"], JOINT_INDEX["right_shoulder"]))
    for hand, wrist, elbow, shoulder in arms:  # bone j - 1 of BONES ends at joint j
        contact = reference[:, hand] < CONTACT_THRESHOLD  # (T, 15)
        episodes = _runs(_close_gaps(contact.any(1), 2 * RAMP_FRAMES + 1))
        if not episodes:
            continue
        per_frame = np.zeros(T)
        for a, b in episodes:  # the ramps of two episodes never overlap (gaps were closed)
            per_frame[max(0, a - RAMP_FRAMES):min(T, b + RAMP_FRAMES)] = rng.uniform(*depth)
        w_all = contact_weight(contact)  # (T, 15)
        frames = np.flatnonzero((w_all > 0).any(1))
        R, t, w = obj_R[frames], obj_t[frames], w_all[frames]
        J = out[frames]
        X = to_object_frame(J[:, hand], R, t)
        sd0 = query.signed_distance(X).astype(np.float64)
        # contact frames (w = 1, sd0 below the threshold): exactly the episode's depth; the frames
        # either side ease in a move of at most (threshold + depth), however far the joint is
        target = sd0 - w * (np.minimum(sd0, CONTACT_THRESHOLD) + per_frame[frames, None])
        # the whole hand first: the weighted mean of the joints' wanted moves, arm by IK
        _, n = _outward(query, X.reshape(-1, 3), sd0.reshape(-1))
        want = (target - sd0)[..., None] * n.reshape(X.shape)
        move = np.einsum("tij,tj->ti", R, (w[..., None] * want).sum(1) / np.maximum(w.sum(1), 1e-9)[:, None])
        S, E, W = J[:, shoulder], J[:, elbow], J[:, wrist]
        # the wrist itself goes no deeper than the fingers' depth
        Wl = to_object_frame((W + move)[:, None], R, t)[:, 0]
        wsd = query.signed_distance(Wl).astype(np.float64)
        deep = wsd < -per_frame[frames]
        if deep.any():
            c, n = _outward(query, Wl[deep], wsd[deep])
            Wl[deep] = c - n * per_frame[frames][deep, None]
            move[deep] = np.einsum("tij,tj->ti", R[deep], Wl[deep]) + t[deep] - W[deep]
        E2, W2 = two_bone(S, W + move, lengths[frames, elbow - 1, None], lengths[frames, wrist - 1, None], E - S)
        J[:, hand] += (W2 - W)[:, None, :]
        J[:, elbow], J[:, wrist] = E2, W2
        # then the fingers, wrist held
        local = to_object_frame(np.concatenate([J[:, hand], J[:, [wrist]]], 1), R, t)
        L = lengths[frames][:, hand - 1]
        X = push_fingers(local[:, :15], local[:, 15], L, target, w > 0, query)
        J[:, hand] = np.einsum("tij,tnj->tni", R, X) + t[:, None, :]
        out[frames] = J
    return out


def add_capture_noise(seq: RawSequence, query: MeshQuery, spec: CaptureNoise,
                      rng: np.random.Generator) -> RawSequence:
    """``seq`` with capture noise added (see the module).

    seq: a sequence of T frames (joints (T, 52, 3) y-up metres, object pose obj_R (T, 3, 3), obj_t
    (T, 3)); query: exact distances to its object's mesh, in the mesh frame; spec: the settings
    (:class:`schemas.recipe.CaptureNoise`: ``hand_depth`` (lo, hi) metres or None, ``jitter``
    metres, ``jitter_frames`` frames, ``foot_slide`` m/s; a zero or None turns that effect off);
    rng: the noise's generator (:func:`noise_rng`). Each effect draws from its own child stream,
    so turning one off leaves the others' draws unchanged.

    Returns a new sequence whose joints are the noisy ones (every bone keeps its length in every
    frame) and whose hand scalars (if the input had them) are recomputed from them; the object's
    motion and everything else are unchanged.
    """
    J = np.asarray(seq.joints, dtype=np.float64)
    if J.ndim != 3 or J.shape[1:] != (NUM_JOINTS, 3):
        raise ValueError(f"joints: expected shape (T, 52, 3), got {J.shape}")
    T = len(J)
    r_jitter, r_feet, r_hands = (np.random.default_rng(s) for s in rng.integers(0, 2**63, size=3))
    lengths = bone_lengths(J)
    targets = J.copy()
    if spec.jitter > 0:
        targets += correlated_noise(r_jitter, (T, NUM_JOINTS, 3), spec.jitter, spec.jitter_frames)
    if spec.foot_slide > 0:
        fc = foot_contacts(J, seq.fps)  # (T, 4): left ankle, left foot, right ankle, right foot
        for a, b in ((0, 1), (2, 3)):
            drift = foot_drift(fc[:, a] & fc[:, b], seq.fps, spec.foot_slide, r_feet)
            for j in FOOT_JOINTS[[a, b]]:
                targets[:, j, 0] += drift[:, 0]
                targets[:, j, 2] += drift[:, 1]
    out = repose(targets, lengths, J) if (spec.jitter > 0 or spec.foot_slide > 0) else J.copy()
    if spec.hand_depth is not None:
        ref = joint_object_distances(query, J, seq.obj_R, seq.obj_t)
        out = _hand_depth(out, ref, seq.obj_R, seq.obj_t, query, tuple(spec.hand_depth), r_hands, lengths)
    hand_rot = None if seq.hand_rot is None else hand_rotation_scalars(out)
    return replace(seq, joints=out, hand_rot=hand_rot)


__all__ = ["add_capture_noise", "noise_rng", "repose", "correlated_noise", "foot_drift", "contact_weight",
           "push_fingers"]
