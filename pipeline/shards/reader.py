"""Shard reader: sha256 and size checked against the lock, column subsets, streaming batches, and
errors that name the corrupt or truncated file."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.errors import DatasetError
from schemas.manifest import FileEntry

from .files import join


def _fetch(fs: pafs.FileSystem, root: str, entry: FileEntry) -> pa.Buffer:
    path = join(root, entry.path)
    try:
        if isinstance(fs, pafs.LocalFileSystem):
            # zero-copy from the page cache; the buffer keeps the mapping alive (shards are immutable)
            data = pa.memory_map(path).read_buffer()
        else:
            with fs.open_input_file(path) as f:
                data = f.read_buffer()
    except FileNotFoundError:
        raise DatasetError(entry.path, "missing: listed in the lock but not on disk") from None
    if data.size != entry.bytes:
        kind = "truncated" if data.size < entry.bytes else "longer than recorded"
        raise DatasetError(entry.path, f"{kind}: {data.size} bytes on disk, {entry.bytes} in the lock")
    return data


def _check_digest(entry: FileEntry, digest: str) -> None:
    if digest != entry.sha256:
        raise DatasetError(entry.path, f"corrupt: sha256 {digest[:16]}... differs from the lock's "
                                       f"{entry.sha256[:16]}...")


def _decode(entry: FileEntry, data: pa.Buffer, columns: list[str] | None) -> pa.Table:
    try:
        return pq.read_table(pa.BufferReader(data), columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None


def read_shard(fs: pafs.FileSystem, root: str, entry: FileEntry, columns: list[str] | None = None,
               verify: bool = True) -> pa.Table:
    """The shard's rows (all columns, or ``columns``). With ``verify``, the file's sha256 is
    computed alongside decoding (hashlib and Parquet both release the GIL) and checked before the
    table is returned."""
    data = _fetch(fs, root, entry)
    if not verify:
        return _decode(entry, data, columns)
    result: dict[str, str] = {}
    hasher = threading.Thread(target=lambda: result.setdefault("d", hashlib.sha256(memoryview(data)).hexdigest()))
    hasher.start()
    try:
        table = _decode(entry, data, columns)
    except DatasetError:
        hasher.join()
        _check_digest(entry, result["d"])  # a changed file is reported as corrupt, not as unreadable
        raise
    hasher.join()
    _check_digest(entry, result["d"])
    return table


def iter_shard_batches(fs: pafs.FileSystem, root: str, entry: FileEntry, columns: list[str] | None = None,
                       batch_size: int = 64, verify: bool = True) -> Iterator[pa.RecordBatch]:
    """Stream record batches of one shard. The file is verified before the first batch is
    yielded, so no unverified row reaches the caller."""
    data = _fetch(fs, root, entry)
    if verify:
        _check_digest(entry, hashlib.sha256(memoryview(data)).hexdigest())
    try:
        pf = pq.ParquetFile(pa.BufferReader(data))
        yield from pf.iter_batches(batch_size=batch_size, columns=columns)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None


def open_shard(fs: pafs.FileSystem, root: str, entry: FileEntry, verify: bool = True) -> pq.ParquetFile:
    """The shard as a ``ParquetFile`` for random access by row group, over the very bytes whose
    sha256 and size were checked against the lock (on a local disk a memory map of the immutable
    file, so opening costs one pass of hashing and no copy)."""
    data = _fetch(fs, root, entry)
    if verify:
        _check_digest(entry, hashlib.sha256(memoryview(data)).hexdigest())
    try:
        return pq.ParquetFile(pa.BufferReader(data))
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None
