"""A build's data-quality report: gather what a build made (committed or about to be), run the
checks, pick the worst items, render their keyframes and the object gallery, and write
``index.html`` (self-contained: inline CSS, SVG charts, PNG pictures as data URIs), ``summary.json``,
``checks.json`` and ``summary.md`` into a folder.

Used before a commit (the augment flow reports on the shards it just wrote and commits only if no
fail-level check fails) and after one (``light-hoi report DATASET``).
"""

from __future__ import annotations

import json
import time
from collections import Counter
from dataclasses import dataclass
from typing import Callable

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs

from schemas.arrow import FORMAT_VERSION, TABLES, schema_for, schema_hash
from schemas.manifest import LOCK_FILE, Lock
from schemas.checks import ChecksSpec

from ..records import records_from_table
from ..render import Scene, fit_camera, grid_image, png_bytes, render, scene_points, world_vertices
from ..shards.columns import to_frames
from ..shards.files import atomic_write, delete_file, delete_tree, join, make_dirs, move_file, read_bytes, resolve
from ..skeleton import HAND_JOINTS
from ..validate import ValidationResult, validate_files
from . import checks as C
from .quality import (COLUMNS, markdown_table, mean_present, quality_rows, reason_key, rejection_reasons,
                      rows_of)

REPORTS = "reports"
PREVIOUS = "previous"  # reports/previous/: the lock and summary of the build before this one
FAILED = "failed-build"  # reports/failed-build/: the report of a build whose checks failed
# (metric, direction of "worse"): the worst accepted augmented rows by each, with pictures
WORST = (("penetration", "max"), ("penetration_body", "max"), ("floating", "max"), ("ch_f1", "min"),
         ("contact_distance_error", "max"), ("body_penetration", "max"), ("implausible_rest", "max"))
SHIFTS = tuple(k for _, k in COLUMNS) + ("contact_distance_error",)  # metrics compared with the last build
HISTOGRAMS = ("penetration", "penetration_body", "floating", "ch_prec", "ch_rec", "ch_f1",
              "contact_distance_error", "foot_skating", "jitter", "bone_length_error", "body_penetration",
              "implausible_rest", "rest_pose_changed")


# what the report keeps of each row: no per-frame column (those are read again only for pictures)
ROW_COLUMNS = ("sequence_id", "source_sequence_id", "dataset", "split", "num_frames", "object_id",
               "object_category", "provenance", "quality")
OBJECT_COLUMNS = ("object_id", "name", "category", "vertices", "faces")


@dataclass
class BuildFacts:
    """Everything the report describes. sequences: the build's rows without their per-frame
    columns; objects: id, name, category and mesh of every object; shard_of: sequence id -> the
    lock entry of its shard (to read a row's motion for a picture); fs / root: where the files are."""

    sequences: pa.Table
    objects: pa.Table
    lock: Lock
    lock_sha256: str
    counts: dict
    validation: ValidationResult
    committed: bool
    previous_lock: Lock | None = None
    previous_summary: dict | None = None
    quality_gate: dict | None = None  # the per-item thresholds (QualitySpec as a dict), if known
    shard_of: dict | None = None
    fs: object = None
    root: str = ""


def gather(location: str, lock: Lock, counts: dict, committed: bool, previous_lock: Lock | None = None,
           previous_summary: dict | None = None, quality_gate: dict | None = None) -> BuildFacts:
    """Verify every file ``lock`` lists at ``location`` (one shard in memory at a time) and keep
    what the report needs."""
    from ..shards.files import sha256

    fs, root = resolve(location)
    parts: dict[str, list[pa.Table]] = {"sequences": [], "objects": []}
    shard_of: dict[str, object] = {}

    def keep(entry, table: pa.Table) -> None:
        if entry.table == "sequences":
            parts["sequences"].append(table.select(list(ROW_COLUMNS)))
            ids = table.column("sequence_id").to_pylist()
            shard_of.update(dict.fromkeys(ids, entry))
        elif entry.table == "objects":
            parts["objects"].append(table.select(list(OBJECT_COLUMNS)))

    val = validate_files(fs, root, lock, counts, on_table=keep)
    tables = {}
    for name, cols in (("sequences", ROW_COLUMNS), ("objects", OBJECT_COLUMNS)):
        schema = pa.schema([TABLES[name].field(c) for c in cols])
        tables[name] = pa.concat_tables(parts[name]) if parts[name] else schema.empty_table()
    return BuildFacts(tables["sequences"], tables["objects"], lock, sha256(lock.to_json().encode()), counts, val,
                      committed, previous_lock, previous_summary, quality_gate, shard_of, fs, root)


