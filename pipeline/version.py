"""The code version recorded in datasets and hashed into work-item keys: the package version and a
digest of the source of the packages whose code shapes the data (schemas, pipeline), leaving out
the modules that only look at data (reports, pictures, the viewer, validation, export to other layouts but the SMPL-H fit, which generated rows carry): changing how a
build is reported must not recompute its items."""

from __future__ import annotations

import hashlib
from functools import lru_cache
from importlib import metadata
from pathlib import Path

_PACKAGES = ("schemas", "pipeline")
# read-only modules: they shape no row, model or shard (paths relative to the repository root)
_LOOK_ONLY = ("pipeline/report/", "pipeline/export/__init__.py", "pipeline/export/common.py",
              "pipeline/export/humanml3d.py", "pipeline/export/light.py", "pipeline/export/npz.py", "pipeline/render.py", "pipeline/viewer.py", "pipeline/validate.py",
              "pipeline/shards/lease.py", "schemas/checks.py")


def source_digest(root: Path) -> str:
    """sha256 over the data-shaping sources under ``root`` (their paths and bytes)."""
    h = hashlib.sha256()
    for pkg in _PACKAGES:
        for f in sorted((root / pkg).rglob("*.py")):
            rel = f.relative_to(root).as_posix()
            if not rel.startswith(_LOOK_ONLY):
                h.update(rel.encode() + b"\0" + f.read_bytes() + b"\0")
    return h.hexdigest()


@lru_cache(maxsize=1)
def code_version() -> str:
    """``<version>+<12 hex digits>``, stable across machines for the same source."""
    digest = source_digest(Path(__file__).resolve().parent.parent)
    try:
        version = metadata.version("light-hoi")
    except metadata.PackageNotFoundError:
        version = "0+unknown"
    return f"{version}+{digest[:12]}"
