"""Building a dataset of source sequences and objects from a recipe (no augmentation).

Written as named steps -- load the object libraries, read the sequence sources, resolve each
sequence's object, label contacts and measure quality, assign splits, write and commit -- that
the Prefect flows reuse. Bad inputs are kept out of the data with their reason (``rejected``),
never dropped silently; a configuration error (a missing SMPL-H folder, say) stops the build
before anything is written.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

from schemas.manifest import Info, InputEntry, Lock, RejectedInput, Stats
from schemas.recipe import MESH_UNITS, Recipe

from . import metrics
from .contacts import MeshQuery, joint_object_distances
from .objects import PreparedObject
from .records import Provenance, Quality, SequenceRecord, measured_record, sequence_content_id
from .shards.dataset import commit, discard_written, refuse_newer_format
from .shards.files import check_location, resolve
from .shards.lease import DEFAULT_TTL, BuildLease
from .shards.tables import write_tables
from .skeleton import hand_rotation_scalars
from .sources.interact import read_interact_sequence, sequence_dirs
from .sources.joints_npz import list_joints_npz, read_joints_npz
from .sources import remote
from .sources.meshes import MESH_SUFFIXES, MeshEntry, category_mapping, list_mesh_folder, read_object
from .sources.omomo import load_records, read_omomo_record
from .sources.record import RawSequence
from .sources.smplh import SmplhUnavailable
from .splits import held_out_objects, sequence_split
from .synthetic.library import SyntheticObject, synthetic_object, synthetic_sequence
from .synthetic.shapes import CATEGORIES
from .synthetic.motion import Infeasible
from .version import code_version

CHUNK = 128  # sequences whose rows are made together: the most rows a build holds at once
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
    one job per object (``mapper``). A library on a store is listed here and each mesh is read
    by its job (:mod:`pipeline.sources.remote`)."""
    lib = Library()
    for spec in recipe.objects:
        if spec.kind == "synthetic":
            cats = spec.categories or CATEGORIES
            objs = mapper(synthetic_object, [(c, i, spec.seed) for c in cats for i in range(spec.instances_per_category)])
            lib.synthetic.extend(objs)
            for o in objs:
                lib.add(o.prepared, f"synthetic:{spec.seed}:{o.prepared.name}")
            continue
        entries = library_entries(spec.path, spec.category_map)
        jobs = [(str(e.path), e.name, e.category, MESH_UNITS[spec.unit], spec.up_axis or "y") for e in entries]
        for entry, (obj, reason, fixed) in zip(entries, mapper(read_object, jobs)):
            origin = remote.plain(str(entry.path))
            if obj is None:
                rejected.append(RejectedInput(origin, reason))
            else:
                repairs.extend(fixed)
                lib.add(obj, origin)
    return lib


def library_entries(root, category_map=None) -> list[MeshEntry]:
    """The meshes of a library folder (local, or on a store: then each entry's path is its URI),
    sorted by path; categories as :func:`pipeline.sources.meshes.list_mesh_folder` gives them."""
    mapping = {}
    if category_map is not None:
        fs, path = resolve(str(category_map))
        with fs.open_input_stream(path) as f:
            mapping = category_mapping(f.read().decode(), remote.plain(str(category_map)))
    if not remote.is_uri(root):
        return list_mesh_folder(root, mapping=mapping)
    out = []
    for rel, _ in remote.list_tree(str(root)):
        if Path(rel).suffix.lower() not in MESH_SUFFIXES:
            continue
        parent = rel.rsplit("/", 1)[0].rsplit("/", 1)[-1] if "/" in rel else None
        cat = mapping.get(rel, mapping.get(Path(rel).stem, parent))
        out.append(MeshEntry(remote.child(str(root), rel), Path(rel).stem, cat or "uncategorised"))
    return out


def _synthetic_job(k: int, objects: list[SyntheticObject], seed: int, capture_noise) -> RawSequence | str:
    """The ``k``-th synthetic sequence, or why it cannot be made."""
    try:
        return synthetic_sequence(k, objects, seed, None, capture_noise)
    except Infeasible as exc:
        return str(exc)