def previous_of(location: str) -> tuple[Lock | None, dict | None]:
    """The previous build's lock and summary as kept in ``reports/previous/`` (None when absent)."""
    fs, root = resolve(location)
    lock = summary = None
    try:
        lock = Lock.from_json(read_bytes(fs, join(root, REPORTS, PREVIOUS, LOCK_FILE)).decode())
    except Exception:  # noqa: BLE001 -- no previous build, or one of another format: nothing to compare
        return None, None
    try:
        summary = json.loads(read_bytes(fs, join(root, REPORTS, PREVIOUS, "summary.json")))
    except Exception:  # noqa: BLE001
        summary = None
    return lock, summary


# --------------------------------------------------------------------------- the numbers


def changes(facts: BuildFacts, rows: list[dict], table: list[dict]) -> dict | None:
    """What changed since the previous build of the same recipe: items reused / computed /
    removed, sequences and objects added / removed, and the shift of each table metric."""
    prev = facts.previous_lock
    if prev is None:
        return None
    if prev.recipe_name != facts.lock.recipe_name:
        return {"comparable": False, "previous_recipe": prev.recipe_name}
    def aug(lock):
        return {e.key: e for e in lock.items if e.kind == "augmented"}
    def src(lock):
        return {e.sequence_id for e in lock.items if e.kind != "augmented"}
    new, old = aug(facts.lock), aug(prev)
    objs_new = {e.id for e in facts.lock.inputs if e.kind == "object"}
    objs_old = {e.id for e in prev.inputs if e.kind == "object"}
    out = {"comparable": True, "previous_code_version": prev.code_version,
           "recipe_changed": prev.recipe_hash != facts.lock.recipe_hash,
           "items_reused": len(new.keys() & old.keys()), "items_computed": len(new.keys() - old.keys()),
           "items_removed": len(old.keys() - new.keys()),
           "accepted_before": sum(e.accepted for e in old.values()),
           "accepted_now": sum(e.accepted for e in new.values()),
           "sources_added": len(src(facts.lock) - src(prev)), "sources_removed": len(src(prev) - src(facts.lock)),
           "objects_added": len(objs_new - objs_old), "objects_removed": len(objs_old - objs_new),
           "metric_shifts": []}
    before = {(r["category"], r["data"]): r for r in (facts.previous_summary or {}).get("quality", [])}
    for r in table:
        b = before.get((r["category"], r["data"]))
        if r["category"] != "all" or b is None:
            continue
        for k in SHIFTS:
            if r.get(k) is not None and b.get(k) is not None:
                out["metric_shifts"].append({"data": r["data"], "metric": k, "before": b[k], "now": r[k],
                                             "change": r[k] - b[k]})
    return out


def worst_items(rows: list[dict], per_metric: int = 3) -> dict[str, list[dict]]:
    """The ``per_metric`` worst accepted augmented rows by each :data:`WORST` metric (rows whose
    value is the best possible, 0 or 1, are not "worst" and left out)."""
    acc = [r for r in rows if r["kind"] == "augmented" and r["accepted"]]
    out = {}
    for metric, direction in WORST:
        vals = [r for r in acc if r.get(metric) is not None and r[metric] == r[metric]]
        perfect = 1.0 if direction == "min" else 0.0
        vals = [r for r in vals if r[metric] != perfect]
        vals.sort(key=lambda r: (r[metric] if direction == "min" else -r[metric], r["sequence_id"]))
        out[metric] = [{"sequence_id": r["sequence_id"], "source_sequence_id": r["source_sequence_id"],
                        "category": r["category"], "value": r[metric]} for r in vals[:per_metric]]
    return out


def report_rows(facts: BuildFacts) -> list[dict]:
    """Per-row dicts of the build (:func:`pipeline.report.quality.rows_of`)."""
    return rows_of(facts.sequences)


