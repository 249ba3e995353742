"""Shared fixtures: small recipes and datasets the tests build themselves."""

from __future__ import annotations

import atexit
import os
import shutil
import tempfile
from pathlib import Path

import pytest
import yaml

# Under pytest-xdist (`make test`: two workers on two cores) every worker's torch and BLAS run one
# thread: two threads each would oversubscribe the cores, and idle pool threads spin. Set before
# anything imports torch; subprocesses the tests start inherit it.
if os.environ.get("PYTEST_XDIST_WORKER"):
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    os.environ.setdefault("MKL_NUM_THREADS", "1")

# Quiet, isolated Prefect for any test that runs a flow (issue: flows).
_prefect_home = tempfile.mkdtemp(prefix="light-hoi-prefect-")
atexit.register(shutil.rmtree, _prefect_home, ignore_errors=True)  # the test server's database and results
os.environ.setdefault("PREFECT_HOME", _prefect_home)
os.environ.setdefault("PREFECT_RESULTS_LOCAL_STORAGE_PATH", os.path.join(_prefect_home, "results"))
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")
# the test server's periodic services (schedules, late runs, workers, cleanup, automations) have
# nothing to do here but poll its database on the cores the tests use; and no test reads the
# events or task runs that the event persister and task run recorder would write from every task's
# events (1.1 s of the server's CPU per build of the small augmentation recipe: 1.4 s with them,
# 0.25 s without; flow runs and artifacts are written by the API itself and are kept)
for _service in ("SCHEDULER", "LATE_RUNS", "FOREMAN", "CANCELLATION_CLEANUP", "PAUSE_EXPIRATIONS", "REPOSSESSOR",
                 "CLEANUP_RECONCILER", "DB_VACUUM", "TRIGGERS", "EVENT_LOGGER", "EVENT_PERSISTER",
                 "TASK_RUN_RECORDER"):
    os.environ.setdefault(f"PREFECT_SERVER_SERVICES_{_service}_ENABLED", "false")

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="session", autouse=True)
def text_cache(tmp_path_factory) -> Path:
    """The text encoder's disk cache of this test run (never the user's), shared by the xdist
    workers and the processes the tests start."""
    from light_model.text import CACHE_ENV

    root = tmp_path_factory.getbasetemp()
    folder = (root.parent if os.environ.get("PYTEST_XDIST_WORKER") else root) / "text-cache"
    os.environ[CACHE_ENV] = str(folder)
    return folder


def write_recipe(folder: Path, **overrides) -> Path:
    """A small synthetic recipe (2 objects per category, 12 sequences) written to ``folder``."""
    raw = {
        "name": "tiny",
        "output": "out",
        "seed": 0,
        "objects": [{"kind": "synthetic", "instances_per_category": 2, "seed": 0}],
        "sources": [{"kind": "synthetic", "num_sequences": 12, "seed": 0}],
        "split": {"by": "sequence", "test_fraction": 0.25},
        "shards": {"target_bytes": 1024 * 1024, "row_group_rows": 4},
    }
    raw.update(overrides)
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "recipe.yaml"
    path.write_text(yaml.safe_dump(raw))
    return path


def write_still_npz(path: Path, mesh: str, frames: int) -> None:
    """A sequence in the joints npz interchange format: a random standing pose held still for
    ``frames`` frames, the object ``mesh`` (relative to the npz file) at rest, 0.1 m up."""
    import numpy as np

    from pipeline.rotation import rotation_about_y

    joints = np.random.default_rng(0).normal(size=(1, 52, 3)) * 0.1 + [0.0, 1.0, 1.0]
    np.savez(path, joints=np.repeat(joints, frames, 0), obj_rot=rotation_about_y(np.zeros(frames)),
             obj_trans=np.tile([0.0, 0.1, 0.0], (frames, 1)), fps=30, up_axis="y", object=mesh)


