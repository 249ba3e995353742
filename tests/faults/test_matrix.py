"""The fault and bad-input matrix (issue: fault matrix): every command against each class of
degenerate input and fault, one table of cases. Each case makes its inputs in a fresh folder (a
recipe, source files, or a damaged copy of a committed build) and runs commands in order; each
command must end with its stated exit code -- 0 with a stated result, 1 for a failed check, 2 with
one line naming the problem -- with no traceback, and a command that fails leaves the committed
dataset's lock byte for byte as it was.

The same faults on a dataset kept in S3 (moto's server, conftest ``s3``) are cases of their own
(``S3: ...``): the dataset is a prefix of a bucket of its own, and the store's own faults (a
missing bucket, an endpoint that does not answer, a store that refuses writes half-way) join them.

``LIGHT_HOI_FAULT_TABLE=FILE pytest tests/faults`` writes the outcomes as a markdown table (case x
command -> exit code and the line that states the outcome; tests/conftest.py)."""

from __future__ import annotations

import contextlib
import hashlib
import io
import json
import resource
import shutil
import signal
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import pytest
import trimesh
import yaml

from flows.cli import main
from pipeline.shards.lease import BuildLease

BASE = {"name": "fault", "output": "out", "seed": 0, "targets_per_sequence": 1, "correspondence": {"steps": 3},
        "retarget": {"iterations": 4, "min_iterations": 2}, "shards": {"target_bytes": 1 << 20, "row_group_rows": 4}}
SYN = [{"kind": "synthetic", "instances_per_category": 2, "categories": ["box", "bottle"]}]
TWO = {"objects": SYN, "sources": [{"kind": "synthetic", "num_sequences": 2}]}
NPZ = [{"kind": "joints_npz", "path": "seqs"}]
FLAT = "v 0 0 0\nv 1 0 0\nv 0 0 1\nf 1 2 3\n"  # one triangle: no volume, rejected at ingest


# --------------------------------------------------------------------------- inputs the cases write

_EXPORTED: dict = {}


def _synthetic_box_sequence():
    """A synthetic box sequence with its object mesh (made once per session)."""
    if not _EXPORTED:
        from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

        objs = synthetic_objects(2, 0, ("box",))
        raw = synthetic_sequence(0, objs, 0)
        obj = next(o for o in objs if o.prepared.name == raw.object_name)
        _EXPORTED.update(joints=raw.joints, obj_rot=raw.obj_R, obj_trans=raw.obj_t, texts=np.array(raw.texts),
                         vertices=obj.instance.vertices, faces=obj.instance.faces)
    return _EXPORTED


def _npz(folder: Path, name: str = "s0", edit: Callable[[dict], dict] | None = None, fps: float = 30.0) -> None:
    """One joints_npz source file (and its mesh) under ``folder/seqs``, changed by ``edit``."""
    s = _synthetic_box_sequence()
    seqs = folder / "seqs"
    (seqs / "box").mkdir(parents=True, exist_ok=True)
    trimesh.Trimesh(s["vertices"], s["faces"]).export(seqs / "box" / "crate.obj")
    d = {"joints": s["joints"], "obj_rot": s["obj_rot"], "obj_trans": s["obj_trans"], "fps": fps, "up_axis": "y",
         "object": "box/crate.obj", "object_category": "box", "texts": s["texts"]}
    np.savez(seqs / f"{name}.npz", **(edit(d) if edit else d))


def _frames(n: int) -> Callable[[dict], dict]:
    def edit(d):
        idx = np.arange(n) % len(d["joints"])
        return {**d, "joints": d["joints"][idx], "obj_rot": d["obj_rot"][idx], "obj_trans": d["obj_trans"][idx]}
    return edit


def _hands_away(static: bool) -> Callable[[dict], dict]:
    """The person 3 m to the side: no joint near the object (which moves alone, or not at all)."""
    def edit(d):
        j = d["joints"] + [3.0, 0.0, 0.0]
        if static:
            return {**d, "joints": j, "obj_rot": np.repeat(d["obj_rot"][:1], len(j), 0),
                    "obj_trans": np.repeat(d["obj_trans"][:1], len(j), 0)}
        return {**d, "joints": j}
    return edit


