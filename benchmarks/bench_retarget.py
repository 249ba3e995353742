"""Retargeting benchmark on the embedded data: the paper's augmentation-quality table (Pene,
Floating, CH_prec, CH_rec, CH_F1) for the source sequences and their augmentations, per category
and overall, with acceptance and throughput; then throughput for 300-frame sequences with one and
with two worker processes.

    python benchmarks/bench_retarget.py [--sequences 120] [--steps 150] [--workers 2] [--capture-noise]

Each source sequence of the demo recipe gets one target: another object of its category, drawn
from a seed. Correspondence models are trained per category on the category's objects.
``--capture-noise`` builds the sources with the synthetic source's default capture noise (fingers
0-8 mm inside the surface, 3 mm marker jitter, 5 cm/s foot slide: ``capture_noise: true``), so the
retargeting starts from captured-like motion instead of clean procedural motion.
"""

from __future__ import annotations

import argparse
import dataclasses
import tempfile
import time
from collections import Counter, defaultdict
from pathlib import Path

import numpy as np

from pipeline.correspondence.clouds import cloud_of
from pipeline.correspondence.train import TrainConfig, train_canonicaliser
from pipeline.ingest import ingest
from pipeline.records import SequenceRecord
from pipeline.report.quality import reason_key
from pipeline.retarget import RetargetConfig, RetargetItem, correspondence_for, retarget
from pipeline.retarget.dataset import load_dataset
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import QualitySpec, Recipe

ROOT = Path(__file__).resolve().parent.parent
COLUMNS = [("Pene", "penetration"), ("Pene_body", "penetration_body"), ("Floating", "floating"),
           ("CH_prec", "ch_prec"), ("CH_rec", "ch_rec"), ("CH_F1", "ch_f1")]


def pad_to(rec: SequenceRecord, frames: int) -> SequenceRecord:
    """The sequence held still at both ends (first and last frames repeated) to ``frames`` frames."""
    T = rec.num_frames
    if T >= frames:
        return rec
    before = (frames - T) // 2
    idx = np.clip(np.arange(frames) - before, 0, T - 1)
    return dataclasses.replace(
        rec, sequence_id=rec.sequence_id + f"-pad{frames}", joints=rec.joints[idx], hand_rot=rec.hand_rot[idx],
        obj_R=rec.obj_R[idx], obj_t=rec.obj_t[idx], contacts=rec.contacts[idx],
        foot_contacts=rec.foot_contacts[idx],
        quality=dataclasses.replace(rec.quality, metrics={}))


def _work(items, config, quality):
    return retarget(items, config, quality)


def run(items: list[RetargetItem], config: RetargetConfig, quality: QualitySpec, workers: int):
    """Results in item order, and the wall time. Items go to the workers in batches."""
    chunks = [items[i:i + config.batch_size] for i in range(0, len(items), config.batch_size)]
    t0 = time.perf_counter()
    if workers <= 1:
        out = [_work(c, config, quality) for c in chunks]
    else:
        from joblib import Parallel, delayed

        out = Parallel(n_jobs=workers, backend="loky")(delayed(_work)(c, config, quality) for c in chunks)
    return [r for chunk in out for r in chunk], time.perf_counter() - t0


