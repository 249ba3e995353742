"""Scale of the augment build on one machine: the demo recipe (synthetic sources, one target per
sequence, its models and iterations) at 1x, 4x and 10x its sequences. For each build: wall time,
peak RSS of the flow process and of the largest worker process, shard count and bytes; then, on the
largest, a no-op rebuild (against its full build) and a rebuild with 1% more sequences (which
items it computes). Each build runs in a process of its own, so each peak is its own.

    python benchmarks/bench_scale.py [--scales 1 4 10] [--runner processes] [--workers 2] [--out DIR]

Ends with a Markdown table and, from the measured retargeting cost per frame, the time and cost of
augmenting InterAct (21.8 h of motion, 10 targets per sequence) on N Dask workers.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
DEMO = ROOT / "data_manifests" / "demo.yaml"
INTERACT_HOURS = 21.8
INTERACT_TARGETS = 10
VCPU_HOUR_USD = 0.0446  # on-demand price of one vCPU-hour of a compute-optimised cloud machine (c7i, 2026)


def _recipe(folder: Path, sequences: int, out: Path) -> Path:
    import yaml

    raw = yaml.safe_load(DEMO.read_text())
    raw["sources"][0]["num_sequences"] = sequences
    raw["output"] = str(out)
    path = folder / f"demo-{sequences}.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def build(recipe: str, runner: str, workers: int) -> dict:
    """One build in this process, with its flow's and workers' peak resident memory (the workers
    sampled every 0.2 s; the Prefect server this process starts is not a worker)."""
    import resource

    import psutil

    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")
    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    from flows.augment import run_augment
    from pipeline.shards.dataset import Dataset
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    peaks: dict[int, int] = {}
    anon = [0]  # the flow process's peak anonymous memory (its RSS less the mapped files' pages)
    stop = threading.Event()

    def sample() -> None:
        me = psutil.Process()
        while not stop.wait(0.2):
            with open("/proc/self/status") as fh:
                kb = next(int(ln.split()[1]) for ln in fh if ln.startswith("RssAnon:"))
            anon[0] = max(anon[0], kb * 1024)
            for child in me.children(recursive=True):
                try:
                    cmd = " ".join(child.cmdline())
                    if "uvicorn" in cmd or "prefect" in cmd and "server" in cmd:
                        continue
                    peaks[child.pid] = max(peaks.get(child.pid, 0), child.memory_info().rss)
                except psutil.Error:
                    pass

    thread = threading.Thread(target=sample, daemon=True)
    thread.start()
    t0 = time.perf_counter()
    r = run_augment(Recipe.load(recipe, CATEGORIES), runner, workers)
    seconds = time.perf_counter() - t0
    stop.set()
    thread.join()
    ds = Dataset.open(r["output"])
    shards = ds.lock.files_of("sequences") + ds.lock.files_of("objects")
    return {"seconds": seconds, "flow_seconds": r["seconds"], "retarget_seconds": r["retarget_seconds"],
            "computed": r["computed"], "reused": r["reused"], "unchanged": r.get("unchanged", False),
            "flow_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, "flow_anon_mb": anon[0] / 2**20,
            "worker_rss_mb": max(peaks.values(), default=0) / 2**20,
            "shards": len(shards), "bytes": sum(f.bytes for f in ds.lock.files), "counts": r["counts"],
            "item_frames": _item_frames(ds)}


def _item_frames(ds) -> int:
    """Frames of the dataset's augmented rows (what the retargeting stage solved)."""
    import pyarrow.compute as pc

    total = 0
    for b in ds.iter_batches("sequences", ["num_frames", "provenance"]):
        kind = pc.struct_field(b.column("provenance"), "kind")
        total += int(pc.sum(pc.filter(b.column("num_frames"), pc.equal(kind, "augmented"))).as_py() or 0)
    return total


