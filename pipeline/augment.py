"""Augmentation builds (DESIGN §5): the stages between a recipe and a committed augmented dataset,
as plain functions the flows wire together.

Stages and their keys (a key hashes contents, settings and the code version; never paths or
times):

- **sources**: read the recipe's sources and object libraries into source rows and prepared
  objects (:mod:`pipeline.ingest`), a chunk of rows at a time, each chunk written as a part
  sorted by id. Key: the source and library specs, the digests of every file under their paths,
  split, seed, code version. Written once to ``.staging/sources-<key>/`` (``meta.json`` last);
  when the previous dataset was built from the same key, its shards are the stage.
- **models**: one correspondence model per category, trained on the category's objects that carry
  source sequences. Key = the model id (:func:`pipeline.correspondence.train.model_key`). Stored
  in ``models/<id>.pt`` in the dataset.
- **items**: one per (source sequence, target object). Targets of a sequence are the objects of
  the categories ``category_map`` allows whose size (bounding-box diagonal) is within the
  recipe's ``size_ratio`` range of the source object's, ranked by a hash of (seed, sequence id, object name): a
  changed mesh keeps its name and so its place, a removed object only frees its own slots. Key:
  the source row's content id and split, the target's content id, both models' ids, the
  retargeting settings, the quality thresholds and the code version. Each finished item is written
  to ``.staging/items/<key>.parquet`` at once, so a killed build resumes where it stopped.
- **write**: every row (sources, reused items from the previous dataset, new items) merged in id
  order from those sorted streams and written to content-addressed shards, counted and summed as
  it passes (no stage holds every row); the lock, info counts and stats made but not committed.
- **report** (:mod:`pipeline.report`): checks on the written shards, every file read back.
- **commit**: the lock (the commit point), info and stats -- unless a fail-level check failed, in
  which case the written shards are dropped and the staged items kept.

Everything a build keeps between stages is in the dataset's own store (a local folder or a
bucket: :mod:`pipeline.shards.files`), so a build killed on one machine resumes on another, and a
worker needs nothing but the dataset's location.

Items are retargeted in batches of pairs of one frame bucket (:func:`retarget_tasks`,
:func:`pipeline.retarget.optimise.padded_frames`): a result is the same bits in any such batch, so
it depends only on its own inputs and an incremental build equals a from-scratch build byte for
byte.
"""

from __future__ import annotations

import hashlib
import heapq
import io
import json
import threading
from collections import OrderedDict
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.arrow import FORMAT_VERSION, OBJECT_SCHEMA, SEQUENCE_SCHEMA, schema_hash
from schemas.errors import DatasetError, RecipeError
from schemas.manifest import LOCK_FILE, FileEntry, InputEntry, ItemEntry, Lock, RejectedInput, Stats
from schemas.recipe import QualitySpec, Recipe

from .correspondence.clouds import cloud_of
from .correspondence.train import Checkpoint, TrainConfig, model_key, train_canonicaliser, train_config_from_dict
from .ingest import Mapper, iter_source_records, load_libraries, named_by_uri, object_inputs, run_jobs
from .objects import PreparedObject
from .records import SequenceRecord, objects_from_table, objects_table, records_from_table, sequences_table
from .retarget import RetargetConfig, pair_item, retarget
from .retarget.config import ConfigError
from .shards.columns import to_frames
from .shards.dataset import Dataset, commit, discard_written, refuse_newer_format
from .shards.files import (atomic_write, delete_file, delete_tree, is_file, is_local, join, list_files, read_bytes,
                           resolve, verify_files)
from .shards.reader import open_shard, read_shard, rows_by_id
from .shards.tables import RowTally
from .shards.writer import ParquetSettings, ShardWriter
from .sources import remote
from .splits import held_out_objects
from .synthetic.shapes import CATEGORIES
from .version import code_version

STAGING = ".staging"
MODELS = "models"
PCA_MODEL = "pca"  # a category with fewer than 2 objects to train on: sign-fixed PCA frames
STAGE_ROW_GROUP = 4  # rows per row group of a staged sources part: the write stage holds one group of each


def _sha(obj) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, default=str).encode()).hexdigest()


# --------------------------------------------------------------------------- settings and checks


@dataclass(frozen=True)
class Settings:
    retarget: RetargetConfig
    correspondence: TrainConfig
    quality: QualitySpec


def settings_of(recipe: Recipe) -> Settings:
    """The typed settings of a recipe; RecipeError naming the bad field."""
    try:
        rt = RetargetConfig.from_dict(recipe.retarget)
    except ConfigError as exc:
        raise RecipeError(exc.field, str(exc).split(": ", 1)[1]) from None
    try:
        # one thread per task unless the recipe says otherwise: tasks run side by side, and a
        # fixed count keeps results independent of the machine
        corr = train_config_from_dict({"threads": 1, **recipe.correspondence})
    except ValueError as exc:
        where, msg = str(exc).split(": ", 1)
        raise RecipeError(where, msg) from None
    return Settings(rt, corr, recipe.quality)


