"""Contacts on captured-like data: box lifts with strong capture noise retargeted onto scanned,
wrapped boxes, the contact-distance error split by hand and body contacts and by where the
source's contact lies (inside the surface, on it, off it).

    python benchmarks/bench_captured.py [--sequences 60] [--hand-depth 0.012] [--jitter 0.005]

The held-out captured lifts of issue 31 are not in this repository; this is their stand-in:

- **sources**: the demo recipe's box sequences built with capture noise stronger than the
  ``capture_noise: true`` defaults (fingers up to ``--hand-depth`` inside the surface, ``--jitter``
  marker noise, ``--foot-slide``);
- **targets**: every other box of the library as a scan: its surface subdivided, cut into
  ``--patches`` overlapping partial views with their own vertices and ``--scan-noise`` of noise,
  then read as a scanned mesh is (:func:`pipeline.sources.meshes.clean_mesh`: no exact repair
  closes it, so it is wrapped, and the wrap is the solid every measure uses);
- one target per source, drawn from a seed, and the demo's retarget settings.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from pipeline.contacts import CONTACT_THRESHOLD, MeshQuery, joint_object_distances
from pipeline.correspondence.clouds import cloud_of
from pipeline.correspondence.train import TrainConfig, train_canonicaliser
from pipeline.ingest import ingest
from pipeline.objects import PreparedObject, prepare_object
from pipeline.retarget import RetargetConfig, pair_item, retarget
from pipeline.retarget.contacts import source_contacts
from pipeline.retarget.dataset import load_dataset
from pipeline.skeleton import HAND_JOINTS, LEFT_WRIST, RIGHT_WRIST
from pipeline.sources.meshes import clean_mesh
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe

ROOT = Path(__file__).resolve().parent.parent
HAND = np.zeros(52, bool)
HAND[[LEFT_WRIST, RIGHT_WRIST, *HAND_JOINTS]] = True
BINS = [("inside (< -2 mm)", -np.inf, -0.002), ("on (-2..2 mm)", -0.002, 0.002),
        ("near (2..10 mm)", 0.002, 0.010), ("off (>= 10 mm)", 0.010, np.inf)]


def scanned(obj: PreparedObject, patches: int, noise: float, seed: int) -> PreparedObject:
    """``obj`` as a scanner would give it: its surface subdivided to edges of at most 1.5 cm, cut
    into ``patches`` overlapping views (the faces whose direction from the centre lies within a
    cone about a random view), each patch with its own vertices and Gaussian noise of std
    ``noise`` metres; cleaned and wrapped as a mesh file is."""
    import trimesh

    rng = np.random.default_rng(seed)
    v, f = trimesh.remesh.subdivide_to_size(obj.vertices.astype(np.float64), obj.faces, max_edge=0.015,
                                            max_iter=12)
    m = trimesh.Trimesh(v, f, process=True)
    c = m.triangles_center - m.bounds.mean(0)
    c /= np.linalg.norm(c, axis=1, keepdims=True)
    views = rng.normal(size=(patches, 3))
    views /= np.linalg.norm(views, axis=1, keepdims=True)
    vs, fs, n = [], [], 0
    covered = np.zeros(len(m.faces), bool)
    for d in views:
        keep = np.flatnonzero(c @ d > 0.45)
        covered[keep] = True
        sub = m.submesh([keep], append=True)
        vs.append(sub.vertices + rng.normal(scale=noise, size=sub.vertices.shape))
        fs.append(sub.faces + n)
        n += len(sub.vertices)
    if not covered.all():  # a scan session covers the whole object: the faces no view saw, once more
        sub = m.submesh([np.flatnonzero(~covered)], append=True)
        vs.append(sub.vertices + rng.normal(scale=noise, size=sub.vertices.shape))
        fs.append(sub.faces + n)
    cm = clean_mesh(np.concatenate(vs), np.concatenate(fs))
    if cm.solid_vertices is None:
        raise RuntimeError(f"{obj.object_id}: the scan closed exactly; expected a wrap")
    return prepare_object(cm.vertices, cm.faces, name=obj.name + "-scan", category=obj.category,
                          source="mesh_file", licence=obj.licence, solid=(cm.solid_vertices, cm.solid_faces))


def contact_errors(source, result, so: PreparedObject, to: PreparedObject, queries: dict) -> dict:
    """Per source contact (frame, joint within the contact threshold): the source's signed
    distance, the result's, and whether the joint is a hand joint."""
    def q(o):
        if o.object_id not in queries:
            queries[o.object_id] = MeshQuery(*o.solid)
        return queries[o.object_id]

    c = source_contacts(source.joints, source.obj_R, source.obj_t, q(so), CONTACT_THRESHOLD)
    d = joint_object_distances(q(to), np.asarray(result.joints, float), result.obj_R, result.obj_t)
    return {"source": c.distance, "result": d[c.frames, c.joints], "hand": HAND[c.joints]}