def quality_table(results, sources: dict[str, dict]) -> str:
    by_cat: dict[str, list] = defaultdict(list)
    for r in results:
        by_cat[r.record.object_category].append(r)
    head = "| category | data | pairs | " + " | ".join(c for c, _ in COLUMNS) + \
           " | contact dist err (mm) | bone err (mm) | jitter ratio | body pen (cm³) | body pen increase | accepted |"
    lines = [head, "|" + "---|" * (head.count("|") - 1)]

    def row(name: str, rs: list) -> None:
        src = [sources[r.record.source_sequence_id] for r in rs]
        srow = [np.mean([s[k] for s in src]) if k.startswith("pen") or k == "floating" else None for _, k in COLUMNS]
        src_body = np.mean([s["body_penetration"] for s in src])
        lines.append(f"| {name} | source | {len(rs)} | " + " | ".join("ref" if v is None else f"{v:.4f}" for v in srow)
                     + f" | -- | {np.mean([s['bone_length_error'] for s in src]) * 1e3:.3f} | 1.00"
                     + f" | {src_body * 1e6:.1f} | -- | -- |")
        m = [r.record.quality.metrics for r in rs]
        jit = np.mean([mm["jitter"] / max(s["jitter"], 1e-9) for mm, s in zip(m, src)])
        acc = np.mean([r.accepted for r in rs])
        body = np.mean([x["body_penetration"] for x in m])
        lines.append(f"| {name} | augmented | {len(rs)} | " + " | ".join(f"{np.mean([x[k] for x in m]):.4f}" for _, k in COLUMNS)
                     + f" | {np.mean([x['contact_distance_error'] for x in m]) * 1e3:.2f}"
                     + f" | {np.mean([x['bone_length_error'] for x in m]) * 1e3:.3f} | {jit:.2f}"
                     + f" | {body * 1e6:.1f} | {body / max(src_body, 1e-12) - 1:+.1%} | {acc:.1%} |")

    for cat in sorted(by_cat):
        row(cat, by_cat[cat])
    row("all", results)
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=120)
    ap.add_argument("--instances", type=int, default=12)
    ap.add_argument("--steps", type=int, default=150, help="correspondence training steps per category")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--throughput-pairs", type=int, default=16)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--dataset", help="use this built dataset instead of ingesting the demo recipe")
    ap.add_argument("--capture-noise", action="store_true",
                    help="build the source sequences with capture noise (capture_noise: true)")
    args = ap.parse_args()
    if args.capture_noise and args.dataset:
        ap.error("--capture-noise applies to the dataset the benchmark builds, not to --dataset")
    config, quality = RetargetConfig(), QualitySpec()

    with tempfile.TemporaryDirectory() as tmp:
        location = args.dataset
        if location is None:
            recipe = Recipe.from_dict({
                "name": "bench-retarget", "output": str(Path(tmp) / "ds"), "seed": 0,
                "objects": [{"kind": "synthetic", "instances_per_category": args.instances}],
                "sources": [{"kind": "synthetic", "num_sequences": args.sequences,
                             **({"capture_noise": True} if args.capture_noise else {})}]}, ROOT, CATEGORIES)
            t0 = time.perf_counter()
            ingest(recipe)
            location = str(recipe.output)
            noise = " with capture noise" if args.capture_noise else ""
            print(f"source dataset: {args.sequences} sequences{noise} in {time.perf_counter() - t0:.1f} s", flush=True)
        records, objects = load_dataset(location)
        records = [r for r in records if r.provenance.kind == "source"]  # an augmented dataset holds both

    models, train_s = {}, {}
    for cat in sorted({o.category for o in objects.values()}):
        clouds = [cloud_of(o) for o in sorted(objects.values(), key=lambda o: o.object_id) if o.category == cat]
        t0 = time.perf_counter()
        models[cat] = train_canonicaliser(clouds, TrainConfig(steps=args.steps))
        train_s[cat] = time.perf_counter() - t0
    print("correspondence models: " + ", ".join(f"{c} {s:.0f} s" for c, s in train_s.items()), flush=True)

    rng = np.random.default_rng(0)
    items, corr_s = [], 0.0
    for rec in records:
        pool = sorted(o.object_id for o in objects.values()
                      if o.category == rec.object_category and o.object_id != rec.object_id)
        tgt = objects[pool[int(rng.integers(len(pool)))]]
        src = objects[rec.object_id]
        t0 = time.perf_counter()
        m = models[src.category]
        corr = correspondence_for(m.model, m.model, src, tgt)
        corr_s += time.perf_counter() - t0
        items.append(RetargetItem(rec, src, tgt, corr, m.model_id))
    sources = {r.sequence_id: r.quality.metrics for r in records}

    results, wall = run(items, config, quality, args.workers)
    frames = sum(it.source.num_frames for it in items)
    print()
    print(f"augmentation quality, {len(items)} pairs (one target per source sequence), "
          f"{frames / len(items):.0f} frames per pair on average; metrics are means over pairs:")
    print(quality_table(results, sources))
    rejected = [r for r in results if not r.accepted]
    print(f"\naccepted {len(results) - len(rejected)} / {len(results)}; retargeting {wall:.1f} s with "
          f"{args.workers} workers = {len(items) / wall * 60:.1f} pairs/min (+ correspondence "
          f"{corr_s / len(items):.2f} s per pair)")
    reasons = Counter(reason_key(x) for r in rejected for x in (r.record.quality.reject_reason or "").split("; "))
    print("rejections by reason: " + (", ".join(f"{k} {v}" for k, v in reasons.most_common()) or "none"))
    for r in rejected:
        print(f"  rejected {r.record.source_sequence_id} -> {r.record.object_id} ({r.record.object_category}): "
              f"{r.record.quality.reject_reason}")
    iters = [r.solution.iterations for r in results if r.solution is not None]
    print(f"optimisation iterations: mean {np.mean(iters):.0f}, converged "
          f"{np.mean([r.solution.converged for r in results if r.solution is not None]):.0%}")

    # throughput on 300-frame sequences: the first pairs of every category, padded
    per_cat = defaultdict(list)
    for it in items:
        per_cat[it.source.object_category].append(it)
    chosen = []
    while len(chosen) < args.throughput_pairs and any(per_cat.values()):
        for cat in sorted(per_cat):
            if per_cat[cat] and len(chosen) < args.throughput_pairs:
                chosen.append(per_cat[cat].pop(0))
    long_items = [dataclasses.replace(it, source=pad_to(it.source, args.frames)) for it in chosen]
    print(f"\nthroughput, {len(long_items)} pairs of {args.frames}-frame sequences "
          f"(sources held still at both ends), retargeting only:")
    print("| workers | seconds | pairs/min | accepted |")
    print("|---|---|---|---|")
    for w in sorted({1, args.workers}):
        res, wall = run(long_items, config, quality, w)
        print(f"| {w} | {wall:.1f} | {len(long_items) / wall * 60:.1f} | {np.mean([r.accepted for r in res]):.0%} |",
              flush=True)


if __name__ == "__main__":
    main()