def library_categories(recipe: Recipe) -> set[str]:
    """Categories the recipe's object libraries can hold, known without reading a mesh: the
    synthetic families asked for, and each mesh folder's sub-folder names (or its category map)."""
    from .sources.meshes import category_mapping

    cats: set[str] = set()
    for spec in recipe.objects:
        if spec.kind == "synthetic":
            cats.update(spec.categories or CATEGORIES)
        elif spec.path is not None and remote.is_dir(str(spec.path)):
            cats.update(rel.rsplit("/", 2)[-2] for rel, _ in remote.list_tree(str(spec.path)) if "/" in rel)
            if spec.category_map is not None:
                fs, path = resolve(str(spec.category_map))
                text = read_bytes(fs, path).decode()
                cats.update(str(v) for v in category_mapping(text, remote.plain(str(spec.category_map))).values())
    return cats


def check_recipe(recipe: Recipe) -> Settings:
    """Everything about a recipe that can be refused before any work starts."""
    settings = settings_of(recipe)
    cats = library_categories(recipe)
    for src, targets in recipe.category_map.items():
        if src not in cats:
            raise RecipeError(f"category_map.{src}", f"unknown category; the object libraries hold {sorted(cats)}")
        for i, t in enumerate(targets):
            if t not in cats:
                raise RecipeError(f"category_map.{src}[{i}]",
                                  f"unknown category {t!r}; the object libraries hold {sorted(cats)}")
    for cat in recipe.size_ratio:
        if cat != "default" and cat not in cats:
            raise RecipeError(f"size_ratio.{cat}", f"unknown category; the object libraries hold {sorted(cats)}")
    return settings


# --------------------------------------------------------------------------- sources


def _digest(location) -> str:
    """Content digest of the files at a source location (local path or store URI)."""
    return remote.digest(str(location))


def source_stage_key(recipe: Recipe) -> str:
    """Key of the sources stage: the source and library specs with every path replaced by the
    digest of the files under it, the split, the seed and the code version."""
    def spec(s) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
        for attr in ("path", "mesh_dir", "smplh_dir", "category_map"):
            p = getattr(s, attr, None)
            if p is not None:
                d[attr] = _digest(p) if remote.exists(str(p)) else "missing"
        return d

    content = recipe.content()
    return _sha([[spec(s) for s in recipe.sources], [spec(o) for o in recipe.objects], content["split"],
                 content["seed"], code_version()])[:16]


@dataclass(frozen=True)
class SourceStage:
    """What the sources stage produced: its files (paths relative to the dataset root: staged
    parts, or the previous dataset's shards with ``source_only``: keep their source rows only),
    each sorted by id; and the stage's lock inputs, rejections and repairs."""

    key: str
    objects: tuple[FileEntry, ...]
    sequences: tuple[FileEntry, ...]
    source_only: bool
    inputs: tuple[InputEntry, ...]
    rejected: tuple[RejectedInput, ...]
    repairs: tuple[str, ...]

    def to_json(self) -> bytes:
        return json.dumps(asdict(self), sort_keys=True).encode()

    @staticmethod
    def from_json(data: bytes) -> "SourceStage":
        raw = json.loads(data)
        return SourceStage(raw["key"], tuple(FileEntry.from_dict(e, "stage") for e in raw["objects"]),
                           tuple(FileEntry.from_dict(e, "stage") for e in raw["sequences"]), raw["source_only"],
                           tuple(InputEntry(**e) for e in raw["inputs"]),
                           tuple(RejectedInput(**e) for e in raw["rejected"]), tuple(raw["repairs"]))


def stage_folder(key: str) -> str:
    """Where the sources stage of ``key`` is staged, relative to the dataset root."""
    return f"{STAGING}/sources-{key}"


