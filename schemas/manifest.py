"""The dataset's JSON files: lock (the commit point), info and stats, as typed dataclasses.

Layout of a dataset folder (DESIGN §4)::

    <dataset>/
      lock.json                    the commit point: inputs, work items, every data file with sha256
      info.json                    summary: format, schema hashes, counts; carries lock_sha256
      stats.json                   mergeable per-feature statistics; carries lock_sha256
      objects/part-NNNNN-<h>.parquet
      sequences/part-NNNNN-<h>.parquet
      reports/

Data files are content-addressed (``<h>`` = first 16 hex digits of their sha256) and never
rewritten, so a build in progress never touches the files of the committed dataset; the atomic
rename of ``lock.json`` is the commit. ``info.json`` and ``stats.json`` are written right after it
and derive from it; a reader that finds their ``lock_sha256`` stale reports it.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from typing import Any

from .arrow import FORMAT_VERSION
from .errors import DatasetError

LOCK_FILE = "lock.json"
INFO_FILE = "info.json"
STATS_FILE = "stats.json"


def _load_json(text: str, where: str) -> dict:
    try:
        raw = json.loads(text)
    except json.JSONDecodeError as exc:
        raise DatasetError(where, f"not valid JSON: {exc}") from None
    if not isinstance(raw, dict):
        raise DatasetError(where, "must be a JSON object")
    return raw


def _require(raw: dict, name: str, where: str, kinds: tuple[type, ...]) -> Any:
    if name not in raw:
        raise DatasetError(where, f"missing field {name!r}")
    value = raw[name]
    if not isinstance(value, kinds):
        raise DatasetError(where, f"field {name!r} must be {kinds[0].__name__}, got {type(value).__name__}")
    return value


@dataclass(frozen=True)
class FileEntry:
    """One data file of the dataset, path relative to the dataset root.

    ``segments``: (offset, first 32 hex digits of the sha256) of each byte range of the file
    between the boundaries its Parquet footer names (header, each column chunk, footer), in order
    and covering the file, so that a reader fetching part of a file from a store verifies exactly
    the ranges it fetched. Empty in locks written before they were kept (the whole file is then
    verified instead)."""

    path: str
    table: str  # "sequences" | "objects"
    sha256: str
    bytes: int
    rows: int
    segments: tuple[tuple[int, str], ...] = ()

    @staticmethod
    def from_dict(raw: dict, where: str) -> "FileEntry":
        segments = raw.get("segments", [])
        if not isinstance(segments, list) or not all(
                isinstance(s, list) and len(s) == 2 and isinstance(s[0], int) and isinstance(s[1], str)
                for s in segments):
            raise DatasetError(where, "field 'segments' must be a list of [offset, sha256 prefix]")
        return FileEntry(
            _require(raw, "path", where, (str,)),
            _require(raw, "table", where, (str,)),
            _require(raw, "sha256", where, (str,)),
            _require(raw, "bytes", where, (int,)),
            _require(raw, "rows", where, (int,)),
            tuple((int(o), str(d)) for o, d in segments),
        )


@dataclass(frozen=True)
class InputEntry:
    """One input of the build (a source sequence or an object) and its content hash."""

    kind: str  # "sequence" | "object"
    id: str
    content_hash: str
    origin: str = ""  # human-readable origin (file path, generator) -- never part of a key


@dataclass(frozen=True)
class ItemEntry:
    """One work item and its outcome. ``key`` hashes the item's input contents, settings, code."""

    key: str
    kind: str  # "source" | "augmented"
    sequence_id: str
    object_id: str
    accepted: bool
    reason: str = ""


@dataclass(frozen=True)
class RejectedInput:
    """An input that could not be read (bad mesh, malformed file) and why."""

    origin: str
    reason: str


@dataclass(frozen=True)
class Lock:
    recipe_name: str
    recipe_hash: str
    code_version: str
    schema_hashes: dict[str, str]
    files: tuple[FileEntry, ...]
    inputs: tuple[InputEntry, ...] = ()
    items: tuple[ItemEntry, ...] = ()
    rejected_inputs: tuple[RejectedInput, ...] = ()
    format_version: int = FORMAT_VERSION
    # stage -> content key of what it was built from (e.g. "sources"), for incremental rebuilds
    stages: dict[str, str] = field(default_factory=dict)

    def files_of(self, table: str) -> list[FileEntry]:
        return [f for f in self.files if f.table == table]

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True) + "\n"

    @staticmethod
    def from_json(text: str, where: str = LOCK_FILE) -> "Lock":
        raw = _load_json(text, where)
        version = _require(raw, "format_version", where, (int,))
        if not 1 <= version <= FORMAT_VERSION:
            raise DatasetError(where, f"format version {version}; this code reads 1 to {FORMAT_VERSION}")
        return Lock(
            recipe_name=_require(raw, "recipe_name", where, (str,)),
            recipe_hash=_require(raw, "recipe_hash", where, (str,)),
            code_version=_require(raw, "code_version", where, (str,)),
            schema_hashes=_require(raw, "schema_hashes", where, (dict,)),
            files=tuple(FileEntry.from_dict(f, f"{where}.files[{i}]")
                        for i, f in enumerate(_require(raw, "files", where, (list,)))),
            inputs=tuple(InputEntry(**e) for e in raw.get("inputs", [])),
            items=tuple(ItemEntry(**e) for e in raw.get("items", [])),
            rejected_inputs=tuple(RejectedInput(**e) for e in raw.get("rejected_inputs", [])),
            format_version=version,
            stages=dict(raw.get("stages", {})),
        )


@dataclass(frozen=True)
class Info:
    """Human-facing summary of a committed dataset (DESIGN §4 ``info.json``)."""

    lock_sha256: str
    recipe_name: str
    recipe_hash: str
    code_version: str
    schema_hashes: dict[str, str]
    counts: dict[str, Any]
    fps: float = 30.0
    up_axis: str = "y"
    units: str = "m"
    format_version: int = FORMAT_VERSION

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True) + "\n"

    @staticmethod
    def from_json(text: str, where: str = INFO_FILE) -> "Info":
        raw = _load_json(text, where)
        names = {f.name for f in dataclasses.fields(Info)}
        missing = sorted(n for n in names if n not in raw and n not in ("fps", "up_axis", "units"))
        if missing:
            raise DatasetError(where, f"missing field {missing[0]!r}")
        return Info(**{k: v for k, v in raw.items() if k in names})


@dataclass
class FeatureStats:
    """Mergeable statistics of one (., D) feature: count, mean, M2 (sum of squared deviations),
    min, max, each a list of D floats. Merge with ``pipeline.shards.stats.merge``."""

    count: int
    mean: list[float]
    m2: list[float]
    min: list[float]
    max: list[float]


@dataclass
class Stats:
    lock_sha256: str
    features: dict[str, FeatureStats] = field(default_factory=dict)

    def to_json(self) -> str:
        return json.dumps(dataclasses.asdict(self), indent=1, sort_keys=True) + "\n"

    @staticmethod
    def from_json(text: str, where: str = STATS_FILE) -> "Stats":
        raw = _load_json(text, where)
        feats = {k: FeatureStats(**v) for k, v in _require(raw, "features", where, (dict,)).items()}
        return Stats(_require(raw, "lock_sha256", where, (str,)), feats)