def _run(recipe: Path, runner: str, workers: int) -> dict:
    """:func:`build` in a new process (its peaks its own)."""
    out = subprocess.run([sys.executable, __file__, "--build", str(recipe), "--runner", runner,
                          "--workers", str(workers)], cwd=ROOT, capture_output=True, text=True,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    line = next((ln for ln in out.stdout.splitlines() if ln.startswith("{")), None)
    if out.returncode != 0 or line is None:
        raise RuntimeError(f"build of {recipe} failed:\n{out.stdout[-3000:]}\n{out.stderr[-3000:]}")
    return json.loads(line)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scales", type=int, nargs="+", default=[1, 4, 10])
    ap.add_argument("--runner", default="processes")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--build", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.build:
        print(json.dumps(build(args.build, args.runner, args.workers)), flush=True)
        return
    tmp = args.out or Path(tempfile.mkdtemp(prefix="bench-scale-"))
    tmp.mkdir(parents=True, exist_ok=True)
    rows = []
    for k in args.scales:
        n = 100 * k
        r = _run(_recipe(tmp, n, tmp / f"x{k}"), args.runner, args.workers)
        rows.append((k, n, r))
        print(f"{k}x ({n} sequences): {r['seconds']:.0f} s, flow RSS {r['flow_rss_mb']:.0f} MB "
              f"(anonymous {r['flow_anon_mb']:.0f} MB), worker RSS "
              f"{r['worker_rss_mb']:.0f} MB, {r['shards']} shards, {r['bytes'] / 1e6:.1f} MB, "
              f"{r['computed']} items computed", flush=True)
    k, n, full = rows[-1]
    noop = _run(_recipe(tmp, n, tmp / f"x{k}"), args.runner, args.workers)
    print(f"no-op rebuild of {k}x: {noop['seconds']:.1f} s ({noop['seconds'] / full['seconds']:.1%} of its full "
          f"build), {noop['computed']} items computed, unchanged {noop['unchanged']}", flush=True)
    more = n + n // 100
    grown = _run(_recipe(tmp, more, tmp / f"x{k}"), args.runner, args.workers)
    added = grown["counts"]["by_kind"].get("source", 0) - full["counts"]["by_kind"].get("source", 0)
    print(f"{more} sequences (+1%) over the {k}x build: {grown['seconds']:.0f} s, {grown['computed']} items computed "
          f"({added} source sequences more), {grown['reused']} reused", flush=True)
    print()
    print("| build | sequences | wall | flow peak RSS (anonymous) | largest worker RSS | shards | bytes | items computed |")
    print("|---|---|---|---|---|---|---|---|")

    def row(name, n, r, wall):
        print(f"| {name} | {n} | {wall} | {r['flow_rss_mb']:.0f} MB ({r['flow_anon_mb']:.0f} MB) | "
              f"{r['worker_rss_mb']:.0f} MB | {r['shards']} | {r['bytes'] / 1e6:.0f} MB | {r['computed']} |")

    for k, n, r in rows:
        row(f"{k}x", n, r, f"{r['seconds'] / 60:.1f} min")
    row(f"{rows[-1][0]}x no-op", rows[-1][1], noop, f"{noop['seconds']:.0f} s")
    row(f"{rows[-1][0]}x + 1%", more, grown, f"{grown['seconds'] / 60:.1f} min")
    # InterAct on paper: retargeting CPU time per solved frame, measured on the largest build
    cpu_s_per_frame = full["retarget_seconds"] * args.workers / max(full["item_frames"], 1)
    frames = INTERACT_HOURS * 3600 * 30 * INTERACT_TARGETS
    cpu_hours = frames * cpu_s_per_frame / 3600
    print()
    print(f"InterAct on paper: {INTERACT_HOURS} h of motion x {INTERACT_TARGETS} targets = {frames / 1e6:.1f} M frames "
          f"to retarget at {cpu_s_per_frame * 1e3:.2f} ms of one core per frame (measured above: "
          f"{full['retarget_seconds']:.0f} s x {args.workers} workers for {full['item_frames']} frames) = "
          f"{cpu_hours:.0f} core-hours, ${cpu_hours * VCPU_HOUR_USD:.0f} at ${VCPU_HOUR_USD}/vCPU-hour")
    for n_workers in (16, 64, 256):
        print(f"  {n_workers} Dask workers (one core each): {cpu_hours / n_workers:.1f} h")


if __name__ == "__main__":
    main()
