"""Augmentation builds (DESIGN §5): the stages between a recipe and a committed augmented dataset,
as plain functions the flows wire together.

Stages and their keys (a key hashes contents, settings and the code version; never paths or
times):

- **sources**: read the recipe's sources and object libraries into source rows and prepared
  objects (:mod:`pipeline.ingest`). Key: the source and library specs, the digests of every file
  under their paths, split, seed, code version. Written once to ``.staging/sources-<key>/``.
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
- **write**: every row (sources, reused items from the previous dataset, new items) sorted by id,
  written to content-addressed shards; the lock, info counts and stats made but not committed.
- **report** (:mod:`pipeline.report`): checks on the written shards.
- **commit**: the lock (the commit point), info and stats -- unless a fail-level check failed, in
  which case the written shards are dropped and the staged items kept.

Items are retargeted in batches of pairs of one frame bucket (:func:`retarget_tasks`,
:func:`pipeline.retarget.optimise.padded_frames`): a result is the same bits in any such batch, so
it depends only on its own inputs and an incremental build equals a from-scratch build byte for
byte.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.arrow import FORMAT_VERSION, OBJECT_SCHEMA, SEQUENCE_SCHEMA, schema_hash
from schemas.errors import DatasetError, RecipeError
from schemas.manifest import LOCK_FILE, InputEntry, ItemEntry, Lock, RejectedInput, Stats
from schemas.recipe import QualitySpec, Recipe

from .correspondence.clouds import cloud_of
from .correspondence.train import Checkpoint, TrainConfig, model_key, train_canonicaliser, train_config_from_dict
from .ingest import Mapper, dataset_counts, feature_stats, run_jobs, source_records
from .objects import PreparedObject
from .records import SequenceRecord, objects_from_table, objects_table, records_from_table, sequences_table
from .retarget import RetargetConfig, RetargetItem, correspondence_for, retarget
from .retarget.config import ConfigError
from .shards.dataset import Dataset, commit, committed_lock, discard_written, refuse_newer_format
from .shards.files import atomic_write, resolve
from .shards.writer import ParquetSettings, write_table_shards
from .splits import held_out_objects
from .synthetic.shapes import CATEGORIES
from .version import code_version

STAGING = ".staging"
MODELS = "models"
PCA_MODEL = "pca"  # a category with fewer than 2 objects to train on: sign-fixed PCA frames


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
    cats: set[str] = set()
    for spec in recipe.objects:
        if spec.kind == "synthetic":
            cats.update(spec.categories or CATEGORIES)
        elif spec.path is not None and spec.path.is_dir():
            cats.update(p.parent.name for p in spec.path.rglob("*") if p.is_file() and p.parent != spec.path)
            if spec.category_map is not None:
                import yaml

                cats.update(str(v) for v in (yaml.safe_load(spec.category_map.read_text()) or {}).values())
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


def _digest_tree(path: Path) -> str:
    h = hashlib.sha256()
    files = [path] if path.is_file() else sorted(p for p in path.rglob("*") if p.is_file())
    for f in files:
        h.update(str(f.relative_to(path.parent if path.is_file() else path)).encode() + b"\0")
        with open(f, "rb") as fh:
            for block in iter(lambda: fh.read(1 << 20), b""):
                h.update(block)
    return h.hexdigest()


def source_stage_key(recipe: Recipe) -> str:
    """Key of the sources stage: the source and library specs with every path replaced by the
    digest of the files under it, the split, the seed and the code version."""
    def spec(s) -> dict:
        d = {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(s).items()}
        for attr in ("path", "mesh_dir", "smplh_dir", "category_map"):
            p = getattr(s, attr, None)
            if p is not None:
                d[attr] = _digest_tree(Path(p)) if Path(p).exists() else "missing"
        return d

    content = recipe.content()
    return _sha([[spec(s) for s in recipe.sources], [spec(o) for o in recipe.objects], content["split"],
                 content["seed"], code_version()])[:16]


@dataclass
class SourceStage:
    """What the sources stage produced, as files in a staging folder."""

    key: str
    folder: str
    inputs: list[InputEntry]
    rejected: list[RejectedInput]
    repairs: list[str]


def build_sources(recipe: Recipe, out: str, previous: Dataset | None, progress=None,
                  mapper: Mapper = run_jobs) -> SourceStage:
    """Run (or reuse) the sources stage; its tables land in ``<out>/.staging/sources-<key>/``.
    ``mapper`` runs its per-object and per-sequence jobs (:func:`pipeline.ingest.source_records`)."""
    key = source_stage_key(recipe)
    folder = Path(out) / STAGING / f"sources-{key}"
    meta = folder / "meta.json"
    say = progress or (lambda m: None)
    if meta.is_file():
        raw = json.loads(meta.read_text())
        say("sources: resumed from staging")
        return SourceStage(key, str(folder), [InputEntry(**e) for e in raw["inputs"]],
                           [RejectedInput(**e) for e in raw["rejected"]], raw["repairs"])
    folder.mkdir(parents=True, exist_ok=True)
    if previous is not None and previous.lock.stages.get("sources") == key:
        objects = previous.read("objects")
        seqs = previous.read("sequences")
        seqs = seqs.filter(pc.equal(pc.struct_field(seqs.column("provenance"), "kind"), "source"))
        inputs = [e for e in previous.lock.inputs if e.kind in ("object", "sequence")]
        rejected, repairs = list(previous.lock.rejected_inputs), []
        say(f"sources: reused {seqs.num_rows} sequences and {objects.num_rows} objects from the previous build")
    else:
        rejected, repairs = [], []
        # rows carry no recipe hash: a recipe change that leaves the sources alone must not change them
        lib, records, inputs = source_records(recipe, rejected, repairs, None, mapper=mapper)
        objects = objects_table(sorted(lib.objects.values(), key=lambda o: o.object_id))
        seqs = sequences_table(sorted(records, key=lambda r: r.sequence_id))
        say(f"sources: {seqs.num_rows} sequences, {objects.num_rows} objects, {len(rejected)} inputs rejected")
    pq.write_table(objects, folder / "objects.parquet")
    pq.write_table(seqs, folder / "sequences.parquet")
    atomic_write(pafs.LocalFileSystem(), str(meta),
                 json.dumps({"inputs": [asdict(e) for e in inputs], "rejected": [asdict(r) for r in rejected],
                             "repairs": repairs}, sort_keys=True).encode())
    return SourceStage(key, str(folder), inputs, rejected, repairs)


_CACHE: dict[str, tuple[list[SequenceRecord], dict[str, PreparedObject]]] = {}


def load_stage(folder: str) -> tuple[list[SequenceRecord], dict[str, PreparedObject]]:
    """Source rows and objects of a staged sources stage (cached per process)."""
    if folder not in _CACHE:
        objs = {o.object_id: o for o in objects_from_table(pq.read_table(Path(folder) / "objects.parquet"))}
        _CACHE.clear()
        _CACHE[folder] = (records_from_table(pq.read_table(Path(folder) / "sequences.parquet")), objs)
    return _CACHE[folder]


# --------------------------------------------------------------------------- models


@dataclass(frozen=True)
class ModelPlan:
    category: str
    model_id: str
    object_ids: tuple[str, ...]


def plan_models(records: list[SequenceRecord], objects: dict[str, PreparedObject], config: TrainConfig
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


def model_path(out: str, model_id: str) -> Path:
    return Path(out) / MODELS / f"{model_id}.pt"


def ensure_model(out: str, stage_folder: str, plan: ModelPlan, config: TrainConfig) -> str:
    """Train the planned model unless ``models/<id>.pt`` already exists; returns its id."""
    if plan.model_id == PCA_MODEL:
        return PCA_MODEL
    path = model_path(out, plan.model_id)
    if path.is_file():
        return plan.model_id
    _, objects = load_stage(stage_folder)
    clouds = [cloud_of(objects[i]) for i in plan.object_ids]
    ck = train_canonicaliser(clouds, config)
    if ck.model_id != plan.model_id:
        raise RuntimeError(f"model id {ck.model_id} differs from the planned {plan.model_id}: "
                           "did the code change during the build?")
    ck.save(path)
    return plan.model_id


_MODELS: dict[str, Checkpoint] = {}


def load_model(out: str, model_id: str):
    """The model of ``models/<id>.pt`` in ``out`` (cached per process and file), or None for PCA."""
    if model_id == PCA_MODEL:
        return None
    path = str(model_path(out, model_id))
    if path not in _MODELS:
        _MODELS[path] = Checkpoint.load(path)
    return _MODELS[path].model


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
    damaged = [f.path for f in ds.lock.files if fs.get_file_info(f"{root}/{f.path}").size != f.bytes]
    if damaged:
        return None, (f"previous dataset damaged ({len(damaged)} of {len(ds.lock.files)} shards missing or "
                      f"truncated, {damaged[0]} first): every item is computed")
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


def augmentable(rec: SequenceRecord) -> bool:
    """Whether a source sequence can be retargeted: it has a contact to carry over (a sequence
    whose hands never come near the object has nothing for the new object to preserve; it stays
    in the dataset as a source row, counted as ``sources_without_contact``)."""
    return bool(np.asarray(rec.contacts).any())


def sources_without_contact(records: list[SequenceRecord]) -> int:
    """Accepted source rows that :func:`augmentable` leaves out."""
    return sum(1 for r in records if r.provenance.kind == "source" and r.quality.accepted and not augmentable(r))


def object_size(obj: PreparedObject) -> float:
    """An object's size: the diagonal of its mesh's bounding box, metres."""
    return float(np.linalg.norm(np.ptp(np.asarray(obj.vertices, dtype=np.float64), axis=0)))


def plan_items(recipe: Recipe, settings: Settings, records: list[SequenceRecord],
               objects: dict[str, PreparedObject], models: dict[str, ModelPlan]) -> list[Item]:
    """Every work item of the recipe, sorted by key."""
    held = held_out_objects(recipe.split, {i: (o.name, o.category) for i, o in objects.items()}, recipe.seed)
    # the batch size is left out: it changes how fast items are made, not what they are
    rt = {k: v for k, v in asdict(settings.retarget).items() if k != "batch_size"}
    common = _sha([rt, asdict(settings.quality), code_version()])
    items = []
    sizes = {oid: object_size(o) for oid, o in objects.items()}
    for rec in records:
        if not rec.quality.accepted or recipe.targets_per_sequence == 0 or not augmentable(rec):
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


def item_file(out: str, key: str) -> Path:
    return Path(out) / STAGING / "items" / f"{key}.parquet"


def run_items(out: str, stage_folder: str, items: list[Item], settings: Settings) -> list[dict]:
    """Retarget ``items`` (skipping those already staged); each result row goes to its staging
    file as soon as it is done. Returns small summaries: key, accepted, reason, seconds.

    Rows carry no recipe hash (``provenance.recipe_hash`` is null): one row serves every recipe
    that plans the same item, and the lock names the recipe."""
    from .torch_threads import torch_threads

    with torch_threads(settings.retarget.threads):  # correspondence inference included
        return _run_items(out, stage_folder, items, settings)


def _run_items(out: str, stage_folder: str, items: list[Item], settings: Settings) -> list[dict]:
    records, objects = load_stage(stage_folder)
    by_id = {r.sequence_id: r for r in records}
    rows: dict[str, dict] = {}
    todo: list[Item] = []
    for it in items:
        if item_file(out, it.key).is_file():
            rows[it.key] = {"key": it.key, "staged": True}
        else:
            todo.append(it)
    work = []
    for it in todo:
        rec, tgt = by_id[it.source_id], objects[it.target_id]
        src = objects[rec.object_id]
        corr = correspondence_for(load_model(out, it.source_model), load_model(out, it.target_model), src, tgt)
        work.append(RetargetItem(rec, src, tgt, corr, it.source_model, key=it.key))

    def keep(i: int, res) -> None:  # each result staged as soon as its batch is done
        path = item_file(out, todo[i].key)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".tmp")
        pq.write_table(sequences_table([res.record]), tmp)
        os.replace(tmp, path)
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
    for it in items:
        if it.key in prev:
            plan.reuse.append(it)
        elif item_file(out, it.key).is_file():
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
    changed = {m for m in retrained if m in before
               and hashlib.sha256(model_path(out, m).read_bytes()).hexdigest() != before[m]}
    moved = [i for i in plan.reuse if i.source_model in changed or i.target_model in changed]
    if moved:
        plan.reuse = [i for i in plan.reuse if i not in moved]
        plan.compute = sorted(plan.compute + moved, key=lambda i: i.key)
    return moved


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


def partition(items: list[Item], chunks: int) -> list[list[Item]]:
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


def write_build(recipe: Recipe, out: str, stage: SourceStage, plan: BuildPlan, models: dict[str, ModelPlan],
                previous: Dataset | None) -> PendingBuild:
    """Write every row to content-addressed shards and make the lock, info counts and stats of
    the build, without committing them: the previous dataset stays the committed one until
    :func:`commit_pending` (after the report's checks)."""
    fs, root = resolve(out)
    objects = pq.read_table(Path(stage.folder) / "objects.parquet")
    sources = pq.read_table(Path(stage.folder) / "sequences.parquet")
    parts = [sources]
    if plan.reuse:
        prev = previous.read("sequences")
        aug_ids = {_aug_id_from_key(it.key) for it in plan.reuse}
        parts.append(prev.filter(pc.is_in(prev.column("sequence_id"), pa.array(sorted(aug_ids)))))
    for it in plan.resume + plan.compute:
        parts.append(pq.read_table(item_file(out, it.key)))
    seqs = pa.concat_tables([p.select(SEQUENCE_SCHEMA.names).cast(SEQUENCE_SCHEMA) for p in parts])
    seqs = seqs.take(pc.sort_indices(seqs, [("sequence_id", "ascending")]))
    files = write_table_shards(fs, root, [("objects", OBJECT_SCHEMA, objects), ("sequences", SEQUENCE_SCHEMA, seqs)],
                               recipe.shards.target_bytes, ParquetSettings(row_group_rows=recipe.shards.row_group_rows))
    ids = seqs.column("sequence_id").to_pylist()
    kinds = pc.struct_field(seqs.column("provenance"), "kind").to_pylist()
    accepted = pc.struct_field(seqs.column("quality"), "accepted").to_pylist()
    reasons = pc.struct_field(seqs.column("quality"), "reject_reason").to_pylist()
    oids = seqs.column("object_id").to_pylist()
    key_of = {_aug_id_from_key(it.key): it.key for it in plan.items}
    items = tuple(ItemEntry(key_of.get(sid, sid), kind, sid, oid, bool(acc), reason or "")
                  for sid, kind, oid, acc, reason in zip(ids, kinds, oids, accepted, reasons))
    model_inputs = []
    used = {it.source_model for it in plan.items} | {it.target_model for it in plan.items}
    for m in sorted(models.values(), key=lambda m: m.category):
        # a model no item uses was never trained (a category without source sequences, or every
        # source rejected): it is not an input of this build
        if m.model_id != PCA_MODEL and m.model_id in used:
            data = model_path(out, m.model_id).read_bytes()
            model_inputs.append(InputEntry("model", m.model_id, hashlib.sha256(data).hexdigest(),
                                           f"{MODELS}/{m.model_id}.pt ({m.category})"))
    lock = Lock(
        recipe_name=recipe.name, recipe_hash=recipe.content_hash(), code_version=code_version(),
        schema_hashes={"sequences": schema_hash(SEQUENCE_SCHEMA), "objects": schema_hash(OBJECT_SCHEMA)},
        files=tuple(files), inputs=tuple(sorted(stage.inputs + model_inputs, key=lambda e: (e.kind, e.id))),
        items=items, rejected_inputs=tuple(sorted(stage.rejected, key=lambda r: (r.origin, r.reason))),
        stages={"sources": stage.key},
    )
    records = records_from_table(seqs)
    objs = objects_from_table(objects)
    counts = dataset_counts(records, objs, files, stage.rejected)
    counts["augmented_accepted"] = sum(r.quality.accepted for r in records if r.provenance.kind == "augmented")
    counts["augmented_rejected"] = sum(not r.quality.accepted for r in records if r.provenance.kind == "augmented")
    counts["sources_without_contact"] = sources_without_contact(records)
    return PendingBuild(lock, counts, Stats("", feature_stats([r for r in records if r.quality.accepted])))


def commit_pending(out: str, pending: PendingBuild) -> None:
    """Commit a written build (lock, info, stats) and remove what its lock does not list."""
    fs, root = resolve(out)
    commit(fs, root, pending.lock, pending.counts, pending.stats)
    _clean(out, pending.lock)


def abandon_pending(out: str, pending: PendingBuild) -> list[str]:
    """Drop a written build that will not be committed (its data files the committed lock does
    not list, damaged or not). The staging area stays, so a rerun reuses the retargeted items."""
    fs, root = resolve(out)
    return discard_written(fs, root, pending.lock, committed_lock(out))


def _aug_id_from_key(key: str) -> str:
    """The row id of an item (as :func:`pipeline.retarget.pairs.augmented_id` derives it)."""
    return "aug-" + hashlib.sha256(key.encode()).hexdigest()[:16]


def _clean(out: str, lock: Lock) -> None:
    """After a commit: drop the staging area and models the lock does not list."""
    shutil.rmtree(Path(out) / STAGING, ignore_errors=True)
    keep = {e.id for e in lock.inputs if e.kind == "model"}
    mdir = Path(out) / MODELS
    if mdir.is_dir():
        for f in mdir.iterdir():
            if f.suffix == ".pt" and f.stem not in keep:
                f.unlink()
