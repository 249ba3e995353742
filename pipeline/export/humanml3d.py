"""HumanML3D's 263-number motion features (Guo et al. 2022), their inverse, and the exporter.

The features of a motion of T frames at 20 fps, from its 22 body joints (SMPL order, y up, metres),
are T - 1 rows of::

    [0]        root angular velocity about y (half the heading change to the next frame, radians)
    [1:3]      root planar velocity (x, z) to the next frame, in the next frame's heading frame
    [3]        root height
    [4:67]     joints 1..21 relative to the root's ground point, in the frame's heading frame
    [67:193]   joints 1..21: 6D local rotations (first two matrix columns) of the position IK below
    [193:259]  all 22 joints' velocity to the next frame, in the frame's heading frame
    [259:263]  foot contacts (left ankle, left foot, right ankle, right foot): 1 where the joint moves
               less than sqrt(0.002) m to the next frame

Before that the motion is put in HumanML3D's canonical frame: the floor (the lowest joint over the
whole motion) at y = 0, the root's ground point at the origin in the first frame, and the first
frame's (smoothed) facing direction along +z. The facing direction of a frame is the up axis
crossed with the across vector (right hip - left hip + right shoulder - left shoulder), smoothed
over time with a Gaussian of 20 frames (HumanML3D's IK). Since the first frame faces +z exactly,
:func:`recover_joints` (the format's inverse) gives the canonical joints back.

The rotation features follow HumanML3D's position IK: along each kinematic chain, a joint's
global rotation is the smallest rotation taking its rest direction (the T2M skeleton's, below) to
the bone from its chain parent; its feature is that rotation relative to the previous joint's on
the chain (the first joint's relative to the root heading). They carry no twist; nothing here reads
them back. Skeletons keep their own bone lengths (HumanML3D retargets every subject onto one
skeleton first; here that would move the hands off the object).
"""

from __future__ import annotations

import json
from itertools import pairwise

import numpy as np

from ..rotation import matrix_to_rot6d, rotation_about_y, smallest_rotation
from ..skeleton import FOOT_JOINTS
from .common import RunningStats, npy_bytes, obj_bytes

FPS = 20.0
BODY_JOINTS = 22
FEATURES = 263
LOADER_FRAMES = (40, 200)  # HumanML3D's loaders keep motions of 40 to 199 frames (2 to 10 s at 20 fps)
FOOT_VELOCITY_SQUARED = 0.002  # m^2 per frame at 20 fps (HumanML3D's foot-contact threshold)
FACING_SMOOTHING = 20.0  # frames (Gaussian sigma)
L_HIP, R_HIP, L_SHOULDER, R_SHOULDER = 1, 2, 16, 17
CHAINS = ((0, 2, 5, 8, 11), (0, 1, 4, 7, 10), (0, 3, 6, 9, 12, 15), (9, 14, 17, 19, 21), (9, 13, 16, 18, 20))
# Direction of each joint's bone from its parent in the T2M rest pose (facing +z, left = +x).
REST_DIRECTIONS = np.array([
    [0, 0, 0], [1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, -1, 0], [0, 1, 0], [0, -1, 0],
    [0, -1, 0], [0, 1, 0], [0, 0, 1], [0, 0, 1], [0, 1, 0], [1, 0, 0], [-1, 0, 0], [0, 0, 1],
    [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0], [0, -1, 0]], dtype=np.float64)
# feature slices
ROOT_YAW, ROOT_XZ, ROOT_Y = slice(0, 1), slice(1, 3), slice(3, 4)
RIC = slice(4, 4 + 21 * 3)
ROT = slice(RIC.stop, RIC.stop + 21 * 6)
VEL = slice(ROT.stop, ROT.stop + 22 * 3)
FOOT = slice(VEL.stop, VEL.stop + 4)
GROUPS = (ROOT_YAW, ROOT_XZ, ROOT_Y, RIC, ROT, VEL, FOOT)


def _check_joints(joints: np.ndarray) -> np.ndarray:
    joints = np.asarray(joints, np.float64)
    if joints.ndim != 3 or joints.shape[1:] != (BODY_JOINTS, 3) or joints.shape[0] < 2:
        raise ValueError(f"joints: expected shape (T, 22, 3) with T >= 2, got {joints.shape}")
    return joints


def headings(joints: np.ndarray) -> np.ndarray:
    """The smoothed facing angle of each frame about +y: (T, 22, 3) -> (T,), radians, 0 = facing +z.
    A frame's facing direction is Ry(angle) (0, 0, 1)."""
    from scipy.ndimage import gaussian_filter1d

    joints = _check_joints(joints)
    across = (joints[:, R_HIP] - joints[:, L_HIP]) + (joints[:, R_SHOULDER] - joints[:, L_SHOULDER])
    forward = np.cross(np.array([0.0, 1.0, 0.0]), across)
    forward /= np.maximum(np.linalg.norm(forward, axis=-1, keepdims=True), 1e-12)
    forward = gaussian_filter1d(forward, FACING_SMOOTHING, axis=0, mode="nearest")
    return np.arctan2(forward[:, 0], forward[:, 2])


