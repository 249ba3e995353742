"""The races around a build's destructive steps, on a local disk: two builds taking over one stale
claim, a build that lost its lease, and a committed lock that cannot be read while a failed build
removes what it wrote."""

import dataclasses
import json
import os
import shutil

import pytest

import pipeline.shards.dataset as dataset_module
import pipeline.shards.lease as lease_module
from pipeline.shards.dataset import Dataset, discard_written
from pipeline.shards.files import resolve
from pipeline.shards.lease import LEASE_FILE, BuildLease, BuildLocked


def _stale_claim(folder) -> str:
    path = os.path.join(folder, LEASE_FILE)
    os.makedirs(folder, exist_ok=True)
    with open(path, "w") as fh:
        json.dump({"host": "another-host", "pid": 1, "owner": "killed-build", "ttl": 5.0}, fh)
    os.utime(path, (0, 0))  # its last beat long ago: lapsed
    return path


def test_of_two_builds_taking_over_one_stale_claim_only_the_first_holds_it(tmp_path, monkeypatch):
    path = _stale_claim(tmp_path / "ds")
    a, b = BuildLease(tmp_path / "ds", ttl=60), BuildLease(tmp_path / "ds", ttl=60)
    real_rename, raced = os.rename, []

    def rename(src, dst):  # b judged the claim stale; a takes it over before b's rename
        if not raced:
            raced.append(True)
            a.__enter__()
        return real_rename(src, dst)

    monkeypatch.setattr(lease_module.os, "rename", rename)
    with pytest.raises(BuildLocked, match="another build"):
        b.__enter__()
    monkeypatch.undo()
    try:
        assert raced and json.loads(open(path).read())["owner"] == a.owner  # a's claim is back in place
        a.renew()  # still a's
        assert [p for p in os.listdir(tmp_path / "ds") if "stale" in p] == []
    finally:
        a.release()
    assert not os.path.exists(path)


def test_the_stale_claim_alone_is_taken_over(tmp_path):
    path = _stale_claim(tmp_path / "ds")
    with BuildLease(tmp_path / "ds", ttl=60) as lease:
        assert json.loads(open(path).read())["owner"] == lease.owner


@pytest.fixture
def built(tiny_dataset, tmp_path):
    """A committed copy of the tiny dataset and a written, uncommitted build that lists one more
    shard than it."""
    ds = tmp_path / "ds"
    shutil.copytree(tiny_dataset, ds)
    lock = Dataset.open(ds).lock
    extra = dataclasses.replace(lock.files[-1], path="sequences/part-99999-extra.parquet")
    shutil.copy(ds / lock.files[-1].path, ds / extra.path)
    return ds, dataclasses.replace(lock, files=lock.files + (extra,)), extra.path


def test_a_failed_build_removes_only_what_the_committed_lock_does_not_list(built):
    ds, written, extra = built
    fs, root = resolve(str(ds))
    assert discard_written(fs, root, written, str(ds)) == [extra]
    assert not (ds / extra).exists() and all((ds / f.path).exists() for f in written.files if f.path != extra)


def test_a_committed_lock_that_cannot_be_read_keeps_every_file(built, monkeypatch):
    ds, written, extra = built
    fs, root = resolve(str(ds))

    def failing(fs, path):
        raise OSError("the store answered 503 SlowDown")

    monkeypatch.setattr(dataset_module, "read_bytes", failing)
    assert discard_written(fs, root, written, str(ds)) == []
    monkeypatch.undo()
    (ds / "lock.json").write_text("{not json")
    assert discard_written(fs, root, written, str(ds)) == []
    assert all((ds / f.path).exists() for f in written.files)


def test_a_build_that_lost_its_lease_removes_nothing(built):
    ds, written, extra = built
    fs, root = resolve(str(ds))
    with BuildLease(ds, ttl=60) as lease:
        claim = ds / LEASE_FILE
        claim.write_text(json.dumps({**json.loads(claim.read_text()), "owner": "the-build-that-took-over"}))
        with pytest.raises(BuildLocked):
            lease.renew()
        with pytest.raises(BuildLocked, match="lost its lease"):
            discard_written(fs, root, written, str(ds), lease)
        assert not lease.still_ours()
    assert all((ds / f.path).exists() for f in written.files)
    assert claim.exists()  # the other build's claim is not ours to release
