"""Shard writer: explicit schema, zstd, page checksums, deterministic bytes, size-based rollover,
content-addressed names. On a local disk a shard is written to a temporary file in its folder and
renamed to its name; on a store it is spooled locally (in memory up to 16 MiB, then a temporary
file) and stored under its name in one PUT (:func:`pipeline.shards.files.put_file`). Each file's
entry lists the sha256 of its segments (header, every column chunk, footer), so a reader on a store
can verify the byte ranges it fetches (:mod:`pipeline.shards.reader`)."""

from __future__ import annotations

import hashlib
import queue
import tempfile
import threading
import uuid
from dataclasses import dataclass
from typing import BinaryIO

import pyarrow as pa
import pyarrow.fs as pafs
import pyarrow.parquet as pq

from schemas.manifest import FileEntry

from .files import delete_file, exists, is_local, join, make_dirs, put_file, verify_file

DEFAULT_TARGET_BYTES = 128 * 1024 * 1024
SPOOL_BYTES = 16 * 1024 * 1024  # a shard bound for a store is kept in memory up to this size
SEGMENT_DIGEST = 32  # hex digits of each segment's sha256 kept in the lock (128 bits)


@dataclass(frozen=True)
class ParquetSettings:
    compression: str = "zstd"
    compression_level: int = 3
    row_group_rows: int = 64

    def writer_kwargs(self) -> dict:
        return dict(compression=self.compression, compression_level=self.compression_level,
                    write_page_checksum=True, write_statistics=True, use_dictionary=True)


def conform(table: pa.Table, schema: pa.Schema, what: str) -> pa.Table:
    """Cast ``table`` to ``schema`` (same field names, in order); ValueError names a bad column."""
    names = [f.name for f in schema]
    missing = [n for n in names if n not in table.column_names]
    if missing:
        raise ValueError(f"{what}: missing column {missing[0]!r}")
    extra = [n for n in table.column_names if n not in names]
    if extra:
        raise ValueError(f"{what}: unexpected column {extra[0]!r}")
    cols = []
    for f in schema:
        col = table.column(f.name)
        if not f.nullable and col.null_count:
            raise ValueError(f"{what}: column {f.name!r} has nulls but is required")
        try:
            cols.append(col.cast(f.type))
        except (pa.ArrowInvalid, pa.ArrowNotImplementedError) as exc:
            raise ValueError(f"{what}: column {f.name!r} has type {col.type}, expected {f.type}: {exc}") from None
    return pa.Table.from_arrays(cols, schema=schema)


def segment_digests(f: BinaryIO, size: int) -> tuple[tuple[int, str], ...]:
    """(offset, sha256 prefix) of each segment of the Parquet file ``f`` (seekable, ``size``
    bytes): the segments run between the boundaries its footer names (the header's end, every
    column chunk's start and end, the footer's start), so together they cover the file."""
    f.seek(0)
    meta = pq.read_metadata(f)
    bounds = {0, 4, size}
    for g in range(meta.num_row_groups):
        rg = meta.row_group(g)
        for c in range(rg.num_columns):
            col = rg.column(c)
            start = col.dictionary_page_offset if col.has_dictionary_page else col.data_page_offset
            bounds.update((start, start + col.total_compressed_size))
    bounds = sorted(b for b in bounds if 0 <= b <= size)
    out = []
    f.seek(0)
    for a, b in zip(bounds[:-1], bounds[1:]):
        out.append((a, hashlib.sha256(f.read(b - a)).hexdigest()[:SEGMENT_DIGEST]))
    return tuple(out)


class _HashingSink:
    """A file-like sink for ParquetWriter: bytes go straight to a temporary file (a local
    temporary next to the shard, or a spool for a store) while a second thread hashes them
    (hashlib releases the GIL), so checksumming overlaps encoding."""

    def __init__(self, fs: pafs.FileSystem, path: str):
        self.path = path
        self.local = is_local(fs)
        self._out = fs.open_output_stream(path) if self.local else \
            tempfile.SpooledTemporaryFile(max_size=SPOOL_BYTES, prefix="light-hoi-shard-")
        self._hash = hashlib.sha256()
        self._queue: queue.Queue = queue.Queue(maxsize=64)
        self._thread = threading.Thread(target=self._digest, daemon=True)
        self._thread.start()
        self._pos = 0
        self.closed = False

    def _digest(self) -> None:
        while (chunk := self._queue.get()) is not None:
            self._hash.update(chunk)

    def write(self, data) -> int:
        chunk = bytes(data)
        if self.closed:  # aborted: the Parquet writer's footer goes nowhere
            return len(chunk)
        self._out.write(chunk)
        self._queue.put(chunk)
        self._pos += len(chunk)
        return len(chunk)

    def tell(self) -> int:
        return self._pos

    def flush(self) -> None:
        pass

    def writable(self) -> bool:
        return True

    def close(self) -> None:
        """Called by ParquetWriter.close(); the file stays open until :meth:`finish`."""

    def finish(self) -> tuple[str, int]:
        """Close the file (a spool stays open for :meth:`spool`); returns (sha256 hex digest, size)."""
        self._queue.put(None)
        self._thread.join()
        if self.local:
            self._out.close()
        self.closed = True
        return self._hash.hexdigest(), self._pos

    def spool(self) -> BinaryIO:
        """The bytes written, as a readable file (a store's spool; the local temporary reopened)."""
        return open(self.path, "rb") if self.local else self._out

    def abort(self) -> None:
        if not self.closed:
            self.closed = True
            self._queue.put(None)
            self._thread.join()
            try:
                self._out.close()
            except OSError:  # a full disk refuses the buffered rest: the file is dropped anyway
                pass


