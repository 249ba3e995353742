"""Checking a dataset on disk: schema, checksums against the lock, and values (NaN, per-frame
lengths, bone-length consistency, rotation orthonormality, object references)."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

from schemas.arrow import TABLES, schema_for, schema_hash, upgrade
from schemas.errors import DatasetError

from .shards.columns import to_frames
from .shards.dataset import Dataset
from .shards.reader import open_shard
from .skeleton import bone_lengths

BONE_TOLERANCE = 0.005  # metres a bone may vary within a sequence before it is reported
ORTHO_TOLERANCE = 1e-3
PER_FRAME = {"joints": 156, "hand_rot": 30, "obj_rot6d": 6, "obj_trans": 3, "contacts": 52, "foot_contacts": 4}


@dataclass
class ValidationResult:
    """Problems found, each with its kind: ``open`` (lock/info unreadable), ``schema``,
    ``checksum`` (a file missing, truncated or changed) or ``values``."""

    problems: list[str] = field(default_factory=list)
    kinds: list[str] = field(default_factory=list)
    files_checked: int = 0
    sequences: int = 0
    objects: int = 0

    @property
    def ok(self) -> bool:
        return not self.problems

    def add(self, kind: str, message: str) -> None:
        self.problems.append(message)
        self.kinds.append(kind)

    def of_kind(self, kind: str) -> list[str]:
        return [p for p, k in zip(self.problems, self.kinds) if k == kind]


def _check_sequences(path: str, table: pa.Table, object_ids: set[str] | None, out: list[str]) -> None:
    nf = table.column("num_frames").to_numpy()
    ids = table.column("sequence_id").to_pylist()
    cols = {name: to_frames(table.column(name), w) for name, w in PER_FRAME.items()}
    body = {name: (to_frames(table.column(name), w) if name in table.column_names else [None] * len(nf))
            for name, w in (("body_poses", 156), ("body_trans", 3))}
    kinds = (pc.struct_field(table.column("provenance"), "kind").to_pylist() if "provenance" in table.column_names
             else [None] * len(ids))
    for i, sid in enumerate(ids):
        where = f"{path}: sequence {sid}"
        for name, rows in cols.items():
            if len(rows[i]) != nf[i]:
                out.append(f"{where}: {name} has {len(rows[i])} frames, num_frames says {nf[i]}")
        for name in ("joints", "hand_rot", "obj_rot6d", "obj_trans"):
            if not np.isfinite(cols[name][i]).all():
                out.append(f"{where}: {name} contains NaN or inf")
        for name, rows in body.items():
            if rows[i] is not None and (len(rows[i]) != nf[i] or not np.isfinite(rows[i]).all()):
                out.append(f"{where}: {name} has {len(rows[i])} frames (num_frames {nf[i]}) or values not finite")
        if (body["body_poses"][i] is None) != (body["body_trans"][i] is None):
            out.append(f"{where}: body_poses and body_trans must both be given or both be null")
        j = cols["joints"][i].reshape(-1, 52, 3)
        # a skeleton must keep its bones; a generated one is a model's output, whose bone-length
        # error is a quality metric (quality.bone_length_error, in the report), not a broken file
        if np.isfinite(j).all() and len(j) > 1 and kinds[i] != "generated":
            bl = bone_lengths(j)
            dev = float(np.abs(bl - bl.mean(0)).max())
            if dev > BONE_TOLERANCE:
                out.append(f"{where}: bone lengths vary by {dev * 1000:.1f} mm (tolerance {BONE_TOLERANCE * 1000:.0f} mm)")
        r6 = cols["obj_rot6d"][i].astype(np.float64)
        a, b = r6[:, :3], r6[:, 3:]
        err = max(np.abs(np.linalg.norm(a, axis=1) - 1).max(initial=0), np.abs(np.linalg.norm(b, axis=1) - 1).max(initial=0),
                  np.abs((a * b).sum(1)).max(initial=0))
        if not err <= ORTHO_TOLERANCE:
            out.append(f"{where}: object rotation not orthonormal (error {err:.2g})")
    if object_ids is not None:
        for oid in sorted(set(table.column("object_id").to_pylist()) - object_ids):
            out.append(f"{path}: sequences reference object {oid}, which is not in the objects table")


def _check_objects(path: str, table: pa.Table, out: list[str]) -> None:
    verts = to_frames(table.column("vertices"), 3)
    faces = to_frames(table.column("faces"), 3)
    res = table.column("sdf_resolution").to_numpy()
    solid_v, solid_f = to_frames(table.column("solid_vertices"), 3), to_frames(table.column("solid_faces"), 3)
    grid_len = [len(g) for g in table.column("sdf_grid").to_pylist()]
    for i, oid in enumerate(table.column("object_id").to_pylist()):
        where = f"{path}: object {oid}"
        for label, v, f in (("", verts[i], faces[i]), ("solid_", solid_v[i], solid_f[i])):
            if (v is None) != (f is None):
                out.append(f"{where}: {label}vertices and {label}faces are not both given")
                continue
            if v is None:
                continue
            if not np.isfinite(v).all():
                out.append(f"{where}: {label}vertices contain NaN or inf")
            if len(f) and (f.min() < 0 or f.max() >= len(v)):
                out.append(f"{where}: {label}face indices out of range")
        if grid_len[i] != int(res[i]) ** 3:
            out.append(f"{where}: sdf_grid has {grid_len[i]} values, expected {int(res[i])}^3")


def _check_rows(entry, t: pa.Table, lock, object_ids: set[str], objects_read: int, values: list[str],
                result: ValidationResult) -> None:
    """The value checks of one row group of ``entry``."""
    if entry.table == "objects":
        _check_objects(entry.path, t, values)
        object_ids.update(t.column("object_id").to_pylist())
        result.objects += t.num_rows
    else:
        # object references are only checkable when every objects shard could be read
        complete = objects_read == len(lock.files_of("objects"))
        _check_sequences(entry.path, t, object_ids if complete else None, values)
        result.sequences += t.num_rows


def validate(location: str) -> ValidationResult:
    """Every check on the dataset at ``location``; problems name the file they concern."""
    result = ValidationResult()
    try:
        ds = Dataset.open(location)
    except DatasetError as exc:
        result.add("open", str(exc))
        return result
    for w in ds.warnings:
        result.add("open", w)
    counts = ds.info.counts if ds.info is not None and not ds.warnings else None
    return validate_files(ds.fs, ds.root, ds.lock, counts, result=result)


def validate_files(fs, root: str, lock, counts: dict | None = None, on_table=None,
                   result: ValidationResult | None = None) -> ValidationResult:
    """The checks of :func:`validate` on the files a lock lists (committed or not yet: a build
    checks its shards before it commits), each file's sha256 checked whole, then its rows checked
    a row group at a time (objects first, for the reference check): one shard's bytes and one
    row group's rows in memory. ``counts``: the info counts to compare with. ``on_table(entry,
    table)`` is called with every row group of a shard that reads back with the right schema."""
    result = result or ValidationResult()
    version = lock.format_version  # an older dataset is checked against its own version's schemas
    for table in TABLES:
        if lock.schema_hashes.get(table) != schema_hash(schema_for(table, version)):
            result.add("schema", f"lock.json: {table} schema hash differs from format version {version}'s")
    values: list[str] = []
    object_ids: set[str] = set()
    objects_read = 0
    entries = sorted(lock.files, key=lambda e: (e.table != "objects", e.path))
    for entry in entries:
        try:
            pf = open_shard(fs, root, entry, whole=True)
        except DatasetError as exc:
            result.add("checksum", str(exc))
            continue
        result.files_checked += 1
        if entry.table not in TABLES:
            result.add("schema", f"{entry.path}: unknown table {entry.table!r}")
            continue
        if not pf.schema_arrow.equals(schema_for(entry.table, version), check_metadata=True):
            result.add("schema", f"{entry.path}: schema differs from the {entry.table} schema of format version {version}")
            continue
        rows = 0
        try:
            for g in range(pf.metadata.num_row_groups):
                t = upgrade(entry.table, pf.read_row_group(g))
                rows += t.num_rows
                _check_rows(entry, t, lock, object_ids, objects_read, values, result)
                if on_table is not None:
                    on_table(entry, t)
                del t
        except (pa.ArrowException, OSError) as exc:
            result.add("checksum", f"{entry.path}: unreadable Parquet: {exc}")
            continue
        if entry.table == "objects":
            objects_read += 1
        if rows != entry.rows:
            result.add("checksum", f"{entry.path}: {rows} rows, the lock says {entry.rows}")
    if counts is not None and result.files_checked == len(lock.files):
        for key, have in (("sequences", result.sequences), ("objects", result.objects)):
            if counts.get(key) != have:
                values.append(f"info.json: counts.{key} = {counts.get(key)}, the shards hold {have}")
    for v in values:
        result.add("values", v)
    return result