@pytest.fixture(scope="session")
def tiny_recipe_path(tmp_path_factory) -> Path:
    return write_recipe(tmp_path_factory.mktemp("recipe"))


def built_once(tmp_path_factory, name: str, build) -> Path:
    """The folder ``build(folder)`` filled, once for the whole test run. Under pytest-xdist the
    workers share it: the first to ask builds it in the run's temporary folder (the parent of the
    workers' own) holding a file lock, and the others wait for it and read it; a build that failed
    is tried again by the next worker that asks (and fails its tests there too). Without xdist: in
    this session's temporary folder."""
    if not os.environ.get("PYTEST_XDIST_WORKER"):
        folder = tmp_path_factory.mktemp(name)
        build(folder)
        return folder
    import shutil

    from filelock import FileLock

    root = tmp_path_factory.getbasetemp().parent
    folder, done = root / name, root / f"{name}.done"
    with FileLock(str(root / f"{name}.lock")):
        if not done.is_file():
            shutil.rmtree(folder, ignore_errors=True)
            folder.mkdir()
            build(folder)
            done.touch()
    return folder


@pytest.fixture(scope="session")
def tiny_dataset(tmp_path_factory) -> Path:
    """The tiny recipe ingested once for the test run (read-only for tests: copy before changing)."""
    from pipeline.ingest import ingest
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    def build(folder: Path) -> None:
        ingest(Recipe.load(write_recipe(folder / "recipe"), CATEGORIES).with_output(folder / "ds"))

    return built_once(tmp_path_factory, "tiny", build) / "ds"


def train_tiny_run(dataset: Path, out: Path, length: int = 24) -> Path:
    """A 2-step run of a very small model on ``dataset`` (for tests that need a checkpoint, not a
    trained model)."""
    from light_model.config import train_config
    from light_model.train import train

    cfg = train_config("tiny", {"model": {"width": 32, "ff": 64}, "data": {"length": length},
                                "optim": {"batch_size": 4, "warmup_steps": 1},
                                "run": {"val_split": "none", "ckpt_every": 100}})
    train(dataset, out, cfg, steps=2, say=lambda m: None)
    return out


@pytest.fixture(scope="session")
def prefect_harness(request):
    """The one Prefect test harness of the session (a temporary database and server).

    The harness migrates a new SQLite database on every start (117 migrations: 10-15 s of its
    20-25 s here). Its migrated, still empty database is kept in pytest's cache, one per Prefect
    version, and copied into the next harness's temporary folder before its server starts, which
    then has nothing to migrate. The copy is made through the harness's own ``mkdtemp``; a Prefect
    whose harness no longer calls it simply migrates again, a template its server cannot start
    from is dropped (and the harness started without it), and one that cannot be kept is not."""
    import prefect
    import prefect.testing.utilities as harness_module

    cache = getattr(request.config, "cache", None)  # None under -p no:cacheprovider
    template = None if cache is None else cache.mkdir("prefect-db") / f"prefect-{prefect.__version__}.db"
    made = getattr(harness_module, "mkdtemp", None)
    if template is None or made is None:
        with harness_module.prefect_test_harness(server_startup_timeout=120):
            yield
        return
    harness = _seeded_harness(harness_module, made, template)
    try:
        next(harness)
    except Exception:  # noqa: BLE001 -- e.g. a template of a changed schema: start as Prefect does
        if not template.is_file():
            raise
        template.unlink(missing_ok=True)
        harness = _seeded_harness(harness_module, made, template)
        next(harness)
    yield
    next(harness, None)


def copy_sqlite(src, dst) -> None:
    """A consistent copy of the SQLite database ``src`` (a server may have it open) at ``dst``."""
    import sqlite3

    a, b = sqlite3.connect(src), sqlite3.connect(dst)
    try:
        a.backup(b)
    finally:  # (a connection's own `with` commits; it does not close)
        a.close()
        b.close()