def summarise(facts: BuildFacts, spec: ChecksSpec, rows: list[dict] | None = None) -> dict:
    """The report's numbers as one JSON-able dict (``summary.json``); ``rows``: those of
    :func:`report_rows`, when already made."""
    rows = report_rows(facts) if rows is None else rows
    table = quality_rows(rows)
    results = C.evaluate(rows, len(facts.lock.rejected_inputs), spec,
                         {k: facts.validation.of_kind(k) for k in ("schema", "checksum", "values")})
    integrity = {
        "format_version": facts.lock.format_version, "code_format_version": FORMAT_VERSION,
        "schema_hashes": facts.lock.schema_hashes,
        # an older dataset is compared with its own version's schemas (it is read in this code's)
        "schemas_match": all(facts.lock.schema_hashes.get(t) == schema_hash(schema_for(t, facts.lock.format_version))
                             for t in TABLES),
        "files": [{"path": f.path, "table": f.table, "rows": f.rows, "bytes": f.bytes, "sha256": f.sha256}
                  for f in facts.lock.files],
        "files_verified": facts.validation.files_checked, "problems": facts.validation.problems,
    }
    return {
        "recipe": facts.lock.recipe_name, "recipe_hash": facts.lock.recipe_hash,
        "code_version": facts.lock.code_version, "lock_sha256": facts.lock_sha256,
        "committed": facts.committed, "status": C.worst(r.status for r in results),
        "checks": [r.to_dict() for r in results], "counts": facts.counts, "quality": table,
        "rejections": rejection_reasons(rows),
        "rejected_items": rejected_items(rows),
        "rejected_inputs": [{"origin": r.origin, "reason": r.reason} for r in facts.lock.rejected_inputs],
        "acceptance": _acceptance(rows), "worst": worst_items(rows), "changes": changes(facts, rows, table),
        "integrity": integrity, "quality_gate": facts.quality_gate,
    }


def rejected_items(rows: list[dict]) -> list[dict]:
    """The rejected rows, grouped for the report: by the key of their first reason
    (:func:`~pipeline.report.quality.reason_key`), then by (source category -> target category),
    the largest groups first; each with its whole reason (every measure against its threshold)."""
    src_cat = {r["sequence_id"]: r["category"] for r in rows if r["kind"] == "source"}
    out = []
    for r in rows:
        if r["accepted"]:
            continue
        reason = r["reject_reason"] or ""
        out.append({"sequence_id": r["sequence_id"], "source_sequence_id": r["source_sequence_id"],
                    "source_category": src_cat.get(r["source_sequence_id"]), "category": r["category"],
                    "reason": r["reject_reason"], "group": reason_key(reason.split("; ")[0]) if reason else "unknown"})
    def pair(it: dict) -> tuple:
        return it["group"], it["source_category"], it["category"]

    groups, pairs = Counter(it["group"] for it in out), Counter(pair(it) for it in out)
    out.sort(key=lambda it: (-groups[it["group"]], it["group"], -pairs[pair(it)], str(it["source_category"]),
                             it["category"], it["sequence_id"]))
    return out


