"""Columnar conversion between per-row numpy arrays and the dataset's Arrow types."""

from __future__ import annotations

import numpy as np
import pyarrow as pa


def frames_array(arrays: list[np.ndarray | None], width: int, dtype=np.float32) -> pa.Array:
    """Rows of (T_i, width) arrays (or None for a null row) -> ``list<fixed_size_list<value, width>>``."""
    present = [a for a in arrays if a is not None]
    lengths = np.array([0 if a is None else len(a) for a in arrays], dtype=np.int32)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int32)
    flat = (np.concatenate([np.asarray(a, dtype=dtype).reshape(-1, width) for a in present])
            if present else np.zeros((0, width), dtype))
    values = pa.array(flat.ravel(), type=pa.bool_() if dtype is np.bool_ else None)
    mask = pa.array([a is None for a in arrays]) if len(present) < len(arrays) else None
    return pa.ListArray.from_arrays(pa.array(offsets), pa.FixedSizeListArray.from_arrays(values, width), mask=mask)


def fixed_array(arrays: list[np.ndarray], width: int, dtype=np.float32) -> pa.Array:
    """Rows of (width,) arrays -> ``fixed_size_list<value, width>``."""
    flat = np.stack([np.asarray(a, dtype=dtype).reshape(width) for a in arrays]) if arrays else np.zeros((0, width), dtype)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat.ravel()), width)


def list_array(arrays: list[np.ndarray | None], dtype=np.float32) -> pa.Array:
    """Rows of 1-D arrays of any length (or None) -> ``list<value>``."""
    return pa.array([None if a is None else np.asarray(a, dtype=dtype) for a in arrays],
                    type=pa.list_(pa.from_numpy_dtype(dtype)))


def _chunks(column: pa.ChunkedArray | pa.Array) -> list[pa.Array]:
    return list(column.chunks) if isinstance(column, pa.ChunkedArray) else [column]


def _fixed_rows(arr: pa.Array, width: int, what: str) -> np.ndarray:
    """(len(arr), width) values of a ``fixed_size_list<., width>`` array, honouring its slice offset.

    ``arr.values`` is the whole child (it ignores the parent's offset) and ``arr.flatten()`` drops
    null entries, shifting every later row; so the child is sliced by hand here."""
    if not pa.types.is_fixed_size_list(arr.type) or arr.type.list_size != width:
        raise ValueError(f"{what}: expected fixed_size_list<., {width}>, got {arr.type}")
    if arr.null_count:
        raise ValueError(f"{what}: {arr.null_count} null entries in a fixed_size_list<., {width}>")
    child = arr.values.slice(arr.offset * width, len(arr) * width)
    return child.to_numpy(zero_copy_only=False).reshape(len(arr), width)


def _primitive_values(arr: pa.Array) -> np.ndarray:
    if pa.types.is_nested(arr.type):
        raise ValueError(f"column: expected list<primitive>, got list<{arr.type}>")
    if arr.null_count:
        raise ValueError(f"column: {arr.null_count} null values inside list rows")
    return arr.to_numpy(zero_copy_only=False)


def _list_rows(column: pa.ChunkedArray | pa.Array, values_of) -> list[np.ndarray | None]:
    """Rows of a ``list<.>`` column: ``values_of(child)`` converts the elements the rows span (the
    child sliced to them), each row is a view of its part, None for a null row."""
    out: list[np.ndarray | None] = []
    for ch in _chunks(column):
        if not pa.types.is_list(ch.type):
            raise ValueError(f"column: expected a list<.> column, got {ch.type}")
        if len(ch) == 0:
            continue
        # offsets honour the slice and index into the whole child (ch.values ignores the slice)
        offsets = ch.offsets.to_numpy()
        base = int(offsets[0])
        values = values_of(ch.values.slice(base, int(offsets[-1]) - base))
        valid = ch.is_valid().to_numpy(zero_copy_only=False) if ch.null_count else None
        out.extend(values[offsets[i] - base: offsets[i + 1] - base] if valid is None or valid[i] else None
                   for i in range(len(ch)))
    return out


def to_frames(column: pa.ChunkedArray | pa.Array, width: int) -> list[np.ndarray | None]:
    """``list<fixed_size_list<., width>>`` -> one (T_i, width) numpy array per row, None for a null
    row (the inverse of :func:`frames_array`). Sliced, chunked and filtered arrays give their own
    rows; zero-copy views where Arrow allows. ValueError for another type or null frames."""
    return _list_rows(column, lambda child: _fixed_rows(child, width, "column frames"))


def to_lists(column: pa.ChunkedArray | pa.Array) -> list[np.ndarray | None]:
    """``list<primitive>`` -> one 1-D numpy array per row, None for a null row (the inverse of
    :func:`list_array`)."""
    return _list_rows(column, _primitive_values)


def to_fixed(column: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """``fixed_size_list<., width>`` -> (N, width); ValueError for another type or null rows."""
    rows = [_fixed_rows(ch, width, "column") for ch in _chunks(column)]
    return np.concatenate(rows) if rows else np.zeros((0, width))
