"""Building a dataset of source sequences and objects from a recipe (no augmentation).

Written as named steps -- load the object libraries, read the sequence sources, resolve each
sequence's object, label contacts and measure quality, assign splits, write and commit -- that
the Prefect flows reuse. Bad inputs are kept out of the data with their reason (``rejected``),
never dropped silently; a configuration error (a missing SMPL-H folder, say) stops the build
before anything is written.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from schemas.arrow import OBJECT_SCHEMA, SEQUENCE_SCHEMA, schema_hash
from schemas.manifest import FileEntry, Info, InputEntry, ItemEntry, Lock, RejectedInput, Stats
from schemas.recipe import MESH_UNITS, Recipe, ShardSpec

from . import metrics
from .contacts import MeshQuery, contact_labels, foot_contacts, joint_object_distances
from .objects import PreparedObject, prepare_object
from .records import Provenance, Quality, SequenceRecord, objects_table, sequence_content_id, sequences_table
from .rotation import matrix_to_rot6d
from .shards.dataset import BuildLock, commit, committed_lock, discard_written, refuse_newer_format
from .shards.files import resolve
from .shards.stats import STAT_FEATURES, compute, merge
from .shards.writer import ParquetSettings, write_table_shards
from .skeleton import hand_rotation_scalars
from .sources.interact import read_interact_sequence, sequence_dirs
from .sources.joints_npz import list_joints_npz, read_joints_npz
from .sources.meshes import MeshError, list_mesh_folder, read_mesh
from .sources.omomo import load_records, read_omomo_record
from .sources.record import RawSequence
from .sources.smplh import SmplhUnavailable
from .splits import held_out_objects, sequence_split
from .synthetic.library import SyntheticObject, synthetic_object, synthetic_sequence
from .synthetic.shapes import CATEGORIES
from .synthetic.motion import Infeasible
from .version import code_version

USER_LICENCE = "user-supplied (see the source's own licence)"
Progress = Callable[[str], None]
# runs ``fn(*job)`` for every job and returns the results in the jobs' order: ``run_jobs`` here, in
# this process; the augment flow's spreads the jobs over its task runner's workers
Mapper = Callable[[Callable, list[tuple]], list]


def run_jobs(fn: Callable, jobs: list[tuple]) -> list:
    """``[fn(*job) for job in jobs]`` with the BLAS under numpy on one thread: the same bits
    whichever process runs a job and whatever runs beside it."""
    from .torch_threads import blas_threads

    with blas_threads(1):
        return [fn(*job) for job in jobs]


@dataclass
class Library:
    """The objects of a build, by id, with the synthetic ones also kept as generator instances."""

    objects: dict[str, PreparedObject] = field(default_factory=dict)
    by_name: dict[str, str] = field(default_factory=dict)  # library object name -> id
    synthetic: list[SyntheticObject] = field(default_factory=list)
    origins: dict[str, str] = field(default_factory=dict)  # id -> where it came from

    def add(self, obj: PreparedObject, origin: str) -> str:
        self.objects.setdefault(obj.object_id, obj)
        self.origins.setdefault(obj.object_id, origin)
        self.by_name.setdefault(obj.name, obj.object_id)
        return obj.object_id


@dataclass
class IngestReport:
    location: str
    info: Info
    lock: Lock
    rejected: list[RejectedInput]
    repairs: list[str]
    seconds: float


def load_libraries(recipe: Recipe, rejected: list[RejectedInput], repairs: list[str],
                   mapper: Mapper = run_jobs) -> Library:
    """Step 1: every object library of the recipe, prepared (normalisation, samples, SDF, BPS),
    one job per object (``mapper``)."""
    lib = Library()
    for spec in recipe.objects:
        if spec.kind == "synthetic":
            cats = spec.categories or CATEGORIES
            objs = mapper(synthetic_object, [(c, i, spec.seed) for c in cats for i in range(spec.instances_per_category)])
            lib.synthetic.extend(objs)
            for o in objs:
                lib.add(o.prepared, f"synthetic:{spec.seed}:{o.prepared.name}")
            continue
        entries = list_mesh_folder(spec.path, spec.category_map)
        jobs = [(str(e.path), e.name, e.category, MESH_UNITS[spec.unit], spec.up_axis or "y") for e in entries]
        for entry, (obj, reason, fixed) in zip(entries, mapper(read_object, jobs)):
            if obj is None:
                rejected.append(RejectedInput(str(entry.path), reason))
            else:
                repairs.extend(fixed)
                lib.add(obj, str(entry.path))
    return lib


def read_object(path: str, name: str, category: str, scale: float, up_axis: str = "y"
                ) -> tuple[PreparedObject | None, str | None, list[str]]:
    """A library mesh read and prepared: (the object, None, the repairs made), or (None, the
    reason it was refused, [])."""
    try:
        mesh = read_mesh(path, scale, up_axis)
        obj = prepare_object(mesh.vertices, mesh.faces, name=name, category=category,
                             source="mesh_file", licence=USER_LICENCE, solid=mesh.solid)
    except (MeshError, ValueError, RuntimeError) as exc:  # RuntimeError: a geometry library refusing the mesh
        return None, str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}", []
    return obj, None, [f"{path}: {r}" for r in mesh.repairs]


def _synthetic_job(k: int, objects: list[SyntheticObject], seed: int, capture_noise) -> RawSequence | str:
    """The ``k``-th synthetic sequence, or why it cannot be made."""
    try:
        return synthetic_sequence(k, objects, seed, None, capture_noise)
    except Infeasible as exc:
        return str(exc)


def read_sources(recipe: Recipe, lib: Library, rejected: list[RejectedInput],
                 progress: Progress | None = None, mapper: Mapper = run_jobs) -> list[RawSequence]:
    """Step 2: every sequence of every source, canonicalised (y up, 30 fps; the source's
    ``up_axis`` says what is up in its files). A file that cannot be read is rejected with its
    reason; a missing SMPL-H folder stops the build. Synthetic sequences are one job each
    (``mapper``)."""
    out: list[RawSequence] = []
    for spec in recipe.sources:
        name = spec.name or spec.kind
        up = spec.up_axis  # None: the reader's default (joints_npz: each file's own entry)
        if spec.kind == "synthetic":
            made = mapper(_synthetic_job, [(k, lib.synthetic, spec.seed, spec.capture_noise)
                                           for k in range(spec.num_sequences)])
            for k, raw in enumerate(made):
                if isinstance(raw, str):
                    rejected.append(RejectedInput(f"synthetic:{spec.seed}:{k}", raw))
                else:
                    out.append(raw)
            if progress:
                infeasible = sum(isinstance(raw, str) for raw in made)
                progress(f"generated {spec.num_sequences} synthetic sequences ({infeasible} infeasible)")
            continue
        if spec.kind == "joints_npz":
            jobs = [(str(p), lambda p=p: read_joints_npz(p, name, up_axis=up)) for p in list_joints_npz(spec.path)]
        elif spec.kind == "interact":
            jobs = [(str(d), lambda d=d: read_interact_sequence(d, spec.smplh_dir, name, up_axis=up or "y"))
                    for d in sequence_dirs(spec.path)]
        else:
            recs = load_records(spec.path)
            jobs = [(f"{spec.path}#{i}", lambda r=r, i=i: read_omomo_record(r, spec.mesh_dir, spec.smplh_dir,
                                                                             f"{spec.path}#{i}", name,
                                                                             up_axis=up or "z"))
                    for i, r in enumerate(recs)]
        for origin, job in jobs:
            try:
                out.append(job())
            except SmplhUnavailable:
                raise
            except (ValueError, OSError, KeyError) as exc:
                rejected.append(RejectedInput(origin, str(exc)))
    return out


def resolve_objects(raws: list[RawSequence], lib: Library, rejected: list[RejectedInput],
                    repairs: list[str]) -> list[tuple[RawSequence, str]]:
    """Step 3: the object id of each sequence; meshes that sequences bring are read and prepared
    (once per file). A sequence whose object cannot be used is rejected."""
    out = []
    cache: dict[tuple, str | None] = {}
    for raw in raws:
        if raw.object_name is not None:
            oid = lib.by_name.get(raw.object_name)
            if oid is None:
                rejected.append(RejectedInput(raw.origin, f"object {raw.object_name!r} is in no library of the recipe"))
                continue
        else:
            key = (raw.mesh.path, raw.mesh.scale, raw.mesh.category)
            if key not in cache:
                obj, reason, fixed = read_object(raw.mesh.path, Path(raw.mesh.path).stem, raw.mesh.category,
                                                 raw.mesh.scale)
                if obj is None:
                    rejected.append(RejectedInput(raw.mesh.path, reason))
                repairs.extend(fixed)
                cache[key] = None if obj is None else lib.add(obj, raw.mesh.path)
            oid = cache[key]
            if oid is None:
                rejected.append(RejectedInput(raw.origin, f"its object mesh {raw.mesh.path} was rejected"))
                continue
        out.append((raw, oid))
    return out


def source_record(raw: RawSequence, obj: PreparedObject, recipe_hash: str | None) -> SequenceRecord:
    """Step 4: contacts, foot contacts, hand scalars and quality metrics of one source sequence."""
    dist = joint_object_distances(MeshQuery(*obj.solid), raw.joints, raw.obj_R, raw.obj_t)
    hand_rot = raw.hand_rot if raw.hand_rot is not None else hand_rotation_scalars(raw.joints)
    sid = sequence_content_id(raw.joints, raw.obj_R, raw.obj_t, obj.object_id, raw.texts)
    quality = Quality(metrics.motion_quality(dist, raw.joints, obj.vertices, raw.obj_R, raw.obj_t, raw.fps, obj))
    return SequenceRecord(
        sequence_id=sid, source_sequence_id=sid, dataset=raw.dataset, split="train", texts=list(raw.texts),
        fps=raw.fps, joints=raw.joints, hand_rot=hand_rot, obj_R=raw.obj_R, obj_t=raw.obj_t,
        object_id=obj.object_id, object_category=obj.category, contacts=contact_labels(dist),
        foot_contacts=foot_contacts(raw.joints, raw.fps),
        provenance=Provenance("source", source_object_id=obj.object_id, recipe_hash=recipe_hash,
                              code_version=code_version()),
        quality=quality, betas=raw.betas, gender=raw.gender,
    )


def feature_stats(records: list[SequenceRecord]) -> dict:
    """Mergeable statistics of the model features over all frames of ``records``."""
    feats = {name: compute(np.zeros((0, d))) for name, d in STAT_FEATURES.items()}
    for r in records:
        parts = {"joints": r.joints.reshape(len(r.joints), -1), "hand_rot": r.hand_rot,
                 "obj_rot6d": matrix_to_rot6d(r.obj_R), "obj_trans": r.obj_t}
        for name, v in parts.items():
            feats[name] = merge(feats[name], compute(np.asarray(v, dtype=np.float32)))
    return feats


def dataset_counts(records: list[SequenceRecord], objects: list[PreparedObject], files: list[FileEntry],
                   rejected: list[RejectedInput]) -> dict:
    frames = sum(r.num_frames for r in records)
    return {
        "sequences": len(records), "objects": len(objects), "frames": frames,
        "hours": round(frames / 30.0 / 3600.0, 4),
        "by_category": dict(sorted(Counter(r.object_category for r in records).items())),
        "objects_by_category": dict(sorted(Counter(o.category for o in objects).items())),
        "by_kind": dict(sorted(Counter(r.provenance.kind for r in records).items())),
        "by_source": dict(sorted(Counter(r.dataset for r in records).items())),
        "by_split": dict(sorted(Counter(r.split for r in records).items())),
        "accepted": sum(r.quality.accepted for r in records),
        "rejected_inputs": len(rejected),
        "bytes": sum(f.bytes for f in files),
    }


def write_dataset(recipe: Recipe, location: str, records: list[SequenceRecord], objects: list[PreparedObject],
                  lock_inputs: list[InputEntry], rejected: list[RejectedInput]) -> tuple[Info, Lock]:
    """:func:`write_shards`, then the commit (lock, info, stats), with no report or checks."""
    lock, counts, stats = write_shards(recipe, location, records, objects, lock_inputs, rejected)
    fs, root = resolve(location)
    return commit(fs, root, lock, counts, stats), lock


def write_shards(recipe: Recipe, location: str, records: list[SequenceRecord], objects: list[PreparedObject],
                 lock_inputs: list[InputEntry], rejected: list[RejectedInput]) -> tuple[Lock, dict, Stats]:
    """Step 6: the shards, and the lock, counts and stats to commit them with. Rows sorted by id:
    same inputs, same bytes."""
    return write_tables(location, recipe.name, recipe.content_hash(), recipe.shards, records, objects,
                        lock_inputs, rejected)


def write_tables(location: str, name: str, recipe_hash: str, shards: ShardSpec, records: list[SequenceRecord],
                 objects: list[PreparedObject], lock_inputs: list[InputEntry], rejected: list[RejectedInput]
                 ) -> tuple[Lock, dict, Stats]:
    """The shards of ``records`` and ``objects`` under ``location`` (nothing committed yet), and the
    lock, counts and stats to commit them with (:func:`pipeline.shards.dataset.commit`); ``name``
    and ``recipe_hash`` say what built them (a recipe, or a sampling run's settings)."""
    fs, root = resolve(location)
    fs.create_dir(root, recursive=True)
    objects = sorted(objects, key=lambda o: o.object_id)
    records = sorted(records, key=lambda r: r.sequence_id)
    files = write_table_shards(fs, root, [("objects", OBJECT_SCHEMA, objects_table(objects)),
                                          ("sequences", SEQUENCE_SCHEMA, sequences_table(records))],
                               shards.target_bytes, ParquetSettings(row_group_rows=shards.row_group_rows))
    lock = Lock(
        recipe_name=name, recipe_hash=recipe_hash, code_version=code_version(),
        schema_hashes={"sequences": schema_hash(SEQUENCE_SCHEMA), "objects": schema_hash(OBJECT_SCHEMA)},
        files=tuple(files), inputs=tuple(sorted(lock_inputs, key=lambda e: (e.kind, e.id))),
        items=tuple(ItemEntry(r.sequence_id, r.provenance.kind, r.sequence_id, r.object_id, r.quality.accepted,
                              r.quality.reject_reason or "") for r in records),
        rejected_inputs=tuple(sorted(rejected, key=lambda r: (r.origin, r.reason))),
    )
    return lock, dataset_counts(records, objects, files, rejected), Stats("", feature_stats(records))


def source_records(recipe: Recipe, rejected: list[RejectedInput], repairs: list[str], recipe_hash: str | None,
                   progress: Progress | None = None, mapper: Mapper = run_jobs
                   ) -> tuple[Library, list[SequenceRecord], list[InputEntry]]:
    """Steps 1-5: the recipe's libraries and source rows (with their splits) and the lock inputs.
    Duplicated sequences are rejected with the origin of the first. The objects, the synthetic
    sequences and the rows are jobs of ``mapper`` (any mapper: the same rows)."""
    lib = load_libraries(recipe, rejected, repairs, mapper)
    raws = read_sources(recipe, lib, rejected, progress, mapper)
    pairs = resolve_objects(raws, lib, rejected, repairs)
    made = mapper(source_record, [(raw, lib.objects[oid], recipe_hash) for raw, oid in pairs])
    records: list[SequenceRecord] = []
    inputs = [InputEntry("object", oid, oid, lib.origins[oid]) for oid in lib.objects]
    seen: dict[str, str] = {}
    for (raw, _), rec in zip(pairs, made):
        if rec.sequence_id in seen:
            rejected.append(RejectedInput(raw.origin, f"duplicate of {seen[rec.sequence_id]}"))
            continue
        seen[rec.sequence_id] = raw.origin
        records.append(rec)
        inputs.append(InputEntry("sequence", rec.sequence_id, rec.sequence_id, raw.origin))
    held = held_out_objects(recipe.split, {i: (o.name, o.category) for i, o in lib.objects.items()}, recipe.seed)
    for r in records:
        r.split = sequence_split(recipe.split, r.source_sequence_id, r.object_id, held, recipe.seed)
    return lib, records, inputs


def ingest(recipe: Recipe, progress: Progress | None = None) -> IngestReport:
    """Build the source dataset of ``recipe`` at ``recipe.output``."""
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    location = str(recipe.output)
    rejected: list[RejectedInput] = []
    repairs: list[str] = []
    refuse_newer_format(location)  # before any work
    with BuildLock(location):
        lib, records, inputs = source_records(recipe, rejected, repairs, recipe.content_hash(), progress)
        say(f"objects: {len(lib.objects)} prepared; sequences: {len(records)}; {len(rejected)} inputs rejected")
        info, lock, status = checked_write(recipe, location, records, list(lib.objects.values()), inputs, rejected)
        say(f"report: {status}")
    return IngestReport(location, info, lock, rejected, repairs, time.perf_counter() - t0)


def checked_write(recipe: Recipe, location: str, records: list[SequenceRecord], objects: list[PreparedObject],
                  lock_inputs: list[InputEntry], rejected: list[RejectedInput]) -> tuple[Info, Lock, str]:
    """:func:`write_shards`, the report and its checks, then the commit unless a fail-level check
    failed (:class:`pipeline.report.ChecksFailed`; the committed dataset, if any, stays)."""
    from .report import ChecksFailed, publish_staged, recipe_gate, reject_staged, stage_report

    fs, root = resolve(location)
    committed = committed_lock(location)
    lock, counts, stats = write_shards(recipe, location, records, objects, lock_inputs, rejected)
    report = stage_report(location, lock, counts, recipe.checks, recipe_gate(recipe))
    if report.status == "fail":
        discard_written(fs, root, lock, committed)
        raise ChecksFailed(report.failed, reject_staged(location))
    done: list[Info] = []
    publish_staged(location, lambda: done.append(commit(fs, root, lock, counts, stats)))
    return done[0], lock, report.status