def build_sources(recipe: Recipe, out: str, previous: Dataset | None, progress=None,
                  mapper: Mapper = run_jobs) -> SourceStage:
    """Run (or reuse) the sources stage; its parts land in ``<out>/.staging/sources-<key>/``.
    ``mapper`` runs its per-object and per-sequence jobs (:func:`pipeline.ingest.iter_source_records`)."""
    fs, root = resolve(out)
    key = source_stage_key(recipe)
    folder = stage_folder(key)
    meta = join(root, folder, "meta.json")
    say = progress or (lambda m: None)
    if is_file(fs, meta):
        say("sources: resumed from staging")
        return SourceStage.from_json(read_bytes(fs, meta))
    if previous is not None and previous.lock.stages.get("sources") == key:
        kinds = (previous.info.counts.get("by_kind", {}) if previous.info else {})
        say(f"sources: reused {kinds.get('source', '?')} sequences and {len(previous.lock.files_of('objects'))} "
            "objects shard(s) from the previous build")
        return SourceStage(key, tuple(previous.files("objects")), tuple(previous.files("sequences")), True,
                           tuple(e for e in previous.lock.inputs if e.kind in ("object", "sequence")),
                           tuple(previous.lock.rejected_inputs), ())
    rejected: list[RejectedInput] = []
    repairs: list[str] = []
    seq_inputs: list[InputEntry] = []
    settings = ParquetSettings(row_group_rows=STAGE_ROW_GROUP)
    parts: list[FileEntry] = []
    rows = 0
    with remote.Mirror() as mirror:
        lib = load_libraries(recipe, rejected, repairs, mapper)
        # rows carry no recipe hash: a recipe change that leaves the sources alone must not change them
        for chunk in iter_source_records(recipe, lib, rejected, repairs, seq_inputs, None, mapper=mapper,
                                         mirror=mirror):
            parts += _write_part(fs, root, folder, "sequences", SEQUENCE_SCHEMA,
                                 sequences_table(sorted(chunk, key=lambda r: r.sequence_id)), settings)
            rows += len(chunk)
        # after the sequences: the objects that sequences brought (their own meshes) are in lib now
        objects = _write_part(fs, root, folder, "objects", OBJECT_SCHEMA,
                              objects_table(sorted(lib.objects.values(), key=lambda o: o.object_id)), settings)
        inputs = object_inputs(lib) + seq_inputs
        named_by_uri(mirror, rejected, repairs, inputs)
    say(f"sources: {rows} sequences, {len(lib.objects)} objects, {len(rejected)} inputs rejected")
    stage = SourceStage(key, tuple(objects), tuple(parts), False, tuple(inputs), tuple(rejected), tuple(repairs))
    atomic_write(fs, meta, stage.to_json())  # last: the stage is complete
    return stage


def _write_part(fs, root: str, folder: str, table: str, schema: pa.Schema, rows: pa.Table,
                settings: ParquetSettings) -> list[FileEntry]:
    """``rows`` as one or more content-addressed files of the staging ``folder``; entries relative
    to the dataset root."""
    w = ShardWriter(fs, join(root, folder), table, schema, settings=settings)
    w.write(rows)
    return [replace(e, path=f"{folder}/{e.path}") for e in w.close()]


def run_staged(out: str, fn, jobs: list[tuple]) -> str:
    """:func:`pipeline.ingest.run_jobs` with the results pickled into the build's staging, for a
    task to hand back their path: the results of a stage's jobs cross to the flow once, and no
    task runner holds them after (Prefect keeps what a task returns for the flow's lifetime)."""
    import pickle
    import uuid

    results = run_jobs(fn, jobs)
    fs, root = resolve(out)
    path = join(root, STAGING, "jobs", f"{uuid.uuid4().hex}.pkl")
    atomic_write(fs, path, pickle.dumps(results, protocol=pickle.HIGHEST_PROTOCOL))
    return path


def take_staged(out: str, path: str) -> list:
    """The results :func:`run_staged` wrote to ``path`` (this build's own staging), removed there."""
    import pickle

    fs, _ = resolve(out)
    data = read_bytes(fs, path)
    delete_file(fs, path)
    return pickle.loads(data)


@dataclass(frozen=True)
class SourceRow:
    """What planning needs of a source row (no per-frame data)."""

    sequence_id: str
    split: str
    num_frames: int
    object_id: str
    object_category: str
    accepted: bool
    has_contact: bool


def _stage_batches(fs, root: str, stage: SourceStage, columns: list[str]) -> Iterator[pa.Table]:
    """The stage's sequence rows (``columns``, source rows only), one row group at a time."""
    need = columns + (["provenance"] if stage.source_only and "provenance" not in columns else [])
    for entry in stage.sequences:
        pf = _open(fs, root, entry)
        for g in range(pf.metadata.num_row_groups):
            t = pf.read_row_group(g, columns=need)
            if stage.source_only:
                t = t.filter(pc.equal(pc.struct_field(t.column("provenance"), "kind"), "source"))
            yield t


def stage_index(out: str, stage: SourceStage) -> list[SourceRow]:
    """The light columns of every source row of the stage, sorted by id."""
    fs, root = resolve(out)
    rows = []
    for t in _stage_batches(fs, root, stage, ["sequence_id", "split", "num_frames", "object_id", "object_category",
                                               "quality", "contacts"]):
        contact = _any_contact(t.column("contacts"))
        accepted = pc.struct_field(t.column("quality"), "accepted").to_pylist()
        for i, (sid, split, nf, oid, cat) in enumerate(zip(*(t.column(c).to_pylist() for c in (
                "sequence_id", "split", "num_frames", "object_id", "object_category")))):
            rows.append(SourceRow(sid, split, int(nf), oid, cat, bool(accepted[i]), contact[i]))
    return sorted(rows, key=lambda r: r.sequence_id)


