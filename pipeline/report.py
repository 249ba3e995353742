"""The data-quality summary of a committed dataset: the paper's augmentation-quality table for
source and augmented rows, overall and per category, with acceptance and rejection reasons."""

from __future__ import annotations

import json
from collections import Counter, defaultdict

import numpy as np
import pyarrow.compute as pc

from .shards.dataset import Dataset

COLUMNS = (("Pene", "penetration"), ("Pene_body", "penetration_body"), ("Floating", "floating"),
           ("CH_prec", "ch_prec"), ("CH_rec", "ch_rec"), ("CH_F1", "ch_f1"))
EXTRA = ("contact_distance_error", "bone_length_error", "jitter", "foot_skating")


def _mean(values: list) -> float | None:
    v = [x for x in values if x is not None and x == x]
    return float(np.mean(v)) if v else None


def quality_rows(rows: list[dict]) -> list[dict]:
    """Table rows (category, data = source | augmented, pairs, the COLUMNS and EXTRA means,
    accepted fraction) from per-row dicts with keys category, kind, accepted and the metrics."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        groups[(r["category"], r["kind"])].append(r)
        groups[("all", r["kind"])].append(r)
    cats = sorted({c for c, _ in groups if c != "all"}) + ["all"]
    out = []
    for cat in cats:
        for kind in ("source", "augmented"):
            g = groups.get((cat, kind))
            if not g:
                continue
            row = {"category": cat, "data": kind, "count": len(g),
                   "accepted": float(np.mean([x["accepted"] for x in g]))}
            for _, k in COLUMNS:
                row[k] = None if kind == "source" and k.startswith("ch_") else _mean([x.get(k) for x in g])
            for k in EXTRA:
                row[k] = _mean([x.get(k) for x in g])
            out.append(row)
    return out


def markdown_table(table: list[dict]) -> str:
    head = ["category", "data", "rows"] + [c for c, _ in COLUMNS] + ["contact dist err (mm)", "bone err (mm)",
                                                                   "jitter", "accepted"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fmt = lambda v, s=1.0, d=4: "ref" if v is None else f"{v * s:.{d}f}"  # noqa: E731
    for r in table:
        cells = [r["category"], r["data"], str(r["count"])] + [fmt(r[k]) for _, k in COLUMNS]
        cells += [fmt(r["contact_distance_error"], 1e3, 2), fmt(r["bone_length_error"], 1e3, 3),
                  fmt(r["jitter"], 1.0, 1), f"{r['accepted']:.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def dataset_rows(ds: Dataset) -> list[dict]:
    """Per-row metric dicts of a dataset's sequences (no per-frame data is read)."""
    t = ds.read("sequences", columns=["sequence_id", "object_category", "provenance", "quality"])
    kinds = pc.struct_field(t.column("provenance"), "kind").to_pylist()
    quality = t.column("quality").to_pylist()
    cats = t.column("object_category").to_pylist()
    ids = t.column("sequence_id").to_pylist()
    return [{"sequence_id": i, "category": c, "kind": k, **q} for i, c, k, q in zip(ids, cats, kinds, quality)]


def summary(location: str) -> dict:
    """The JSON-able quality summary of the dataset at ``location``."""
    ds = Dataset.open(location)
    rows = dataset_rows(ds)
    table = quality_rows(rows)
    reasons = Counter()
    for r in rows:
        if not r["accepted"]:
            for part in (r["reject_reason"] or "unknown").split("; "):
                reasons[part.split(" ")[0]] += 1
    return {"recipe": ds.lock.recipe_name, "lock_sha256": ds.info.lock_sha256 if ds.info else None,
            "counts": ds.info.counts if ds.info else {}, "quality": table,
            "rejections": dict(sorted(reasons.items())),
            "rejected_items": [{"sequence_id": r["sequence_id"], "category": r["category"],
                                "reason": r["reject_reason"]} for r in rows if not r["accepted"]]}


def summary_json(s: dict) -> str:
    return json.dumps(s, indent=1, sort_keys=True) + "\n"