def _seeded_harness(harness_module, made, template: Path):
    """A generator: starts the harness with ``template`` copied in (when there is one), keeps its
    migrated database as the template (when there is none), yields once, then stops it."""
    import shutil
    import sqlite3

    from prefect.settings import PREFECT_SERVER_DATABASE_CONNECTION_URL

    def seeded_mkdtemp(*args, **kwargs):
        folder = made(*args, **kwargs)
        if template.is_file():
            shutil.copyfile(template, Path(folder) / "prefect-test.db")
        return folder

    harness_module.mkdtemp = seeded_mkdtemp
    try:
        with harness_module.prefect_test_harness(server_startup_timeout=120):
            harness_module.mkdtemp = made
            if not template.is_file():  # keep the migrated schema, before any test writes a run
                part = template.with_name(f"{template.name}.{os.getpid()}")
                try:
                    copy_sqlite(PREFECT_SERVER_DATABASE_CONNECTION_URL.value().split(":///", 1)[1], part)
                    os.replace(part, template)  # whole, whichever worker writes it last
                except (OSError, sqlite3.Error):  # a cache that cannot be written: migrate next time
                    part.unlink(missing_ok=True)
            yield
    finally:
        harness_module.mkdtemp = made


AUGMENT_RECIPE = {
    "name": "aug-report",
    "output": "out",
    "seed": 0,
    "objects": [{"kind": "synthetic", "instances_per_category": 3, "categories": ["box", "bottle"]},
                {"kind": "mesh_folder", "path": "meshes"}],
    "sources": [{"kind": "synthetic", "num_sequences": 4}],
    "targets_per_sequence": 2,
    "correspondence": {"steps": 5},
    "retarget": {"iterations": 10, "min_iterations": 5},
    "shards": {"target_bytes": 1 << 20, "row_group_rows": 4},
}
CRATE = (0.46, 0.24, 0.34)  # the extents of the library's one mesh file, meshes/box/crate.obj


def write_box(path: Path, extents) -> None:
    """A box mesh of ``extents`` standing on the ground (y up) at ``path``."""
    import trimesh

    path.parent.mkdir(parents=True, exist_ok=True)
    m = trimesh.creation.box(extents=extents)
    m.apply_translation([0, extents[1] / 2, 0])
    m.export(path)


def write_augment_recipe(folder: Path, **overrides) -> Path:
    """The small augmentation recipe (3 synthetic boxes and bottles and a mesh library of one box,
    the crate; 4 sequences x 2 targets) written to ``folder``, with the crate unless the folder has
    a mesh library already."""
    folder.mkdir(parents=True, exist_ok=True)
    if not (folder / "meshes").exists():
        write_box(folder / "meshes" / "box" / "crate.obj", CRATE)
    path = folder / "recipe.yaml"
    path.write_text(yaml.safe_dump({**AUGMENT_RECIPE, **overrides}))
    return path


@pytest.fixture(scope="session")
def augmented_dataset(tmp_path_factory, request) -> Path:
    """The small augmentation recipe built once for the test run through the flow, with its
    report (read-only for tests: copy the folder before changing anything). Returns the recipe's
    folder; the dataset is ``<folder>/out``, the flow's counts are in ``<folder>/build.json``. The
    Prefect harness is started only where the build runs (under xdist, another worker may have
    built it): a test that reads the flow run's own records must build something itself."""
    import json

    from flows.augment import run_augment
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    def build(folder: Path) -> None:
        request.getfixturevalue("prefect_harness")
        r = run_augment(Recipe.load(write_augment_recipe(folder), CATEGORIES), "threads", 2)
        keep = ("counts", "computed", "reused", "resumed", "removed", "models_trained", "status")
        (folder / "build.json").write_text(json.dumps({k: r[k] for k in keep}))

    return built_once(tmp_path_factory, "augmented", build)


_SLOW_FIXTURES = {"prefect_harness", "augmented_dataset", "browser"}  # a flow build or a browser