def _any_contact(column) -> list[bool]:
    """Per row of a ``contacts`` column: whether any (frame, joint) is in contact."""
    return [r is not None and bool(r.any()) for r in to_frames(column, 52)]


_OPEN = threading.local()  # a ParquetFile reads through one position: each thread keeps its own
OPEN_SHARDS = 8  # verified shards kept open per thread (the tasks a worker runs in turn share them)
OPEN_CACHE_BYTES = 16 * 1024 * 1024  # of a shard on a store: the verified segments kept (a few row groups)


def _open(fs, root: str, entry: FileEntry) -> pq.ParquetFile:
    """A verified shard (:func:`pipeline.shards.reader.open_shard`), kept open for later reads."""
    cache = getattr(_OPEN, "files", None)
    if cache is None:
        cache = _OPEN.files = OrderedDict()
    key = (fs.type_name, root, entry)
    if key not in cache:
        cache[key] = open_shard(fs, root, entry, cache_bytes=OPEN_CACHE_BYTES)
        while len(cache) > OPEN_SHARDS:
            cache.popitem(last=False)
    cache.move_to_end(key)
    return cache[key]


_OBJECTS: dict[tuple, dict[str, PreparedObject]] = {}


def stage_objects(out: str, stage: SourceStage) -> dict[str, PreparedObject]:
    """The stage's prepared objects by id (cached per process and stage)."""
    fs, root = resolve(out)
    key = (root, stage.key, tuple(e.sha256 for e in stage.objects))
    if key not in _OBJECTS:
        tables = [read_shard(fs, root, e) for e in stage.objects]
        table = pa.concat_tables(tables) if tables else OBJECT_SCHEMA.empty_table()
        _OBJECTS.clear()
        _OBJECTS[key] = {o.object_id: o for o in objects_from_table(table)}
    return _OBJECTS[key]


def stage_rows(out: str, stage: SourceStage, ids: set[str]) -> dict[str, SequenceRecord]:
    """The stage's source rows of ``ids`` (read by row group: the groups whose id range can hold
    one of them)."""
    fs, root = resolve(out)
    found: dict[str, SequenceRecord] = {}
    for entry in stage.sequences:
        t = rows_by_id(_open(fs, root, entry), ids)
        if stage.source_only:
            t = t.filter(pc.equal(pc.struct_field(t.column("provenance"), "kind"), "source"))
        for r in records_from_table(t):
            found[r.sequence_id] = r
    missing = sorted(ids - found.keys())
    if missing:
        raise DatasetError(STAGING, f"source row {missing[0]} is not in the sources stage {stage.key}")
    return found


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class ModelPlan:
    category: str
    model_id: str
    object_ids: tuple[str, ...]


def plan_models(records: list[SourceRow], objects: dict[str, PreparedObject], config: TrainConfig
                ) -> dict[str, ModelPlan]:
    """One model per category: trained on the category's objects that carry source sequences
    (all of the category's objects when fewer than two do); fewer than two objects: PCA frames."""
    used = {r.object_id for r in records}
    out = {}
    for cat in sorted({o.category for o in objects.values()}):
        ids = sorted(o.object_id for o in objects.values() if o.category == cat)
        train = [i for i in ids if i in used]
        if len(train) < 2:
            train = ids
        mid = model_key(cat, train, config) if len(train) >= 2 else PCA_MODEL
        out[cat] = ModelPlan(cat, mid, tuple(train))
    return out


def model_path(out: str, model_id: str) -> str:
    """The model file's path in the dataset's store."""
    fs, root = resolve(out)
    return join(root, MODELS, f"{model_id}.pt")


def model_exists(out: str, model_id: str) -> bool:
    fs, _ = resolve(out)
    return is_file(fs, model_path(out, model_id))


def ensure_model(out: str, stage: SourceStage, plan: ModelPlan, config: TrainConfig) -> str:
    """Train the planned model unless ``models/<id>.pt`` already exists; returns its id."""
    if plan.model_id == PCA_MODEL:
        return PCA_MODEL
    if model_exists(out, plan.model_id):
        return plan.model_id
    objects = stage_objects(out, stage)
    clouds = [cloud_of(objects[i]) for i in plan.object_ids]
    ck = train_canonicaliser(clouds, config)
    if ck.model_id != plan.model_id:
        raise RuntimeError(f"model id {ck.model_id} differs from the planned {plan.model_id}: "
                           "did the code change during the build?")
    fs, _ = resolve(out)
    atomic_write(fs, model_path(out, plan.model_id), ck.to_bytes())
    return plan.model_id


