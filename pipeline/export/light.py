"""Export to the layout the official LIGHT code reads (its ``Text2MotionDatasetV3`` training loader,
the InterAct folder it is run beside; FACTS §8 and the README's table)::

    <out>/<NAME>/sequences_canonical/<seq>/data.npz
    <out>/<NAME>/objects/<obj>/<obj>.obj, <obj>_can.npy, <obj>_sdf.npz
    <out>/stats/<NAME>_mean.npy, <NAME>_std.npy                (195,) float64
    <out>/stats/test_seq.txt, test_seq_orig.txt, test_obj.txt, test_obj_orig.txt

``<out>`` is laid out as the folder LIGHT calls ``./InterAct``; train with ``--dataset NAME``.
``NAME`` is the dataset's recipe name with everything but letters and digits removed (LIGHT splits
names at "_"), in lower case; "interact", which LIGHT's loader expands to its own subsets, becomes
"interactx".

The 195-number frame: 52 joints (xyz, joint-major) [0:156], the 30 hand rotation scalars [156:186],
the object's rotation as the first two *rows* of R [186:192] (LIGHT's rotation_6d convention; our
shards store columns), its translation [192:195]; world = R p + t with p in the object's mesh frame.
Rows longer than 300 frames (LIGHT pads to 300 and never crops) are written as consecutive
windows of at most 300 frames, ``<seq>-w<k>``; rows shorter than 8 frames are passed over.
"""

from __future__ import annotations

import re

import numpy as np
from scipy.spatial import cKDTree

from ..objects import signed_distance
from ..rotation import matrix_to_rot6d
from .common import RunningStats, npy_bytes, npz_bytes, obj_bytes

MAX_FRAMES = 300
MIN_FRAMES = 8
OBJ_POINTS = 340  # LIGHT's evaluation reshapes obj_points to 340 points
SDF_RESOLUTION = 64  # samples a side of the evaluation's SDF cube (LIGHT's own objects have 256)
RESERVED = {"interact": "interactx"}  # LIGHT's loader expands --dataset interact to its own subsets
FRAME = 195
LIGHT_GENDERS = ("male", "female", "neutral")  # beta[10:13], LIGHT's gender order
FOOT_ORDER = [2, 3, 0, 1]  # our (7, 10, 8, 11) -> LIGHT's (8, 11, 7, 10)


def plain_name(text: str) -> str:
    """Letters and digits only (LIGHT parses names at "_")."""
    return re.sub(r"[^A-Za-z0-9]", "", text)


def frame_matrix(joints: np.ndarray, hand_rot: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray) -> np.ndarray:
    """LIGHT's motion matrix: joints (T, 52, 3), hand_rot (T, 30), obj_R (T, 3, 3), obj_t (T, 3) ->
    (T, 195) float32."""
    T = joints.shape[0]
    rows6d = matrix_to_rot6d(np.swapaxes(obj_R, -1, -2))  # first two rows of R
    return np.concatenate([joints.reshape(T, 156), hand_rot, rows6d, obj_t], axis=1).astype(np.float32)


def beta13(betas: np.ndarray | None, gender: str | None) -> np.ndarray:
    """The first 10 betas (zeros where the row has fewer) and the gender one-hot (male, female,
    neutral; neutral when unknown): (13,) float32."""
    out = np.zeros(13, np.float32)
    if betas is not None:
        b = np.asarray(betas, np.float32)[:10]
        out[:len(b)] = b
    out[10 + LIGHT_GENDERS.index(gender if gender in LIGHT_GENDERS else "neutral")] = 1.0
    return out


def cube_sdf(vertices: np.ndarray, faces: np.ndarray, lo: np.ndarray, hi: np.ndarray,
             resolution: int = SDF_RESOLUTION) -> dict:
    """The signed distance of a watertight mesh (vertices (V, 3), faces (F, 3); metres, negative
    inside) as LIGHT's evaluation reads it: a cube of ``resolution``^3 samples, side max(hi - lo)
    about the centre of the box [lo, hi], indexed [x, y, z], values in units of half the side."""
    lo, hi = np.asarray(lo, np.float64), np.asarray(hi, np.float64)
    centre, side = (lo + hi) / 2, float((hi - lo).max())
    axis = np.linspace(-side / 2, side / 2, resolution)
    q = np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), axis=-1) + centre
    sdf = signed_distance(vertices, faces, q) * 2 / side
    return {"sdf": sdf.astype(np.float32), "centroid": centre.astype(np.float32),
            "extents": np.full(3, side, np.float32)}


