"""Sources and object libraries given as store URIs (``s3://bucket/meshes?endpoint_override=...``).

How they are read (README "Running on a cluster"):

- a mesh library's files are listed here and each is read by the job that prepares it, on
  whichever worker runs it (:func:`fetch`: the file's bytes into a temporary file of the worker);
- sequence sources (joints npz, InterAct, OMOMO) and the folders they name (SMPL-H models, OMOMO
  meshes) are read by the process that runs the sources stage, from a temporary local copy
  (:class:`Mirror`) that is removed when the stage is done.

Inputs are named in the lock, the rejections and the report by their URI without its query (the
endpoint is where a store is, not what a file is). The content digest of a location (the sources
stage's key) hashes each file's relative path and contents; on S3 the object's ETag (the store's
own content fingerprint, from one listing) stands in for reading the contents.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit, urlunsplit

import pyarrow.fs as pafs

from ..shards.files import bucket_key, is_s3, is_uri, resolve, s3_client


def plain(location: str) -> str:
    """``location`` without its query: how an input on a store is named."""
    if not is_uri(location):
        return str(location)
    p = urlsplit(str(location))
    return urlunsplit((p.scheme, p.netloc, p.path, "", ""))


def child(location: str, rel: str) -> str:
    """The URI of ``rel`` under the folder ``location`` (its query kept)."""
    p = urlsplit(str(location))
    return urlunsplit((p.scheme, p.netloc, p.path.rstrip("/") + "/" + rel.lstrip("/"), p.query, ""))


def list_tree(location: str) -> list[tuple[str, int]]:
    """(path relative to ``location``, size) of every file under it, sorted; a file location
    gives its own name. Empty when nothing is there."""
    fs, root = resolve(location)
    info = fs.get_file_info(root)
    if info.type == pafs.FileType.File:
        return [(info.base_name, info.size)]
    if info.type == pafs.FileType.NotFound:
        return []
    files = fs.get_file_info(pafs.FileSelector(root, recursive=True))
    return sorted((f.path[len(root):].lstrip("/"), f.size) for f in files if f.type == pafs.FileType.File)


def exists(location: str) -> bool:
    fs, root = resolve(location)
    return fs.get_file_info(root).type != pafs.FileType.NotFound


def is_dir(location: str) -> bool:
    fs, root = resolve(location)
    return fs.get_file_info(root).type == pafs.FileType.Directory


def digest(location: str) -> str:
    """Content digest of the files under ``location`` (module docstring)."""
    fs, root = resolve(location)
    h = hashlib.sha256()
    files = list_tree(location)
    single = fs.get_file_info(root).type == pafs.FileType.File
    etags = _etags(fs, root) if is_s3(fs) else {}
    for rel, size in files:
        h.update(rel.encode() + b"\0" + str(size).encode() + b"\0")
        tag = etags.get(rel)
        if tag is not None:
            h.update(tag.encode())
            continue
        with fs.open_input_stream(root if single else f"{root}/{rel}") as f:
            while block := f.read(1 << 20):
                h.update(block)
    return h.hexdigest()


def _etags(fs, root: str) -> dict[str, str]:
    bucket, key = bucket_key(root)
    prefix = key.rstrip("/") + "/" if key else ""
    out = {}
    for page in s3_client(fs).get_paginator("list_objects_v2").paginate(Bucket=bucket, Prefix=prefix):
        for obj in page.get("Contents", []):
            out[obj["Key"][len(prefix):]] = obj["ETag"]
    if key and not out:  # a single object
        try:
            out[key.rsplit("/", 1)[-1]] = s3_client(fs).head_object(Bucket=bucket, Key=key)["ETag"]
        except Exception:  # noqa: BLE001 -- not there: listed as nothing
            pass
    return out


def fetch(location: str, folder: str | os.PathLike) -> Path:
    """The file at ``location`` copied into ``folder`` (keeping its name); returns its path."""
    fs, root = resolve(location)
    dest = Path(folder) / root.rsplit("/", 1)[-1]
    with fs.open_input_stream(root) as src, open(dest, "wb") as out:
        shutil.copyfileobj(src, out, 1 << 20)
    return dest


@dataclass
class Mirror:
    """Local copies of store locations for the readers that need files, and the names to report
    them by. ``local(location)``: a local path holding the location's files (the path itself when
    it is local); ``name(text)``: ``text`` with every copy's path replaced by its URI (no query)."""

    folder: Path | None = None
    copies: dict[str, Path] = None

    def __post_init__(self):
        self.copies = {}

    def local(self, location) -> Path | None:
        if location is None:
            return None
        if not is_uri(location):
            return Path(location)
        key = str(location)
        if key not in self.copies:
            if self.folder is None:
                self.folder = Path(tempfile.mkdtemp(prefix="light-hoi-sources-"))
            dest = self.folder / f"{len(self.copies):03d}"
            dest.mkdir()
            fs, root = resolve(key)
            files = list_tree(key)
            if fs.get_file_info(root).type == pafs.FileType.File:
                self.copies[key] = fetch(key, dest)
            else:
                for rel, _ in files:
                    target = dest / rel
                    target.parent.mkdir(parents=True, exist_ok=True)
                    with fs.open_input_stream(f"{root}/{rel}") as src, open(target, "wb") as out:
                        shutil.copyfileobj(src, out, 1 << 20)
                self.copies[key] = dest
        return self.copies[key]

    def name(self, text: str) -> str:
        for uri, path in self.copies.items():
            text = text.replace(str(path), plain(uri).rstrip("/"))
        return text

    def close(self) -> None:
        if self.folder is not None:
            shutil.rmtree(self.folder, ignore_errors=True)
            self.folder = None
        self.copies = {}

    def __enter__(self) -> "Mirror":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
