"""Generated samples as a dataset: a trained run, prompts and an object in; a committed dataset of
``kind = generated`` rows out, with the lock, checksums and stats of any build, so ``validate``, the
report, the viewer and the metrics read samples unchanged.

Each row carries its prompt in ``texts``, its contacts and quality metrics measured on the
generated motion exactly as for source rows, and in ``provenance.generation`` (JSON) the
checkpoint (path, sha256, step, weights), the sampler settings, the task, the frame count and the
sample's own seed, so any sample can be made again alone.

Shapes: T frames, 195 frame width, 52 joints.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from light_model.checkpoint import LoadedRun
from light_model.data import body_shape
from light_model.frame import facing_transform, frame_features, frame_parts, transform_frames, untransform_frames
from light_model.sample import Condition, Sampler, SamplerConfig
from light_model.text import TextEncoder
from pipeline import metrics
from pipeline.contacts import MeshQuery, joint_object_distances
from pipeline.objects import PreparedObject
from pipeline.records import Provenance, Quality, SequenceRecord, measured_record, sequence_content_id
from pipeline.rotation import matrix_to_rot6d, rot6d_to_matrix
from pipeline.version import code_version
from schemas.manifest import InputEntry
from schemas.recipe import ShardSpec

GENERATED_SPLIT = "test"  # generated rows are evaluation data, never training data
GENERATED_DATASET = "generated"


def resolve_object(spec: str, dataset: str | None, category: str | None = None) -> tuple[PreparedObject, str]:
    """The object ``spec`` names: a mesh file (prepared as any ingested mesh: SDF, samples, BPS) or
    an object id of ``dataset``. Returns it and its origin. ValueError naming what is wrong."""
    from pipeline.sources.meshes import read_object

    if os.path.isfile(spec):
        obj, reason, _ = read_object(spec, Path(spec).stem, category or "unknown", 1.0)
        if obj is None:
            raise ValueError(f"--object {spec}: the mesh failed preparation ({reason})")
        return obj, spec
    import pyarrow.compute as pc

    from pipeline.records import objects_from_table
    from pipeline.shards.dataset import Dataset

    if dataset is None:
        raise ValueError(f"--object {spec!r}: not a mesh file, and no dataset to look its id up in")
    table = Dataset.open(dataset).read("objects")
    hit = table.filter(pc.equal(table.column("object_id"), spec))
    if hit.num_rows == 0:
        ids = table.column("object_id").to_pylist()
        raise ValueError(f"--object {spec!r}: no such object id in {dataset} ({len(ids)} objects, e.g. {ids[:2]}) "
                         "and no such mesh file")
    return objects_from_table(hit)[0], f"{dataset}#{spec}"


def frames_to_record(frames: np.ndarray, obj: PreparedObject, query: MeshQuery, text: str, fps: float,
                     generation: dict, recipe_hash: str) -> SequenceRecord:
    """A generated row from denormalised frames (T, 195): joints, hand scalars (clipped at 0, they
    are norms), the 6D rotation made a rotation (Gram-Schmidt), translation; contacts and quality
    measured as for a source row."""
    joints, hand_rot, rot6d, t = frame_parts(frames)
    R = rot6d_to_matrix(rot6d.astype(np.float64)).astype(np.float32)
    return parts_to_record(joints, hand_rot, R, t, obj, query, text, fps, generation, recipe_hash)


def parts_to_record(joints: np.ndarray, hand_rot: np.ndarray, R: np.ndarray, t: np.ndarray, obj: PreparedObject,
                    query: MeshQuery, text: str, fps: float, generation: dict, recipe_hash: str) -> SequenceRecord:
    """A generated row from its parts: joints (T, 52, 3), hand scalars (T, 30; clipped at 0),
    object rotations (T, 3, 3) and translations (T, 3); contacts and quality measured as for a
    source row."""
    joints, hand_rot, t = joints.astype(np.float32), np.maximum(hand_rot, 0).astype(np.float32), t.astype(np.float32)
    R = R.astype(np.float32)
    dist = joint_object_distances(query, joints, R, t)
    quality = Quality(metrics.motion_quality(dist, joints, obj.vertices, R, t, fps, obj))
    texts = [text]
    sid = sequence_content_id(joints, R, t, obj.object_id, texts + [json.dumps(generation, sort_keys=True)])
    return measured_record(
        sequence_id=sid, source_sequence_id=sid, dataset=GENERATED_DATASET, split=GENERATED_SPLIT, texts=texts,
        fps=fps, joints=joints, hand_rot=hand_rot, obj_R=R, obj_t=t, obj=obj, distances=dist, quality=quality,
        provenance=Provenance("generated", source_object_id=obj.object_id, recipe_hash=recipe_hash,
                              code_version=code_version(), generation=json.dumps(generation, sort_keys=True)))


def given_tokens(given: str, slices: tuple[tuple[int, int], ...], T: int, N: int) -> torch.Tensor:
    """(N, T, M) bool tokens held clean for ``given``: "object", "human" (body and hand),
    "first:K" or "last:K" (every token of the first / last K frames)."""
    from light_model.sample import known_tokens_for

    if given in ("object", "human"):
        return known_tokens_for(slices, T, N, modalities=("object",) if given == "object" else ("body", "hand"))
    where, _, k = given.partition(":")
    if where not in ("first", "last") or not k.isdigit() or not 0 < int(k) < T:
        raise ValueError(f"--given: expected object, human, first:K or last:K with 0 < K < {T} frames, got {given!r}")
    frames = torch.zeros(N, T, dtype=torch.bool)
    if where == "first":
        frames[:, : int(k)] = True
    else:
        frames[:, T - int(k):] = True
    return known_tokens_for(slices, T, N, frames=frames)


def find_sequence(dataset: str, sequence_id: str) -> SequenceRecord:
    """The row ``sequence_id`` of ``dataset`` (ValueError when there is none)."""
    import pyarrow.compute as pc

    from pipeline.records import records_from_table
    from pipeline.shards.dataset import Dataset

    t = Dataset.open(dataset).read("sequences")
    hit = t.filter(pc.equal(t.column("sequence_id"), sequence_id))
    if hit.num_rows == 0:
        raise ValueError(f"--from-sequence {sequence_id!r}: no such sequence in {dataset}")
    return records_from_table(hit)[0]


@dataclass
class GenerateResult:
    location: str
    samples: int
    seconds: float
    evaluations: int  # network evaluations per sample, summed over the batches
    info: object
    skeleton_fit: str | None = None  # where the skeleton-fitted copy is, when one was asked for


def generate(run: LoadedRun, prompts: list[str], obj: PreparedObject, object_origin: str, num: int,
             out: str | os.PathLike, sampler: SamplerConfig = SamplerConfig(), *, frames: int | None = None,
             seed: int = 0, batch: int = 64, fps: float = 30.0, unconditional: bool = False,
             given: str | None = None, source: SequenceRecord | None = None, fit_body: str | None = None,
             skeleton_fit: str | None = None, say: Callable[[str], None] = lambda message: None) -> GenerateResult:
    """``num`` samples per prompt (or ``num`` unconditional ones) of ``frames`` frames (default: the
    run's window length) with ``obj``, written as a committed dataset at ``out``. Sample i (over
    prompts, then repeats) has seed ``seed + i``. ``given`` ("object", "human", "first:K",
    "last:K") holds that part of the ``source`` sequence clean (controllable generation,
    inpainting); the samples then have the source's length when it is shorter. ``fit_body``: a
    folder of SMPL-H model files; each sample then carries SMPL-H parameters fitted to its joints
    (:func:`fit_bodies`). ``skeleton_fit``: a second location, where the samples are written again
    with their joints held to one skeleton (:func:`skeleton_fit_records`; the source's bone lengths
    with ``source``, else each sample's own median ones). Everything is checked before anything is
    written; ``out`` (and ``skeleton_fit``) must not hold anything yet."""
    import time

    t0 = time.perf_counter()
    if unconditional:
        prompts = [""]
    if not unconditional and (not prompts or any(not isinstance(p, str) or not p.strip() for p in prompts)):
        raise ValueError("--text / --prompts: every prompt must be a non-empty text")
    if not isinstance(num, int) or num < 1:
        raise ValueError(f"--num: must be a positive integer, got {num!r}")
    T = frames or run.config.data.length
    if not isinstance(T, int) or T < 2:
        raise ValueError(f"--frames: must be an integer >= 2, got {T!r}")
    _check_frames(run, T)
    known_x = place = None
    if given is not None:
        if source is None:
            raise ValueError("--given: needs the sequence to take it from (--from-sequence)")
        T = min(T, source.num_frames)
        given_tokens(given, run.model.config.slices, T, 1)  # refuse a bad --given before anything runs
        frames = frame_features(source.joints[:T], source.hand_rot[:T], matrix_to_rot6d(source.obj_R[:T]), source.obj_t[:T])
        place = _placement(run, source.joints[0])  # a canonical model works in the source's canonical frame
        known_x = torch.from_numpy(run.normaliser.normalise(frames if place is None else transform_frames(frames, *place)))
    out = str(out)
    _check_outs(out, skeleton_fit)
    _check_body_dir(fit_body)
    sampler_obj = Sampler(run.model, run.schedule, sampler)  # checks the guidance against the schedule
    enc = _text_encoder(run)
    for i, p in enumerate(prompts):
        n = len(enc.tokenizer(p, truncation=False)["input_ids"]) if p else 0
        if n > enc.max_tokens:
            say(f"warning: prompt {i + 1} has {n} tokens; the encoder takes {enc.max_tokens}, the rest is cut")
    task = "unconditional" if unconditional else "text"
    if given is not None:
        task += f"; given {given} of {source.sequence_id}"
    settings = {**_run_settings(run, sampler), "frames": T, "task": task}
    recipe_hash = hashlib.sha256(json.dumps({**settings, "object": obj.object_id, "seed": seed, "num": num,
                                             "prompts": prompts}, sort_keys=True).encode()).hexdigest()
    jobs = [(p, i * num + r) for i, p in enumerate(prompts) for r in range(num)]
    query = MeshQuery(*obj.solid)
    dev = next(run.model.parameters()).device
    bps = torch.from_numpy(obj.bps.astype(np.float32)).to(dev)
    shape = torch.from_numpy(body_shape(None, None)).to(dev)
    records, evaluations = [], 0
    for s in range(0, len(jobs), batch):
        part = jobs[s:s + batch]
        n = len(part)
        if unconditional:
            text, mask = torch.zeros(n, 1, enc.dim), torch.zeros(n, 1, dtype=torch.bool)
        else:
            text, mask = enc.encode([p for p, _ in part])
        cond = Condition(text.to(dev), mask.to(dev), bps.expand(n, -1), shape.expand(n, -1),
                         torch.ones(n, T, dtype=torch.bool, device=dev))
        if given is not None:
            cond.known = given_tokens(given, run.model.config.slices, T, n).to(dev)
            cond.known_x = known_x.to(dev).expand(n, -1, -1)
        res = sampler_obj.sample(cond, [seed + j for _, j in part])
        evaluations += res.evaluations
        x = run.normaliser.denormalise(res.x0.float().cpu().numpy())
        for (p, j), xi in zip(part, x, strict=True):
            xi = xi if place is None else untransform_frames(xi, *place)  # back where the source is
            records.append(frames_to_record(xi, obj, query, p, fps, {**settings, "seed": seed + j}, recipe_hash))
        say(f"sampled {min(s + batch, len(jobs))}/{len(jobs)}")
    inputs = [InputEntry("object", obj.object_id, obj.object_id, object_origin)]
    lengths = [None if source is None else reference_lengths(source)] * len(records)
    return _write_samples(out, records, [obj], inputs, recipe_hash, fit_body, say, evaluations, t0,
                          skeleton_fit, lengths)


def _placement(run: LoadedRun, joints0: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """For a model trained in canonical frames (``data.frame: canonical``), the transform of the
    pose ``joints0`` (52, 3) to its canonical frame (:func:`light_model.frame.facing_transform`);
    None for a model of world frames."""
    return facing_transform(joints0) if run.config.data.frame == "canonical" else None


def _check_body_dir(model_dir: str | None) -> None:
    if model_dir is not None:
        from pipeline.export.smplh import check_model_dir

        check_model_dir(model_dir, "--fit-body")


def fit_bodies(records: list[SequenceRecord], model_dir: str | None,
               say: Callable[[str], None] = lambda message: None) -> list[SequenceRecord]:
    """The records with SMPL-H parameters fitted to their joints (body_poses (T, 156), body_trans
    (T, 3), betas, gender; pipeline.export.smplh), the fit's joint error (mm) added to each one's
    ``provenance.generation`` as ``body_fit``; unchanged when ``model_dir`` is None. The raw joints
    and their quality metrics stay what the model sampled."""
    if model_dir is None:
        return records
    from dataclasses import replace

    from pipeline.export.smplh import with_body

    out = []
    for i, r in enumerate(records):
        gen = json.loads(r.provenance.generation or "{}")
        try:
            body, fit = with_body(r, model_dir)
            gen["body_fit"] = {"mean_mm": round(fit.mean_error * 1e3, 3), "max_mm": round(fit.max_error * 1e3, 3)}
        except ValueError as exc:  # joints not finite: the row stays joints only, and says why
            body, gen["body_fit"] = r, f"not fitted: {exc}"
        out.append(replace(body, provenance=replace(r.provenance, generation=json.dumps(gen, sort_keys=True))))
        say(f"fitted SMPL-H {i + 1}/{len(records)}")
    return out


def _check_frames(run: LoadedRun, frames: int) -> None:
    window = run.config.data.length
    if frames > window:
        raise ValueError(f"--frames: {frames} frames is longer than the model's {window}-frame training window "
                         "(its positions were never trained past it)")


def _run_settings(run: LoadedRun, sampler: SamplerConfig) -> dict:
    """What ``provenance.generation`` records of the checkpoint, the sampler and the device the
    network ran on (a sample re-made with its seed on another device differs by rounding)."""
    device = next(run.model.parameters()).device
    return {"checkpoint": str(run.path), "checkpoint_sha256": run.sha256, "step": run.step, "weights": run.weights,
            "sampler": sampler.to_dict(),
            "device": torch.cuda.get_device_name(device) if device.type == "cuda" else device.type}


def _check_outs(out: str, skeleton_fit: str | None) -> None:
    """The samples' location and the skeleton-fitted copy's (when asked for): new or empty, and
    not the same."""
    from pipeline.shards.files import resolve

    _check_out(out)
    if skeleton_fit is not None:
        skeleton_fit = str(skeleton_fit)
        if not skeleton_fit.strip():
            raise ValueError("--skeleton-fit: give the location of the fitted samples")
        (fa, a), (fb, b) = resolve(out), resolve(skeleton_fit)
        a, b = a.rstrip("/") + "/", b.rstrip("/") + "/"
        if fa.type_name == fb.type_name and (a.startswith(b) or b.startswith(a)):
            raise ValueError(f"--skeleton-fit: {skeleton_fit} is --out or holds it or lies inside it; the fitted "
                             "samples go beside the raw ones")
        _check_out(skeleton_fit, "--skeleton-fit")


def reference_lengths(record: SequenceRecord) -> np.ndarray:
    """(51,) a row's bone lengths (metres; each bone's mean over the frames, one length for a
    captured or retargeted skeleton)."""
    from pipeline.skeleton import bone_lengths

    return bone_lengths(record.joints.astype(np.float64)).mean(0)


def skeleton_fit_records(records: list[SequenceRecord], lengths: list[np.ndarray | None],
                         objects: dict[str, PreparedObject], recipe_hash: str,
                         say: Callable[[str], None] = lambda message: None) -> list[SequenceRecord]:
    """The generated rows again, their joints moved the least that holds every bone to one length
    (:func:`light_model.skeleton_fit.fit_skeleton`, each row on its own, so a row's fit does not
    depend on the others): ``lengths[i]`` (51,) for row i, or None for its own median bone
    lengths. Contacts and quality are measured again on the fitted joints; the object motion and
    the hand scalars are the row's. Each row's ``provenance.generation`` gains ``skeleton_fit``:
    where its lengths came from, how far the joints moved (mean, max; mm), the fit's iterations and
    the raw row's id; a row that cannot be fitted (joints not finite, a length not > 0) is kept as
    it is, ``skeleton_fit`` saying why. ``say`` gets a progress line every 32 rows."""
    from light_model.skeleton_fit import fit_skeleton

    if len(lengths) != len(records):
        raise ValueError(f"lengths: one per record expected, got {len(lengths)} for {len(records)}")
    queries: dict[str, MeshQuery] = {}
    out = []
    for r, length in zip(records, lengths, strict=True):
        gen = json.loads(r.provenance.generation)
        obj = objects[r.object_id]
        try:
            fit = fit_skeleton(r.joints, length)
        except ValueError as exc:  # the row stays as sampled, and says why
            gen["skeleton_fit"] = {"not_fitted": str(exc), "raw_sequence_id": r.sequence_id}
            joints = r.joints
        else:
            gen["skeleton_fit"] = {"lengths": "own median" if length is None else "reference",
                                   "moved_mean_mm": round(fit.moved_mean * 1e3, 3),
                                   "moved_max_mm": round(fit.moved_max * 1e3, 3), "iterations": fit.iterations,
                                   "converged": fit.converged, "raw_sequence_id": r.sequence_id}
            joints = fit.joints
        if obj.object_id not in queries:
            queries[obj.object_id] = MeshQuery(*obj.solid)
        out.append(parts_to_record(joints, r.hand_rot, r.obj_R, r.obj_t, obj, queries[obj.object_id], r.texts[0], r.fps,
                                   gen, recipe_hash))
        if len(out) % 32 == 0 or len(out) == len(records):
            say(f"held {len(out)}/{len(records)} samples to one skeleton")
    return out


def _check_out(out: str, flag: str = "--out") -> None:
    """``out`` must be a new or empty folder (a store's prefix with nothing under it)."""
    from pipeline.shards.files import check_location, is_uri
    from pipeline.sources.remote import list_tree

    if is_uri(out):
        check_location(out)
        if list_tree(out):
            raise ValueError(f"{flag}: {out} is not empty (samples go to a new location)")
    elif os.path.exists(out) and os.listdir(out):
        raise ValueError(f"{flag}: {out} exists and is not empty (samples go to a new folder)")


def _text_encoder(run: LoadedRun) -> TextEncoder:
    enc = TextEncoder(run.config.text.encoder, run.config.text.max_tokens)
    if enc.dim != run.model.config.text_dim:
        raise ValueError(f"text encoder {run.config.text.encoder!r} gives width {enc.dim}, the model takes "
                         f"{run.model.config.text_dim}")
    return enc


def generate_for_dataset(run: LoadedRun, dataset: str, out: str | os.PathLike, sampler: SamplerConfig = SamplerConfig(),
                         *, split: str = "test", num: int = 1, max_frames: int | None = None, seed: int = 0,
                         batch: int = 64, limit: int | None = None, fit_body: str | None = None,
                         skeleton_fit: str | None = None,
                         say: Callable[[str], None] = lambda message: None) -> GenerateResult:
    """Text-to-HOI samples for the ``split`` source rows of ``dataset`` (the evaluation protocol):
    for each row, ``num`` samples (repeats) with its object, its length (cut at ``max_frames``,
    default the run's window length) and, in repeat r, its caption r (cycling). Each sample's
    ``provenance.generation`` names its ``reference`` (the row) and ``repeat``, which the
    evaluation pairs it by. Samples of one length are batched together, so a sample's noise is
    the one it would get alone (seed ``seed`` + its index over rows, then repeats). ``limit``:
    the first rows only. Written as a committed dataset at ``out`` (new or empty); with
    ``skeleton_fit``, written again there with each sample's joints held to its row's bone lengths
    (:func:`skeleton_fit_records`), for evaluating beside the raw samples."""
    import time

    import pyarrow as pa

    from pipeline.records import objects_from_table, records_from_table
    from pipeline.shards.dataset import Dataset

    t0 = time.perf_counter()
    if not isinstance(num, int) or num < 1:
        raise ValueError(f"--num: must be a positive integer, got {num!r}")
    out = str(out)
    _check_outs(out, skeleton_fit)
    _check_body_dir(fit_body)
    ds = Dataset.open(dataset)
    rows = []
    for b in ds.iter_batches("sequences", batch_size=64):
        rows += [r for r in records_from_table(pa.Table.from_batches([b]))
                 if r.split == split and r.provenance.kind == "source" and r.texts]
    rows = rows[:limit] if limit is not None else rows
    if not rows:
        raise ValueError(f"--test-set {dataset}: no captioned source rows in split {split!r}")
    objects = {o.object_id: o for o in objects_from_table(ds.read("objects"))}
    sampler_obj = Sampler(run.model, run.schedule, sampler)
    enc = _text_encoder(run)
    cap = max_frames or run.config.data.length
    _check_frames(run, cap)
    settings = {**_run_settings(run, sampler), "task": f"text; for the {split} rows of {dataset}",
                "dataset_lock": ds.lock_sha256}
    recipe_hash = hashlib.sha256(json.dumps({**settings, "seed": seed, "num": num, "cap": cap},
                                            sort_keys=True).encode()).hexdigest()
    jobs = [(r, k, i * num + k) for i, r in enumerate(rows) for k in range(num)]  # (row, repeat, index)
    by_len: dict[int, list] = {}
    for j in jobs:
        by_len.setdefault(min(j[0].num_frames, cap), []).append(j)
    dev = next(run.model.parameters()).device
    queries: dict[str, MeshQuery] = {}
    records, lengths, evaluations, done = [], [], 0, 0
    for T in sorted(by_len):
        group = by_len[T]
        for s in range(0, len(group), batch):
            part = group[s:s + batch]
            n = len(part)
            prompts = [r.texts[k % len(r.texts)] for r, k, _ in part]
            text, mask = enc.encode(prompts)
            bps = torch.from_numpy(np.stack([objects[r.object_id].bps for r, _, _ in part]).astype(np.float32))
            shape = torch.from_numpy(np.stack([body_shape(r.betas, r.gender) for r, _, _ in part]))
            cond = Condition(text.to(dev), mask.to(dev), bps.to(dev), shape.to(dev),
                             torch.ones(n, T, dtype=torch.bool, device=dev))
            res = sampler_obj.sample(cond, [seed + i for _, _, i in part])
            evaluations += res.evaluations
            x = run.normaliser.denormalise(res.x0.float().cpu().numpy())
            for (r, k, i), p, xi in zip(part, prompts, x, strict=True):
                place = _placement(run, r.joints[0])
                xi = xi if place is None else untransform_frames(xi, *place)  # starting where the row starts
                obj = objects[r.object_id]
                if obj.object_id not in queries:
                    queries[obj.object_id] = MeshQuery(*obj.solid)
                gen = {**settings, "frames": T, "seed": seed + i, "reference": r.sequence_id, "repeat": k}
                records.append(frames_to_record(xi, obj, queries[obj.object_id], p, r.fps, gen, recipe_hash))
                lengths.append(reference_lengths(r))
            done += n
            say(f"sampled {done}/{len(jobs)}")
    used = sorted({r.object_id for r in rows})
    inputs = [InputEntry("object", o, o, f"{dataset}#{o}") for o in used]
    return _write_samples(out, records, [objects[o] for o in used], inputs, recipe_hash, fit_body, say, evaluations, t0,
                          skeleton_fit, lengths)


def _write_samples(out: str, records: list[SequenceRecord], objects: list[PreparedObject], inputs: list[InputEntry],
                   recipe_hash: str, fit_body: str | None, say: Callable[[str], None], evaluations: int,
                   t0: float, skeleton_fit: str | None = None, lengths: list | None = None) -> GenerateResult:
    """What both generation paths end with: the bodies fitted (``fit_body``), the rows and their
    objects written and committed at ``out`` as a dataset named ``samples``; with ``skeleton_fit``,
    the rows held to one skeleton (``lengths``, :func:`skeleton_fit_records`; bodies fitted to
    those joints) written and committed there too."""
    import time

    from pipeline.shards.dataset import commit
    from pipeline.shards.files import resolve
    from pipeline.shards.tables import write_tables

    def write(where: str, rows: list[SequenceRecord], h: str):
        rows = fit_bodies(rows, fit_body, say)
        lock, counts, stats = write_tables(where, "samples", h, ShardSpec(), rows, objects, inputs, [])
        fs, root = resolve(where)
        return commit(fs, root, lock, counts, stats)

    infos = [write(out, records, recipe_hash)]  # the raw samples are committed before any fit starts
    if skeleton_fit is not None:
        fit_hash = hashlib.sha256(f"{recipe_hash} skeleton-fit".encode()).hexdigest()
        try:
            fitted = skeleton_fit_records(records, lengths, {o.object_id: o for o in objects}, fit_hash, say)
            infos.append(write(str(skeleton_fit), fitted, fit_hash))
        except (OSError, ValueError) as exc:
            raise ValueError(f"--skeleton-fit: writing {skeleton_fit} failed ({exc}); the raw samples are committed "
                             f"at {out}") from None
    return GenerateResult(out, len(records), time.perf_counter() - t0, evaluations, infos[0],
                          None if skeleton_fit is None else str(skeleton_fit))
