"""File-system access for datasets: local paths or any ``pyarrow.fs`` URI (s3://, gs://, ...)."""

from __future__ import annotations

import hashlib
import os
import uuid
from pathlib import Path

import pyarrow.fs as pafs


def resolve(location: str | os.PathLike) -> tuple[pafs.FileSystem, str]:
    """(file system, root path inside it) of a dataset location. Plain paths are local."""
    loc = str(location)
    if "://" in loc:
        return pafs.FileSystem.from_uri(loc)
    return pafs.LocalFileSystem(), str(Path(loc).resolve())


def join(root: str, *parts: str) -> str:
    return "/".join([root.rstrip("/"), *parts])


def exists(fs: pafs.FileSystem, path: str) -> bool:
    return fs.get_file_info(path).type != pafs.FileType.NotFound


def read_bytes(fs: pafs.FileSystem, path: str) -> bytes:
    with fs.open_input_stream(path) as f:
        return f.read()


def atomic_write(fs: pafs.FileSystem, path: str, data) -> None:
    """Write ``data`` to a temporary sibling and rename it over ``path``: readers see the old file
    or the new one, never a partial one."""
    parent = path.rsplit("/", 1)[0]
    fs.create_dir(parent, recursive=True)
    tmp = f"{parent}/.tmp-{uuid.uuid4().hex}-{path.rsplit('/', 1)[1]}"
    try:
        with fs.open_output_stream(tmp) as out:
            out.write(data)
        fs.move(tmp, path)
    except BaseException:
        if exists(fs, tmp):
            fs.delete_file(tmp)
        raise


def sha256(data: bytes | memoryview) -> str:
    return hashlib.sha256(data).hexdigest()