_MODELS: dict[str, Checkpoint] = {}


def load_model(out: str, model_id: str):
    """The model of ``models/<id>.pt`` in ``out`` (cached per process and file), or None for PCA."""
    if model_id == PCA_MODEL:
        return None
    path = model_path(out, model_id)
    if path not in _MODELS:
        fs, _ = resolve(out)
        _MODELS[path] = Checkpoint.from_bytes(read_bytes(fs, path), path)
    return _MODELS[path].model


def model_sha256(out: str, model_id: str) -> str:
    fs, _ = resolve(out)
    return hashlib.sha256(read_bytes(fs, model_path(out, model_id))).hexdigest()


# --------------------------------------------------------------------------- the previous build


def previous_build(out: str) -> tuple[Dataset | None, str]:
    """The committed dataset at ``out`` that a build may reuse, and a note when one is there but
    cannot be reused (read as no previous build: everything is recomputed, the models on disk
    are still used). Raises DatasetError for a lock of a newer format version."""
    refuse_newer_format(out)
    fs, root = resolve(out)
    if fs.get_file_info(f"{root}/{LOCK_FILE}").type != pafs.FileType.File:
        return None, ""
    try:
        ds = Dataset.open(out)
    except (DatasetError, OSError) as exc:
        return None, f"previous dataset not reusable ({exc}): every item is computed"
    if ds.lock.format_version < FORMAT_VERSION:
        return None, (f"previous dataset of format version {ds.lock.format_version} (this code writes "
                      f"{FORMAT_VERSION}: its rows lack measures): every item is computed")
    damaged = verify_files(fs, root, ds.lock.files)  # sizes; on a store its checksums too
    if damaged:
        return None, (f"previous dataset damaged ({len(damaged)} of {len(ds.lock.files)} shards missing, "
                      f"truncated or changed; {damaged[0]} first): every item is computed")
    return ds, ""


# --------------------------------------------------------------------------- items


@dataclass(frozen=True)
class Item:
    """A planned (source sequence, target object) pair."""

    key: str
    source_id: str
    target_id: str
    category: str
    source_model: str
    target_model: str
    frames: int = 0  # the source sequence's frames (which items batch together); not part of the key


def _rank(seed: int, sequence_id: str, obj: PreparedObject) -> str:
    return hashlib.sha256(f"{seed}\0{sequence_id}\0{obj.category}\0{obj.name}".encode()).hexdigest()


def augmentable(rec: SourceRow) -> bool:
    """Whether a source sequence can be retargeted: it has a contact to carry over (a sequence
    whose hands never come near the object has nothing for the new object to preserve; it stays
    in the dataset as a source row, counted as ``sources_without_contact``)."""
    return rec.has_contact


def sources_without_contact(records: list[SourceRow]) -> int:
    """Accepted source rows that :func:`augmentable` leaves out."""
    return sum(1 for r in records if r.accepted and not augmentable(r))


def object_size(obj: PreparedObject) -> float:
    """An object's size: the diagonal of its mesh's bounding box, metres."""
    return float(np.linalg.norm(np.ptp(np.asarray(obj.vertices, dtype=np.float64), axis=0)))


def plan_items(recipe: Recipe, settings: Settings, records: list[SourceRow],
               objects: dict[str, PreparedObject], models: dict[str, ModelPlan]) -> list[Item]:
    """Every work item of the recipe, sorted by key."""
    held = held_out_objects(recipe.split, {i: (o.name, o.category) for i, o in objects.items()}, recipe.seed)
    # the batch size is left out: it changes how fast items are made, not what they are
    rt = {k: v for k, v in asdict(settings.retarget).items() if k != "batch_size"}
    common = _sha([rt, asdict(settings.quality), code_version()])
    items = []
    sizes = {oid: object_size(o) for oid, o in objects.items()}
    for rec in records:
        if not rec.accepted or recipe.targets_per_sequence == 0 or not augmentable(rec):
            continue
        cats = recipe.category_map.get(rec.object_category, (rec.object_category,))
        lo, hi = recipe.size_range(rec.object_category)
        pool = [o for o in objects.values() if o.category in cats and o.object_id != rec.object_id
                and (rec.split == "test" or o.object_id not in held) and o.category in models
                and lo <= sizes[o.object_id] / sizes[rec.object_id] <= hi]
        pool.sort(key=lambda o: _rank(recipe.seed, rec.sequence_id, o))
        for tgt in pool[: recipe.targets_per_sequence]:
            sm, tm = models[rec.object_category].model_id, models[tgt.category].model_id
            key = _sha([rec.sequence_id, rec.split, tgt.object_id, sm, tm, common])[:32]
            items.append(Item(key, rec.sequence_id, tgt.object_id, rec.object_category, sm, tm, rec.num_frames))
    return sorted(items, key=lambda i: i.key)