def canonical_transform(joints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """HumanML3D's canonical frame for a motion: (R (3, 3), offset (3,)) with canonical = R (p - offset)."""
    joints = _check_joints(joints)
    offset = np.array([joints[0, 0, 0], joints[:, :, 1].min(), joints[0, 0, 2]])
    return rotation_about_y(-headings(joints)[0]), offset


def features(joints: np.ndarray) -> np.ndarray:
    """The 263 features of a motion already in the canonical frame (:func:`canonical_transform`):
    joints (T, 22, 3) at 20 fps -> (T - 1, 263) float64."""
    p = _check_joints(joints)
    T = p.shape[0]
    theta = headings(p)
    to_heading = rotation_about_y(-theta)  # (T, 3, 3): world -> the frame's heading frame
    dyaw = np.angle(np.exp(1j * (theta[1:] - theta[:-1])))
    root_yaw = -dyaw / 2  # HumanML3D stores half the heading change, with its sign convention
    root_xz = np.einsum("tij,tj->ti", to_heading[1:], p[1:, 0] - p[:-1, 0])[:, [0, 2]]
    root_y = p[:, 0, 1:2]
    ground = p[:, :1] * np.array([1.0, 0.0, 1.0])
    ric = np.einsum("tij,tkj->tki", to_heading, p - ground)[:, 1:].reshape(T, -1)
    vel = np.einsum("tij,tkj->tki", to_heading[:-1], p[1:] - p[:-1]).reshape(T - 1, -1)
    step = np.sum((p[1:, FOOT_JOINTS] - p[:-1, FOOT_JOINTS]) ** 2, axis=-1)
    foot = (step < FOOT_VELOCITY_SQUARED).astype(np.float64)
    rot = np.zeros((T, BODY_JOINTS, 3, 3))
    for chain in CHAINS:
        prev = to_heading
        for a, b in pairwise(chain):
            bone = p[:, b] - p[:, a]
            bone /= np.maximum(np.linalg.norm(bone, axis=-1, keepdims=True), 1e-12)
            G = smallest_rotation(np.broadcast_to(REST_DIRECTIONS[b], bone.shape), bone)
            rot[:, b] = np.swapaxes(prev, -1, -2) @ G
            prev = G
    rot6 = matrix_to_rot6d(rot[:, 1:]).reshape(T, -1)
    out = np.concatenate([root_yaw[:, None], root_xz, root_y[:-1], ric[:-1], rot6[:-1], vel, foot], axis=1)
    assert out.shape == (T - 1, FEATURES)
    return out


def recover_joints(feats: np.ndarray) -> np.ndarray:
    """The format's inverse: (N, 263) features -> (N, 22, 3) joints in the canonical frame, from the
    root velocities, the root height and the root-relative positions (HumanML3D's ``recover_from_ric``)."""
    f = np.asarray(feats, np.float64)
    if f.ndim != 2 or f.shape[1] != FEATURES:
        raise ValueError(f"features: expected shape (N, {FEATURES}), got {f.shape}")
    N = f.shape[0]
    theta = np.zeros(N)
    theta[1:] = -2 * np.cumsum(f[:-1, 0])
    from_heading = rotation_about_y(theta)
    step = np.zeros((N, 3))
    step[1:, [0, 2]] = f[:-1, ROOT_XZ]
    root = np.cumsum(np.einsum("tij,tj->ti", from_heading, step), axis=0)
    root[:, 1] = f[:, 3]
    rel = f[:, RIC].reshape(N, 21, 3)
    joints = np.einsum("tij,tkj->tki", from_heading, rel)
    joints[..., 0] += root[:, None, 0]
    joints[..., 2] += root[:, None, 2]
    return np.concatenate([root[:, None], joints], axis=1)


def std_by_group(std: np.ndarray) -> np.ndarray:
    """HumanML3D's ``Std.npy``: each feature group (root yaw, root xz, root y, positions, rotations,
    velocities, foot contacts) takes its mean standard deviation. (263,) -> (263,)."""
    out = np.array(std, np.float64)
    for g in GROUPS:
        out[g] = out[g].mean()
    return out


def caption_line(caption: str, tagger=None) -> str:
    """One line of ``texts/<id>.txt``: ``caption#word/POS word/POS ...#0.0#0.0`` (the whole motion).
    ``tagger``: a spaCy pipeline (HumanML3D's: nouns and verbs lemmatised, "left" kept, words of
    letters only); None tags every word ``OTHER``, which HumanML3D's loaders read as an unknown tag."""
    caption = " ".join(caption.replace("#", " ").split())
    text = caption.lower().replace("-", "")
    if tagger is None:
        words = ["".join(ch for ch in w if ch.isalpha()) for w in text.split()]
        tokens = [f"{w}/OTHER" for w in words if w]
    else:
        tokens = []
        for tok in tagger(text):
            if not tok.text.isalpha():
                continue
            word = tok.lemma_ if tok.pos_ in ("NOUN", "VERB") and tok.text != "left" else tok.text
            tokens.append(f"{word}/{tok.pos_}")
    return f"{caption}#{' '.join(tokens)}#0.0#0.0"


def load_tagger():
    """spaCy's ``en_core_web_sm`` when installed (the tagger HumanML3D used), else None."""
    try:
        import spacy

        return spacy.load("en_core_web_sm")
    except (ImportError, OSError):  # spaCy or its model not installed: words are tagged OTHER
        return None


class HumanML3DWriter:
    """``new_joints/<id>.npy`` (N, 22, 3), ``new_joint_vecs/<id>.npy`` (N, 263) float32,
    ``texts/<id>.txt``, ``object_motion/<id>_object.npy`` (N, 9: 6D rotation, translation in the
    motion's canonical frame), ``object_meshes/<object id>.obj`` and ``objects.json`` (each
    sequence's object and category), ``Mean.npy`` / ``Std.npy`` over the exported training rows
    (all exported rows when none is a training row), ``<split>.txt`` and ``all.txt``."""

    name, version = "humanml3d", 1

    def __init__(self, output, objects: dict):
        self.output, self.objects = output, objects
        self.tagger = load_tagger()
        self.ids: dict[str, list[str]] = {}
        self.stats = {k: RunningStats(FEATURES) for k in ("train", "all")}
        self.meshes_written: set[str] = set()
        self.outside = 0
        self.index: dict[str, dict] = {}

    def add(self, rec, tally) -> None:
        from ..sources.record import RawSequence, resample

        lines = [ln for ln in (caption_line(t, self.tagger) for t in rec.texts) if ln.split("#")[1]]
        if not lines:  # HumanML3D's loaders drop a motion without a caption of words
            tally.skip("no caption with words")
            return
        raw = resample(RawSequence(origin=rec.sequence_id, dataset=rec.dataset, joints=rec.joints,
                                   obj_R=rec.obj_R, obj_t=rec.obj_t, fps=rec.fps), FPS)
        if raw.joints.shape[0] < 3:
            tally.skip("shorter than 3 frames at 20 fps")
            return
        R, offset = canonical_transform(raw.joints[:, :BODY_JOINTS])
        joints = (raw.joints[:, :BODY_JOINTS] - offset) @ R.T
        feats = features(joints)
        n = feats.shape[0]
        obj_R = R @ raw.obj_R[:n]
        obj_t = (raw.obj_t[:n] - offset) @ R.T
        sid = rec.sequence_id
        out = self.output
        out.write(f"new_joints/{sid}.npy", npy_bytes(joints[:n].astype(np.float32)))
        out.write(f"new_joint_vecs/{sid}.npy", npy_bytes(feats.astype(np.float32)))
        out.write(f"object_motion/{sid}_object.npy",
                  npy_bytes(np.concatenate([matrix_to_rot6d(obj_R), obj_t], axis=1).astype(np.float32)))
        out.write(f"texts/{sid}.txt", ("\n".join(lines) + "\n").encode())
        if rec.object_id not in self.meshes_written:
            o = self.objects[rec.object_id]
            out.write(f"object_meshes/{rec.object_id}.obj", obj_bytes(o.vertices, o.faces))
            self.meshes_written.add(rec.object_id)
        self.index[sid] = {"object_id": rec.object_id, "object_category": rec.object_category,
                           "object_mesh": f"object_meshes/{rec.object_id}.obj", "split": rec.split,
                           "kind": rec.provenance.kind, "frames": n}
        self.ids.setdefault(rec.split, []).append(sid)
        if not LOADER_FRAMES[0] <= n < LOADER_FRAMES[1]:
            self.outside += 1
        for key in ("train", "all") if rec.split == "train" else ("all",):
            self.stats[key].add(feats)

    def finish(self) -> dict:
        key = "train" if self.stats["train"].count else "all"
        s = self.stats[key]
        extra = {"fps": FPS, "pos_tagger": "spaCy en_core_web_sm" if self.tagger else
                 "none (spaCy's en_core_web_sm is not installed): every word is tagged OTHER",
                 "mean_std_rows": key,
                 "rows_outside_loader_lengths": self.outside}
        if s.count:
            self.output.write("Mean.npy", npy_bytes(s.mean.astype(np.float32)))
            std = std_by_group(s.std())
            flat = std <= 1e-8
            if flat.any():  # a group that never varies (feet always on the ground): 1, as trainers divide by it
                extra["notes"] = [f"{int(flat.sum())} features never vary over the {key} rows: Std.npy holds 1 there"]
                std = np.where(flat, 1.0, std)
            self.output.write("Std.npy", npy_bytes(std.astype(np.float32)))
        every = []
        for split, ids in sorted(self.ids.items()):
            self.output.write(f"{split}.txt", ("\n".join(ids) + "\n").encode())
            every += ids
        self.output.write("all.txt", ("\n".join(every) + "\n").encode() if every else b"")
        self.output.write("objects.json", (json.dumps(self.index, indent=1, sort_keys=True) + "\n").encode())
        return extra