def read_sources(recipe: Recipe, lib: Library, rejected: list[RejectedInput],
                 progress: Progress | None = None, mapper: Mapper = run_jobs, mirror: remote.Mirror | None = None,
                 chunk: int = CHUNK) -> Iterator[list[RawSequence]]:
    """Step 2: every sequence of every source, canonicalised (y up, 30 fps; the source's
    ``up_axis`` says what is up in its files), in lists of at most ``chunk`` in the sources' order.
    A file that cannot be read is rejected with its reason; a missing SMPL-H folder stops the
    build. Synthetic sequences are one job each (``mapper``). Sources on a store are read from
    ``mirror``'s local copies (named by their URIs once :meth:`~pipeline.sources.remote.Mirror.name`
    renames the origins)."""
    mirror = mirror or remote.Mirror()
    for spec in recipe.sources:
        name = spec.name or spec.kind
        up = spec.up_axis  # None: the reader's default (joints_npz: each file's own entry)
        if spec.kind == "synthetic":
            infeasible = 0
            for start in range(0, spec.num_sequences, chunk):
                ks = range(start, min(start + chunk, spec.num_sequences))
                made = mapper(_synthetic_job, [(k, lib.synthetic, spec.seed, spec.capture_noise) for k in ks])
                out = []
                for k, raw in zip(ks, made):
                    if isinstance(raw, str):
                        rejected.append(RejectedInput(f"synthetic:{spec.seed}:{k}", raw))
                        infeasible += 1
                    else:
                        out.append(raw)
                yield out
            if progress:
                progress(f"generated {spec.num_sequences} synthetic sequences ({infeasible} infeasible)")
            continue
        path, smplh = mirror.local(spec.path), mirror.local(spec.smplh_dir)
        if spec.kind == "joints_npz":
            jobs = [(str(p), lambda p=p: read_joints_npz(p, name, up_axis=up)) for p in list_joints_npz(path)]
        elif spec.kind == "interact":
            jobs = [(str(d), lambda d=d: read_interact_sequence(d, smplh, name, up_axis=up or "y"))
                    for d in sequence_dirs(path)]
        else:
            recs, mesh_dir = load_records(path), mirror.local(spec.mesh_dir)
            jobs = [(f"{path}#{i}", lambda r=r, i=i: read_omomo_record(r, mesh_dir, smplh, f"{path}#{i}", name,
                                                                        up_axis=up or "z"))
                    for i, r in enumerate(recs)]
        out = []
        for origin, job in jobs:
            try:
                out.append(job())
            except SmplhUnavailable:
                raise
            except (ValueError, OSError, KeyError) as exc:
                rejected.append(RejectedInput(origin, str(exc)))
            if len(out) == chunk:
                yield out
                out = []
        if out:
            yield out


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
    return measured_record(
        sequence_id=sid, source_sequence_id=sid, dataset=raw.dataset, split="train", texts=raw.texts,
        fps=raw.fps, joints=raw.joints, hand_rot=hand_rot, obj_R=raw.obj_R, obj_t=raw.obj_t, obj=obj,
        distances=dist, quality=quality,
        provenance=Provenance("source", source_object_id=obj.object_id, recipe_hash=recipe_hash,
                              code_version=code_version()),
        betas=raw.betas, gender=raw.gender, body_poses=raw.body_poses, body_trans=raw.body_trans)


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


def iter_source_records(recipe: Recipe, lib: Library, rejected: list[RejectedInput], repairs: list[str],
                        inputs: list[InputEntry], recipe_hash: str | None, progress: Progress | None = None,
                        mapper: Mapper = run_jobs, mirror: remote.Mirror | None = None, chunk: int = CHUNK
                        ) -> Iterator[list[SequenceRecord]]:
    """Steps 2-5 for the libraries ``lib`` (step 1): the recipe's source rows with their splits,
    in lists of at most ``chunk`` in the sources' order (so a build holds no more rows than that at
    once); each row's lock input is appended to ``inputs``. Duplicated sequences are rejected with
    the origin of the first. The synthetic sequences and the rows are jobs of ``mapper`` (any
    mapper: the same rows). An object's held-out status depends on itself alone
    (:func:`pipeline.splits.held_out_objects`), so objects that later chunks bring leave the splits
    of earlier ones as they are."""
    seen: dict[str, str] = {}
    for raws in read_sources(recipe, lib, rejected, progress, mapper, mirror, chunk):
        pairs = resolve_objects(raws, lib, rejected, repairs)
        made = mapper(source_record, [(raw, lib.objects[oid], recipe_hash) for raw, oid in pairs])
        held = held_out_objects(recipe.split, {i: (o.name, o.category) for i, o in lib.objects.items()}, recipe.seed)
        records: list[SequenceRecord] = []
        for (raw, _), rec in zip(pairs, made):
            if rec.sequence_id in seen:
                rejected.append(RejectedInput(raw.origin, f"duplicate of {seen[rec.sequence_id]}"))
                continue
            seen[rec.sequence_id] = raw.origin
            rec.split = sequence_split(recipe.split, rec.source_sequence_id, rec.object_id, held, recipe.seed)
            records.append(rec)
            inputs.append(InputEntry("sequence", rec.sequence_id, rec.sequence_id, raw.origin))
        yield records