def _bad_frame(value: float) -> Callable[[dict], dict]:
    def edit(d):
        j = d["joints"].copy()
        j[5, 3, 1] = value
        return {**d, "joints": j}
    return edit


def _mesh(path: Path, text: str | None = None, box: float | None = None) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    if text is not None:
        path.write_text(text)
    else:
        m = trimesh.creation.box(extents=(box, box * 0.6, box * 0.8))
        m.apply_translation([0, box * 0.3, 0])
        m.export(path)


def every_source_rejected(f):
    (f / "seqs").mkdir()
    (f / "seqs" / "flat.obj").write_text(FLAT)
    _npz(f, edit=lambda d: {**d, "object": "flat.obj"})
    return {"objects": [{"kind": "synthetic", "instances_per_category": 3, "categories": ["box", "bottle"]}],
            "sources": NPZ}


def every_target_rejected(f):
    _npz(f)
    _mesh(f / "lib" / "box" / "flat.obj", FLAT)
    _mesh(f / "lib" / "box" / "flat2.obj", FLAT)
    return {"objects": [{"kind": "mesh_folder", "path": "lib"}], "sources": NPZ}


def one_object_per_category(f):
    return {"objects": [{"kind": "synthetic", "instances_per_category": 1, "categories": ["box", "bottle"]}],
            "sources": [{"kind": "synthetic", "num_sequences": 2}]}


def tiny_and_huge_targets(f, size_ratio=None):
    _npz(f)
    _mesh(f / "lib" / "box" / "tiny.obj", box=0.01)
    _mesh(f / "lib" / "box" / "huge.obj", box=5.0)
    return {"objects": [{"kind": "mesh_folder", "path": "lib"}], "sources": NPZ, "targets_per_sequence": 2,
            **({"size_ratio": size_ratio} if size_ratio else {})}


def duplicate_ids(f):
    _npz(f)
    shutil.copytree(f / "seqs", f / "seqs2")  # the same sequence and mesh again, in a second source
    return {"objects": SYN, "sources": NPZ + [{"kind": "joints_npz", "path": "seqs2"}], "targets_per_sequence": 0}


def npz_with(edit=None, fps=30.0):
    def make(f):
        _npz(f, edit=edit, fps=fps)
        return {"objects": SYN, "sources": NPZ}
    return make


def ablation_without_unseen_objects(f):
    """An ablation recipe whose dataset's split holds out no object: nothing to compare on unseen
    objects, refused before any work."""
    dataset = {k: v for k, v in {**BASE, **TWO}.items() if k not in ("name", "output")}
    (f / "ablate.yaml").write_text(yaml.safe_dump({"name": "abl", "output": "abl", "dataset": {
        **dataset, "split": {"by": "sequence", "test_fraction": 0.5}}}))
    return TWO


def recipe(**over):
    return lambda f: {**TWO, **over}


# --------------------------------------------------------------------------- faults on a committed build


class Where:
    """The case's dataset: the folder ``f/out``, or (``store``) a prefix of a bucket of the S3
    server reached at ``endpoint`` (the server itself, or a proxy in front of it)."""

    def __init__(self, f: Path, s3=None, bucket: str | None = None, endpoint: str | None = None):
        self.f, self.s3, self.bucket = f, s3, bucket
        self.held: list = []  # leases a fault holds for the case (released after it)
        self.location = str(f / "out") if s3 is None else \
            f"s3://{bucket}/out?endpoint_override={endpoint or s3.endpoint}&scheme=http"

    def _client(self):
        return self.s3.client()

    def read(self, rel: str) -> bytes | None:
        if self.s3 is None:
            p = self.f / "out" / rel
            return p.read_bytes() if p.is_file() else None
        try:
            return self._client().get_object(Bucket=self.bucket, Key=f"out/{rel}")["Body"].read()
        except Exception as exc:  # noqa: BLE001 -- botocore's: only "not there" means None
            if _missing(exc):
                return None
            raise

    def write(self, rel: str, data: bytes) -> None:
        if self.s3 is None:
            (self.f / "out" / rel).write_bytes(data)
        else:
            self._client().put_object(Bucket=self.bucket, Key=f"out/{rel}", Body=data)

    def delete(self, rel: str) -> None:
        if self.s3 is None:
            (self.f / "out" / rel).unlink()
        else:
            self._client().delete_object(Bucket=self.bucket, Key=f"out/{rel}")

    def files(self, prefix: str = "") -> list[str]:
        if self.s3 is None:
            root = self.f / "out"
            return sorted(p.relative_to(root).as_posix() for p in (root / prefix).rglob("*") if p.is_file()) \
                if (root / prefix).is_dir() else []
        try:
            return sorted(k for k in self.s3.keys(self.bucket, "out") if k.startswith(prefix))
        except Exception as exc:  # noqa: BLE001
            if _missing(exc):
                return []
            raise

    def hold(self, lease) -> None:
        self.held.append(lease)

    def upload(self, folder: Path) -> None:
        """Copy the committed build in ``folder`` to the bucket (made here)."""
        self.s3.bucket(self.bucket)
        for p in folder.rglob("*"):
            if p.is_file():
                self.write(p.relative_to(folder).as_posix(), p.read_bytes())


