"""Golden snapshot of the on-disk schemas: a schema change without a format-version bump fails.

After a deliberate change: bump schemas.arrow.FORMAT_VERSION, then add its entry with
``python tests/schemas/test_golden.py --update``."""

import json
import sys
from pathlib import Path

import pyarrow as pa
import pytest

from schemas.arrow import ADDED_FIELDS, FORMAT_VERSION, TABLES, schema_for, schema_text, upgrade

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


def test_each_older_schema_is_the_current_one_without_the_fields_added_since():
    # what lets an older dataset be read and validated: schema_for(table, v) is exactly the
    # schema version v wrote (its golden text), for every version and table
    golden = json.loads(GOLDEN.read_text())
    assert sorted(ADDED_FIELDS) == list(range(2, FORMAT_VERSION + 1)), "each version lists the fields it added"
    for v in range(1, FORMAT_VERSION + 1):
        for table in TABLES:
            assert schema_text(schema_for(table, v)) == golden[str(v)][table], (table, v)
    with pytest.raises(ValueError, match="version"):
        schema_for("sequences", FORMAT_VERSION + 1)


def test_upgrade_reads_older_rows_with_the_added_fields_null():
    old = schema_for("sequences", 1)
    quality = old.field("quality").type
    row = {f.name: None for f in quality}
    row.update(penetration=0.25, accepted=True)
    arr = pa.array([row, dict(row, accepted=False, reject_reason="x")], quality)
    t = pa.table({"quality": arr}, schema=pa.schema([old.field("quality")], metadata=old.metadata))
    up = upgrade("sequences", t, ["quality"])
    assert up.schema.field("quality").type == TABLES["sequences"].field("quality").type
    q = up.column("quality").to_pylist()
    assert q[0]["penetration"] == 0.25 and q[0]["penetration_body"] is None and q[0]["body_penetration"] is None
    assert [r["accepted"] for r in q] == [True, False] and q[1]["reject_reason"] == "x"
    # a whole objects table of version 3 gains the solid columns, null
    objects_v3 = schema_for("objects", 3).empty_table()
    assert upgrade("objects", objects_v3).schema.equals(TABLES["objects"], check_metadata=True)
    # current data is returned as it is
    current = TABLES["objects"].empty_table()
    assert upgrade("objects", current) is current


if __name__ == "__main__" and "--update" in sys.argv:
    golden = json.loads(GOLDEN.read_text()) if GOLDEN.exists() else {}
    if str(FORMAT_VERSION) in golden and golden[str(FORMAT_VERSION)] != current():
        sys.exit(f"version {FORMAT_VERSION} already has a different golden entry: bump FORMAT_VERSION first")
    golden[str(FORMAT_VERSION)] = current()
    GOLDEN.write_text(json.dumps(golden, indent=1, sort_keys=True) + "\n")
    print(f"wrote {GOLDEN}")