def object_inputs(lib: Library) -> list[InputEntry]:
    """The lock inputs of a library's objects."""
    return [InputEntry("object", oid, oid, lib.origins[oid]) for oid in lib.objects]


def named_by_uri(mirror: remote.Mirror, rejected: list[RejectedInput], repairs: list[str],
                 inputs: list[InputEntry]) -> None:
    """Origins that name ``mirror``'s local copies renamed (in place) by their URIs."""
    if not mirror.copies:
        return
    rejected[:] = [RejectedInput(mirror.name(r.origin), mirror.name(r.reason)) for r in rejected]
    repairs[:] = [mirror.name(r) for r in repairs]
    inputs[:] = [InputEntry(e.kind, e.id, e.content_hash, mirror.name(e.origin)) for e in inputs]


def source_records(recipe: Recipe, rejected: list[RejectedInput], repairs: list[str], recipe_hash: str | None,
                   progress: Progress | None = None, mapper: Mapper = run_jobs
                   ) -> tuple[Library, list[SequenceRecord], list[InputEntry]]:
    """Steps 1-5 in memory: the recipe's libraries and source rows (with their splits) and the
    lock inputs (:func:`iter_source_records`)."""
    with remote.Mirror() as mirror:
        lib = load_libraries(recipe, rejected, repairs, mapper)
        seq_inputs: list[InputEntry] = []
        records = [r for part in iter_source_records(recipe, lib, rejected, repairs, seq_inputs, recipe_hash,
                                                     progress, mapper, mirror) for r in part]
        inputs = object_inputs(lib) + seq_inputs
        named_by_uri(mirror, rejected, repairs, inputs)
    return lib, records, inputs


def ingest(recipe: Recipe, progress: Progress | None = None, lease: bool = True,
           lease_ttl: float = DEFAULT_TTL) -> IngestReport:
    """Build the source dataset of ``recipe`` at ``recipe.output`` (in memory: the rows of every
    source at once), holding the output's build lease (:mod:`pipeline.shards.lease`) unless
    ``lease`` is False."""
    t0 = time.perf_counter()
    say = progress or (lambda msg: None)
    location = str(recipe.output)
    rejected: list[RejectedInput] = []
    repairs: list[str] = []
    check_location(location)
    refuse_newer_format(location)  # before any work
    with BuildLease(location, lease_ttl, enabled=lease) as claim:
        lib, records, inputs = source_records(recipe, rejected, repairs, recipe.content_hash(), progress)
        say(f"objects: {len(lib.objects)} prepared; sequences: {len(records)}; {len(rejected)} inputs rejected")
        info, lock, status = checked_write(recipe, location, records, list(lib.objects.values()), inputs, rejected,
                                           claim)
        say(f"report: {status}")
    return IngestReport(location, info, lock, rejected, repairs, time.perf_counter() - t0)


def checked_write(recipe: Recipe, location: str, records: list[SequenceRecord], objects: list[PreparedObject],
                  lock_inputs: list[InputEntry], rejected: list[RejectedInput], lease: BuildLease | None = None
                  ) -> tuple[Info, Lock, str]:
    """:func:`write_shards`, the report and its checks (which read every file back), then the
    commit (renewing ``lease`` first) unless a fail-level check failed
    (:class:`pipeline.report.ChecksFailed`; the committed dataset, if any, stays)."""
    from .report import ChecksFailed, publish_staged, recipe_gate, reject_staged, stage_report

    fs, root = resolve(location)
    lock, counts, stats = write_shards(recipe, location, records, objects, lock_inputs, rejected)
    report = stage_report(location, lock, counts, recipe.checks, recipe_gate(recipe))
    if report.status == "fail":
        discard_written(fs, root, lock, location, lease)
        raise ChecksFailed(report.failed, reject_staged(location))
    if lease is not None:
        lease.renew()  # publishing moves the reports before the commit: only while the lease is ours
    done: list[Info] = []
    publish_staged(location, lambda: done.append(commit(fs, root, lock, counts, stats, verified=True, lease=lease)))
    return done[0], lock, report.status