def _all_items_staged(w: Where, n: int) -> None:
    staged = [k for k in w.files(".staging/items/") if k.endswith(".parquet")]
    assert len(staged) == n, f"{len(staged)} items staged, expected {n}"


def _lock(w: Where) -> dict:
    return json.loads(w.read("lock.json"))


def shard_deleted(w: Where) -> None:
    w.delete(next(x["path"] for x in _lock(w)["files"] if x["table"] == "sequences"))


def model_deleted(w: Where) -> None:
    for m in w.files("models/"):
        w.delete(m)


def newer_lock(w: Where) -> None:
    lock = _lock(w)
    lock["format_version"] += 1
    w.write("lock.json", json.dumps(lock).encode())


def lock_not_json(w: Where) -> None:
    w.write("lock.json", b"{not json")


def truncated_shard(w: Where) -> None:
    seq = next(x["path"] for x in _lock(w)["files"] if x["table"] == "sequences")
    w.write(seq, w.read(seq)[:-100])


def flipped_byte(w: Where) -> None:
    seq = next(x["path"] for x in _lock(w)["files"] if x["table"] == "sequences")
    data = bytearray(w.read(seq))
    data[len(data) // 2] ^= 0x01
    w.write(seq, bytes(data))


def more_sequences(w: Where) -> None:
    recipe = w.f / "recipe.yaml"
    recipe.write_text(recipe.read_text().replace("num_sequences: 2", "num_sequences: 4"))


# --------------------------------------------------------------------------- commands


def _first(w: Where, kind: str = "source") -> str:
    try:
        return next(e["sequence_id"] for e in _lock(w)["items"] if e["kind"] == kind)
    except (OSError, StopIteration, ValueError, TypeError):
        return "seq-none"


TINY_MODEL = {"model": {"width": 32, "ff": 64}, "data": {"length": 24}, "optim": {"batch_size": 4, "warmup_steps": 1},
              "run": {"val_split": "none", "ckpt_every": 100}}


def argv(command: str, w: Where, run: Path | None) -> list[str]:
    """The command line of ``command`` for the case's dataset ``w`` (its folder ``w.f``)."""
    f, out = w.f, w.location
    here = [] if w.s3 is None else ["--out", out]  # a build onto the store: the recipe's output replaced
    if command == "train":
        (f / "train.yaml").write_text(yaml.safe_dump(TINY_MODEL))
        return ["train", "--dataset", out, "--out", str(f / "run"), "--steps", "2", "--config", str(f / "train.yaml")]
    return {
        "augment": ["augment", str(f / "recipe.yaml"), "--runner", "threads", "--workers", "1", *here],
        "ingest": ["ingest", str(f / "recipe.yaml"), *here],
        "validate": ["validate", out], "info": ["info", out], "report": ["report", out, "--no-pictures"],
        "view": ["view", out, _first(w), "--out", str(f / "view.html")],
        "view-missing": ["view", out, "seq-nowhere", "--out", str(f / "view.html")],
        "correspondence": ["correspondence", "train", "--dataset", out, "--category", "box", "--steps", "2",
                           "--out", str(f / "corr.pt")],
        "correspondence-eval": ["correspondence", "eval", "--dataset", out, "--ckpt", str(f / "ev.pt")],
        "retarget": ["retarget", "--dataset", out, "--sequence", _first(w), "--target", "obj-nowhere",
                     "--out", str(f / "one.npz")],
        "sample": ["sample", "--ckpt", str(run), "--test-set", out, "--split", "train", "--limit", "1", "--steps", "2",
                   "--out", str(f / "samples")],
        "evaluator": ["evaluator", "train", "--dataset", out, "--out", str(f / "ev.pt"), "--steps", "2"],
        "ablate": ["ablate", str(f / "ablate.yaml")],
        "eval": ["eval", "--dataset", out, "--samples", out, "--evaluator", str(f / "ev.pt"), "--out", str(f / "e")],
    }[command]


@dataclass(frozen=True)
class Case:
    make: Callable[[Path], dict] | None  # writes inputs, returns recipe parts (None: a copy of the shared build)
    runs: tuple[tuple[str, int, str | tuple[str, ...]], ...]  # (command, exit code, text(s) its output must contain)
    fault: Callable[[Where], None] | None = None  # applied to the copied build's output before the runs
    limit_bytes: int | None = None  # largest file a command may write (a full disk), for the augment runs
    same_lock: bool = False  # after the runs, the lock is the one before the fault (a rebuild heals to the same bytes)
    after: Callable[[Where], None] | None = None  # more checks on the case's dataset after the runs
    store: str | None = None  # on S3: "s3" (the server), "full" (through a proxy refusing shard writes),
    #                           "no bucket" (a bucket that does not exist), "no endpoint" (nothing answers)


SKIPS = "skip acceptance_rate"
CASES: dict[str, Case] = {
    # empty results
    "every source rejected": Case(every_source_rejected, (
        ("augment", 0, "0 sequences (0 source"), ("validate", 0, "OK: 0 sequences, 6 objects"),
        ("info", 0, "rejected inputs: 2"),
        ("report", 0, (SKIPS, "skip mean_ch_f1", "skip mean_penetration:", "warn rejected_inputs: 2.0")),
        ("view-missing", 2, "0 sequences"),
        ("train", 2, "no accepted source+augmented rows"), ("evaluator", 2, "0 captioned source rows"),
        ("correspondence", 0, "done in"))),
    "every target rejected": Case(every_target_rejected, (
        ("augment", 0, "1 sequences (1 source, 0 augmented"), ("info", 0, "flat.obj: fewer than 4 usable faces"),
        ("report", 0, SKIPS))),
    "one object per category": Case(one_object_per_category, (
        ("augment", 0, "0 augmented accepted"), ("report", 0, SKIPS), ("view", 0, "wrote"))),
    "targets_per_sequence > category": Case(recipe(targets_per_sequence=10), (
        ("augment", 0, "plan: 2 items"), ("validate", 0, "OK: 4 sequences"))),
    "split without train rows": Case(recipe(split={"by": "object", "held_out": ["box", "bottle"]}), (
        ("augment", 0, "checks warn"), ("report", 0, "warn empty_splits: 1.0 (no train rows)"),
        ("train", 2, "split 'train'"))),
    "split without test rows": Case(recipe(split={"by": "sequence", "test_fraction": 0.0}), (
        ("augment", 0, "checks warn"), ("report", 0, "warn empty_splits: 1.0 (no test rows)"))),
    "split of only test rows": Case(recipe(split={"by": "sequence", "test_fraction": 1.0}), (
        ("augment", 2, "split.test_fraction"), ("validate", 1, "no committed dataset"))),
    "every item rejected by the gate": Case(recipe(quality={"min_ch_f1": 1.0, "max_penetration": 0.0}), (
        ("augment", 1, "acceptance_rate 0 (fail < 0.5)"), ("validate", 1, "no committed dataset"))),
    # degenerate inputs
    "1-frame sequence": Case(npz_with(_frames(1)), (
        ("augment", 0, "0 sequences"), ("info", 0, "with T >= 2, got (1, 52, 3)"))),
    "2-frame sequence": Case(npz_with(_frames(2)), (
        ("augment", 0, "1 sequences (1 source"), ("validate", 0, "OK: 1 sequences"))),
    "2 frames at 60 fps (1 at 30)": Case(npz_with(_frames(2), fps=60.0), (
        ("augment", 0, "0 sequences"), ("info", 0, "1 frame at 30 fps; at least 2 are needed"))),
    "no contact, object moving": Case(npz_with(_hands_away(static=False)), (
        ("augment", 0, "1 source sequences without contact are not augmented"),
        ("report", 0, SKIPS))),
    "object never touched": Case(npz_with(_hands_away(static=True)), (
        ("augment", 0, "1 source sequences without contact are not augmented"),
        ("retarget", 2, "obj-nowhere"))),
    "NaN joints in one frame": Case(npz_with(_bad_frame(np.nan)), (
        ("augment", 0, "0 sequences"), ("info", 0, "joints: NaN or inf in 1 of"))),
    "inf joints in one frame": Case(npz_with(_bad_frame(np.inf)), (
        ("ingest", 0, "1 rejected"), ("info", 0, "(frame 5)"))),
    "10,000 frames": Case(npz_with(_frames(10_000)), (
        ("ingest", 0, "10000 frames"), ("validate", 0, "OK: 1 sequences"), ("view", 0, "wrote"))),
    # the recipe's size_ratio (0.5-2x by default) keeps them out of the pairs; allowed, they are rejected
    "1 cm and 5 m targets": Case(tiny_and_huge_targets, (
        ("augment", 0, "plan: 0 items"), ("validate", 0, "OK: 1 sequences"))),
    "1 cm and 5 m targets, any size allowed": Case(lambda f: tiny_and_huge_targets(f, {"default": [0.001, 1000]}), (
        ("augment", 1, "acceptance_rate 0 (fail < 0.5)"), ("validate", 1, "no committed dataset"))),
    "duplicate sequence across sources": Case(duplicate_ids, (
        ("augment", 0, "1 sequences (1 source"), ("info", 0, "seqs2/s0.npz: duplicate of"))),
    "ablation without unseen objects": Case(ablation_without_unseen_objects, (
        ("ablate", 2, "dataset.split"),)),
    # environment faults, on a copy of a committed build
    "shard deleted between builds": Case(None, (
        ("validate", 1, "missing: listed in the lock"), ("report", 1, "fail checksums"),
        ("augment", 0, "previous dataset damaged"), ("validate", 0, "OK: 4 sequences")), fault=shard_deleted,
        same_lock=True),
    "shard truncated": Case(None, (
        ("validate", 1, "FAIL"), ("augment", 0, "previous dataset damaged"), ("validate", 0, "OK")),
        fault=truncated_shard, same_lock=True),
    "model deleted between builds": Case(None, (
        ("augment", 0, "1 models trained"), ("validate", 0, "OK: 4 sequences")), fault=model_deleted, same_lock=True),
    # concurrency: a build holds the output (this process's claim, alive) while others come
    "another build holds the output": Case(None, (
        ("augment", 2, "another build"), ("validate", 0, "OK: 4 sequences"), ("info", 0, "sequences 4"),
        ("report", 0, "report warn"), ("view", 0, "wrote")),
        fault=lambda w: w.hold(BuildLease(w.location).__enter__())),
    "lock of a newer format": Case(None, (
        ("validate", 1, "format version"), ("info", 2, "format version"), ("report", 2, "format version"),
        ("view", 2, "format version"), ("augment", 2, "is newer than this code's"),
        ("ingest", 2, "is newer than this code's"), ("train", 2, "format version")), fault=newer_lock),
    "disk full while writing": Case(None, (
        ("augment", 2, "File too large"), ("validate", 0, "OK: 4 sequences")),
        fault=more_sequences,
        limit_bytes=1_000_000,  # the staged sources and items fit, the new 1.15 MB sequences shard does not
        after=lambda w: _all_items_staged(w, 2)),  # both new items (2 are reused): the write failed in write-shards
    "output not a folder": Case(recipe(output="recipe.yaml/out"), (
        ("augment", 2, "Not a directory"), ("ingest", 2, "Not a directory"))),
    "bad model inputs": Case(None, (
        ("sample", 2, "checkpoint"), ("eval", 2, "ev.pt"), ("correspondence-eval", 2, "not a correspondence checkpoint"),
        ("view-missing", 2, "no sequence 'seq-nowhere'"),
        ("retarget", 2, "obj-nowhere"))),
    # the same faults on a dataset kept in S3, and the store's own
    "S3: shard deleted between builds": Case(None, (
        ("validate", 1, "missing: listed in the lock"), ("report", 1, "fail checksums"),
        ("augment", 0, "previous dataset damaged"), ("validate", 0, "OK: 4 sequences")), fault=shard_deleted,
        same_lock=True, store="s3"),
    "S3: shard truncated": Case(None, (
        ("validate", 1, "truncated"), ("augment", 0, "previous dataset damaged"), ("validate", 0, "OK")),
        fault=truncated_shard, same_lock=True, store="s3"),
    "S3: a flipped byte in a shard": Case(None, (
        ("validate", 1, "corrupt: sha256"), ("report", 1, "fail checksums"),
        ("augment", 0, "previous dataset damaged"), ("validate", 0, "OK: 4 sequences")),
        fault=flipped_byte, same_lock=True, store="s3"),
    "S3: model deleted between builds": Case(None, (
        ("augment", 0, "1 models trained"), ("validate", 0, "OK: 4 sequences")), fault=model_deleted,
        same_lock=True, store="s3"),
    "S3: another build holds the lease": Case(None, (
        ("augment", 2, "another build"), ("ingest", 2, "another build"), ("validate", 0, "OK: 4 sequences"),
        ("view", 0, "wrote")), fault=lambda w: w.hold(BuildLease(w.location).__enter__()), store="s3"),
    "S3: lock of a newer format": Case(None, (
        ("validate", 1, "format version"), ("info", 2, "format version"), ("augment", 2, "is newer than this code's"),
        ("train", 2, "format version")), fault=newer_lock, store="s3"),
    "S3: lock that is not JSON": Case(None, (
        ("validate", 1, "lock.json: not valid JSON"), ("info", 2, "not valid JSON"), ("view", 2, "not valid JSON"),
        ("augment", 0, "previous dataset not reusable"), ("validate", 0, "OK: 4 sequences")),
        fault=lock_not_json, store="s3"),
    "S3: store full while writing": Case(None, (
        ("augment", 2, "XMinioStorageFull"), ("validate", 0, "OK: 4 sequences")), fault=more_sequences,
        store="full", after=lambda w: _all_items_staged(w, 2)),
    "S3: bucket missing": Case(None, (
        ("augment", 2, "bucket 'missing-bucket' does not exist"), ("ingest", 2, "does not exist"),
        ("validate", 2, "does not exist"), ("info", 2, "does not exist"), ("train", 2, "does not exist")),
        store="no bucket"),
    "S3: endpoint that does not answer": Case(None, (
        ("augment", 2, "store unreachable"), ("validate", 2, "store unreachable"), ("view", 2, "store unreachable")),
        store="no endpoint"),
}


def _missing(exc: BaseException) -> bool:
    from pipeline.shards.files import s3_error_code

    return s3_error_code(exc) in ("NoSuchKey", "NoSuchBucket", "404")


def _sha(w: Where) -> str | None:
    data = w.read("lock.json")
    return None if data is None else hashlib.sha256(data).hexdigest()


@contextlib.contextmanager
def _file_size_limit(limit: int | None):
    """Writes past ``limit`` bytes fail with EFBIG in this process (a full disk, portably)."""
    if limit is None:
        yield
        return
    soft, hard = resource.getrlimit(resource.RLIMIT_FSIZE)
    old = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
    resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))
    try:
        yield
    finally:
        resource.setrlimit(resource.RLIMIT_FSIZE, (soft, hard))
        signal.signal(signal.SIGXFSZ, old)


