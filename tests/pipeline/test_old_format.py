"""A dataset written by an older format version still opens, validates against its own version's
schemas, reads in this code's schema (the fields added since are null) and is recomputed, not
reused, by a build over it. The old datasets are made here by writing the tiny dataset's rows in
the schemas of formats 1, 2 and 3 (exactly the golden snapshots, tests/schemas/test_golden.py)."""

import dataclasses
import hashlib
import json
import shutil

import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from pipeline.augment import previous_build
from pipeline.records import records_from_table
from pipeline.shards.dataset import Dataset
from pipeline.validate import validate
from schemas.arrow import FORMAT_VERSION, TABLES, schema_for, schema_hash
from schemas.errors import DatasetError
from schemas.manifest import Lock

def _downgrade(column, field: pa.Field):
    """A column in an older field's type: struct children that version lacked dropped."""
    if column.type.equals(field.type):
        return column
    chunks = []
    for c in column.chunks:
        children = [c.field(f.name) for f in field.type]
        chunks.append(pa.StructArray.from_arrays(children, fields=list(field.type), mask=c.is_null()))
    return pa.chunked_array(chunks, field.type)


def write_as(version: int, src, dst) -> None:
    """Copy the dataset at ``src`` to ``dst`` as format ``version`` wrote it."""
    shutil.copytree(src, dst)
    lock = Dataset.open(str(dst)).lock
    files = []
    for entry in lock.files:
        path = dst / entry.path
        table = pq.read_table(path)
        old = schema_for(entry.table, version)
        table = pa.Table.from_arrays([_downgrade(table.column(f.name), f) for f in old], schema=old)
        pq.write_table(table, path)
        data = path.read_bytes()
        files.append(dataclasses.replace(entry, sha256=hashlib.sha256(data).hexdigest(), bytes=len(data)))
    lock = dataclasses.replace(lock, files=tuple(files), format_version=version,
                               schema_hashes={t: schema_hash(schema_for(t, version)) for t in TABLES})
    text = lock.to_json()
    (dst / "lock.json").write_text(text)
    for name in ("info.json", "stats.json"):  # they name the lock they belong to
        raw = json.loads((dst / name).read_text())
        raw["lock_sha256"] = hashlib.sha256(text.encode()).hexdigest()
        if "format_version" in raw:
            raw["format_version"] = version
        (dst / name).write_text(json.dumps(raw))


@pytest.mark.parametrize("OLD", [1, 2, 3])
def test_an_older_dataset_validates_reads_and_is_recomputed(tiny_dataset, tmp_path, OLD):
    old = tmp_path / f"v{OLD}"
    write_as(OLD, tiny_dataset, old)
    assert json.loads((old / "lock.json").read_text())["format_version"] == OLD < FORMAT_VERSION
    result = validate(str(old))
    assert result.ok, result.problems
    ds = Dataset.open(str(old))
    seq = ds.read("sequences")
    assert seq.schema.equals(TABLES["sequences"], check_metadata=True)  # read in this code's schema
    quality = seq.column("quality").to_pylist()
    assert all(q["body_penetration"] is None and q["implausible_rest"] is None for q in quality)
    assert all(q["penetration"] is not None for q in quality)  # the fields the old version had are kept
    objs = ds.read("objects", columns=["object_id", "solid_vertices"])
    assert objs.column("solid_vertices").null_count == objs.num_rows
    with pytest.raises(DatasetError, match="no column 'bpss'"):  # only newer columns may be absent
        ds.read("objects", columns=["object_id", "bpss"])
    batch = next(ds.iter_batches("sequences", ["sequence_id", "quality"]))
    assert batch.schema.field("quality").type == TABLES["sequences"].field("quality").type
    assert all(r.body_poses is None for r in records_from_table(seq))
    # readers that take a shard as stored (the report's row lookups) build rows without the newer columns
    from pipeline.shards.reader import open_shard

    stored = open_shard(ds.fs, ds.root, ds.files("sequences")[0]).read()
    assert "body_poses" not in stored.column_names
    assert all(r.body_poses is None and r.body_trans is None for r in records_from_table(stored))
    from flows.cli import main

    assert main(["report", str(old), "--no-pictures", "--out", str(tmp_path / "report")]) in (0, 1)
    # what the old version wrote is checked against that version's schemas: a lock naming another
    # version is caught, and so is one flipped byte in a shard
    lock = Lock.from_json((old / "lock.json").read_text())
    bad = tmp_path / "bad"
    shutil.copytree(old, bad)
    (bad / "lock.json").write_text(dataclasses.replace(lock, format_version=OLD + 1).to_json())
    assert not validate(str(bad)).ok
    flipped = tmp_path / "flipped"
    shutil.copytree(old, flipped)
    shard = flipped / next(e.path for e in lock.files if e.table == "sequences")
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    result = validate(str(flipped))
    assert not result.ok and result.of_kind("checksum"), result.problems
    # a build over it recomputes every item: its rows lack the measures of this version
    previous, note = previous_build(str(old))
    assert previous is None and f"format version {OLD}" in note