def failing_frame(group: str, joints: np.ndarray, obj_R: np.ndarray, obj_t: np.ndarray, vertices: np.ndarray,
                  faces: np.ndarray, contacts: np.ndarray, source_contacts: np.ndarray | None = None) -> int:
    """The frame that shows why a row was rejected, for the key ``group`` of its first reason:
    body collision and penetration -- the frame of the deepest overlap of the object's vertices with
    the body capsules (without the hands for body collision); floating -- the first frame the object
    is off the ground with no hand in contact; implausible rest -- the first frame it rests on the
    ground with no hand in contact off every stable pose (else the first such frame at all); CH_F1
    and contact distance -- the frame whose hand contacts differ most from the source's; anything
    else -- the first frame with hand contact (0 when none).

    joints (T, 52, 3); obj_R (T, 3, 3), obj_t (T, 3); vertices (V, 3), faces (F, 3) the mesh;
    contacts (T, 52) bool, the row's; source_contacts (T', 52) bool or None."""
    from ..body import BODY_CAPSULES
    from ..metrics import FLOATING_HEIGHT, REST_ANGLE, capsule_depths, stable_poses

    J = np.asarray(joints, dtype=np.float64)
    R, t = np.asarray(obj_R, dtype=np.float64), np.asarray(obj_t, dtype=np.float64)
    v = np.asarray(vertices, dtype=np.float64)
    c = np.asarray(contacts, dtype=bool)
    T = len(J)
    held = c[:, HAND_JOINTS].any(1) | c[:, [20, 21]].any(1)

    def first(mask: np.ndarray) -> int | None:
        return int(np.flatnonzero(mask)[0]) if mask.any() else None

    if group in ("body_penetration increase", "penetration", "penetration increase"):
        depth = capsule_depths(v, R, t, J, BODY_CAPSULES if group.startswith("body") else None)
        if depth.size and depth.max() > 0:
            return int(depth.sum(1).argmax())
    low = (R[:, 1, :] @ v.T).min(1) + t[:, 1]
    if group == "floating":
        f = first((low > FLOATING_HEIGHT) & ~held)
        if f is not None:
            return f
    if group == "implausible_rest":
        resting = (low < FLOATING_HEIGHT) & ~held
        poses = stable_poses(v, faces)
        if len(poses.up) and resting.any():
            off = np.degrees(np.arccos(np.clip(R[:, 1, :] @ poses.up.T, -1.0, 1.0))).min(1) > REST_ANGLE
            f = first(resting & off)
            if f is not None:
                return f
        f = first(resting)
        if f is not None:
            return f
    if group in ("ch_f1", "contact_distance_error") and source_contacts is not None:
        s = np.asarray(source_contacts, dtype=bool)[:T]
        n = min(len(s), T)
        diff = (s[:n, HAND_JOINTS] != c[:n, HAND_JOINTS]).sum(1)
        if n and diff.max() > 0:
            return int(diff.argmax())
    return first(held) or 0


def _acceptance(rows: list[dict]) -> list[dict]:
    """Augmented rows accepted / rejected per (source category -> target category), with the
    accepted rows' mean CH_F1, contact-distance error and unstable rest (so a cross-category pair can be
    compared with the same-category ones)."""
    src_cat = {r["sequence_id"]: r["category"] for r in rows if r["kind"] == "source"}
    groups: dict[tuple[str, str], list[dict]] = {}
    for r in rows:
        if r["kind"] == "augmented":
            groups.setdefault((src_cat.get(r["source_sequence_id"], "?"), r["category"]), []).append(r)
    out = []
    for (s, t), g in sorted(groups.items()):
        acc = [r for r in g if r["accepted"]]
        out.append({"source_category": s, "target_category": t, "items": len(g), "accepted": len(acc),
                    "rejected": len(g) - len(acc), "ch_f1": mean_present([r.get("ch_f1") for r in acc]),
                    "contact_distance_error": mean_present([r.get("contact_distance_error") for r in acc]),
                    "implausible_rest": mean_present([r.get("implausible_rest") for r in acc]),
                    "rest_pose_changed": mean_present([r.get("rest_pose_changed") for r in acc])})
    return out


# --------------------------------------------------------------------------- pictures

REJECTED_PICTURES = 120  # rejected rows drawn in the report (the rest are listed without a picture)


