"""Arrow -> numpy conversions against ``to_pylist`` on every kind of array view a reader meets:
sliced, chunked, filtered, taken, empty, with null rows, and with a child that is itself sliced."""

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pytest

from pipeline.shards.columns import fixed_array, frames_array, list_array, to_fixed, to_frames, to_lists


def _frames_rows(rng, n, width, dtype, nulls=False):
    rows = []
    for i in range(n):
        if nulls and i % 3 == 1:
            rows.append(None)
        elif dtype is np.bool_:
            rows.append(rng.random((int(rng.integers(0, 6)), width)) < 0.5)
        else:
            rows.append((rng.normal(size=(int(rng.integers(0, 6)), width)) * 100).astype(dtype))
    return rows


def _views(arr: pa.Array) -> dict[str, pa.Array | pa.ChunkedArray]:
    """The same data seen as a reader may see it."""
    n = len(arr)
    mask = pa.array([i % 2 == 0 for i in range(n)])
    return {
        "whole": arr,
        "slice(1, 3)": arr.slice(1, 3),
        "slice(n-1)": arr.slice(n - 1),
        "slice(2, 0)": arr.slice(2, 0),
        "table.slice(2, 1)": pa.table({"x": arr}).slice(2, 1)["x"],
        "chunked, sliced chunks": pa.chunked_array([arr.slice(0, 2), arr.slice(3, 2), arr.slice(5)]),
        "chunked, no chunks": pa.chunked_array([], type=arr.type),
        "filtered": pc.filter(arr, mask),
        "taken": arr.take(pa.array([4, 0, 2])),
        "batch.slice(3)": pa.record_batch({"x": arr}).slice(3)["x"],
        "combined": pa.chunked_array([arr.slice(1, 2), arr.slice(4)]).combine_chunks(),
        "empty": arr.slice(0, 0),
    }


def _reference(view, width=None):
    rows = view.to_pylist()
    dtype = view.type.value_type
    while pa.types.is_nested(dtype):
        dtype = dtype.value_type
    np_dtype = dtype.to_pandas_dtype()
    if width is None:
        return [None if r is None else np.array(r, np_dtype) for r in rows]
    return [None if r is None else np.array(r, np_dtype).reshape(-1, width) for r in rows]


def _same(got, want, name):
    assert len(got) == len(want), name
    for i, (g, w) in enumerate(zip(got, want, strict=True)):
        if w is None:
            assert g is None, f"{name}: row {i} should be null"
        else:
            assert g is not None and g.dtype == w.dtype and g.shape == w.shape, f"{name}: row {i}"
            np.testing.assert_array_equal(g, w, err_msg=f"{name}: row {i}")


@pytest.mark.parametrize("width,dtype", [(3, np.float32), (52, np.bool_), (3, np.int32), (156, np.float32)])
@pytest.mark.parametrize("nulls", [False, True])
def test_to_frames_agrees_with_to_pylist_on_every_view(width, dtype, nulls):
    arr = frames_array(_frames_rows(np.random.default_rng(width), 7, width, dtype, nulls), width, dtype)
    assert (arr.null_count > 0) == nulls
    for name, view in _views(arr).items():
        _same(to_frames(view, width), _reference(view, width), name)


def test_to_frames_on_a_list_over_a_sliced_child():
    values = pa.FixedSizeListArray.from_arrays(pa.array(np.arange(30, dtype=np.float32)), 3)  # 10 frames
    arr = pa.ListArray.from_arrays(pa.array([0, 2, 5], pa.int32()), values.slice(4, 5))  # frames 4..8
    _same(to_frames(arr, 3), _reference(arr, 3), "sliced child")
    assert to_frames(arr, 3)[0][0, 0] == 12.0
    _same(to_frames(arr.slice(1), 3), _reference(arr.slice(1), 3), "sliced list over a sliced child")


@pytest.mark.parametrize("width", [3, 6145])
def test_to_fixed_agrees_with_to_pylist_on_every_view(width):
    rng = np.random.default_rng(width)
    arr = fixed_array([rng.normal(size=width).astype(np.float32) for _ in range(7)], width)
    for name, view in _views(arr).items():
        want = [np.array(r, np.float32) for r in view.to_pylist()]
        got = to_fixed(view, width)
        assert got.shape == (len(want), width), name
        for i, w in enumerate(want):
            np.testing.assert_array_equal(got[i], w, err_msg=f"{name}: row {i}")


@pytest.mark.parametrize("nulls", [False, True])
def test_to_lists_agrees_with_to_pylist_on_every_view(nulls):
    rng = np.random.default_rng(1)
    rows = [None if nulls and i % 3 == 1 else rng.normal(size=int(rng.integers(0, 9))) for i in range(7)]
    arr = list_array(rows)
    for name, view in _views(arr).items():
        _same(to_lists(view), _reference(view), name)


def test_null_entries_inside_fixed_lists_are_refused_not_shifted():
    # flatten() would drop the null entry and move the later rows up by one
    arr = pa.FixedSizeListArray.from_arrays(pa.array(np.arange(12.0)), 3, mask=pa.array([False, True, False, False]))
    with pytest.raises(ValueError, match="null entries"):
        to_fixed(arr, 3)
    frames = pa.ListArray.from_arrays(pa.array([0, 4], pa.int32()), arr)
    with pytest.raises(ValueError, match="null entries"):
        to_frames(frames, 3)


def test_wrong_types_are_named():
    arr = frames_array([np.zeros((2, 3))], 3)
    with pytest.raises(ValueError, match=r"fixed_size_list<., 4>"):
        to_frames(arr, 4)
    with pytest.raises(ValueError, match="list<.> column"):
        to_frames(pa.array([1.0, 2.0]), 3)
    with pytest.raises(ValueError, match=r"fixed_size_list<., 3>"):
        to_fixed(pa.array([1.0, 2.0]), 3)
    with pytest.raises(ValueError, match="list<primitive>"):
        to_lists(arr)