class ShardWriter:
    """Writes the rows of one table into ``<root>/<table>/part-NNNNN-<sha16>.parquet`` files.

    Rows are grouped into row groups of exactly ``row_group_rows`` (the last may be shorter)
    whatever the sizes of the tables passed to :meth:`write`, and a new file starts once the
    current one reaches ``target_bytes``: the same rows in the same order give the same bytes.
    """

    def __init__(self, fs: pafs.FileSystem, root: str, table: str, schema: pa.Schema,
                 target_bytes: int = DEFAULT_TARGET_BYTES, settings: ParquetSettings = ParquetSettings()):
        self.fs, self.root, self.table, self.schema = fs, root, table, schema
        self.target_bytes, self.settings = target_bytes, settings
        self.entries: list[FileEntry] = []
        self.created: list[str] = []  # paths of entries that were not on disk before
        self._failed = False  # a failed write: the writer takes no more rows (they would miss some)
        self._pending: list[pa.Table] = []
        self._pending_rows = 0
        self._sink: _HashingSink | None = None
        self._writer: pq.ParquetWriter | None = None
        self._rows = 0

    def write(self, table: pa.Table) -> None:
        """Add rows; a failed write (a full disk) drops the file being written and raises."""
        self._usable()
        table = conform(table, self.schema, self.table)
        self._pending.append(table)
        self._pending_rows += table.num_rows
        n = self.settings.row_group_rows
        try:
            while self._pending_rows >= n:
                merged = pa.concat_tables(self._pending)
                self._write_group(merged.slice(0, n))
                rest = merged.slice(n)
                self._pending, self._pending_rows = ([rest] if rest.num_rows else []), rest.num_rows
        except BaseException:
            self.abort()
            raise

    def _usable(self) -> None:
        if self._failed:
            raise RuntimeError(f"{self.table}: this writer failed earlier; its rows are incomplete")

    def _write_group(self, group: pa.Table) -> None:
        if self._writer is None:
            make_dirs(self.fs, join(self.root, self.table))
            tmp = join(self.root, self.table, f".tmp-{uuid.uuid4().hex}.parquet")
            self._sink = _HashingSink(self.fs, tmp)
            self._writer = pq.ParquetWriter(self._sink, self.schema, **self.settings.writer_kwargs())
        if group.num_rows:
            self._writer.write_table(group, row_group_size=group.num_rows)
        self._rows += group.num_rows
        if self._sink.tell() >= self.target_bytes:
            self._finish_file()

    def _finish_file(self) -> None:
        """Close the current file and give it its content-addressed name (a rename, or one PUT)."""
        try:
            self._writer.close()
            digest, size = self._sink.finish()
            rel = f"{self.table}/part-{len(self.entries):05d}-{digest[:16]}.parquet"
            path = join(self.root, rel)
            # the same bytes there already (a committed shard; on a store, checked by its checksum)
            if self._sink.local:
                info = self.fs.get_file_info(path)
                there = info.type == pafs.FileType.File and info.size == size
            else:
                there = verify_file(self.fs, path, size, digest) is None
            spool = self._sink.spool()
            try:
                segments = segment_digests(spool, size)
                if self._sink.local:
                    self.fs.move(self._sink.path, path)
                elif not there:
                    spool.seek(0)
                    put_file(self.fs, path, spool, size, digest)
            finally:
                spool.close()
        except BaseException:
            self.abort()
            raise
        if not there:
            self.created.append(rel)
        self.entries.append(FileEntry(rel, self.table, digest, size, self._rows, segments))
        self._writer, self._sink, self._rows = None, None, 0

    def abort(self) -> None:
        """Drop the file being written (its temporary name never becomes a shard); the writer
        refuses further rows."""
        self._failed = True
        if self._sink is not None:
            self._sink.abort()
            if self._writer is not None:
                try:
                    self._writer.close()  # into the aborted sink: frees the writer, writes nothing
                except Exception:  # noqa: BLE001 -- the file is being dropped
                    pass
            if not self._sink.local:
                self._sink.spool().close()
            elif exists(self.fs, self._sink.path):
                self.fs.delete_file(self._sink.path)
        self._writer, self._sink, self._rows = None, None, 0

    def close(self) -> list[FileEntry]:
        """Flush and return the written files. A table with no rows gets one empty file, so that
        its schema is always on disk."""
        self._usable()
        try:
            if self._pending_rows:
                self._write_group(pa.concat_tables(self._pending))
                self._pending, self._pending_rows = [], 0
            if self._writer is None and not self.entries:
                self._write_group(self.schema.empty_table())
            if self._writer is not None:
                self._finish_file()
        except BaseException:
            self.abort()
            raise
        return self.entries


def write_table_shards(fs: pafs.FileSystem, root: str, tables: list[tuple[str, pa.Schema, pa.Table]],
                       target_bytes: int = DEFAULT_TARGET_BYTES, settings: ParquetSettings = ParquetSettings()
                       ) -> list[FileEntry]:
    """Each (name, schema, table) through a :class:`ShardWriter`; returns every file written. On a
    failure (a full disk) the files this call created are deleted before the error goes on, so an
    uncommitted build leaves no shards behind; a file that was there before (a committed shard
    with the same bytes, hence the same name) stays."""
    files: list[FileEntry] = []
    created: list[str] = []
    try:
        for name, schema, table in tables:
            w = ShardWriter(fs, root, name, schema, target_bytes, settings)
            try:
                w.write(table)
                files.extend(w.close())
            finally:
                created.extend(w.created)
    except BaseException:
        for path in created:
            try:
                delete_file(fs, join(root, path))
            except OSError:
                pass
        raise
    return files
