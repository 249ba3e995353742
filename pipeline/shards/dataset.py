"""A dataset folder as a whole: the commit protocol, and opening and reading a committed dataset.

Commit protocol (schemas.manifest; the same on local disks and object stores): data files are
content-addressed and written whole under their final names (:mod:`pipeline.shards.files`: a
rename on a local disk, one PUT on a store); ``lock.json`` is the commit point, written in one
piece only after every file it lists is there with its size and sha256 (and, when a build holds a
lease, after the lease is renewed); ``info.json`` and ``stats.json`` follow and carry the lock's
sha256; files the new lock no longer lists are removed only after the commit. A build killed at
any moment leaves the previous dataset readable. The build lease is :mod:`pipeline.shards.lease`.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.fs as pafs

from schemas.errors import DatasetError
from schemas.manifest import INFO_FILE, LOCK_FILE, STATS_FILE, FileEntry, Info, Lock, Stats

from .files import (atomic_write, check_location, delete_file, exists, is_local, join, read_bytes, resolve, sha256,
                    verify_files)
from .reader import iter_shard_batches, read_shard

DATA_DIRS = ("sequences", "objects")


def commit(fs: pafs.FileSystem, root: str, lock: Lock, counts: dict, stats: Stats, verified: bool = False,
           lease=None) -> Info:
    """Commit a build whose data files are already written: check every file the lock lists (its
    size, and its sha256 by the store's checksum; read back as well unless ``verified``: the
    build's report read every one back), renew ``lease`` (a :class:`~pipeline.shards.lease.BuildLease`,
    or None), then the lock, info and stats, then remove data files the lock does not list (unless
    the lease was lost meanwhile).
    Returns the info written; DatasetError (nothing committed) when a file is not as listed."""
    problems = verify_files(fs, root, lock.files, full=not verified)
    if problems:
        more = f" (and {len(problems) - 1} more)" if len(problems) > 1 else ""
        raise DatasetError(problems[0].split(":", 1)[0], f"not committed: {problems[0].split(': ', 1)[1]}{more}")
    if lease is not None:
        lease.renew()
    lock_text = lock.to_json().encode()
    lock_sha = sha256(lock_text)
    atomic_write(fs, join(root, LOCK_FILE), lock_text)
    info = Info(lock_sha256=lock_sha, recipe_name=lock.recipe_name, recipe_hash=lock.recipe_hash,
                code_version=lock.code_version, schema_hashes=lock.schema_hashes, counts=counts)
    atomic_write(fs, join(root, INFO_FILE), info.to_json().encode())
    stats.lock_sha256 = lock_sha
    atomic_write(fs, join(root, STATS_FILE), stats.to_json().encode())
    if lease is None or lease.still_ours():  # a lease lost meanwhile: another build's files may be there
        remove_unlisted(fs, root, lock)
    return info


def discard_written(fs: pafs.FileSystem, root: str, written: Lock, location: str, lease=None) -> list[str]:
    """Remove the data files of a build that will not be committed: those ``written`` lists and
    the lock committed at ``location`` (if any) does not. When that lock is there but cannot be
    read (the store failed, or it is not a lock this code reads), nothing is removed: which of the
    files it needs is unknown. ``lease`` (a :class:`~pipeline.shards.lease.BuildLease`) is
    checked first: a build that lost its lease removes nothing."""
    if lease is not None:
        lease.check()
    try:
        committed = committed_lock(location)
    except (OSError, DatasetError):
        return []
    keep = {f.path for f in committed.files} if committed is not None else set()
    removed = []
    for f in written.files:
        if f.path not in keep and delete_file(fs, join(root, f.path)):
            removed.append(f.path)
    return removed


def remove_unlisted(fs: pafs.FileSystem, root: str, lock: Lock) -> list[str]:
    """Delete data files (and stale temporaries) that ``lock`` does not list."""
    keep = {f.path for f in lock.files}
    removed = []
    for d in DATA_DIRS:
        base = join(root, d)
        if not exists(fs, base):
            continue
        for info in fs.get_file_info(pafs.FileSelector(base, recursive=False)):
            rel = f"{d}/{info.base_name}"
            if info.type == pafs.FileType.File and rel not in keep:
                delete_file(fs, info.path)
                removed.append(rel)
    return removed


@dataclass
class Dataset:
    """A committed dataset, opened for reading."""

    fs: pafs.FileSystem
    root: str
    lock: Lock
    lock_sha256: str
    info: Info | None
    stats: Stats | None
    warnings: list[str]

    @staticmethod
    def open(location: str | os.PathLike) -> "Dataset":
        """The dataset committed at ``location``: DatasetError when there is none (or its lock is
        unreadable), StoreError when its store cannot be reached (named as such)."""
        fs, root = resolve(location)
        try:
            present = exists(fs, join(root, LOCK_FILE))
        except OSError:
            check_location(location)  # an unreachable store or refused credentials, said in one line
            raise
        if not present:
            if not is_local(fs):
                check_location(location)  # a missing bucket is not a missing dataset
            raise DatasetError(LOCK_FILE, f"no committed dataset at {location} (lock.json missing)")
        text = read_bytes(fs, join(root, LOCK_FILE))
        lock = Lock.from_json(text.decode())
        lock_sha = sha256(text)
        warnings: list[str] = []

        def summary(name: str, cls, stale: str):  # info.json / stats.json: written after the lock, for it
            if not exists(fs, join(root, name)):
                warnings.append(f"{name}: missing")
                return None
            found = cls.from_json(read_bytes(fs, join(root, name)).decode())
            if found.lock_sha256 != lock_sha:
                warnings.append(f"{name}: stale (written for another lock){stale}")
            return found

        info = summary(INFO_FILE, Info, "; the build was interrupted while committing")
        stats = summary(STATS_FILE, Stats, "")
        return Dataset(fs, root, lock, lock_sha, info, stats, warnings)

    def files(self, table: str) -> list[FileEntry]:
        return self.lock.files_of(table)

    def read(self, table: str, columns: list[str] | None = None, verify: bool = True) -> pa.Table:
        """All rows of ``table`` ("sequences" or "objects"), every shard verified."""
        from schemas.arrow import TABLES

        parts = [read_shard(self.fs, self.root, e, columns, verify) for e in self.files(table)]
        if not parts:
            schema = TABLES[table]
            return schema.empty_table() if columns is None else schema.empty_table().select(columns)
        return pa.concat_tables(parts)

    def iter_batches(self, table: str, columns: list[str] | None = None, batch_size: int = 64,
                     verify: bool = True) -> Iterator[pa.RecordBatch]:
        for e in self.files(table):
            yield from iter_shard_batches(self.fs, self.root, e, columns, batch_size, verify)


def refuse_newer_format(location: str | os.PathLike) -> None:
    """Raise DatasetError when the lock at ``location`` is of a newer format version than this
    code's: a build must not overwrite (and its commit clean away) a dataset it cannot read."""
    from schemas.arrow import FORMAT_VERSION

    fs, root = resolve(location)
    try:
        version = json.loads(read_bytes(fs, join(root, LOCK_FILE))).get("format_version")
    except (OSError, ValueError, AttributeError):
        return  # no lock, or none this check can read: Dataset.open says what is wrong with it
    if isinstance(version, int) and version > FORMAT_VERSION:
        raise DatasetError(LOCK_FILE, f"format version {version} is newer than this code's {FORMAT_VERSION}: "
                                      f"this light-hoi cannot build into {location} (upgrade it, or choose another output)")


def committed_lock(location: str | os.PathLike) -> Lock | None:
    """The lock committed at ``location`` whatever the state of its files; None when there is no
    lock.json. OSError when the store fails to read it, DatasetError when it is not a lock this
    code reads: a caller deciding what to delete must not take either for "no lock"."""
    fs, root = resolve(location)
    path = join(root, LOCK_FILE)
    if not exists(fs, path):
        return None
    text = read_bytes(fs, path)
    try:
        return Lock.from_json(text.decode())
    except DatasetError:
        raise
    except (ValueError, KeyError, TypeError, AttributeError) as exc:
        raise DatasetError(LOCK_FILE, f"unreadable ({type(exc).__name__}: {exc})") from None
