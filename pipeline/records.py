"""Dataset rows in memory and their Arrow tables (schemas.arrow): sequences and objects."""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa

from schemas.arrow import OBJECT_SCHEMA, QUALITY_METRICS, SEQUENCE_SCHEMA

from .contacts import CONTACT_THRESHOLD, contact_labels, foot_contacts
from .objects import PreparedObject
from .rotation import matrix_to_rot6d, rot6d_to_matrix
from .shards.columns import fixed_array, frames_array, list_array, to_fixed, to_frames, to_lists


@dataclass
class Quality:
    metrics: dict[str, float | None] = field(default_factory=dict)
    accepted: bool = True
    reject_reason: str | None = None


@dataclass
class Provenance:
    kind: str  # "source" | "augmented" | "generated"
    source_object_id: str | None = None
    target_object_id: str | None = None
    correspondence_model_id: str | None = None
    recipe_hash: str | None = None
    code_version: str | None = None
    generation: str | None = None  # generated rows: JSON of checkpoint, sampler settings, seed


@dataclass
class SequenceRecord:
    """One sequence row. T frames at ``fps``; joints (T, 52, 3), obj_R (T, 3, 3), obj_t (T, 3)."""

    sequence_id: str
    source_sequence_id: str
    dataset: str
    split: str
    texts: list[str]
    fps: float
    joints: np.ndarray
    hand_rot: np.ndarray  # (T, 30)
    obj_R: np.ndarray
    obj_t: np.ndarray
    object_id: str
    object_category: str
    contacts: np.ndarray  # (T, 52) bool
    foot_contacts: np.ndarray  # (T, 4) bool
    provenance: Provenance
    quality: Quality
    betas: np.ndarray | None = None
    gender: str | None = None
    body_poses: np.ndarray | None = None  # (T, 156) SMPL-H axis-angle poses, with body_trans (T, 3)
    body_trans: np.ndarray | None = None

    @property
    def num_frames(self) -> int:
        return len(self.joints)


def measured_record(*, sequence_id: str, source_sequence_id: str, dataset: str, split: str, texts: list[str],
                    fps: float, joints: np.ndarray, hand_rot: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray,
                    obj: PreparedObject, distances: np.ndarray, quality: Quality, provenance: Provenance,
                    contact_threshold: float = CONTACT_THRESHOLD, betas: np.ndarray | None = None,
                    gender: str | None = None, body_poses: np.ndarray | None = None,
                    body_trans: np.ndarray | None = None) -> SequenceRecord:
    """A sequence row whose labels are measured from its motion, as every stage that makes rows
    (ingest, retargeting, generation) makes them: the contacts are the (frame, joint) entries of
    ``distances`` (T, 52), the signed joint-to-``obj`` distances, within ``contact_threshold``; the
    foot contacts come from ``joints`` (T, 52, 3) at ``fps``. The object's id and category are
    ``obj``'s; hand_rot (T, 30), obj_R (T, 3, 3), obj_t (T, 3) are stored as given."""
    return SequenceRecord(
        sequence_id=sequence_id, source_sequence_id=source_sequence_id, dataset=dataset, split=split,
        texts=list(texts), fps=fps, joints=joints, hand_rot=hand_rot, obj_R=obj_R, obj_t=obj_t,
        object_id=obj.object_id, object_category=obj.category,
        contacts=contact_labels(distances, contact_threshold), foot_contacts=foot_contacts(joints, fps),
        provenance=provenance, quality=quality, betas=betas, gender=gender, body_poses=body_poses,
        body_trans=body_trans)


def sequence_content_id(joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, object_id: str,
                        texts: list[str] | tuple[str, ...]) -> str:
    """``seq-`` + 16 hex digits hashing the motion (float32), the object id and the captions."""
    h = hashlib.sha256()
    for a in (joints, obj_R, obj_t):
        h.update(np.ascontiguousarray(a, dtype="<f4").tobytes())
    h.update(object_id.encode() + b"\0" + json.dumps(list(texts)).encode())
    return "seq-" + h.hexdigest()[:16]