def item_file(out: str, key: str) -> str:
    """The staged item's path in the dataset's store."""
    _, root = resolve(out)
    return join(root, STAGING, "items", f"{key}.parquet")


def staged_items(out: str) -> set[str]:
    """Keys of the items staged at ``out`` (one listing)."""
    fs, root = resolve(out)
    return {n[: -len(".parquet")] for n in list_files(fs, join(root, STAGING, "items")) if n.endswith(".parquet")}


def run_items(out: str, stage: SourceStage, items: list[Item], settings: Settings) -> list[dict]:
    """Retarget ``items`` (skipping those already staged); each result row goes to its staging
    file as soon as it is done. Returns small summaries: key, accepted, reason, seconds.

    Rows carry no recipe hash (``provenance.recipe_hash`` is null): one row serves every recipe
    that plans the same item, and the lock names the recipe."""
    from .torch_threads import torch_threads

    with torch_threads(settings.retarget.threads):  # correspondence inference included
        return _run_items(out, stage, items, settings)


def _run_items(out: str, stage: SourceStage, items: list[Item], settings: Settings) -> list[dict]:
    fs, _ = resolve(out)
    staged = staged_items(out)
    rows: dict[str, dict] = {it.key: {"key": it.key, "staged": True} for it in items if it.key in staged}
    todo = [it for it in items if it.key not in staged]
    if not todo:
        return [rows[it.key] for it in items]
    objects = stage_objects(out, stage)
    by_id = stage_rows(out, stage, {it.source_id for it in todo})
    work = []
    for it in todo:
        rec, tgt = by_id[it.source_id], objects[it.target_id]
        src = objects[rec.object_id]
        work.append(pair_item(rec, src, tgt, load_model(out, it.source_model), load_model(out, it.target_model),
                              it.source_model, key=it.key))

    def keep(i: int, res) -> None:  # each result staged as soon as its batch is done
        buf = io.BytesIO()
        pq.write_table(sequences_table([res.record]), buf)
        atomic_write(fs, item_file(out, todo[i].key), buf.getvalue())
        rows[todo[i].key] = {"key": todo[i].key, "accepted": res.accepted,
                             "reason": res.record.quality.reject_reason, "seconds": round(res.seconds, 3)}

    # batching leaves results as they are with one torch thread per optimisation (tested); with
    # more, torch may split a reduction by the batch's size, so each pair is solved alone
    config = settings.retarget if settings.retarget.threads == 1 else replace(settings.retarget, batch_size=1)
    retarget(work, config, settings.quality, None, {}, on_result=keep)
    return [rows[it.key] for it in items]


# --------------------------------------------------------------------------- plan summary and commit


@dataclass
class BuildPlan:
    items: list[Item]
    reuse: list[Item] = field(default_factory=list)  # done in the previous build, same key
    resume: list[Item] = field(default_factory=list)  # staged by an interrupted build
    compute: list[Item] = field(default_factory=list)
    remove: list[ItemEntry] = field(default_factory=list)  # previous items no longer planned


def classify(out: str, items: list[Item], previous: Dataset | None) -> BuildPlan:
    prev = {e.key: e for e in previous.lock.items if e.kind == "augmented"} if previous else {}
    plan = BuildPlan(items)
    keys = {i.key for i in items}
    staged = staged_items(out)
    for it in items:
        if it.key in prev:
            plan.reuse.append(it)
        elif it.key in staged:
            plan.resume.append(it)
        else:
            plan.compute.append(it)
    plan.remove = [e for k, e in sorted(prev.items()) if k not in keys]
    return plan


def recompute_if_retrained_differs(out: str, plan: BuildPlan, previous: Dataset | None,
                                   retrained: list[str]) -> list[Item]:
    """Reused items made with a model that was retrained in this build (its file was gone) and
    came out with other bytes than the previous build's (training on another machine, another
    torch): they move from ``plan.reuse`` to ``plan.compute``, so no row is attributed to a model
    that did not make it. Returns the moved items."""
    if previous is None or not retrained:
        return []
    before = {e.id: e.content_hash for e in previous.lock.inputs if e.kind == "model"}
    changed = {m for m in retrained if m in before and model_sha256(out, m) != before[m]}
    moved = [i for i in plan.reuse if i.source_model in changed or i.target_model in changed]
    if moved:
        plan.reuse = [i for i in plan.reuse if i not in moved]
        plan.compute = sorted(plan.compute + moved, key=lambda i: i.key)
    return moved