def file_order(counts: dict[str, int], first: set[str], slow: set[str], workers: int) -> list[str]:
    """The order test files are handed to xdist workers in (``--dist loadfile
    --no-loadscope-reorder``). ``counts``: tests per file (in collection order); ``first``: files
    with a test marked ``first`` (the longest: minutes on one core); ``slow``: files with a slow test.

    xdist hands one file to each worker, then one more to each worker with at most 2 tests
    pending, which then waits behind the first. So: the ``first`` files, one per worker; then
    the biggest other files for the remaining workers (more than 2 tests pending: they take no
    second file yet); then one quick file (no slow test, fewest tests) for each ``first`` file's
    worker to hold; then the rest, most tests first (xdist's own default order)."""
    rest = sorted((f for f in counts if f not in first), key=lambda f: -counts[f])  # stable: ties keep their order
    lead = [f for f in counts if f in first] + rest[:max(workers - len(first), 0)]
    quick = sorted((f for f in rest if f not in lead and f not in slow), key=lambda f: counts[f])[:len(first)]
    return lead + quick + [f for f in rest if f not in lead and f not in quick]


def pytest_collection_modifyitems(config, items):
    """Tests that need a flow build or a browser are slow (``make test-fast`` leaves them out).
    The files are then ordered for xdist's workers by :func:`file_order`."""
    for item in items:
        if _SLOW_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.slow)
    files: dict[str, list] = {}
    for item in items:
        files.setdefault(item.nodeid.split("::")[0], []).append(item)
    first = {f for f, its in files.items() if any(it.get_closest_marker("first") for it in its)}
    slow = {f for f, its in files.items() if any(it.get_closest_marker("slow") for it in its)}
    workers = int(getattr(config, "workerinput", {}).get("workercount", 1))
    order = file_order({f: len(its) for f, its in files.items()}, first, slow, workers)
    items[:] = [it for f in order for it in files[f]]


def pytest_sessionfinish(session, exitstatus):
    """With LIGHT_HOI_FAULT_TABLE=FILE, the fault matrix's outcomes as a markdown table."""
    import sys

    path, matrix = os.environ.get("LIGHT_HOI_FAULT_TABLE"), sys.modules.get("test_matrix")
    if not path or matrix is None or not matrix.OUTCOMES:  # (under xdist: the worker that ran it)
        return
    lines = ["| case | command | exit | outcome |", "|---|---|---|---|"]
    for name, rows in matrix.OUTCOMES.items():
        lines += [f"| {name} | {command} | {rc} | {line.replace('|', '/')} |" for command, rc, line in rows]
    Path(path).write_text("\n".join(lines) + "\n")