def sequences_table(records: list[SequenceRecord]) -> pa.Table:
    """Arrow table (SEQUENCE_SCHEMA) of the records, in the given order."""
    n = len(records)
    cols = {
        "sequence_id": pa.array([r.sequence_id for r in records], pa.string()),
        "source_sequence_id": pa.array([r.source_sequence_id for r in records], pa.string()),
        "dataset": pa.array([r.dataset for r in records], pa.string()),
        "split": pa.array([r.split for r in records], pa.string()),
        "texts": pa.array([list(r.texts) for r in records], pa.list_(pa.string())),
        "fps": pa.array([r.fps for r in records], pa.float32()),
        "num_frames": pa.array([r.num_frames for r in records], pa.int32()),
        "betas": list_array([r.betas for r in records]),
        "gender": pa.array([r.gender for r in records], pa.string()),
        "body_poses": frames_array([r.body_poses for r in records], 156),
        "body_trans": frames_array([r.body_trans for r in records], 3),
        "joints": frames_array([r.joints.reshape(len(r.joints), -1) for r in records], 156),
        "hand_rot": frames_array([r.hand_rot for r in records], 30),
        "obj_rot6d": frames_array([matrix_to_rot6d(r.obj_R) for r in records], 6),
        "obj_trans": frames_array([r.obj_t for r in records], 3),
        "object_id": pa.array([r.object_id for r in records], pa.string()),
        "object_category": pa.array([r.object_category for r in records], pa.string()),
        "contacts": frames_array([r.contacts for r in records], 52, np.bool_),
        "foot_contacts": frames_array([r.foot_contacts for r in records], 4, np.bool_),
        "provenance": pa.array([vars(r.provenance) for r in records], SEQUENCE_SCHEMA.field("provenance").type),
        "quality": pa.array(
            [{**{m: r.quality.metrics.get(m) for m in QUALITY_METRICS}, "accepted": r.quality.accepted,
              "reject_reason": r.quality.reject_reason} for r in records],
            SEQUENCE_SCHEMA.field("quality").type),
    }
    assert all(len(c) == n for c in cols.values())
    return pa.Table.from_pydict(cols, schema=SEQUENCE_SCHEMA)


def objects_table(objects: list[PreparedObject]) -> pa.Table:
    """Arrow table (OBJECT_SCHEMA) of prepared objects, in the given order."""
    cols = {
        "object_id": pa.array([o.object_id for o in objects], pa.string()),
        "name": pa.array([o.name for o in objects], pa.string()),
        "category": pa.array([o.category for o in objects], pa.string()),
        "source": pa.array([o.source for o in objects], pa.string()),
        "licence": pa.array([o.licence for o in objects], pa.string()),
        "vertices": frames_array([o.vertices for o in objects], 3),
        "faces": frames_array([o.faces for o in objects], 3, np.int32),
        "solid_vertices": frames_array([o.solid_vertices for o in objects], 3),
        "solid_faces": frames_array([o.solid_faces for o in objects], 3, np.int32),
        "surface_points": frames_array([o.surface_points for o in objects], 3),
        "surface_normals": frames_array([o.surface_normals for o in objects], 3),
        "surface_params": frames_array([o.surface_params for o in objects], 4),
        "norm_center": fixed_array([o.norm_center for o in objects], 3),
        "norm_scale": pa.array([o.norm_scale for o in objects], pa.float32()),
        "sdf_resolution": pa.array([o.sdf_grid.shape[0] for o in objects], pa.int32()),
        "sdf_min": fixed_array([o.sdf_min for o in objects], 3),
        "sdf_max": fixed_array([o.sdf_max for o in objects], 3),
        "sdf_grid": list_array([o.sdf_grid.ravel() for o in objects]),
        "bps": fixed_array([o.bps for o in objects], 6145),
        "shape_params": pa.array([o.shape_params for o in objects], pa.string()),
    }
    return pa.Table.from_pydict(cols, schema=OBJECT_SCHEMA)