def unchanged(recipe: Recipe, previous: Dataset | None, stage: SourceStage, plan: BuildPlan,
              trained: list) -> bool:
    """Whether the build would write the previous dataset again, byte for byte: the same recipe,
    code and sources, every item reused and none removed, no model retrained, and every file
    of the previous lock still there as listed: its size and sha256 (read back on a local disk; on
    a store, the store's checksum, or read back where it keeps none)."""
    if previous is None or plan.compute or plan.resume or plan.remove or trained:
        return False
    lock = previous.lock
    if (lock.recipe_name, lock.recipe_hash, lock.code_version, lock.stages.get("sources")) != \
            (recipe.name, recipe.content_hash(), code_version(), stage.key) or previous.warnings:
        return False
    return not verify_files(previous.fs, previous.root, lock.files, full=is_local(previous.fs))


def retarget_tasks(items: list[Item], per_task: int) -> list[list[Item]]:
    """The retargeting stage's tasks: items grouped by frame bucket (the items one optimisation
    can batch, :func:`pipeline.retarget.optimise.padded_frames`), each bucket's run (sorted by
    key) cut into tasks of at most ``per_task`` items, the longest buckets first (their tasks
    take longest)."""
    from .retarget.optimise import padded_frames

    buckets: dict[int, list[Item]] = {}
    for it in sorted(items, key=lambda i: i.key):
        buckets.setdefault(padded_frames(it.frames), []).append(it)
    return [run[k:k + per_task] for _, run in sorted(buckets.items(), reverse=True)
            for k in range(0, len(run), per_task)]


def partition(items: list, chunks: int) -> list[list]:
    """Split a list (in its order) into at most ``chunks`` contiguous runs of near-equal size."""
    chunks = max(1, min(chunks, len(items)))
    bounds = np.linspace(0, len(items), chunks + 1).round().astype(int)
    return [items[a:b] for a, b in zip(bounds[:-1], bounds[1:]) if b > a]


@dataclass
class PendingBuild:
    """A build whose shards are written but whose lock is not committed yet."""

    lock: Lock
    counts: dict
    stats: Stats


def _rows_of(fs, root: str, entries, keep) -> Iterator[tuple[str, pa.Table]]:
    """(sequence id, one-row table) of each row of ``entries`` in order that ``keep(table)`` (a
    boolean mask of a row group) selects, a verified row group at a time."""
    for entry in entries:
        pf = _open(fs, root, entry)
        for g in range(pf.metadata.num_row_groups):
            t = pf.read_row_group(g)
            if keep is not None:
                t = t.filter(keep(t))
            t = t.select(SEQUENCE_SCHEMA.names).cast(SEQUENCE_SCHEMA)
            for i, sid in enumerate(t.column("sequence_id").to_pylist()):
                yield sid, t.slice(i, 1)


def _staged_rows(out: str, items: list[Item]) -> Iterator[tuple[str, pa.Table]]:
    fs, _ = resolve(out)
    for aug, it in sorted((_aug_id_from_key(it.key), it) for it in items):
        t = pq.read_table(io.BytesIO(read_bytes(fs, item_file(out, it.key))))
        yield aug, t.select(SEQUENCE_SCHEMA.names).cast(SEQUENCE_SCHEMA)


def merged_rows(out: str, stage: SourceStage, plan: BuildPlan, previous: Dataset | None
                ) -> Iterator[tuple[str, pa.Table]]:
    """Every row of the build in id order: the stage's source rows, the reused items' rows of the
    previous dataset and the staged items, merged from those sorted streams."""
    fs, root = resolve(out)
    reused = pa.array(sorted({_aug_id_from_key(it.key) for it in plan.reuse}), pa.string())

    def kind_is_source(t):
        return pc.equal(pc.struct_field(t.column("provenance"), "kind"), "source")

    def is_reused(t):
        return pc.is_in(t.column("sequence_id"), reused)

    streams = []
    if stage.source_only:  # the previous shards: one sorted stream of its sources and reused rows
        streams.append(_rows_of(fs, root, stage.sequences, lambda t: pc.or_(kind_is_source(t), is_reused(t))))
    else:
        streams += [_rows_of(fs, root, [e], None) for e in stage.sequences]
        if len(reused):
            if previous is None:
                raise DatasetError(LOCK_FILE, f"the dataset at {out} whose rows this build reuses can no longer be "
                                              "read (changed or damaged during the build); run the build again")
            streams.append(_rows_of(previous.fs, previous.root, previous.files("sequences"), is_reused))
    streams.append(_staged_rows(out, plan.resume + plan.compute))
    return heapq.merge(*streams, key=lambda row: row[0])


