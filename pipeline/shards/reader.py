"""Shard reader: sha256 and size checked against the lock, column subsets, streaming batches, and
errors that name the corrupt or truncated file. Shards of an older format version are read in
this code's schema (:func:`schemas.arrow.upgrade`: the fields added since read as null).

Whole files (:func:`read_shard`) are fetched and their sha256 checked. For random access on a
store (:func:`open_shard`, :func:`iter_shard_batches`) a shard is read by byte range, never
downloaded whole: each range is served from whole segments (the lock's per-segment digests,
:class:`schemas.manifest.FileEntry`) fetched on demand and checked before any byte of them is
used, so only the column chunks a reader asks for (and the footer) cross the network."""

from __future__ import annotations

import bisect
import hashlib
import io
import threading
from collections import OrderedDict
from collections.abc import Iterator

import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.arrow import columns_added_since, file_version, upgrade
from schemas.errors import DatasetError
from schemas.manifest import FileEntry

from .files import is_local, join

SEGMENT_CACHE_BYTES = 64 * 1024 * 1024  # verified segments a shard open on a store keeps


class SegmentFile(io.RawIOBase):
    """A shard on a store as a seekable binary file whose every byte was verified: reads are
    served from whole segments of ``entry`` (fetched by range, the touching missing ones in one
    request, each checked against its digest; the last ``cache_bytes`` of them kept)."""

    def __init__(self, fs: pafs.FileSystem, root: str, entry: FileEntry, cache_bytes: int = SEGMENT_CACHE_BYTES):
        super().__init__()
        self.entry = entry
        try:
            self._raw = fs.open_input_file(join(root, entry.path))
        except FileNotFoundError:
            raise DatasetError(entry.path, "missing: listed in the lock but not on disk") from None
        size = self._raw.size()
        if size != entry.bytes:
            kind = "truncated" if size < entry.bytes else "longer than recorded"
            raise DatasetError(entry.path, f"{kind}: {size} bytes on disk, {entry.bytes} in the lock")
        self._starts = [o for o, _ in entry.segments]
        if not self._starts or self._starts[0] != 0 or self._starts != sorted(set(self._starts)) or self._starts[-1] >= size:
            raise DatasetError(entry.path, "the lock's segments do not cover the file")
        self._ends = self._starts[1:] + [size]
        self._digests = [d for _, d in entry.segments]
        self._size, self._pos, self._cache_bytes = size, 0, cache_bytes
        self._cache: OrderedDict[int, bytes] = OrderedDict()
        self.fetched = 0  # bytes fetched from the store

    def readable(self) -> bool:
        return True

    def seekable(self) -> bool:
        return True

    def tell(self) -> int:
        return self._pos

    def seek(self, offset: int, whence: int = 0) -> int:
        self._pos = {0: 0, 1: self._pos, 2: self._size}[whence] + offset
        return self._pos

    def readinto(self, buffer) -> int:
        end = min(self._pos + len(buffer), self._size)
        if end <= self._pos:
            return 0
        data = self._range(self._pos, end)
        buffer[: len(data)] = data
        self._pos = end
        return len(data)

    def _range(self, a: int, b: int) -> bytes:
        first = bisect.bisect_right(self._starts, a) - 1
        last = bisect.bisect_left(self._starts, b) - 1
        missing = [i for i in range(first, last + 1) if i not in self._cache]
        k = 0
        while k < len(missing):  # runs of touching segments, one request each
            j = k
            while j + 1 < len(missing) and missing[j + 1] == missing[j] + 1:
                j += 1
            lo, hi = missing[k], missing[j]
            blob = self._raw.read_at(self._ends[hi] - self._starts[lo], self._starts[lo])
            self.fetched += len(blob)
            for i in range(lo, hi + 1):
                part = blob[self._starts[i] - self._starts[lo]: self._ends[i] - self._starts[lo]]
                if hashlib.sha256(part).hexdigest()[: len(self._digests[i])] != self._digests[i]:
                    raise DatasetError(self.entry.path, f"corrupt: bytes {self._starts[i]}-{self._ends[i]} differ "
                                                        "from the lock's digest of them")
                self._cache[i] = part
            k = j + 1
        data = b"".join(self._cache[i] for i in range(first, last + 1))
        for i in range(first, last + 1):
            self._cache.move_to_end(i)
        while len(self._cache) > 1 and sum(len(v) for v in self._cache.values()) > self._cache_bytes:
            self._cache.popitem(last=False)
        return data[a - self._starts[first]: b - self._starts[first]]

    def close(self) -> None:
        if not self.closed:
            self._raw.close()
        super().close()


def _streamed(fs: pafs.FileSystem, entry: FileEntry) -> bool:
    """Whether ``entry`` is read by (verified) range rather than fetched whole: a shard on a store
    whose lock entry lists its segments."""
    return not is_local(fs) and bool(entry.segments)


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
    yielded (on a store: each range as it is fetched), so no unverified row reaches the caller."""
    pf = open_shard(fs, root, entry, verify)
    try:
        for batch in pf.iter_batches(batch_size=batch_size, columns=_present(entry, pf.schema_arrow, columns)):
            yield upgrade(entry.table, batch, columns) if entry.table in ("sequences", "objects") else batch
    except DatasetError:
        raise
    except (pa.ArrowException, OSError, ValueError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None


def open_shard(fs: pafs.FileSystem, root: str, entry: FileEntry, verify: bool = True,
               cache_bytes: int = SEGMENT_CACHE_BYTES, whole: bool = False) -> pq.ParquetFile:
    """The shard as a ``ParquetFile`` for random access by row group, over the very bytes whose
    sha256 and size were checked against the lock (on a local disk a memory map of the immutable
    file, so opening costs one pass of hashing and no copy; on a store a :class:`SegmentFile`,
    which fetches and verifies only the ranges read, keeping up to ``cache_bytes`` of them;
    ``whole``: on a store too, the whole file fetched and its sha256 checked)."""
    if _streamed(fs, entry) and not whole:
        try:
            return pq.ParquetFile(SegmentFile(fs, root, entry, cache_bytes))
        except (pa.ArrowException, OSError) as exc:
            raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None
    data = _fetch(fs, root, entry)
    if verify:
        _check_digest(entry, hashlib.sha256(memoryview(data)).hexdigest())
    try:
        return pq.ParquetFile(pa.BufferReader(data))
    except (pa.ArrowException, OSError) as exc:
        raise DatasetError(entry.path, f"unreadable Parquet: {exc}") from None


def rows_by_id(pf: pq.ParquetFile, ids, column: str = "sequence_id", columns: list[str] | None = None) -> pa.Table:
    """The rows of ``pf`` whose ``column`` is one of ``ids``, read a row group at a time and only
    from the row groups whose statistics (min and max of ``column``) can hold one of them: a few
    rows of a large shard cost a few row groups, not the file."""
    want = sorted(set(ids))
    keep = pa.array(want, pa.string())
    col = pf.schema_arrow.get_field_index(column)
    parts = []
    for g in range(pf.metadata.num_row_groups):
        st = pf.metadata.row_group(g).column(col).statistics
        if st is not None and st.has_min_max and not any(st.min <= i <= st.max for i in want):
            continue
        t = pf.read_row_group(g, columns=columns)
        parts.append(t.filter(pc.is_in(t.column(column), keep)))
    if not parts:
        return pf.schema_arrow.empty_table() if columns is None else pf.schema_arrow.empty_table().select(columns)
    return pa.concat_tables(parts)