def objects_from_table(table: pa.Table) -> list[PreparedObject]:
    """Inverse of :func:`objects_table`."""
    d = {name: table.column(name) for name in table.column_names}
    verts, faces = to_frames(d["vertices"], 3), to_frames(d["faces"], 3)
    solid_v, solid_f = to_frames(d["solid_vertices"], 3), to_frames(d["solid_faces"], 3)
    pts, nrm = to_frames(d["surface_points"], 3), to_frames(d["surface_normals"], 3)
    params = to_frames(d["surface_params"], 4)
    res = d["sdf_resolution"].to_numpy()
    grids = to_lists(d["sdf_grid"])
    lo, hi = to_fixed(d["sdf_min"], 3), to_fixed(d["sdf_max"], 3)
    centre, bps = to_fixed(d["norm_center"], 3), to_fixed(d["bps"], 6145)
    out = []
    for i in range(table.num_rows):
        g = int(res[i])
        out.append(PreparedObject(
            object_id=d["object_id"][i].as_py(), name=d["name"][i].as_py(), category=d["category"][i].as_py(),
            source=d["source"][i].as_py(), licence=d["licence"][i].as_py(),
            vertices=verts[i].astype(np.float32), faces=faces[i].astype(np.int32),
            surface_points=pts[i].astype(np.float32), surface_normals=nrm[i].astype(np.float32),
            surface_params=None if params[i] is None else params[i].astype(np.float32),
            norm_center=centre[i].astype(np.float32), norm_scale=float(d["norm_scale"][i].as_py()),
            sdf_min=lo[i].astype(np.float32), sdf_max=hi[i].astype(np.float32),
            sdf_grid=np.array(grids[i], np.float32).reshape(g, g, g), bps=bps[i].astype(np.float32),
            shape_params=d["shape_params"][i].as_py(),
            solid_vertices=None if solid_v[i] is None else solid_v[i].astype(np.float32),
            solid_faces=None if solid_f[i] is None else solid_f[i].astype(np.int32),
        ))
    return out


def sequence_arrays(table: pa.Table) -> list[dict]:
    """Per-row numpy views of a sequences table: joints (T, 52, 3), obj_R (T, 3, 3), obj_t (T, 3),
    hand_rot (T, 30), contacts (T, 52), plus the scalar columns."""
    joints = to_frames(table.column("joints"), 156) if "joints" in table.column_names else None
    rot = to_frames(table.column("obj_rot6d"), 6) if "obj_rot6d" in table.column_names else None
    trans = to_frames(table.column("obj_trans"), 3) if "obj_trans" in table.column_names else None
    out = []
    for i in range(table.num_rows):
        row = {}
        if joints is not None:
            row["joints"] = joints[i].reshape(-1, 52, 3)
        if rot is not None:
            row["obj_R"] = rot6d_to_matrix(rot[i])
        if trans is not None:
            row["obj_t"] = trans[i]
        out.append(row)
    return out


def records_from_table(table: pa.Table) -> list[SequenceRecord]:
    """Inverse of :func:`sequences_table`: the rows as :class:`SequenceRecord` (float64 motion)."""
    c = {name: table.column(name) for name in table.column_names}
    joints, hand = to_frames(c["joints"], 156), to_frames(c["hand_rot"], 30)
    rot, trans = to_frames(c["obj_rot6d"], 6), to_frames(c["obj_trans"], 3)
    contacts, feet = to_frames(c["contacts"], 52), to_frames(c["foot_contacts"], 4)
    prov, qual = c["provenance"].to_pylist(), c["quality"].to_pylist()
    betas = to_lists(c["betas"])
    none = [None] * table.num_rows  # a file of format < 6, read as stored: no body columns
    poses = to_frames(c["body_poses"], 156) if "body_poses" in c else none
    body_t = to_frames(c["body_trans"], 3) if "body_trans" in c else none
    out = []
    for i in range(table.num_rows):
        q = dict(qual[i])
        accepted, reason = q.pop("accepted"), q.pop("reject_reason")
        out.append(SequenceRecord(
            sequence_id=c["sequence_id"][i].as_py(), source_sequence_id=c["source_sequence_id"][i].as_py(),
            dataset=c["dataset"][i].as_py(), split=c["split"][i].as_py(), texts=list(c["texts"][i].as_py()),
            fps=float(c["fps"][i].as_py()), joints=joints[i].reshape(-1, 52, 3).astype(np.float64),
            hand_rot=np.asarray(hand[i], np.float32), obj_R=rot6d_to_matrix(rot[i]),
            obj_t=np.asarray(trans[i], np.float64), object_id=c["object_id"][i].as_py(),
            object_category=c["object_category"][i].as_py(), contacts=np.asarray(contacts[i], bool),
            foot_contacts=np.asarray(feet[i], bool), provenance=Provenance(**prov[i]),
            quality=Quality(q, accepted, reason),
            betas=None if betas[i] is None else np.array(betas[i], np.float32), gender=c["gender"][i].as_py(),
            body_poses=None if poses[i] is None else np.asarray(poses[i], np.float32),
            body_trans=None if body_t[i] is None else np.asarray(body_t[i], np.float32),
        ))
    return out
