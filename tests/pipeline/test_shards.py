import numpy as np
import pyarrow as pa
import pytest

from pipeline.shards.columns import frames_array, to_frames
from pipeline.shards.files import resolve
from pipeline.shards.reader import iter_shard_batches, read_shard
from pipeline.shards.stats import compute, merge, std
from pipeline.shards.writer import ParquetSettings, ShardWriter
from schemas.errors import DatasetError

SCHEMA = pa.schema([pa.field("id", pa.string(), nullable=False),
                    pa.field("x", pa.list_(pa.field("element", pa.list_(pa.field("element", pa.float32()), 3))),
                             nullable=False)])


def table(n, seed=0, start=0):
    rng = np.random.default_rng(seed)
    arrays = [rng.normal(size=(int(rng.integers(5, 50)), 3)) for _ in range(n)]
    return pa.table({"id": [f"r{start + i:05d}" for i in range(n)], "x": frames_array(arrays, 3)}), arrays


def write(tmp_path, t, target=1 << 20, rows=8, batches=None):
    fs, root = resolve(tmp_path)
    w = ShardWriter(fs, root, "t", SCHEMA, target, ParquetSettings(row_group_rows=rows))
    if batches is None:
        w.write(t)
    else:
        for b in batches:
            w.write(b)
    return fs, root, w.close()


def test_frames_round_trip():
    t, arrays = table(20)
    back = to_frames(t.column("x"), 3)
    assert all(np.allclose(a, b) for a, b in zip(arrays, back, strict=True))
    with_null = frames_array([arrays[0], None], 3)
    assert with_null.null_count == 1


def test_same_rows_same_bytes_whatever_the_batching(tmp_path):
    t, _ = table(50)
    _, _, a = write(tmp_path / "a", t)
    _, _, b = write(tmp_path / "b", t, batches=[t.slice(0, 7), t.slice(7, 30), t.slice(37)])
    assert [e.sha256 for e in a] == [e.sha256 for e in b] and [e.path for e in a] == [e.path for e in b]
    assert (tmp_path / "a" / a[0].path).read_bytes() == (tmp_path / "b" / b[0].path).read_bytes()


def test_rollover_by_size_and_round_trip(tmp_path):
    t, arrays = table(300, seed=1)
    fs, root, entries = write(tmp_path, t, target=20_000, rows=16)
    assert len(entries) > 2 and sum(e.rows for e in entries) == 300
    assert all(e.path.startswith("t/part-") and e.sha256[:16] in e.path for e in entries)
    back = pa.concat_tables([read_shard(fs, root, e) for e in entries])
    assert back.column("id").to_pylist() == t.column("id").to_pylist()
    assert back.schema.equals(SCHEMA, check_metadata=True)
    only_ids = read_shard(fs, root, entries[0], columns=["id"])
    assert only_ids.column_names == ["id"]
    streamed = [b for e in entries for b in iter_shard_batches(fs, root, e, batch_size=10)]
    assert sum(b.num_rows for b in streamed) == 300
    assert not list((tmp_path / "t").glob(".tmp-*"))


def test_empty_table_still_has_a_file(tmp_path):
    fs, root, entries = write(tmp_path, SCHEMA.empty_table())
    assert len(entries) == 1 and entries[0].rows == 0
    assert read_shard(fs, root, entries[0]).num_rows == 0


def test_corrupt_and_truncated_shards_are_named(tmp_path):
    t, _ = table(40)
    fs, root, entries = write(tmp_path, t)
    e = entries[0]
    path = tmp_path / e.path
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(DatasetError, match="corrupt: sha256") as err:
        read_shard(fs, root, e)
    assert err.value.field == e.path
    with pytest.raises(DatasetError, match="corrupt"):
        next(iter_shard_batches(fs, root, e))
    path.write_bytes(bytes(data[: len(data) // 3]))
    with pytest.raises(DatasetError, match="truncated") as err:
        read_shard(fs, root, e)
    assert e.path in str(err.value)
    path.unlink()
    with pytest.raises(DatasetError, match="missing"):
        read_shard(fs, root, e)


def test_bad_rows_are_refused_naming_the_column(tmp_path):
    fs, root = resolve(tmp_path)
    w = ShardWriter(fs, root, "t", SCHEMA)
    with pytest.raises(ValueError, match="missing column 'x'"):
        w.write(pa.table({"id": ["a"]}))
    with pytest.raises(ValueError, match="column 'id' has nulls"):
        w.write(pa.table({"id": pa.array([None], pa.string()), "x": frames_array([np.zeros((2, 3))], 3)}))


def test_stats_merge_equals_direct():
    rng = np.random.default_rng(3)
    a, b, c = rng.normal(size=(100, 4)), rng.normal(size=(37, 4)) + 2, rng.normal(size=(1, 4))
    merged = merge(merge(compute(a), compute(b)), compute(c))
    full = np.concatenate([a, b, c])
    assert merged.count == 138
    assert np.allclose(merged.mean, full.mean(0)) and np.allclose(std(merged), full.std(0))
    assert np.allclose(merged.min, full.min(0)) and np.allclose(merged.max, full.max(0))
    empty = compute(np.zeros((0, 4)))
    assert merge(empty, compute(a)).count == 100