def run_command(args: list[str], limit: int | None = None) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err), _file_size_limit(limit):
        rc = main(args)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def committed(tmp_path_factory, prefect_harness):
    """The two-sequence recipe built once (copied by the fault cases)."""
    f = tmp_path_factory.mktemp("committed")
    (f / "recipe.yaml").write_text(yaml.safe_dump({**BASE, **TWO}))
    rc, _, err = run_command(argv("augment", Where(f), None))
    assert rc == 0, err
    return f


@pytest.fixture(scope="module")
def run_dir(tiny_dataset, tmp_path_factory):
    from conftest import train_tiny_run

    return train_tiny_run(tiny_dataset, tmp_path_factory.mktemp("faultrun") / "run")


OUTCOMES: dict[str, list[tuple[str, int, str]]] = {}


@pytest.mark.parametrize("name", list(CASES))
def test_fault_matrix(name, committed, run_dir, prefect_harness, tmp_path, request):
    case = CASES[name]
    f = tmp_path / "case"
    if case.make is None:
        shutil.copytree(committed, f)
    else:
        f.mkdir()
        (f / "recipe.yaml").write_text(yaml.safe_dump({**BASE, **case.make(f)}))
    w, proxy = _where(case, f, request)
    try:
        _run_case(name, case, f, w, run_dir)
        if case.store in ("no bucket", "no endpoint"):  # nothing was written anywhere
            assert w.files() == [], name
    finally:
        for lease in w.held:
            lease.release()
        if proxy is not None:
            proxy.stop()