def write_build(recipe: Recipe, out: str, stage: SourceStage, plan: BuildPlan, models: dict[str, ModelPlan],
                previous: Dataset | None) -> PendingBuild:
    """Write every row to content-addressed shards and make the lock, info counts and stats of
    the build, without committing them: the previous dataset stays the committed one until
    :func:`commit_pending` (after the report's checks). Rows stream from :func:`merged_rows` to
    the shard writer a row group at a time; nothing holds them all."""
    fs, root = resolve(out)
    settings = ParquetSettings(row_group_rows=recipe.shards.row_group_rows)
    objs = sorted(stage_objects(out, stage).values(), key=lambda o: o.object_id)
    writers = [ShardWriter(fs, root, "objects", OBJECT_SCHEMA, recipe.shards.target_bytes, settings),
               ShardWriter(fs, root, "sequences", SEQUENCE_SCHEMA, recipe.shards.target_bytes, settings)]
    key_of = {_aug_id_from_key(it.key): it.key for it in plan.items}
    tally = RowTally(accepted_only=True)
    items: list[ItemEntry] = []
    try:
        writers[0].write(objects_table(objs))
        files = writers[0].close()
        batch: list[pa.Table] = []

        def flush() -> None:
            t = pa.concat_tables(batch)
            writers[1].write(t)
            recs = records_from_table(t)
            tally.add(recs)
            items.extend(ItemEntry(key_of.get(r.sequence_id, r.sequence_id), r.provenance.kind, r.sequence_id,
                                   r.object_id, bool(r.quality.accepted), r.quality.reject_reason or "") for r in recs)
            batch.clear()

        for _, row in merged_rows(out, stage, plan, previous):
            batch.append(row)
            if len(batch) == settings.row_group_rows:
                flush()
        if batch:
            flush()
        files += writers[1].close()
    except BaseException:
        for w in writers:  # what this build created (a file there before, with the same bytes, stays)
            w.abort()
            for path in w.created:
                delete_file(fs, join(root, path))
        raise
    model_inputs = []
    used = {it.source_model for it in plan.items} | {it.target_model for it in plan.items}
    for m in sorted(models.values(), key=lambda m: m.category):
        # a model no item uses was never trained (a category without source sequences, or every
        # source rejected): it is not an input of this build
        if m.model_id != PCA_MODEL and m.model_id in used:
            model_inputs.append(InputEntry("model", m.model_id, model_sha256(out, m.model_id),
                                           f"{MODELS}/{m.model_id}.pt ({m.category})"))
    lock = Lock(
        recipe_name=recipe.name, recipe_hash=recipe.content_hash(), code_version=code_version(),
        schema_hashes={"sequences": schema_hash(SEQUENCE_SCHEMA), "objects": schema_hash(OBJECT_SCHEMA)},
        files=tuple(files), inputs=tuple(sorted(list(stage.inputs) + model_inputs, key=lambda e: (e.kind, e.id))),
        items=tuple(items), rejected_inputs=tuple(sorted(stage.rejected, key=lambda r: (r.origin, r.reason))),
        stages={"sources": stage.key},
    )
    counts = tally.counts(objs, files, list(stage.rejected))
    counts["augmented_accepted"] = tally.augmented_accepted
    counts["augmented_rejected"] = tally.augmented_rejected
    counts["sources_without_contact"] = tally.sources_without_contact
    return PendingBuild(lock, counts, Stats("", tally.features))


def commit_pending(out: str, pending: PendingBuild, lease=None) -> None:
    """Commit a written build (lock, info, stats; the report read every file back, and ``lease``
    is renewed first) and remove what its lock does not list."""
    fs, root = resolve(out)
    commit(fs, root, pending.lock, pending.counts, pending.stats, verified=True, lease=lease)
    if lease is None or lease.still_ours():  # the staging area may be another build's by now
        _clean(out, pending.lock)


def abandon_pending(out: str, pending: PendingBuild, lease=None) -> list[str]:
    """Drop a written build that will not be committed (its data files the committed lock does
    not list, damaged or not; nothing when that lock cannot be read, or when ``lease`` was lost).
    The staging area stays, so a rerun reuses the retargeted items."""
    fs, root = resolve(out)
    return discard_written(fs, root, pending.lock, out, lease)


def _aug_id_from_key(key: str) -> str:
    """The row id of an item (as :func:`pipeline.retarget.pairs.augmented_id` derives it)."""
    return "aug-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def _clean(out: str, lock: Lock) -> None:
    """After a commit: drop the staging area and models the lock does not list."""
    fs, root = resolve(out)
    delete_tree(fs, join(root, STAGING))
    keep = {e.id for e in lock.inputs if e.kind == "model"}
    for name in list_files(fs, join(root, MODELS)):
        if name.endswith(".pt") and name[:-3] not in keep:
            delete_file(fs, join(root, MODELS, name))
