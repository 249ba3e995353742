"""Shard reader: sha256 and size checked against the lock, column subsets, streaming batches, and
errors that name the corrupt or truncated file. Shards of an older format version are read in
this code's schema (:func:`schemas.arrow.upgrade`: the fields added since read as null)."""

from __future__ import annotations

import hashlib
import threading
from collections.abc import Iterator

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.arrow import columns_added_since, file_version, upgrade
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


def _present(entry: FileEntry, schema: pa.Schema, columns: list[str] | None) -> list[str] | None:
    """The requested columns the file has. A column a later format version added is not in an
    older file (:func:`upgrade` adds it as null); any other missing column is an error naming it."""
    if columns is None:
        return None
    later = columns_added_since(entry.table, file_version(schema))
    missing = [c for c in columns if c not in schema.names and c not in later]
    if missing:
        raise DatasetError(entry.path, f"no column {missing[0]!r} (it has {', '.join(schema.names)})")
    return [c for c in columns if c in schema.names]


def _decode(entry: FileEntry, data: pa.Buffer, columns: list[str] | None, as_stored: bool = False) -> pa.Table:
    try:
        present = None if columns is None else _present(entry, pq.read_schema(pa.BufferReader(data)), columns)
        table = pq.read_table(pa.BufferReader(data), columns=present)
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None
    if as_stored or entry.table not in ("sequences", "objects"):
        return table
    try:
        return upgrade(entry.table, table, columns)
    except (ValueError, pa.ArrowException) as exc:
        raise DatasetError(entry.path, f"not readable in this code's {entry.table} schema: {exc}") from None


def read_shard(fs: pafs.FileSystem, root: str, entry: FileEntry, columns: list[str] | None = None,
               verify: bool = True, as_stored: bool = False) -> pa.Table:
    """The shard's rows (all columns, or ``columns``), in this code's schema (``as_stored``: in the
    file's own). With ``verify``, the file's sha256 is computed alongside decoding (hashlib and
    Parquet both release the GIL) and checked before the table is returned."""
    data = _fetch(fs, root, entry)
    if not verify:
        return _decode(entry, data, columns, as_stored)
    result: dict[str, str] = {}
    hasher = threading.Thread(target=lambda: result.setdefault("d", hashlib.sha256(memoryview(data)).hexdigest()))
    hasher.start()
    try:
        table = _decode(entry, data, columns, as_stored)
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
        for batch in pf.iter_batches(batch_size=batch_size, columns=_present(entry, pf.schema_arrow, columns)):
            yield upgrade(entry.table, batch, columns) if entry.table in ("sequences", "objects") else batch
    except (pa.ArrowException, OSError, ValueError) as exc:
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