def table(errs: list[dict]) -> str:
    src = np.concatenate([e["source"] for e in errs])
    res = np.concatenate([e["result"] for e in errs])
    hand = np.concatenate([e["hand"] for e in errs])
    err = np.abs(res - np.maximum(src, 0.0))  # the gate's measure (metrics.contact_distance_error)
    lines = ["| contacts | where the source's joint lies | count | mean err (mm) | median (mm) | p90 (mm) "
             "| mean res - src (mm) | mean \\|res - src\\| (mm) |", "|---|---|---|---|---|---|---|---|"]
    for who, sel in (("hand", hand), ("body", ~hand), ("all", np.ones_like(hand))):
        for name, lo, hi in [("all", -np.inf, np.inf), *BINS]:
            m = sel & (src >= lo) & (src < hi)
            if not m.any():
                continue
            e = err[m]
            lines.append(f"| {who} | {name} | {m.sum()} | {e.mean() * 1e3:.2f} | {np.median(e) * 1e3:.2f} | "
                         f"{np.percentile(e, 90) * 1e3:.1f} | {(res[m] - src[m]).mean() * 1e3:+.2f} | "
                         f"{np.abs(res[m] - src[m]).mean() * 1e3:.2f} |")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=60, help="sequences of the synthetic source (all categories)")
    ap.add_argument("--instances", type=int, default=8, help="objects per category")
    ap.add_argument("--steps", type=int, default=50, help="correspondence training steps")
    ap.add_argument("--hand-depth", type=float, default=0.012, help="fingers up to this far inside (m)")
    ap.add_argument("--jitter", type=float, default=0.005, help="marker noise std (m)")
    ap.add_argument("--foot-slide", type=float, default=0.08, help="planted-foot drift (m/s)")
    ap.add_argument("--patches", type=int, default=24, help="views of a scan (0: the targets as they are)")
    ap.add_argument("--scan-noise", type=float, default=0.001)
    ap.add_argument("--category", default="box")
    ap.add_argument("--retarget", default="{}", help="JSON of retarget settings over the demo's, e.g. "
                    "'{\"iterations\": 300, \"weights\": {\"con\": 300}}'")
    args = ap.parse_args()
    recipe_path = ROOT / "data_manifests" / "demo.yaml"
    settings = Recipe.load(recipe_path, tuple(CATEGORIES))
    from pipeline.augment import settings_of

    st = settings_of(settings)
    quality = st.quality
    config = RetargetConfig.from_dict({**settings.retarget, **json.loads(args.retarget)})

    with tempfile.TemporaryDirectory() as tmp:
        noise = {"hand_depth": [0.0, args.hand_depth], "jitter": args.jitter, "foot_slide": args.foot_slide}
        recipe = Recipe.from_dict({
            "name": "bench-captured", "output": str(Path(tmp) / "ds"), "seed": 0,
            "objects": [{"kind": "synthetic", "instances_per_category": args.instances}],
            "sources": [{"kind": "synthetic", "num_sequences": args.sequences, "capture_noise": noise}]},
            ROOT, CATEGORIES)
        t0 = time.perf_counter()
        ingest(recipe)
        records, objects = load_dataset(str(recipe.output))
    records = [r for r in records if r.object_category == args.category]
    print(f"sources: {len(records)} {args.category} sequences with capture noise {noise} "
          f"({time.perf_counter() - t0:.0f} s)", flush=True)

    pool = sorted((o for o in objects.values() if o.category == args.category), key=lambda o: o.object_id)
    t0 = time.perf_counter()
    scans = {o.object_id: scanned(o, args.patches, args.scan_noise, k) if args.patches else o
             for k, o in enumerate(pool)}
    offs = [float(np.abs(MeshQuery(s.vertices, s.faces).signed_distance(
        s.surface_points[:512].astype(np.float64))).mean()) for s in scans.values()]
    print(f"scanned targets: {len(scans)}, wrapped in {time.perf_counter() - t0:.0f} s; the wrap lies "
          f"{np.mean(offs) * 1e3:.2f} mm (mean) from the scanned surface", flush=True)

    t0 = time.perf_counter()
    clouds = [cloud_of(o) for o in pool] + [cloud_of(s) for s in scans.values() if args.patches]
    model = train_canonicaliser(clouds, TrainConfig(steps=args.steps))
    print(f"correspondence model: {time.perf_counter() - t0:.0f} s", flush=True)

    rng = np.random.default_rng(0)
    items, pairs = [], []
    for rec in records:
        others = [o for o in pool if o.object_id != rec.object_id]
        tgt = scans[others[int(rng.integers(len(others)))].object_id]
        src = objects[rec.object_id]
        items.append(pair_item(rec, src, tgt, model.model, model.model, model.model_id))
        pairs.append((rec, src, tgt))
    t0 = time.perf_counter()
    results = retarget(items, config, quality)
    wall = time.perf_counter() - t0

    queries: dict = {}
    acc = [(p, r) for p, r in zip(pairs, results) if r.accepted]
    errs = [contact_errors(rec, r.record, so, to, queries) for (rec, so, to), r in acc]
    m = [r.record.quality.metrics for _, r in acc]
    print(f"\nretargeted {len(results)} pairs in {wall:.0f} s; accepted {len(acc)}")
    for (rec, _, to), r in zip(pairs, results):
        if not r.accepted:
            print(f"  rejected {rec.sequence_id} -> {to.object_id}: {r.record.quality.reject_reason}")
    if not acc:
        return
    srcq = {rec.sequence_id: rec.quality.metrics for rec, _, _ in pairs}
    print(f"accepted rows: CH_F1 {np.mean([x['ch_f1'] for x in m]):.4f}, contact distance error "
          f"{np.mean([x['contact_distance_error'] for x in m]) * 1e3:.2f} mm (the gate's measure, mean over rows), "
          f"penetration {np.mean([x['penetration'] for x in m]):.4f} against the sources' "
          f"{np.mean([srcq[p[0].sequence_id]['penetration'] for p, _ in acc]):.4f}")
    print()
    print(table(errs))
    hand_rows = [np.abs(e["result"] - np.maximum(e["source"], 0.0))[e["hand"]].mean() for e in errs if e["hand"].any()]
    print(f"\nper row, hand contacts: mean of row means {np.mean(hand_rows) * 1e3:.2f} mm")


if __name__ == "__main__":
    main()
