"""Golden snapshot of the on-disk schemas: a schema change without a format-version bump fails.

After a deliberate change: bump schemas.arrow.FORMAT_VERSION, then add its entry with
``python tests/schemas/test_golden.py --update``."""

import json
import sys
from pathlib import Path

from schemas.arrow import FORMAT_VERSION, TABLES, schema_text

GOLDEN = Path(__file__).with_name("golden_schemas.json")


def current() -> dict[str, str]:
    return {name: schema_text(schema) for name, schema in TABLES.items()}


def test_schema_matches_golden_for_this_version():
    golden = json.loads(GOLDEN.read_text())
    assert str(FORMAT_VERSION) in golden, (
        f"format version {FORMAT_VERSION} has no golden entry: run this file with --update")
    for table, text in current().items():
        assert golden[str(FORMAT_VERSION)][table] == text, (
            f"the {table} schema changed without bumping FORMAT_VERSION ({FORMAT_VERSION})")


def test_older_versions_are_kept():
    golden = json.loads(GOLDEN.read_text())
    # every version from 1 to the current one, none removed, none from the future
    assert sorted(golden, key=int) == [str(v) for v in range(1, FORMAT_VERSION + 1)]
    for v in range(1, FORMAT_VERSION + 1):
        assert set(golden[str(v)]) == set(TABLES), f"version {v} lacks a table's schema"
        if v > 1:
            assert golden[str(v)] != golden[str(v - 1)], f"version {v} was bumped without a schema change"


if __name__ == "__main__" and "--update" in sys.argv:
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    if str(FORMAT_VERSION) in golden and golden[str(FORMAT_VERSION)] != current():
        sys.exit(f"version {FORMAT_VERSION} already has a different golden entry: bump FORMAT_VERSION first")
    golden[str(FORMAT_VERSION)] = current()
    GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
