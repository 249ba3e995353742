"""Datasets on object storage, against a real S3 endpoint (moto's server, conftest ``s3``): a build
into S3 equals the local build byte for byte; every command reads (and where it writes, writes) an
S3 dataset; a flipped byte is caught; the build lease; a build killed mid-retarget on S3 resumes
to the same bytes; bad locations and a store that refuses writes half-way."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from conftest import ROOT, free_port
from flows.cli import main
from pipeline.records import records_from_table
from pipeline.shards.dataset import Dataset
from pipeline.shards.lease import BuildLease, BuildLocked

DATA = ("lock.json", "info.json", "stats.json")
LAPSE = 3.3  # seconds for a 2 s claim to lapse (the store's clock counts whole seconds)


def _local_files(folder: Path) -> dict[str, bytes]:
    """The committed dataset's files (lock, info, stats, shards, models) by relative path."""
    return {p.relative_to(folder).as_posix(): p.read_bytes() for p in folder.rglob("*")
            if p.is_file() and (p.name in DATA or p.parent.name in ("objects", "sequences", "models"))}


def _store_files(s3, bucket: str, prefix: str) -> dict[str, bytes]:
    return {k: v for k, v in s3.keys(bucket, prefix).items()
            if k in DATA or k.split("/")[0] in ("objects", "sequences", "models")}


def _run(*args) -> tuple[int, str, str]:
    import contextlib
    import io

    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main([str(a) for a in args])
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def on_s3(augmented_dataset, s3, prefect_harness):
    """The shared augmentation recipe built into S3 (with the recipe file of the local build, so the
    inputs are named alike): (recipe folder, S3 location)."""
    uri = s3.uri("built", "aug")
    rc, out, err = _run("augment", augmented_dataset / "recipe.yaml", "--runner", "threads", "--workers", "2",
                        "--out", uri)
    assert rc == 0, out + err
    return augmented_dataset, uri


def test_a_build_into_s3_equals_the_local_build_byte_for_byte(on_s3, s3):
    folder, uri = on_s3
    local, store = _local_files(folder / "out"), _store_files(s3, "built", "aug")
    assert set(store) == set(local) and len(local) > 5
    assert all(store[k] == local[k] for k in local), [k for k in local if store[k] != local[k]]
    everything = s3.keys("built", "aug")
    assert not [k for k in everything if k.startswith(".staging") or k.endswith("/") or not k], sorted(everything)
    assert {"reports/index.html", "reports/checks.json"} <= set(everything)