def _where(case: Case, f: Path, request):
    """The case's dataset (on S3: the committed build copied to a bucket of its own), and the proxy
    its location goes through (or None)."""
    if case.store is None:
        return Where(f), None
    from conftest import FaultProxy, free_port

    s3 = request.getfixturevalue("s3")
    bucket = "case-" + hashlib.sha256(f"{f}".encode()).hexdigest()[:12]
    if case.store == "no bucket":
        return Where(f, s3, "missing-bucket"), None
    if case.store == "no endpoint":
        return Where(f, s3, bucket, f"127.0.0.1:{free_port()}"), None
    proxy = FaultProxy(s3.endpoint, refuse=rf"^/{bucket}/out/(objects|sequences)/part-") if case.store == "full" else None
    w = Where(f, s3, bucket, None if proxy is None else proxy.endpoint)
    w.upload(f / "out")
    shutil.rmtree(f / "out")  # the dataset is the bucket's now
    return w, proxy


def _run_case(name: str, case: Case, f: Path, w: Where, run_dir: Path) -> None:
    initial = _sha(w)
    if case.fault is not None:
        case.fault(w)
    if name == "bad model inputs":
        (f / "ev.pt").write_bytes(b"not a checkpoint")
        run = f / "badrun"
        run.mkdir()
        (run / "checkpoint.pt").write_bytes((run_dir / "checkpoint.pt").read_bytes()[:2000])  # truncated
    else:
        run = run_dir
    seen = OUTCOMES.setdefault(name, [])
    for command, code, text in case.runs:
        lock = _sha(w)
        rc, out, err = run_command(argv(command, w, run), case.limit_bytes if command == "augment" else None)
        said = out + err
        texts = (text,) if isinstance(text, str) else text
        seen.append((command, rc, _stated(err if rc == 2 else said, texts[0])))
        assert "Traceback" not in said, (name, command, said[-3000:])
        assert rc == code, (name, command, rc, said[-3000:])
        for t in texts:
            assert t in said, (name, command, t, said[-3000:])
        if rc == 2:
            assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), (name, command, err)
        if rc != 0:  # a failing command changes no committed dataset
            assert _sha(w) == lock, (name, command)
        if command in ("augment", "ingest") and rc != 0:
            # nothing half-written is left: no temporaries, no shard the committed lock does not list
            # (the staging area keeps finished work for the next attempt, by design)
            listed = {x["path"] for x in _lock(w)["files"]} if lock else set()
            stray = [p for p in w.files() if ".tmp" in p.rsplit("/", 1)[-1] or (
                p.count("/") == 1 and p.split("/")[0] in ("objects", "sequences") and p not in listed)]
            assert not stray, (name, command, stray)
    if case.same_lock:
        assert _sha(w) == initial, name
    if case.after is not None:
        case.after(w)


def _stated(text: str, want: str) -> str:
    """The output line that holds ``want`` (for the table)."""
    return next((ln.strip() for ln in text.splitlines() if want in ln), want)[:110]
