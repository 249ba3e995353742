"""What every exporter shares: the rows to export (streamed, filtered by kind and split), the
output folder that appears whole or not at all, whole-file writes, and the manifest.

An export writes into a staging folder beside its output (``.<name>.partial-<host>-<pid>``) and
renames it to the output when every file and ``manifest.json`` are written: a killed export leaves
no output folder and no half file in one. Its staging folder is removed by the next export to the
same output on the same machine once its process is gone (one of another machine is left alone).
The output must not exist or be an empty folder.
"""

from __future__ import annotations

import io
import json
import os
import shutil
import socket
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.fs as pafs

from schemas.arrow import SEQUENCE_KINDS, SPLITS

from ..records import SequenceRecord, objects_from_table, records_from_table
from ..shards.dataset import Dataset
from ..shards.files import atomic_write, is_uri

KINDS = SEQUENCE_KINDS
SPLIT_CHOICES = (*SPLITS, "all")
DEFAULT_KINDS = ("source", "augmented")
MANIFEST = "manifest.json"
_LOCAL = pafs.LocalFileSystem()
_HOST = "".join(c if c.isalnum() else "_" for c in socket.gethostname()) or "host"


class ExportError(ValueError):
    """A request that cannot be exported (bad format, output, dataset): one line for the user."""


@dataclass
class Selection:
    """Which rows an export takes: their kinds and split; rejected rows are never exported."""

    kinds: tuple[str, ...] = DEFAULT_KINDS
    split: str = "all"

    def __post_init__(self):
        bad = [k for k in self.kinds if k not in KINDS]
        if bad or not self.kinds:
            raise ExportError(f"--kinds: each must be one of {', '.join(KINDS)}, got {', '.join(self.kinds) or 'none'}")
        if self.split not in SPLIT_CHOICES:
            raise ExportError(f"--split: must be one of {', '.join(SPLIT_CHOICES)}, got {self.split!r}")

    def reason_to_skip(self, kind: str, split: str, accepted: bool) -> str | None:
        if kind not in self.kinds:
            return f"kind {kind}"
        if self.split != "all" and split != self.split:
            return f"split {split}"
        if not accepted:
            return "rejected by the quality gate"
        return None


@dataclass
class Tally:
    """Rows exported and rows passed over, by reason (the manifest's ``rows``)."""

    exported: int = 0
    skipped: dict[str, int] = field(default_factory=dict)

    @property
    def passed_over(self) -> int:
        return sum(self.skipped.values())

    def skip(self, reason: str) -> None:
        self.skipped[reason] = self.skipped.get(reason, 0) + 1

    def as_dict(self) -> dict:
        return {"exported": self.exported, "skipped": dict(sorted(self.skipped.items()))}


def total_rows(ds: Dataset) -> int:
    return sum(e.rows or 0 for e in ds.files("sequences"))


def iter_selected(ds: Dataset, selection: Selection, tally: Tally, batch_size: int = 16
                  ) -> Iterator[SequenceRecord]:
    """The dataset's sequence rows that ``selection`` takes, one at a time, a row group of at most
    ``batch_size`` rows in memory; rows passed over are counted in ``tally`` with their reason.
    A row whose motion is not finite is passed over ("motion not finite")."""
    light = ["provenance", "split", "quality"]
    for batch in ds.iter_batches("sequences", batch_size=batch_size):
        table = pa.Table.from_batches([batch])
        keep = []
        prov, split, qual = (table.column(c).to_pylist() for c in light)
        for i in range(table.num_rows):
            why = selection.reason_to_skip(prov[i]["kind"], split[i], bool(qual[i]["accepted"]))
            if why:
                tally.skip(why)
            else:
                keep.append(i)
        if not keep:
            continue
        for rec in records_from_table(table.take(keep)):
            if not all(np.isfinite(a).all() for a in (rec.joints, rec.obj_t, rec.obj_R, rec.hand_rot)):
                tally.skip("motion not finite")
                continue
            yield rec


def read_objects(ds: Dataset) -> dict:
    """Every object of the dataset as a PreparedObject, by id."""
    return {o.object_id: o for o in objects_from_table(ds.read("objects"))}


def npy_bytes(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, np.asarray(a), allow_pickle=False)
    return buf.getvalue()