def test_commands_read_and_write_s3_datasets(on_s3, s3, tmp_path):
    folder, uri = on_s3
    ds = Dataset.open(uri)
    source = next(e for e in ds.lock.items if e.kind == "source")
    augmented = next(e.sequence_id for e in ds.lock.items if e.kind == "augmented")
    assert _run("validate", uri)[:2] == (0, f"OK: 12 sequences, 7 objects, {len(ds.lock.files)} files verified\n")
    assert "sequences 12" in _run("info", uri)[1]
    rc, out, _ = _run("report", uri, "--no-pictures", "--out", s3.uri("built", "report-again"))
    written = s3.keys("built", "report-again")  # the report's files right under --out, not in reports/
    assert rc == 0 and "index.html" in written and not any(k.startswith("reports/") for k in written), sorted(written)
    assert f": s3://built/report-again/index.html ({len(written['index.html']) / 1e6:.2f} MB" in out, out
    assert _run("view", uri, augmented, "--out", tmp_path / "v.html")[0] == 0
    assert _run("correspondence", "train", "--dataset", uri, "--category", "box", "--steps", "2", "--threads", "1",
                "--out", tmp_path / "c.pt")[0] == 0
    assert _run("correspondence", "eval", "--dataset", uri, "--ckpt", tmp_path / "c.pt", "--pairs", "2")[0] == 0
    assert _run("retarget", "--dataset", uri, "--sequence", source.sequence_id, "--target", source.object_id,
                "--model", tmp_path / "c.pt", "--settings", _settings(tmp_path), "--out", tmp_path / "r.npz")[0] == 0
    (tmp_path / "t.yaml").write_text(yaml.safe_dump({
        "model": {"width": 32, "ff": 64}, "data": {"length": 24, "split": None},
        "optim": {"batch_size": 4, "warmup_steps": 1}, "run": {"val_split": "none", "ckpt_every": 100, "workers": 2}}))
    rc, out, err = _run("train", "--dataset", uri, "--out", tmp_path / "run", "--steps", "3", "--config", tmp_path / "t.yaml")
    assert rc == 0, out + err
    samples = s3.uri("built", "samples")
    rc, out, err = _run("sample", "--ckpt", tmp_path / "run", "--test-set", uri, "--split", "train", "--num", "2",
                        "--steps", "2", "--out", samples)
    assert rc == 0 and "wrote 8 samples" in out, out + err
    assert _run("validate", samples)[0] == 0
    rc, _, err = _run("sample", "--ckpt", tmp_path / "run", "--test-set", uri, "--split", "train", "--steps", "2",
                      "--out", samples)
    assert rc == 2 and "is not empty" in err, err
    rc, out, err = _run("sample", "--ckpt", tmp_path / "run", "--text", "a person lifts a box", "--object",
                        source.object_id, "--dataset", uri, "--steps", "2", "--out", s3.uri("built", "one"))
    assert rc == 0, out + err
    (tmp_path / "ev.yaml").write_text(yaml.safe_dump({"batch_size": 4, "width": 32, "ff": 64, "latent": 16}))
    rc, out, err = _run("evaluator", "train", "--dataset", uri, "--out", tmp_path / "ev.pt", "--steps", "2",
                        "--config", tmp_path / "ev.yaml")
    assert rc == 0, out + err
    rc, out, err = _run("eval", "--dataset", uri, "--samples", samples, "--evaluator", tmp_path / "ev.pt",
                        "--split", "train", "--rprecision-batch", "4", "--out", tmp_path / "e")
    assert rc == 0 and (tmp_path / "e.md").is_file(), out + err


def _settings(tmp_path: Path) -> Path:
    path = tmp_path / "rt.yaml"
    path.write_text(yaml.safe_dump({"retarget": {"iterations": 4, "min_iterations": 2}}))
    return path


def test_training_reads_an_s3_dataset_by_verified_range(on_s3, s3):
    """The trainer's loader fetches a shard's column chunks it needs, not the file; each range is
    checked against the lock's segment digests, so a flipped byte is refused where it is read."""
    from light_model.data import WindowConfig, WindowDataset
    from pipeline.shards.reader import SegmentFile

    _, uri = on_s3
    ds = WindowDataset(uri, WindowConfig(length=24, split=None))
    rows = records_from_table(Dataset.open(uri).read("sequences"))
    trainable = [r for r in rows if r.quality.accepted and r.provenance.kind in ("source", "augmented")]
    assert len(trainable) > 6 and len(ds.rows) == len(trainable) and ds[0]["x"].shape == (24, 195)
    entry = max(Dataset.open(uri).files("sequences"), key=lambda e: e.bytes)
    fs, root = Dataset.open(uri).fs, Dataset.open(uri).root
    import pyarrow.parquet as pq

    f = SegmentFile(fs, root, entry)
    pq.ParquetFile(f).read_row_group(0, columns=["sequence_id", "num_frames"])
    assert 0 < f.fetched < entry.bytes / 2, (f.fetched, entry.bytes)


