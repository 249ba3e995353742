"""The code version recorded in datasets and hashed into work-item keys: the package version and a
digest of the source of the packages whose code shapes the data (schemas, pipeline)."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from importlib import metadata
from pathlib import Path

_PACKAGES = ("schemas", "pipeline")


@lru_cache(maxsize=1)
def code_version() -> str:
    """``<version>+<12 hex digits>``, stable across machines for the same source."""
    root = Path(__file__).resolve().parent.parent
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            h.update(f.relative_to(root).as_posix().encode() + b"\0" + f.read_bytes() + b"\0")
    try:
        version = metadata.version("light-hoi")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    return f"{version}+{h.hexdigest()[:12]}"