class S3Server:
    """A real S3 endpoint on localhost (moto's server mode, a process of its own)."""

    def __init__(self, port: int, auth: bool = False):
        import subprocess
        import sys
        import time
        import urllib.request

        self.port = port
        self.endpoint = f"127.0.0.1:{port}"
        env = dict(os.environ, **({"INITIAL_NO_AUTH_ACTION_COUNT": "0"} if auth else {}))
        self.proc = subprocess.Popen([sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
                                     env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 30
        while True:
            try:
                urllib.request.urlopen(f"http://{self.endpoint}/moto-api/", timeout=1)
                return
            except OSError:
                if self.proc.poll() is not None or time.monotonic() > deadline:
                    raise RuntimeError("moto's S3 server did not start")
                time.sleep(0.1)

    def client(self):
        import boto3

        return boto3.client("s3", endpoint_url=f"http://{self.endpoint}", region_name="us-east-1")

    def bucket(self, name: str) -> str:
        """Create bucket ``name`` (if new); returns its ``s3://`` URI (no prefix, no query)."""
        client = self.client()
        if name not in {b["Name"] for b in client.list_buckets().get("Buckets", [])}:
            client.create_bucket(Bucket=name)
        return f"s3://{name}"

    def uri(self, bucket: str, prefix: str = "") -> str:
        """The location of ``prefix`` in ``bucket`` on this server (the bucket made if new)."""
        self.bucket(bucket)
        return f"s3://{bucket}/{prefix}?endpoint_override={self.endpoint}&scheme=http"

    def keys(self, bucket: str, prefix: str = "") -> dict[str, bytes]:
        """Every object under ``prefix`` -> its bytes."""
        client, out = self.client(), {}
        for page in client.get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
            for obj in page.get("Contents", []):
                out[obj["Key"][len(prefix):].lstrip("/")] = client.get_object(Bucket=bucket, Key=obj["Key"])["Body"].read()
        return out

    def stop(self) -> None:
        self.proc.terminate()
        self.proc.wait(10)


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3():
    """moto's S3 server for the session (each xdist worker its own), with test credentials in
    the environment, which pyarrow, boto3 and the processes the tests start read."""
    os.environ.setdefault("AWS_ACCESS_KEY_ID", "testing")
    os.environ.setdefault("AWS_SECRET_ACCESS_KEY", "testing")
    os.environ.setdefault("AWS_DEFAULT_REGION", "us-east-1")
    server = S3Server(free_port())
    yield server
    server.stop()


class FaultProxy:
    """An HTTP proxy in front of an S3 endpoint that answers ``507 XMinioStorageFull`` (what an
    S3-compatible store whose disks are full answers) to every PUT whose path (``/bucket/key``)
    matches the regular expression ``refuse``, and passes everything else through."""

    def __init__(self, upstream: str, refuse: str | None = None):
        import http.client
        import re
        import threading
        from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

        proxy = self
        self.refuse = refuse
        self.refused = 0

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"

            def log_message(self, *args):  # quiet
                pass

            def _body(self) -> bytes:
                if self.headers.get("Transfer-Encoding", "").lower() == "chunked":
                    data = b""
                    while (size := int(self.rfile.readline().split(b";")[0], 16)) > 0:
                        data += self.rfile.read(size)
                        self.rfile.readline()
                    self.rfile.readline()
                    return data
                return self.rfile.read(int(self.headers.get("Content-Length") or 0))

            def _reply(self, status: int, headers: list[tuple[str, str]], body: bytes, head: bool = False) -> None:
                self.send_response(status)
                for k, v in headers:
                    if k.lower() not in ("transfer-encoding", "connection", "content-length"):
                        self.send_header(k, v)
                self.send_header("Content-Length", str(len(body)) if not head else
                                 dict((k.lower(), v) for k, v in headers).get("content-length", "0"))
                self.end_headers()
                if not head:
                    self.wfile.write(body)

            def _forward(self) -> None:
                body = self._body()
                path = self.path.split("?", 1)[0]
                if self.command == "PUT" and proxy.refuse and re.search(proxy.refuse, path):
                    proxy.refused += 1
                    xml = (b"<?xml version='1.0' encoding='UTF-8'?><Error><Code>XMinioStorageFull</Code><Message>"
                           b"Storage backend has reached its minimum free drive threshold.</Message></Error>")
                    self._reply(507, [("Content-Type", "application/xml")], xml)
                    return
                conn = http.client.HTTPConnection(upstream, timeout=60)
                headers = {k: v for k, v in self.headers.items() if k.lower() not in ("transfer-encoding", "expect")}
                if body or self.command in ("PUT", "POST"):
                    headers["Content-Length"] = str(len(body))
                conn.request(self.command, self.path, body=body, headers=headers)
                resp = conn.getresponse()
                data = resp.read()
                self._reply(resp.status, resp.getheaders(), data, head=self.command == "HEAD")
                conn.close()

            do_GET = do_PUT = do_POST = do_DELETE = do_HEAD = _forward

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.endpoint = f"127.0.0.1:{self.server.server_port}"
        threading.Thread(target=self.server.serve_forever, daemon=True).start()

    def stop(self) -> None:
        self.server.shutdown()
        self.server.server_close()