def npz_bytes(arrays: dict, allow_pickle: bool = False) -> bytes:
    """An uncompressed ``.npz`` of ``arrays``; ``allow_pickle`` for object arrays (lists of dicts)."""
    buf = io.BytesIO()
    if not allow_pickle:
        for k, v in arrays.items():
            if np.asarray(v).dtype == object:
                raise TypeError(f"{k}: an object array needs allow_pickle")
    np.savez(buf, **arrays)
    return buf.getvalue()


def obj_bytes(vertices: np.ndarray, faces: np.ndarray) -> bytes:
    """A Wavefront OBJ of a triangle mesh: vertices (V, 3), faces (F, 3) zero-based."""
    lines = [f"v {x:.7g} {y:.7g} {z:.7g}" for x, y, z in np.asarray(vertices, np.float64)]
    lines += [f"f {a + 1} {b + 1} {c + 1}" for a, b, c in np.asarray(faces, np.int64)]
    return ("\n".join(lines) + "\n").encode()


class Output:
    """The export's output folder while it is written: ``write`` puts whole files into the staging
    folder; ``commit`` writes the manifest and renames the staging folder to the output."""

    def __init__(self, out: str | os.PathLike):
        if is_uri(out):
            raise ExportError(f"--out: a local folder, got {out} (export, then copy the folder to a store)")
        self.out = Path(out).absolute()
        if self.out.exists() and (not self.out.is_dir() or any(self.out.iterdir())):
            raise ExportError(f"--out: {self.out} exists and is not an empty folder (left untouched)")
        self.out.parent.mkdir(parents=True, exist_ok=True)
        _remove_dead_staging(self.out)
        self.staging = self.out.parent / f".{self.out.name}.partial-{_HOST}-{os.getpid()}"
        shutil.rmtree(self.staging, ignore_errors=True)
        self.staging.mkdir()
        self.files = 0
        self.bytes = 0

    def write(self, rel: str, data: bytes) -> None:
        if not self.staging.is_dir():
            raise OSError(f"{self.staging}: the export's staging folder is gone (removed by someone else)")
        path = self.staging / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write(_LOCAL, str(path), data)
        self.files += 1
        self.bytes += len(data)

    def commit(self, manifest: dict) -> dict:
        manifest = dict(manifest, files=self.files + 1, bytes=self.bytes)
        self.write(MANIFEST, (json.dumps(manifest, indent=2, sort_keys=True) + "\n").encode())
        on_disk = sum(1 for p in self.staging.rglob("*") if p.is_file())
        if on_disk != self.files:
            raise OSError(f"{self.staging}: {on_disk} files where {self.files} were written; not committed")
        if self.out.exists():
            self.out.rmdir()  # empty, checked when the export began
        os.rename(self.staging, self.out)
        return manifest

    def abandon(self) -> None:
        shutil.rmtree(self.staging, ignore_errors=True)


def _remove_dead_staging(out: Path) -> None:
    """Remove the staging folders of exports to ``out`` that ran on this machine and died."""
    import glob

    from ..shards.lease import pid_alive

    prefix = f".{out.name}.partial-{_HOST}-"
    for p in out.parent.glob(glob.escape(prefix) + "*"):
        pid = p.name[len(prefix):]
        if p.is_dir() and pid.isdigit() and not pid_alive(int(pid)):
            shutil.rmtree(p, ignore_errors=True)


def base_manifest(ds: Dataset, location: str, fmt: str, format_version: int, selection: Selection) -> dict:
    from ..version import code_version

    return {
        "format": fmt, "format_version": format_version,
        "dataset": str(location), "dataset_lock_sha256": ds.lock_sha256,
        "dataset_format_version": ds.lock.format_version,
        "recipe": ds.lock.recipe_name, "kinds": list(selection.kinds), "split": selection.split,
        "code_version": code_version(),
    }


ProgressFn = Callable[[int, int], None]


class RunningStats:
    """Per-feature mean and standard deviation of rows added a batch at a time (the shards'
    mergeable statistics, pipeline.shards.stats): ``add`` (N, D) values."""

    def __init__(self, width: int):
        from ..shards.stats import compute

        self.stats = compute(np.zeros((0, width)))

    @property
    def count(self) -> int:
        return self.stats.count

    def add(self, values: np.ndarray) -> None:
        from ..shards.stats import compute, merge

        self.stats = merge(self.stats, compute(values))

    @property
    def mean(self) -> np.ndarray:
        return np.array(self.stats.mean)

    def std(self) -> np.ndarray:
        from ..shards.stats import std

        return std(self.stats)