class Pictures:
    """Keyframe strips and thumbnails rendered from a build's tables (PNG bytes)."""

    def __init__(self, facts: BuildFacts, width: int = 200, height: int = 150):
        self.facts = facts
        self.ids = set(facts.sequences.column("sequence_id").to_pylist())
        obj = facts.objects
        verts, faces = to_frames(obj.column("vertices"), 3), to_frames(obj.column("faces"), 3)
        self.meshes = {oid: (np.asarray(verts[i], float), np.asarray(faces[i], np.int64))
                       for i, oid in enumerate(obj.column("object_id").to_pylist())}
        self.obj_rows = [(oid, n, c) for oid, n, c in zip(obj.column("object_id").to_pylist(),
                                                          obj.column("name").to_pylist(),
                                                          obj.column("category").to_pylist())]
        self.size = (width, height)
        self._records: dict[str, object] = {}

    def load(self, sequence_ids) -> None:
        """Read the full rows of ``sequence_ids`` (of each shard the row groups that hold them)."""
        from ..shards.reader import open_shard, rows_by_id

        want = sorted(set(sequence_ids) - set(self._records))
        by_shard: dict[str, list[str]] = {}
        for sid in want:
            by_shard.setdefault(self.facts.shard_of[sid].path, []).append(sid)
        entries = {e.path: e for e in self.facts.lock.files}
        for path, ids in sorted(by_shard.items()):
            pf = open_shard(self.facts.fs, self.facts.root, entries[path], verify=False)  # verified by gather
            for rec in records_from_table(rows_by_id(pf, ids)):
                self._records[rec.sequence_id] = rec

    def record(self, sequence_id: str):
        self.load([sequence_id])
        return self._records[sequence_id]

    def _scenes(self, rec, frames) -> list[Scene]:
        v, f = self.meshes.get(rec.object_id, (None, None))
        return [Scene(rec.joints[t], None if v is None else world_vertices(v, rec.obj_R[t], rec.obj_t[t]), f,
                      rec.contacts[t]) for t in frames]

    def comparison(self, sequence_id: str, keyframes: int = 4, frames: list[int] | None = None) -> bytes:
        """Source (top) and augmented (bottom) keyframes as PNG bytes (``frames``, or ``keyframes``
        of :func:`keyframe_indices`); each keyframe's column has one fixed camera framing both
        rows, so the two are seen from the same place."""
        aug = self.record(sequence_id)
        src = self.record(aug.source_sequence_id) if aug.source_sequence_id in self.ids else None
        if frames is None:
            frames = keyframe_indices(src.contacts if src is not None else aug.contacts, keyframes)
        rows = [self._scenes(r, [min(t, r.num_frames - 1) for t in frames]) for r in (src, aug) if r is not None]
        columns = []
        for k in range(len(frames)):
            pts = scene_points([row[k] for row in rows])
            cam = fit_camera(pts, *self.size)
            extent = (pts.min(0) - 0.4, pts.max(0) + 0.4)
            columns.append([render(row[k], cam, ground_extent=extent) for row in rows])
        return png_bytes(grid_image([list(r) for r in zip(*columns)]))

    def failing(self, item: dict) -> int:
        """The frame :func:`failing_frame` picks for a rejected item of :func:`rejected_items`."""
        rec = self.record(item["sequence_id"])
        src = self.record(rec.source_sequence_id) if rec.source_sequence_id in self.ids else None
        if rec.object_id not in self.meshes:  # an object the library lacks: the first hand contact
            return keyframe_indices(rec.contacts, 1)[0]
        v, f = self.meshes[rec.object_id]
        return failing_frame(item["group"], rec.joints, rec.obj_R, rec.obj_t, v, f, rec.contacts,
                             None if src is None else src.contacts)

    def thumbnail(self, object_id: str, size: tuple[int, int] = (120, 100)) -> bytes:
        v, f = self.meshes[object_id]
        v = v - [0.0, v[:, 1].min(), 0.0]  # standing on the ground
        scene = Scene(None, v, f)
        pts = scene_points([scene])
        cam = fit_camera(pts, *size, elevation=25.0, min_radius=0.05)
        return png_bytes(render(scene, cam, ground_extent=(pts.min(0) - 0.1, pts.max(0) + 0.1)))


def keyframe_indices(contacts: np.ndarray, n: int = 4) -> list[int]:
    """``n`` frames evenly spread over the frames where a hand touches (contacts (T, 52)), or
    over the whole sequence when fewer than ``n`` frames have hand contact."""
    c = np.asarray(contacts, bool)
    touch = np.flatnonzero(c[:, HAND_JOINTS].any(1)) if c.ndim == 2 and len(c) else np.array([], int)
    pool = touch if len(touch) >= n else np.arange(len(c))
    return [int(pool[i]) for i in np.linspace(0, len(pool) - 1, n).round().astype(int)] if len(pool) else [0]


# --------------------------------------------------------------------------- writing


@dataclass
class Report:
    summary: dict
    html: str
    seconds: float

    @property
    def status(self) -> str:
        return self.summary["status"]

    @property
    def failed(self) -> list[dict]:
        return [c for c in self.summary["checks"] if c["status"] == "fail"]


