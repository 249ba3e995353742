"""Benchmark of the augment flow: a no-op rebuild (nothing changed) against the full build it
repeats; then the retargeting stage of the same recipe on a Dask LocalCluster with 1 and with 2
worker processes (correspondence models trained once beforehand and copied in, so both runs time
the same work), and whether the two datasets are byte-identical.

    python benchmarks/bench_augment.py [--sequences 24] [--targets 2]
"""

from __future__ import annotations

import argparse
import os
import shutil
import tempfile
from pathlib import Path

os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")

from flows.augment import run_augment  # noqa: E402
from pipeline.shards.dataset import Dataset  # noqa: E402
from pipeline.synthetic.shapes import CATEGORIES  # noqa: E402
from schemas.recipe import Recipe  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--sequences", type=int, default=24)
    ap.add_argument("--targets", type=int, default=2)
    ap.add_argument("--instances", type=int, default=6)
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench-augment-"))
    raw = {"name": "bench-augment", "output": "out", "seed": 0,
           "objects": [{"kind": "synthetic", "instances_per_category": args.instances}],
           "sources": [{"kind": "synthetic", "num_sequences": args.sequences}],
           "targets_per_sequence": args.targets, "correspondence": {"steps": 50}}
    base = Recipe.from_dict(raw, tmp, CATEGORIES)
    warm = run_augment(base.with_output(tmp / "warm"), "threads", 2)
    print(f"warm-up build (trains the models): {warm['seconds']:.1f} s, {warm['computed']} items", flush=True)
    noop = run_augment(base.with_output(tmp / "warm"), "threads", 2)
    print(f"no-op rebuild: {noop['seconds']:.1f} s ({noop['computed']} items computed, {noop['reused']} reused), "
          f"{noop['seconds'] / warm['seconds']:.1%} of the full build", flush=True)
    rows = []
    for workers in (1, 2):
        out = tmp / f"dask{workers}"
        shutil.copytree(tmp / "warm" / "models", out / "models")
        r = run_augment(base.with_output(out), "dask", workers)
        rows.append((workers, r))
        print(f"dask, {workers} worker(s): retargeting {r['retarget_seconds']:.1f} s for {r['computed']} items, "
              f"whole flow {r['seconds']:.1f} s", flush=True)
    same = [(f.path, f.sha256) for f in Dataset.open(str(tmp / "dask1")).lock.files] == \
           [(f.path, f.sha256) for f in Dataset.open(str(tmp / "dask2")).lock.files]
    print()
    print("| workers | items | retargeting s | items/min | speed-up |")
    print("|---|---|---|---|---|")
    t1 = rows[0][1]["retarget_seconds"]
    for w, r in rows:
        print(f"| {w} | {r['computed']} | {r['retarget_seconds']:.1f} | {r['computed'] / r['retarget_seconds'] * 60:.1f} "
              f"| {t1 / r['retarget_seconds']:.2f}x |")
    print(f"\ndatasets byte-identical (every shard's sha256): {same}")
    shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
