"""Correspondence benchmark on the embedded categories: train each category's canonicaliser on 10
instances, then measure on randomly rotated pairs whose target is held out -- mean error against
the parametric ground truth (normalised units, AABB diagonal = 1, best over the target's
symmetries) for the method and the baselines, the canonical-frame angle, and times.

    python benchmarks/bench_correspondence.py [--categories box,chair] [--steps 300]
"""

from __future__ import annotations

import argparse
import time

from pipeline.correspondence.clouds import cloud_of
from pipeline.correspondence.evaluate import evaluate_category, format_table
from pipeline.correspondence.train import TrainConfig, train_canonicaliser
from pipeline.synthetic.library import synthetic_objects
from pipeline.synthetic.shapes import CATEGORIES


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--categories", default=",".join(CATEGORIES))
    ap.add_argument("--steps", type=int, default=TrainConfig.steps)
    ap.add_argument("--train", type=int, default=10)
    ap.add_argument("--held-out", type=int, default=3)
    ap.add_argument("--pairs", type=int, default=24)
    args = ap.parse_args()
    rows = []
    for cat in args.categories.split(","):
        objs = synthetic_objects(args.train + args.held_out, seed=0, categories=(cat,))
        clouds = [cloud_of(o.prepared) for o in objs]
        train, test = clouds[: args.train], clouds[args.train:]
        t0 = time.perf_counter()
        ck = train_canonicaliser(train, TrainConfig(steps=args.steps))
        train_s = time.perf_counter() - t0
        rep = evaluate_category(ck.model, train, test, seed=1, max_pairs=args.pairs)
        rows.append((cat, train_s, rep))
        print(f"{cat}: trained in {train_s:.1f} s", flush=True)
    print()
    print("mean correspondence error, normalised units (AABB diagonal 1), best over the target's symmetries:")
    print(format_table([rep for _, _, rep in rows]))
    print()
    print("| category | train s (%d instances) | inference s per pair |" % args.train)
    print("|---|---|---|")
    for cat, train_s, rep in rows:
        print(f"| {cat} | {train_s:.0f} | {rep.seconds_per_pair:.2f} |")


if __name__ == "__main__":
    main()
