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


def to_frames(column: pa.ChunkedArray | pa.Array, width: int) -> list[np.ndarray]:
    """``list<fixed_size_list<., width>>`` -> list of (T_i, width) numpy arrays (zero-copy views
    where Arrow allows)."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    out = []
    for ch in chunks:
        offsets = ch.offsets.to_numpy()
        values = ch.values.flatten().to_numpy(zero_copy_only=False).reshape(-1, width)
        base = offsets[0]
        out.extend(values[offsets[i] - base: offsets[i + 1] - base] for i in range(len(ch)))
    return out


def to_fixed(column: pa.ChunkedArray | pa.Array, width: int) -> np.ndarray:
    """``fixed_size_list<., width>`` -> (N, width)."""
    chunks = column.chunks if isinstance(column, pa.ChunkedArray) else [column]
    if not chunks:
        return np.zeros((0, width))
    return np.concatenate([ch.flatten().to_numpy(zero_copy_only=False).reshape(-1, width) for ch in chunks])
