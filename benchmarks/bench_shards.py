"""Shard I/O throughput: the project's writer/reader (schema checks, fixed row groups, sha256,
temporary-then-rename; reads verified against the recorded hash) against plain pyarrow writing and
reading the same table with the same compression. Prints MB/s of in-memory Arrow data and the
ratio project / plain, best of several rounds measured side by side.

    python benchmarks/bench_shards.py [--rows 400] [--frames 300] [--rounds 5]
"""

from __future__ import annotations

import argparse
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq

from pipeline.records import Provenance, Quality, SequenceRecord, sequences_table
from pipeline.rotation import rotation_about_y
from pipeline.shards.files import resolve
from pipeline.shards.reader import read_shard
from pipeline.shards.writer import ParquetSettings, ShardWriter
from schemas.arrow import SEQUENCE_SCHEMA


def make_table(rows: int, frames: int):
    rng = np.random.default_rng(0)
    recs = []
    for i in range(rows):
        T = frames
        joints = np.cumsum(rng.normal(scale=0.004, size=(T, 52, 3)), 0) + rng.normal(size=(1, 52, 3))
        recs.append(SequenceRecord(
            sequence_id=f"seq-{i:016x}", source_sequence_id=f"seq-{i:016x}", dataset="bench", split="train",
            texts=["a person lifts a box"], fps=30.0, joints=joints, hand_rot=rng.uniform(0, 1, (T, 30)),
            obj_R=rotation_about_y(np.cumsum(rng.normal(scale=0.01, size=T))),
            obj_t=np.cumsum(rng.normal(scale=0.003, size=(T, 3)), 0), object_id="obj-0", object_category="box",
            contacts=rng.uniform(size=(T, 52)) < 0.1, foot_contacts=rng.uniform(size=(T, 4)) < 0.5,
            provenance=Provenance("source"), quality=Quality()))
    return sequences_table(recs)


def timed(fn):
    t = time.perf_counter()
    out = fn()
    return time.perf_counter() - t, out


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--rows", type=int, default=400)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--rounds", type=int, default=5)
    args = ap.parse_args()
    table = make_table(args.rows, args.frames)
    mb = table.nbytes / 1e6
    settings = ParquetSettings()
    tmp = Path(tempfile.mkdtemp(prefix="bench-shards-"))
    best = {"project write": 1e9, "plain write": 1e9, "project read": 1e9, "plain read": 1e9}
    try:
        for r in range(args.rounds):
            proj, plain = tmp / f"p{r}", tmp / f"q{r}"
            plain.mkdir()
            fs, root = resolve(proj)

            def project_write():
                w = ShardWriter(fs, root, "sequences", SEQUENCE_SCHEMA, settings=settings)
                w.write(table)
                return w.close()

            def plain_write():
                pq.write_table(table, plain / "part-0.parquet", row_group_size=settings.row_group_rows,
                               compression=settings.compression, compression_level=settings.compression_level)

            t, entries = timed(project_write)
            best["project write"] = min(best["project write"], t)
            t, _ = timed(plain_write)
            best["plain write"] = min(best["plain write"], t)
            t, _ = timed(lambda: [read_shard(fs, root, e) for e in entries])
            best["project read"] = min(best["project read"], t)
            t, _ = timed(lambda: pq.read_table(plain / "part-0.parquet"))
            best["plain read"] = min(best["plain read"], t)
            shutil.rmtree(proj)
            shutil.rmtree(plain)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"table: {args.rows} sequences x {args.frames} frames, {mb:.0f} MB in memory; best of {args.rounds}")
    for k, v in best.items():
        print(f"  {k:<14} {v * 1000:8.1f} ms  {mb / v:8.1f} MB/s")
    print(f"write ratio project/plain: {best['plain write'] / best['project write']:.2f}")
    print(f"read  ratio project/plain: {best['plain read'] / best['project read']:.2f}")


if __name__ == "__main__":
    main()