def make_report(facts: BuildFacts, spec: ChecksSpec, pictures: bool = True, gallery_per_category: int = 24,
                commit_on_pass: bool = False, progress: Callable[[int, int], None] | None = None) -> Report:
    """Numbers, checks, pictures and the HTML page of ``facts``. commit_on_pass: the report of a
    build about to be committed unless a check fails (it then says "committed" when none does).
    ``progress(done, total)`` is called after each picture is drawn."""
    from .page import page

    t0 = time.perf_counter()
    rows = report_rows(facts)
    s = summarise(facts, spec, rows)
    if commit_on_pass and s["status"] != "fail":
        s["committed"] = True
    images: dict[str, bytes] = {}
    thumbs: dict[str, bytes] = {}
    if pictures and facts.sequences.num_rows:
        pics = Pictures(facts)
        worst = {it["sequence_id"] for items in s["worst"].values() for it in items}
        src_of = dict(zip(facts.sequences.column("sequence_id").to_pylist(),
                          facts.sequences.column("source_sequence_id").to_pylist()))
        shown = s["rejected_items"][:REJECTED_PICTURES]
        wanted = worst | {it["sequence_id"] for it in shown}
        pics.load(wanted | {src_of[w] for w in wanted if src_of[w] in pics.ids})
        per_cat: dict[str, int] = {}
        gallery = []
        for oid, _, cat in sorted(pics.obj_rows, key=lambda r: (r[2], r[1], r[0])):
            if per_cat.get(cat, 0) < gallery_per_category:
                per_cat[cat] = per_cat.get(cat, 0) + 1
                gallery.append(oid)
        total = len(worst) + len(shown) + len(gallery)
        for items in s["worst"].values():
            for it in items:
                if it["sequence_id"] not in images:
                    images[it["sequence_id"]] = pics.comparison(it["sequence_id"])
                    if progress:
                        progress(len(images), total)
        for it in shown:  # why each rejected row was rejected, at the frame that shows it
            it["frame"] = pics.failing(it)
            images[f"{it['sequence_id']}@{it['frame']}"] = pics.comparison(it["sequence_id"], frames=[it["frame"]])
            if progress:
                progress(len(images), total)
        for oid in gallery:
            thumbs[oid] = pics.thumbnail(oid)
            if progress:
                progress(len(images) + len(thumbs), total)
    verts = to_frames(facts.objects.column("vertices"), 3)
    objects = [{"object_id": oid, "name": n, "category": c,
                "size": [round(float(x), 3) for x in np.ptp(np.asarray(verts[i]), axis=0)] if len(verts[i]) else None}
               for i, (oid, n, c) in enumerate(zip(facts.objects.column("object_id").to_pylist(),
                                                   facts.objects.column("name").to_pylist(),
                                                   facts.objects.column("category").to_pylist()))]
    metric_values = _metric_values(rows)
    html = page(s, metric_values, images, thumbs, objects)
    return Report(s, html, time.perf_counter() - t0)


def _metric_values(rows: list[dict]) -> dict[str, dict[str, list[float]]]:
    """metric -> {source, augmented, accepted} -> values, for the histograms."""
    out = {}
    for m in HISTOGRAMS:
        groups = {"source": [r.get(m) for r in rows if r["kind"] == "source"],
                  "augmented": [r.get(m) for r in rows if r["kind"] == "augmented"],
                  "accepted": [r.get(m) for r in rows if r["kind"] == "augmented" and r["accepted"]]}
        out[m] = {k: v for k, v in groups.items() if any(x is not None for x in v)}
    return out


def write_report(report: Report, folder: str, fs: pafs.FileSystem | None = None) -> dict[str, str]:
    """Write the report's files into ``folder`` (a location; or, with ``fs``, a path in that file
    system), each replaced whole; returns their paths."""
    fs, root = resolve(folder) if fs is None else (fs, folder)
    make_dirs(fs, root)
    s = report.summary
    files = {
        "index.html": report.html.encode(),
        "summary.json": (json.dumps(s, indent=1, sort_keys=True, default=_plain) + "\n").encode(),
        "checks.json": (json.dumps({"status": s["status"], "committed": s["committed"], "checks": s["checks"]},
                                   indent=1, sort_keys=True, default=_plain) + "\n").encode(),
        "summary.md": markdown_summary(s).encode(),
    }
    out = {}
    for name, data in files.items():
        atomic_write(fs, join(root, name), data)
        out[name] = join(root, name)
    return out


