"""Everything written to a dataset reads back as written: every field of every object and of
every sequence, whole, shard by shard, and row by row from a sliced table."""

import dataclasses

import numpy as np
import pyarrow as pa
import pytest

from conftest import write_recipe
from pipeline.ingest import source_record, write_dataset
from pipeline.records import objects_from_table, records_from_table
from pipeline.shards.dataset import Dataset
from pipeline.synthetic.library import synthetic_objects, synthetic_sequence
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe


def _equal(a, b, where: str) -> None:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        assert isinstance(a, np.ndarray) and isinstance(b, np.ndarray), where
        assert a.shape == b.shape, f"{where}: shape {a.shape} != {b.shape}"
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-6 if a.dtype.kind == "f" else 0, err_msg=where)
    elif dataclasses.is_dataclass(a):
        for f in dataclasses.fields(a):
            _equal(getattr(a, f.name), getattr(b, f.name), f"{where}.{f.name}")
    elif isinstance(a, dict):
        assert isinstance(b, dict) and sorted(a) == sorted(b), f"{where}: keys {sorted(a)} != {sorted(b)}"
        for k in a:
            _equal(a[k], b[k], f"{where}[{k!r}]")
    elif isinstance(a, float):
        assert a == pytest.approx(b, rel=1e-6, abs=1e-9), where
    else:
        assert a == b, where


@pytest.fixture(scope="module")
def written(tmp_path_factory):
    """Objects of three categories, one of them a "read mesh" with no parametric coordinates,
    written with 2 rows per row group into several shards."""
    folder = tmp_path_factory.mktemp("round-trip")
    objs = [o.prepared for o in synthetic_objects(2, 0, ("box", "mug", "stool"))]
    bare = dataclasses.replace(objs[0], object_id="obj-read-mesh-0000", name="scan", surface_params=None,
                               shape_params=None)
    objects = objs + [bare]
    recipe = Recipe.load(write_recipe(folder, shards={"target_bytes": 600_000, "row_group_rows": 2}), CATEGORIES)
    write_dataset(recipe, str(folder / "ds"), [], objects, [], [])
    return {o.object_id: o for o in objects}, folder / "ds"


def test_objects_read_back_field_for_field(written):
    objects, location = written
    ds = Dataset.open(location)
    assert len(ds.lock.files) > 2  # several object shards
    table = ds.read("objects")
    assert table.column("vertices").num_chunks > 1
    read = objects_from_table(table)
    assert sorted(o.object_id for o in read) == sorted(objects)
    for o in read:
        _equal(o, objects[o.object_id], o.object_id)
    # the parametric coordinates differ between objects, so a reader serving one object's for
    # another's would be caught above; make sure of it
    params = [o.surface_params for o in read if o.surface_params is not None]
    assert not np.array_equal(params[0], params[1])


def test_objects_read_row_by_row_from_a_sliced_table(written):
    objects, location = written
    table = Dataset.open(location).read("objects")
    for i in range(table.num_rows):
        (o,) = objects_from_table(table.slice(i, 1))
        _equal(o, objects[o.object_id], f"row {i}")
    tail = objects_from_table(table.slice(3))
    assert [o.object_id for o in tail] == table.column("object_id").to_pylist()[3:]


def test_sequences_read_the_same_whole_and_row_by_row(tiny_dataset):
    table = Dataset.open(tiny_dataset).read("sequences")
    whole = records_from_table(table)
    assert table.column("joints").num_chunks > 1
    for i in range(table.num_rows):
        (r,) = records_from_table(table.slice(i, 1))
        _equal(r, whole[i], f"row {i}")
    batches = pa.Table.from_batches(table.to_batches(max_chunksize=3))
    for a, b in zip(records_from_table(batches), whole, strict=True):
        _equal(a, b, a.sequence_id)
    assert len({r.joints.shape[0] for r in whole}) > 1  # rows of different lengths


def test_sequences_read_back_as_written(tmp_path):
    """The rows read from the shards against the records that were written (not the reader
    against itself): every field, the quality metrics and the 6D-stored rotations included."""
    lib = synthetic_objects(1, 0, ("box", "mug"))
    by_name = {o.prepared.name: o.prepared for o in lib}
    raws = [synthetic_sequence(k, lib, 0) for k in range(3)]
    records = [source_record(raw, by_name[raw.object_name], "0" * 16) for raw in raws]
    recipe = Recipe.load(write_recipe(tmp_path, shards={"target_bytes": 200_000, "row_group_rows": 1}), CATEGORIES)
    write_dataset(recipe, str(tmp_path / "ds"), records, list(by_name.values()), [], [])
    read = records_from_table(Dataset.open(tmp_path / "ds").read("sequences"))
    assert sorted(r.sequence_id for r in read) == sorted(r.sequence_id for r in records)
    by_id = {r.sequence_id: r for r in read}
    for r in records:
        got = by_id[r.sequence_id]
        # the table has a column for every quality metric: the ones a source row has no value for
        # (the contact metrics against a source) read back as None
        extra = set(got.quality.metrics) - set(r.quality.metrics)
        assert extra and all(got.quality.metrics[k] is None for k in extra), r.sequence_id
        want = dataclasses.replace(r, quality=dataclasses.replace(
            r.quality, metrics={k: r.quality.metrics.get(k) for k in got.quality.metrics}))
        _equal(got, want, r.sequence_id)
    assert len({r.num_frames for r in records}) > 1 and any(np.asarray(r.contacts).any() for r in records)
