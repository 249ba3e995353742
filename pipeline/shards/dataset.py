"""A dataset folder as a whole: the commit protocol, opening and reading a committed dataset, and
the build lock that keeps two builds off one output.

Commit protocol (schemas.manifest): data files are content-addressed and written through
temporary names; ``lock.json`` is replaced atomically and is the commit point; ``info.json`` and
``stats.json`` follow and carry the lock's sha256; files the new lock no longer lists are removed
only after the commit. A build killed at any moment leaves the previous dataset readable.
"""

from __future__ import annotations

import json
import os
import socket
from collections.abc import Iterator
from dataclasses import dataclass

import pyarrow as pa
import pyarrow.fs as pafs

from schemas.errors import DatasetError
from schemas.manifest import INFO_FILE, LOCK_FILE, STATS_FILE, FileEntry, Info, Lock, Stats

from .files import atomic_write, exists, join, read_bytes, resolve, sha256
from .reader import iter_shard_batches, read_shard

DATA_DIRS = ("sequences", "objects")
BUILD_LOCK = ".build.lock"


def commit(fs: pafs.FileSystem, root: str, lock: Lock, counts: dict, stats: Stats) -> Info:
    """Commit a build whose data files are already written: lock, then info and stats, then
    remove data files the lock does not list. Returns the info written."""
    lock_text = lock.to_json().encode()
    lock_sha = sha256(lock_text)
    atomic_write(fs, join(root, LOCK_FILE), lock_text)
    info = Info(lock_sha256=lock_sha, recipe_name=lock.recipe_name, recipe_hash=lock.recipe_hash,
                code_version=lock.code_version, schema_hashes=lock.schema_hashes, counts=counts)
    atomic_write(fs, join(root, INFO_FILE), info.to_json().encode())
    stats.lock_sha256 = lock_sha
    atomic_write(fs, join(root, STATS_FILE), stats.to_json().encode())
    remove_unlisted(fs, root, lock)
    return info


def discard_written(fs: pafs.FileSystem, root: str, written: Lock, committed: Lock | None) -> list[str]:
    """Remove the data files of a build that will not be committed: those ``written`` lists and
    the ``committed`` lock (if any) does not."""
    keep = {f.path for f in committed.files} if committed is not None else set()
    removed = []
    for f in written.files:
        if f.path not in keep:
            try:
                fs.delete_file(join(root, f.path))
                removed.append(f.path)
            except FileNotFoundError:
                pass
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
                fs.delete_file(info.path)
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
        fs, root = resolve(location)
        if not exists(fs, join(root, LOCK_FILE)):
            raise DatasetError(LOCK_FILE, f"no committed dataset at {location} (lock.json missing)")
        text = read_bytes(fs, join(root, LOCK_FILE))
        lock = Lock.from_json(text.decode())
        lock_sha = sha256(text)
        warnings = []
        info = stats = None
        if exists(fs, join(root, INFO_FILE)):
            info = Info.from_json(read_bytes(fs, join(root, INFO_FILE)).decode())
            if info.lock_sha256 != lock_sha:
                warnings.append(f"{INFO_FILE}: stale (written for another lock); the build was interrupted while committing")
        else:
            warnings.append(f"{INFO_FILE}: missing")
        if exists(fs, join(root, STATS_FILE)):
            stats = Stats.from_json(read_bytes(fs, join(root, STATS_FILE)).decode())
            if stats.lock_sha256 != lock_sha:
                warnings.append(f"{STATS_FILE}: stale (written for another lock)")
        else:
            warnings.append(f"{STATS_FILE}: missing")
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
    """The lock committed at ``location`` whatever the state of its files (None when there is none
    this code reads): what a build that is abandoned must leave in place."""
    try:
        return Dataset.open(location).lock
    except (DatasetError, OSError):
        return None


class BuildLocked(RuntimeError):
    """Another build holds this output."""


class BuildLock:
    """Exclusive claim on a dataset location for the duration of a build (local file systems).

    The claim is a file created exclusively, holding host and pid; a claim whose process is gone
    is taken over. On other file systems no claim is made (object stores have no exclusive create).
    """

    def __init__(self, location: str | os.PathLike):
        self.fs, self.root = resolve(location)
        self.path = join(self.root, BUILD_LOCK)
        self.held = False

    def __enter__(self) -> "BuildLock":
        if not isinstance(self.fs, pafs.LocalFileSystem):
            return self
        os.makedirs(self.root, exist_ok=True)
        me = {"host": socket.gethostname(), "pid": os.getpid()}
        for _ in range(2):
            try:
                with open(self.path, "x") as fh:
                    json.dump(me, fh)
                self.held = True
                return self
            except FileExistsError:
                try:
                    other = json.loads(open(self.path).read() or "{}")
                except (OSError, json.JSONDecodeError):
                    other = {}
                if other.get("host") == me["host"] and not _alive(other.get("pid", -1)):
                    os.unlink(self.path)  # its process is gone: a stale claim
                    continue
                raise BuildLocked(f"another build (host {other.get('host')}, pid {other.get('pid')}) is "
                                  f"writing {self.root}; wait for it or remove {self.path} if it is dead")
        raise BuildLocked(f"could not claim {self.root}")

    def __exit__(self, *exc) -> None:
        if self.held:
            os.unlink(self.path)
            self.held = False


def _alive(pid: int) -> bool:
    if pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