def _plain(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    raise TypeError(f"not JSON-able: {type(x).__name__}")


def checks_markdown(checks: list[dict]) -> str:
    lines = ["| check | observed | warn | fail | status | detail |", "|---|---|---|---|---|---|"]
    for c in checks:
        lines.append(f"| {c['name']} | {_num(c['observed'])} | {_num(c['warn'])} | {_num(c['fail'])} | "
                     f"**{c['status']}** | {c['detail'].replace('|', '/')} |")
    return "\n".join(lines)


def _num(x) -> str:
    return "—" if x is None else f"{x:.4g}"


def markdown_summary(s: dict) -> str:
    """The report's summary as markdown (``summary.md`` and the Prefect markdown artifact)."""
    c = s["counts"]
    head = (f"# {s['recipe']}: {s['status'].upper()}\n\n"
            f"{c.get('sequences')} sequences ({c.get('by_kind', {})}), {c.get('objects')} objects, "
            f"{c.get('frames')} frames ({c.get('hours')} h), {c.get('bytes', 0) / 1e6:.1f} MB; "
            f"lock {s['lock_sha256'][:12]}{'' if s['committed'] else ' (not committed)'}\n\n")
    pairs = ""
    if s["acceptance"]:
        pairs = ("\n## By category pair (accepted rows' means)\n\n| source | target | items | accepted | CH_F1 | "
                 "contact dist err (mm) | unstable rest | rest pose changed |\n|---|---|---|---|---|---|---|---|\n"
                 + "".join(f"| {a['source_category']} | {a['target_category']} | {a['items']} | {a['accepted']} | "
                           f"{_num(a['ch_f1'])} | {_num(None if a['contact_distance_error'] is None else a['contact_distance_error'] * 1e3)} | "
                           f"{_num(a['implausible_rest'])} | {_num(a.get('rest_pose_changed'))} |\n"
                           for a in s["acceptance"]))
    return head + "## Checks\n\n" + checks_markdown(s["checks"]) + "\n\n## Augmentation quality\n\n" + \
        markdown_table(s["quality"]) + "\n" + pairs


def keep_previous(location: str) -> None:
    """Before a commit: copy the committed lock and report summary into ``reports/previous/``,
    for the next report's "what changed"."""
    fs, root = resolve(location)
    try:
        lock = read_bytes(fs, join(root, LOCK_FILE))
    except Exception:  # noqa: BLE001 -- first build
        return
    make_dirs(fs, join(root, REPORTS, PREVIOUS))
    atomic_write(fs, join(root, REPORTS, PREVIOUS, LOCK_FILE), lock)
    try:
        summary = read_bytes(fs, join(root, REPORTS, "summary.json"))
        atomic_write(fs, join(root, REPORTS, PREVIOUS, "summary.json"), summary)
    except Exception:  # noqa: BLE001 -- a dataset without a report: changes without metric shifts
        delete_file(fs, join(root, REPORTS, PREVIOUS, "summary.json"))


class ChecksFailed(RuntimeError):
    """A build's fail-level checks failed: it was not committed. ``failed``: the failed checks
    (dicts as in ``checks.json``); ``folder``: where its report was written."""

    def __init__(self, failed: list[dict], folder: str):
        self.failed, self.folder = failed, folder
        what = "; ".join(f"{c['name']} {_num(c['observed'])} (fail {'<' if c['direction'] == 'min' else '>'} "
                         f"{_num(c['fail'])})" for c in failed)
        super().__init__(f"checks failed, build not committed: {what}; report in {folder}")


def committed_summary(location: str) -> dict | None:
    """``reports/summary.json`` of the committed dataset at ``location`` (None when absent)."""
    fs, root = resolve(location)
    try:
        return json.loads(read_bytes(fs, join(root, REPORTS, "summary.json")))
    except Exception:  # noqa: BLE001 -- no report yet
        return None


def spec_from_summary(summary: dict | None) -> ChecksSpec:
    """The check thresholds a report was made with (defaults for checks it does not have)."""
    if not summary:
        return ChecksSpec()
    raw = {c["name"]: {"warn": c["warn"], "fail": c["fail"]} for c in summary.get("checks", [])
           if c["name"] in dict(ChecksSpec().thresholds)}
    return ChecksSpec.from_dict("checks", raw)


def report_dataset(location: str, spec: ChecksSpec | None = None, quality_gate: dict | None = None,
                   folder: str | None = None, pictures: bool = True,
                   progress: Callable[[int, int], None] | None = None) -> tuple[Report, dict[str, str]]:
    """(Re)make the report of the committed dataset at ``location`` into ``folder`` (default
    ``<dataset>/reports``). Thresholds: ``spec``, else those of the dataset's last report, else the
    defaults; the per-item gate drawn on the histograms likewise. ``progress(done, total)``: after
    each picture."""
    from ..shards.dataset import Dataset

    ds = Dataset.open(location)
    last = committed_summary(location)
    spec = spec or spec_from_summary(last)
    gate = quality_gate if quality_gate is not None else (last or {}).get("quality_gate")
    prev_lock, prev_summary = previous_of(location)
    counts = ds.info.counts if ds.info is not None else {}
    facts = gather(location, ds.lock, counts, True, prev_lock, prev_summary, gate)
    report = make_report(facts, spec, pictures=pictures, progress=progress)
    return report, (write_report(report, folder) if folder else write_report(report, join(ds.root, REPORTS), ds.fs))


# --------------------------------------------------------------------------- gating a commit

STAGED = (".staging", "report")  # <dataset>/.staging/report: the report of a build not yet committed


def recipe_gate(recipe) -> dict:
    """What the report states of a recipe's per-item rules: the quality gate's thresholds
    (:class:`schemas.recipe.QualitySpec`) and ``size_ratio``, the sizes targets may have."""
    from dataclasses import asdict

    return {**asdict(recipe.quality), "size_ratio": {k: list(v) for k, v in sorted(recipe.size_ratio.items())}}


def stage_report(location: str, lock: Lock, counts: dict, spec: ChecksSpec, quality_gate: dict | None,
                 pictures: bool = True) -> Report:
    """Report on a written, uncommitted build (its lock not yet in place) into the staging area;
    "what changed" compares with the dataset committed there now, if any."""
    from ..shards.dataset import Dataset

    fs, root = resolve(location)
    try:
        prev = Dataset.open(location).lock
    except Exception:  # noqa: BLE001 -- no committed dataset (first build), or one this code cannot read
        prev = None
    facts = gather(location, lock, counts, committed=False, previous_lock=prev,
                   previous_summary=committed_summary(location) if prev else None, quality_gate=quality_gate)
    report = make_report(facts, spec, pictures=pictures, commit_on_pass=True)
    write_report(report, join(root, *STAGED), fs)
    return report


def _move_files(fs, src: str, dst: str) -> None:
    """Move every file of folder ``src`` into folder ``dst`` (replacing), then remove ``src``."""
    make_dirs(fs, dst)
    for info in fs.get_file_info(pafs.FileSelector(src, recursive=False, allow_not_found=True)):
        if info.type == pafs.FileType.File:
            move_file(fs, info.path, join(dst, info.base_name))
    delete_tree(fs, src)


def _remove_dir(fs, path: str) -> None:
    delete_tree(fs, path)


def publish_staged(location: str, commit) -> str:
    """Commit through ``commit()`` and put the staged report in ``reports/``: the previous build's
    lock and summary go to ``reports/previous/``, a failed build's report is removed."""
    fs, root = resolve(location)
    reports = join(root, REPORTS)
    nxt = join(reports, ".next")
    _remove_dir(fs, nxt)
    _move_files(fs, join(root, *STAGED), nxt)  # the commit clears the staging area
    keep_previous(location)
    commit()
    _move_files(fs, nxt, reports)
    _remove_dir(fs, join(reports, FAILED))
    staging = join(root, STAGED[0])
    if fs.get_file_info(staging).type == pafs.FileType.Directory and \
            not fs.get_file_info(pafs.FileSelector(staging)):
        delete_tree(fs, staging)  # an ingest leaves nothing else staged
    return reports


def reject_staged(location: str) -> str:
    """Move the staged report of a build that will not be committed to ``reports/failed-build/``."""
    fs, root = resolve(location)
    dst = join(root, REPORTS, FAILED)
    _remove_dir(fs, dst)
    _move_files(fs, join(root, *STAGED), dst)
    return dst
