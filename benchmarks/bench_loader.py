"""Streaming benchmark of the training windows (light_model.data): windows per second of the
loader with 0 and 2 DataLoader workers, against the windows per second the trainer consumes in a
``tiny`` and a ``paper`` training step (light_model.train's own step: noise, forward, the full loss,
backward, AdamW, EMA), each in a fresh process, with its peak resident memory.

    python benchmarks/bench_loader.py --dataset out/demo [--dataset out/demo-10x] [--length 240]
        [--run-steps 80 --run-preset cpu]   # also the trainer's own loop with 0, 2 and 4 workers
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time


def loader_run(dataset: str, length: int, batch: int, workers: int, batches: int) -> dict:
    import torch

    from light_model.data import ResumableSampler, WindowConfig, WindowDataset

    t0 = time.perf_counter()
    ds = WindowDataset(dataset, WindowConfig(length=length, split=None))
    opened = time.perf_counter() - t0
    loader = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=ResumableSampler(ds), num_workers=workers)
    n, t0 = 0, time.perf_counter()
    for i, b in enumerate(loader):
        n += len(b["x"])
        if i + 1 >= batches:
            break
    secs = time.perf_counter() - t0
    return {"rows": len(ds.rows), "open_s": opened, "windows": n, "windows_per_s": n / secs}


def model_run(dataset: str, length: int, batch: int, steps: int, name: str) -> dict:
    """The trainer's own step (light_model.train: noise, forward, the full loss, backward, AdamW,
    EMA) on batches of the dataset; median seconds per step, the first (warm-up) left out."""
    import tempfile

    from light_model.model import count_parameters
    from light_model.config import train_config
    from light_model.train import Trainer

    cfg = train_config(name, {"data": {"length": length, "split": None}, "optim": {"batch_size": batch},
                              "run": {"val_split": "none"}})
    t = Trainer.create(dataset, tempfile.mkdtemp(prefix="bench-train-"), cfg, say=lambda m: None)
    times = []
    for i, b in enumerate(t._loader()):
        t0 = time.perf_counter()
        t.train_step(b)
        times.append(time.perf_counter() - t0)
        if i + 1 >= steps:
            break
    step = sorted(times[1:])[len(times[1:]) // 2]
    return {"params": count_parameters(t.model), "step_s": step, "windows_per_s": batch / step}


def trainer_run(dataset: str, preset: str, batch: int, steps: int, workers: int) -> dict:
    """``steps`` steps of the trainer's own loop (``Trainer.run``: its DataLoader with ``workers``
    processes, validation and checkpoints out of the way): the wall time, the part spent in
    ``train_step`` and the rest (waiting for batches, starting workers), the epochs crossed."""
    import tempfile

    from light_model.config import train_config
    from light_model.train import Trainer

    cfg = train_config(preset, {"optim": {"batch_size": batch, "steps": steps},
                                "run": {"workers": workers, "val_split": "none", "val_every": 10**9,
                                        "ckpt_every": 10**9, "log_every": 10**9}})
    t = Trainer.create(dataset, tempfile.mkdtemp(prefix="bench-run-"), cfg, say=lambda m: None)
    inner, step = t.train_step, []

    def timed(b):
        t0 = time.perf_counter()
        out = inner(b)
        step.append(time.perf_counter() - t0)
        return out

    t.train_step = timed
    t0 = time.perf_counter()
    t.run()
    wall = time.perf_counter() - t0
    t.close()
    return {"wall_s": wall, "step_s": sum(step), "epochs": t.batches.sampler.epoch, "length": cfg.data.length}


def _child(kind: str, args: list[str]) -> dict:
    out = subprocess.run([sys.executable, __file__, "--child", kind, *args], capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--dataset", action="append", default=[])
    ap.add_argument("--length", type=int, default=240)  # the demo's sequences are 130-269 frames
    ap.add_argument("--batch", type=int, default=32)
    ap.add_argument("--batches", type=int, default=30)
    ap.add_argument("--run-steps", type=int, default=0,
                    help="also time this many steps of the trainer's loop (Trainer.run) with 0, 2 and 4 workers")
    ap.add_argument("--run-preset", default="cpu")
    ap.add_argument("--child", nargs="+")
    args = ap.parse_args()
    if args.child:
        kind, *rest = args.child
        if kind == "run":
            res = trainer_run(rest[0], rest[1], *map(int, rest[2:]))
        elif kind == "loader":
            res = loader_run(rest[0], *map(int, rest[1:]))
        else:
            res = model_run(rest[0], int(rest[1]), int(rest[2]), int(rest[3]), rest[4])
        res["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
        res["worker_rss_mb"] = resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024
        # resident anonymous memory at the end (the peak RSS also counts the pages of memory-mapped
        # shards that were hashed: file-backed, reclaimable, as large as the shards read)
        status = dict(line.split(":", 1) for line in open("/proc/self/status") if ":" in line)
        res["anon_mb"] = int(status.get("RssAnon", "0 kB").split()[0]) / 1024
        print(json.dumps(res))
        return
    print("| what | rows | windows/s | peak RSS, main process (MB) | note |\n|---|---|---|---|---|")
    for name, steps in (("tiny", 6), ("paper", 3)):
        r = _child("model", [args.dataset[0], str(args.length), str(args.batch), str(steps), name])
        print(f"| {name} model, training step, batch {args.batch} x {args.length} | -- | {r['windows_per_s']:.1f} | "
              f"{r['peak_rss_mb']:.0f} | {r['params'] / 1e6:.1f} M parameters, {r['step_s']:.2f} s per step |", flush=True)
    for d in args.dataset:
        for workers in (0, 2):
            r = _child("loader", [d, str(args.length), str(args.batch), str(workers), str(args.batches)])
            print(f"| loader {d}, {workers} workers | {r['rows']} | {r['windows_per_s']:.0f} | {r['peak_rss_mb']:.0f} | "
                  f"anonymous {r['anon_mb']:.0f} MB at the end; largest worker {r['worker_rss_mb']:.0f} MB; opened in {r['open_s']:.1f} s, {r['windows']} windows |", flush=True)
    if args.run_steps:
        print(f"\n| trainer loop, {args.run_preset} preset, batch {args.batch}, {args.run_steps} steps | seconds | in train_step | "
              "the rest (batches, workers) | epochs |\n|---|---|---|---|---|")
        for workers in (0, 2, 4):
            r = _child("run", [args.dataset[0], args.run_preset, str(args.batch), str(args.run_steps), str(workers)])
            print(f"| {workers} workers, {r['length']}-frame windows | {r['wall_s']:.1f} | {r['step_s']:.1f} | "
                  f"{r['wall_s'] - r['step_s']:.1f} | {r['epochs']} |", flush=True)


if __name__ == "__main__":
    main()