def test_a_flipped_byte_in_an_s3_shard_is_caught(on_s3, s3):
    folder, uri = on_s3
    copy = s3.uri("flipped", "aug")
    client = s3.client()
    for key, data in s3.keys("built", "aug").items():
        client.put_object(Bucket="flipped", Key=f"aug/{key}", Body=data)
    entry = max(Dataset.open(copy).files("sequences"), key=lambda e: e.bytes)
    data = bytearray(client.get_object(Bucket="flipped", Key=f"aug/{entry.path}")["Body"].read())
    data[len(data) // 2] ^= 0x01
    client.put_object(Bucket="flipped", Key=f"aug/{entry.path}", Body=bytes(data))
    rc, out, _ = _run("validate", copy)
    assert rc == 1 and f"FAIL {entry.path}: corrupt" in out, out
    from light_model.data import WindowConfig, WindowDataset
    from schemas.errors import DatasetError

    with pytest.raises(DatasetError, match="corrupt"):
        ds = WindowDataset(copy, WindowConfig(length=24, split=None))
        for i in range(len(ds)):
            ds[i]


def test_the_build_lease_on_s3(s3, tmp_path, prefect_harness):
    """A second build is refused while another holds the lease; a killed holder's claim lapses
    after its ttl and is then taken over; a holder whose claim was taken over cannot commit."""
    uri = s3.uri("lease", "ds")
    holder = BuildLease(uri, ttl=2.0).__enter__()
    try:
        recipe = tmp_path / "r.yaml"
        recipe.write_text(yaml.safe_dump({"name": "l", "output": uri, "objects": [{"kind": "synthetic",
                          "instances_per_category": 1, "categories": ["box"]}],
                          "sources": [{"kind": "synthetic", "num_sequences": 1}]}))
        rc, out, err = _run("augment", recipe, "--runner", "threads", "--workers", "1")
        assert rc == 2 and "another build" in err and len(err.strip().splitlines()) == 1, out + err
        time.sleep(2.5)  # the holder's heartbeat keeps the claim alive past its ttl
        with pytest.raises(BuildLocked, match="another build"):
            BuildLease(uri, ttl=2.0).__enter__()
    finally:
        holder.release()
    # a holder that is SIGKILLed: its claim stays until it lapses, then a build takes it over
    code = ("import sys,time; sys.path.insert(0, %r); from pipeline.shards.lease import BuildLease; "
            "BuildLease(%r, ttl=2.0).__enter__(); print('held', flush=True); time.sleep(60)") % (str(ROOT), uri)
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    assert proc.stdout.readline().strip() == "held"
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    with pytest.raises(BuildLocked, match="lapses in"):
        BuildLease(uri, ttl=2.0).__enter__()
    time.sleep(LAPSE)
    taker = BuildLease(uri, ttl=2.0).__enter__()
    taker._stop.set()  # its heartbeat stops (a process that hangs): after its ttl another takes over
    time.sleep(LAPSE)
    other = BuildLease(uri, ttl=30.0).__enter__()
    with pytest.raises(BuildLocked, match="lost its lease"):
        taker.renew()
    other.release()
    assert "ds/.build.lock" not in s3.keys("lease")


def test_a_build_killed_mid_retarget_on_s3_resumes_to_the_same_bytes(on_s3, s3, prefect_harness):
    from prefect.settings import PREFECT_API_URL

    folder, built_uri = on_s3
    uri = s3.uri("killed", "aug")
    args = [sys.executable, "-m", "flows.cli", "augment", str(folder / "recipe.yaml"), "--runner", "threads",
            "--workers", "1", "--lease-ttl", "2", "--out", uri]
    env = dict(os.environ, PREFECT_API_URL=PREFECT_API_URL.value())
    proc = subprocess.Popen(args, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    client, deadline = s3.client(), time.monotonic() + 300
    try:
        while time.monotonic() < deadline and proc.poll() is None:
            staged = client.list_objects_v2(Bucket="killed", Prefix="aug/.staging/items/").get("KeyCount", 0)
            if staged:
                break
            time.sleep(0.05)
        assert proc.poll() is None, proc.stdout.read()
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert "lock.json" not in s3.keys("killed", "aug")
    time.sleep(LAPSE)  # the killed build's claim lapses
    rc, out, err = _run("augment", folder / "recipe.yaml", "--runner", "threads", "--workers", "2", "--out", uri)
    assert rc == 0 and "resume" in out, out + err
    resumed = int(out.split("resume ")[1].split(",")[0])
    assert resumed >= 1, out
    assert _store_files(s3, "killed", "aug") == _store_files(s3, "built", "aug")


def _bad_locations(s3, auth) -> dict[str, tuple[str, str]]:
    ep = s3.endpoint
    s3.bucket("bad")
    s3.client().put_object(Bucket="bad", Key="notjson/lock.json", Body=b"{not json")
    return {
        "unknown scheme": ("foo://bucket/ds", "not a location this code can open"),
        "unknown query key": (f"s3://bad/ds?endpoint_override={ep}&scheme=http&colour=red", "unknown query key 'colour'"),
        "unreachable endpoint": (f"s3://bad/ds?endpoint_override=127.0.0.1:{free_port()}&scheme=http", "store unreachable"),
        "missing bucket": (f"s3://nobucket/ds?endpoint_override={ep}&scheme=http", "bucket 'nobucket' does not exist"),
        "credentials refused": (f"s3://bad/ds?endpoint_override={auth.endpoint}&scheme=http", "refused (HTTP 403)"),
    }


@pytest.fixture(scope="module")
def auth_s3():
    """An S3 server that refuses every request's credentials."""
    from conftest import S3Server

    server = S3Server(free_port(), auth=True)
    yield server
    server.stop()


def test_bad_locations_are_one_line_exit_2(s3, auth_s3, tmp_path, tiny_recipe_path):
    for name, (loc, text) in _bad_locations(s3, auth_s3).items():
        for args in (["validate", loc], ["info", loc], ["ingest", tiny_recipe_path, "--out", loc],
                     ["augment", tiny_recipe_path, "--runner", "threads", "--out", loc],
                     ["view", loc, "seq-x", "--out", tmp_path / "v.html"]):
            rc, out, err = _run(*args)
            assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, (name, args, out, err)
            assert text in err and "Traceback" not in out + err, (name, args, err)


def test_a_lock_that_is_not_json_on_s3(s3, tmp_path, prefect_harness):
    uri = s3.uri("notjson", "ds")
    s3.client().put_object(Bucket="notjson", Key="ds/lock.json", Body=b"{not json")
    rc, out, _ = _run("validate", uri)
    assert rc == 1 and "FAIL lock.json: not valid JSON" in out
    rc, _, err = _run("info", uri)
    assert rc == 2 and "lock.json: not valid JSON" in err
    recipe = tmp_path / "r.yaml"
    recipe.write_text(yaml.safe_dump({"name": "nj", "output": uri, "objects": [{"kind": "synthetic",
                      "instances_per_category": 1, "categories": ["box"]}],
                      "sources": [{"kind": "synthetic", "num_sequences": 1}]}))
    rc, out, err = _run("augment", recipe, "--runner", "threads", "--workers", "1")
    assert rc == 0 and "previous dataset not reusable (lock.json: not valid JSON" in out, out + err
    assert _run("validate", uri)[0] == 0  # the build replaced what could not be read


def test_a_store_without_exclusive_create_refuses_a_lease(tiny_recipe_path):
    rc, _, err = _run("ingest", tiny_recipe_path, "--out", "mock:///somewhere/ds")
    assert rc == 2 and "offers no exclusive create" in err and "--no-lease" in err


def test_a_store_that_refuses_writes_half_way(s3, tmp_path, prefect_harness):
    """Staging and models are written, then every shard PUT is refused (a full quota): one line,
    exit 2, nothing committed, no shard left behind; with the store's room back the build resumes."""
    from conftest import FaultProxy, write_augment_recipe

    proxy = FaultProxy(s3.endpoint, refuse=r"^/full/ds/(objects|sequences)/part-")
    try:
        uri = f"s3://full/ds?endpoint_override={proxy.endpoint}&scheme=http"
        s3.bucket("full")
        recipe = write_augment_recipe(tmp_path, targets_per_sequence=1)
        rc, out, err = _run("augment", recipe, "--runner", "threads", "--workers", "2", "--out", uri)
        assert rc == 2 and err.startswith("error: ") and len(err.strip().splitlines()) == 1, out + err
        assert "XMinioStorageFull" in err and "s3://full/ds/" in err, err
        keys = s3.keys("full", "ds")
        assert "lock.json" not in keys and not [k for k in keys if k.startswith(("objects/", "sequences/"))], sorted(keys)
        assert [k for k in keys if k.startswith(".staging/items/")], sorted(keys)  # the finished work is kept
        proxy.refuse = None
        rc, out, err = _run("augment", recipe, "--runner", "threads", "--workers", "2", "--out", uri)
        assert rc == 0 and "resume 4" in out, out + err
    finally:
        proxy.stop()


class DaskCluster:
    """A Dask scheduler and ``workers`` single-threaded workers, each a process of its own in its
    own empty working folder with its own temporary folder: nothing of the flow's disk is theirs."""

    def __init__(self, root: Path, workers: int, env: dict):
        port = free_port()
        self.address = f"tcp://127.0.0.1:{port}"
        self.procs = []
        for name, args in [("scheduler", ["-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1", "--port",
                                          str(port), "--no-dashboard"])] + \
                [(f"worker{i}", ["-m", "distributed.cli.dask_worker", self.address, "--nthreads", "1", "--nworkers",
                                 "1", "--no-dashboard", "--local-directory", "dask"]) for i in range(workers)]:
            cwd = root / name
            (cwd / "tmp").mkdir(parents=True)
            self.procs.append(subprocess.Popen([sys.executable, *args], cwd=cwd, env={**env, "TMPDIR": str(cwd / "tmp")},
                                               stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                               start_new_session=True))
        from distributed import Client

        with Client(self.address, timeout=60) as client:
            client.wait_for_workers(workers, timeout=120)

    def stop(self) -> None:
        for p in reversed(self.procs):
            os.killpg(p.pid, signal.SIGTERM)
        for p in self.procs:
            try:
                p.wait(20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)
                p.wait()


def test_a_dask_cluster_sharing_no_disk_builds_the_same_bytes(s3, tmp_path, prefect_harness):
    """Sources (a mesh library) and output on S3; the scheduler and workers are processes started
    apart from the flow, in empty folders of their own: the same dataset bytes as the threads
    runner's build of the same recipe."""
    from prefect.settings import PREFECT_API_URL

    from conftest import AUGMENT_RECIPE, CRATE, write_box
    from flows.augment import run_augment
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    write_box(tmp_path / "meshes" / "box" / "crate.obj", CRATE)
    s3.client().put_object(Bucket=s3.bucket("sources").split("/")[-1], Key="meshes/box/crate.obj",
                           Body=(tmp_path / "meshes" / "box" / "crate.obj").read_bytes())
    raw = {**AUGMENT_RECIPE, "objects": [AUGMENT_RECIPE["objects"][0], {"kind": "mesh_folder",
                                                                        "path": s3.uri("sources", "meshes")}]}
    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(raw))
    recipe = Recipe.load(path, CATEGORIES)
    run_augment(recipe.with_output(s3.uri("cluster", "threads")), "threads", 2)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PYTEST")}
    env.update(PREFECT_API_URL=PREFECT_API_URL.value(), PYTHONPATH=str(ROOT), OMP_NUM_THREADS="1")
    cluster = DaskCluster(tmp_path / "cluster", 2, env)
    try:
        r = run_augment(recipe.with_output(s3.uri("cluster", "dask")), "dask", 2, cluster.address)
    finally:
        cluster.stop()
    assert r["computed"] == 8 and r["models_trained"] == 2
    assert _store_files(s3, "cluster", "dask") == _store_files(s3, "cluster", "threads")
    lock = json.loads(_store_files(s3, "cluster", "dask")["lock.json"])
    crate = next(e for e in lock["inputs"] if e["kind"] == "object" and "crate" in e["origin"])
    assert crate["origin"] == "s3://sources/meshes/box/crate.obj"
    for name in ("worker0", "worker1"):  # the workers wrote nothing but their own scratch space
        left = {p.relative_to(tmp_path / "cluster" / name).parts[0] for p in (tmp_path / "cluster" / name).rglob("*")}
        assert left <= {"tmp", "dask"}, left


def test_sequence_sources_on_s3_are_read_from_a_copy_and_named_by_their_uri(s3, tmp_path):
    """A joints-npz source on S3 (with the meshes its files name, and one file that is not an npz):
    the rows are those of the same files read locally, the inputs and the rejection are named by
    their URIs, and the temporary copy is gone."""
    import tempfile

    from conftest import CRATE, write_box, write_still_npz

    local = tmp_path / "seqs"
    write_box(local / "box" / "crate.obj", CRATE)
    write_still_npz(local / "s0.npz", "box/crate.obj", 40)
    (local / "bad.npz").write_bytes(b"not an npz")
    client = s3.client()
    s3.bucket("seqsrc")
    for p in local.rglob("*"):
        if p.is_file():
            client.put_object(Bucket="seqsrc", Key=f"seqs/{p.relative_to(local).as_posix()}", Body=p.read_bytes())
    before = set(Path(tempfile.gettempdir()).glob("light-hoi-sources-*"))
    results = {}
    for name, path in (("local", str(local)), ("s3", s3.uri("seqsrc", "seqs"))):
        recipe = tmp_path / f"{name}.yaml"
        recipe.write_text(yaml.safe_dump({"name": "npz", "output": str(tmp_path / f"out-{name}"),
                                          "objects": [{"kind": "synthetic", "instances_per_category": 1,
                                                       "categories": ["box"]}],
                                          "sources": [{"kind": "joints_npz", "path": path}]}))
        rc, out, err = _run("ingest", recipe)
        assert rc == 0 and "1 rejected" in out, out + err
        results[name] = Dataset.open(str(tmp_path / f"out-{name}"))
    local_ds, s3_ds = results["local"], results["s3"]
    # the same rows (a row's id hashes its motion, object and captions; ingested rows also carry
    # the recipe's hash, which names the source's path)
    ids = [[(e.sequence_id, e.object_id) for e in ds.lock.items] for ds in (local_ds, s3_ds)]
    assert ids[0] == ids[1] and len(ids[0]) == 1
    origins = sorted(e.origin for e in s3_ds.lock.inputs if not e.origin.startswith("synthetic"))
    assert origins == ["s3://seqsrc/seqs/box/crate.obj", "s3://seqsrc/seqs/s0.npz"], origins
    assert [r.origin for r in s3_ds.lock.rejected_inputs] == ["s3://seqsrc/seqs/bad.npz"]
    assert set(Path(tempfile.gettempdir()).glob("light-hoi-sources-*")) == before


def test_no_credentials_at_all_is_one_line_exit_2(s3):
    env = {k: v for k, v in os.environ.items() if not k.startswith("AWS_")}
    env.update(AWS_EC2_METADATA_DISABLED="true", AWS_SHARED_CREDENTIALS_FILE="/nonexistent",
               AWS_CONFIG_FILE="/nonexistent")
    uri = s3.uri("nocreds", "ds")
    for args in (["validate", uri], ["augment", str(ROOT / "data_manifests" / "demo.yaml"), "--out", uri]):
        p = subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=ROOT, env=env, capture_output=True,
                           text=True, timeout=120)
        assert p.returncode == 2 and p.stderr.startswith("error: ") and len(p.stderr.strip().splitlines()) == 1, p.stderr
        assert "no credentials for the store" in p.stderr, p.stderr


def test_export_reads_a_dataset_on_s3(on_s3, augmented_dataset, tmp_path):
    """An export from a dataset on a store writes the same files as from its local twin (the
    output is a local folder: a store URI there is refused in one line)."""
    from pipeline.export import ExportError, export_dataset

    _, uri = on_s3
    local = export_dataset(str(augmented_dataset / "out"), "npz", tmp_path / "local")
    remote = export_dataset(uri, "npz", tmp_path / "remote")
    assert remote["rows"] == local["rows"] and remote["rows"]["exported"] > 0
    files = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*.npz"))
    assert files == sorted(p.relative_to(tmp_path / "remote") for p in (tmp_path / "remote").rglob("*.npz"))
    assert all((tmp_path / "local" / f).read_bytes() == (tmp_path / "remote" / f).read_bytes() for f in files)
    with pytest.raises(ExportError, match="--out: a local folder"):
        export_dataset(uri, "npz", uri + "-export")
