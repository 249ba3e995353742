"""Where one retargeting work item's time goes (issue: first run in minutes): correspondence
(canonicalisation + dense map), contacts and placement, the optimisation, metrics and gate.

    python benchmarks/profile_item.py [--dataset DIR] [--pairs 4] [--iterations 150]

Uses the demo recipe's objects and sequences (ingested into a temporary folder when no dataset is
given) and the demo's settings; prints the split per stage over ``--pairs`` pairs (one warm-up pair
first, not counted) and the top functions by cumulative time."""

from __future__ import annotations

import argparse
import cProfile
import pstats
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset")
    ap.add_argument("--pairs", type=int, default=4)
    ap.add_argument("--iterations", type=int, default=150)
    args = ap.parse_args()
    from pipeline.correspondence import TrainConfig, clouds_from_dataset, train_canonicaliser
    from pipeline.retarget import RetargetConfig, RetargetItem, correspondence_for, retarget
    from pipeline.retarget.dataset import load_dataset
    from pipeline.torch_threads import torch_threads
    from schemas.recipe import QualitySpec

    dataset = args.dataset
    if dataset is None:
        from pipeline.ingest import ingest
        from pipeline.synthetic.shapes import CATEGORIES
        from schemas.recipe import Recipe

        dataset = tempfile.mkdtemp(prefix="profile-") + "/ds"
        ingest(Recipe.load(ROOT / "data_manifests" / "demo.yaml", CATEGORIES).with_output(dataset))
    records, objects = load_dataset(dataset)
    by_cat: dict[str, list] = {}
    for o in objects.values():
        by_cat.setdefault(o.category, []).append(o)
    models = {}
    pairs = []
    for rec in records:
        if len(pairs) > args.pairs:
            break
        src = objects[rec.object_id]
        tgt = next(o for o in sorted(by_cat[src.category], key=lambda o: o.name) if o.object_id != src.object_id)
        pairs.append((rec, src, tgt))
    config = RetargetConfig.from_dict({"iterations": args.iterations, "threads": 1})
    split = {"correspondence model (per category, once)": 0.0, "correspondence map": 0.0, "retarget (all)": 0.0}
    prof = cProfile.Profile()
    with torch_threads(1):
        for k, (rec, src, tgt) in enumerate(pairs):
            t0 = time.perf_counter()
            if src.category not in models:
                models[src.category] = train_canonicaliser(clouds_from_dataset(dataset, src.category),
                                                           TrainConfig(steps=100, seed=0)).model
            t1 = time.perf_counter()
            if k:
                prof.enable()
            corr = correspondence_for(models[src.category], models[src.category], src, tgt)
            t2 = time.perf_counter()
            retarget([RetargetItem(rec, src, tgt, corr)], config, QualitySpec(), None, {})[0]
            t3 = time.perf_counter()
            if k:
                prof.disable()
                split["correspondence model (per category, once)"] += t1 - t0
                split["correspondence map"] += t2 - t1
                split["retarget (all)"] += t3 - t2
            print(f"pair {k}: {rec.num_frames} frames, {src.category}: map {t2 - t1:.2f} s, retarget {t3 - t2:.2f} s"
                  + (" (warm-up, not counted)" if k == 0 else ""))
    n = len(pairs) - 1
    print(f"\nper pair over {n} pairs (1 torch thread, {args.iterations} iterations):")
    for name, v in split.items():
        print(f"  {name:<44} {v / n:6.2f} s")
    stats = pstats.Stats(prof)
    wanted = {"source_contacts": "contacts", "initial_placement": "placement", "solve": "optimisation",
              "motion_quality": "metrics", "gate_reasons": "gate", "correspond": "correspondence map",
              "joint_object_distances": "joint-object distances (all calls)"}
    print("\nstages inside (cumulative s per pair):")
    for (file, line, fn), (cc, nc, tt, ct, callers) in sorted(stats.stats.items(), key=lambda kv: -kv[1][3]):
        if fn in wanted:
            print(f"  {wanted.pop(fn):<44} {ct / n:6.2f} s   ({Path(file).name}:{fn})")
    print("\ntop functions by cumulative time:")
    stats.sort_stats("cumulative").print_stats(18)


if __name__ == "__main__":
    main()