def windows(T: int) -> list[tuple[int, int]]:
    """Consecutive windows of at most :data:`MAX_FRAMES` frames, of near-equal length, covering T."""
    n = -(-T // MAX_FRAMES)
    edges = np.linspace(0, T, n + 1).round().astype(int)
    return list(zip(edges[:-1].tolist(), edges[1:].tolist()))


class LightWriter:
    """See the module docstring; ``add`` writes a row's ``data.npz`` (one per window) and, once,
    its object's files; ``finish`` the statistics and split files."""

    name, version = "light", 1

    def __init__(self, output, objects: dict, ds):
        self.output, self.objects = output, objects
        name = plain_name(ds.lock.recipe_name).lower() or "export"
        self.dataset = RESERVED.get(name, name)
        self.object_names: dict[str, str] = {}
        self.stats = {"train": RunningStats(FRAME), "all": RunningStats(FRAME)}
        self.tests: list[str] = []
        self.folders = 0

    def _object(self, object_id: str) -> str:
        if object_id in self.object_names:
            return self.object_names[object_id]
        o = self.objects[object_id]
        name = plain_name(o.name) or "object"
        if name.lower() in {n.lower() for n in self.object_names.values()}:  # one folder on a case-blind disk
            name += plain_name(object_id)[-8:]
        self.object_names[object_id] = name
        base = f"{self.dataset}/objects/{name}/{name}"
        self.output.write(f"{base}.obj", obj_bytes(o.vertices, o.faces))
        self.output.write(f"{base}_can.npy", npy_bytes(np.eye(3, dtype=np.float32)))
        self.output.write(f"{base}_sdf.npz", npz_bytes(cube_sdf(*o.solid, o.sdf_min, o.sdf_max)))
        return name

    def add(self, rec, tally) -> None:
        T = rec.num_frames
        if T < MIN_FRAMES:
            tally.skip(f"shorter than {MIN_FRAMES} frames")
            return
        o = self.objects[rec.object_id]
        obj_name = self._object(rec.object_id)
        points = np.asarray(o.surface_points[:OBJ_POINTS], np.float64)
        local = np.einsum("tji,tkj->tki", rec.obj_R, rec.joints - rec.obj_t[:, None])  # R^T (j - t)
        nearest = cKDTree(points).query(local.reshape(-1, 3))[1].reshape(T, -1)
        dist = signed_distance(*o.solid, local)
        motion = frame_matrix(rec.joints, rec.hand_rot, rec.obj_R, rec.obj_t)
        bps = np.asarray(o.bps, np.float32)
        texts = np.empty(max(len(rec.texts), 1), dtype=object)
        texts[:] = [{"caption": t} for t in rec.texts] or [{"caption": ""}]
        parts = windows(T)
        for k, (a, b) in enumerate(parts):
            folder = rec.sequence_id if len(parts) == 1 else f"{rec.sequence_id}-w{k}"
            data = {
                "motion": motion[a:b], "length": np.int64(b - a), "text": texts,
                "seq_name": np.array(f"{self.dataset}_{folder}_{obj_name}"),
                "obj_points": points.astype(np.float32), "object_cids": nearest[a:b].astype(np.int64),
                "contact_ids": rec.contacts[a:b].astype(np.float32), "dist": dist[a:b].astype(np.float32),
                "foot_contact": rec.foot_contacts[a:b][:, FOOT_ORDER].astype(np.float32),
                "obj_bps": bps[:3072].reshape(1024, 3), "bps_normalize": bps[3072:],
                "beta": beta13(rec.betas, rec.gender),
            }
            self.output.write(f"{self.dataset}/sequences_canonical/{folder}/data.npz", npz_bytes(data, allow_pickle=True))
            self.folders += 1
            if rec.split != "train":
                self.tests.append(folder)
        for key in ("train", "all") if rec.split == "train" else ("all",):
            self.stats[key].add(motion)

    def finish(self) -> dict:
        key = "train" if self.stats["train"].count else "all"
        s = self.stats[key]
        notes = []
        if s.count:
            std = s.std()
            flat = std <= 1e-8
            if flat.any():
                notes.append(f"{int(flat.sum())} of {FRAME} features do not vary over the {key} rows: their std is "
                             "written as 1 (LIGHT divides by it)")
                std = np.where(flat, 1.0, std)
            self.output.write(f"stats/{self.dataset}_mean.npy", npy_bytes(s.mean))
            self.output.write(f"stats/{self.dataset}_std.npy", npy_bytes(std))
        listing = ("\n".join(self.tests) + "\n").encode() if self.tests else b""
        for f in ("test_seq.txt", "test_seq_orig.txt", "test_obj.txt", "test_obj_orig.txt"):
            self.output.write(f"stats/{f}", listing)
        return {"light_dataset": self.dataset, "sequence_folders": self.folders, "objects": len(self.object_names),
                "stats_rows": key, "notes": notes}
