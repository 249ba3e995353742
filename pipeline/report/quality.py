"""The augmentation-quality numbers of a dataset: the paper's table (Pene, Floating, CH_prec,
CH_rec, CH_F1) for source, augmented and accepted augmented rows, overall and per category, with
acceptance and rejection reasons."""

from __future__ import annotations

import re
from collections import Counter, defaultdict

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc

COLUMNS = (("Pene", "penetration"), ("Pene_body", "penetration_body"), ("Floating", "floating"),
           ("CH_prec", "ch_prec"), ("CH_rec", "ch_rec"), ("CH_F1", "ch_f1"))
EXTRA = ("contact_distance_error", "bone_length_error", "jitter", "foot_skating", "body_penetration",
         "body_penetration_max", "implausible_rest", "rest_pose_changed")
KINDS = ("source", "augmented", "accepted")  # "accepted": augmented rows that passed the gate


def mean_present(values: list) -> float | None:
    """Mean of the values that are neither None nor NaN; None when there are none."""
    v = [x for x in values if x is not None and x == x]
    return float(np.mean(v)) if v else None


def quality_rows(rows: list[dict]) -> list[dict]:
    """Table rows (category, data = source | augmented | accepted, count, the COLUMNS and EXTRA
    means, accepted fraction) from per-row dicts with keys category, kind, accepted and the
    metrics (:func:`rows_of`). Categories are the rows' object categories (the target's, for an
    augmented row)."""
    groups: dict[tuple[str, str], list[dict]] = defaultdict(list)
    for r in rows:
        kinds = [r["kind"]] + (["accepted"] if r["kind"] == "augmented" and r["accepted"] else [])
        for kind in kinds:
            groups[(r["category"], kind)].append(r)
            groups[("all", kind)].append(r)
    cats = sorted({c for c, _ in groups if c != "all"}) + ["all"]
    out = []
    for cat in cats:
        for kind in KINDS:
            g = groups.get((cat, kind))
            if not g:
                continue
            row = {"category": cat, "data": kind, "count": len(g),
                   "accepted": float(np.mean([x["accepted"] for x in g]))}
            for _, k in COLUMNS:
                row[k] = None if kind == "source" and k.startswith("ch_") else mean_present([x.get(k) for x in g])
            for k in EXTRA:
                row[k] = mean_present([x.get(k) for x in g])
            out.append(row)
    return out


def markdown_table(table: list[dict]) -> str:
    head = ["category", "data", "rows"] + [c for c, _ in COLUMNS] + ["contact dist err (mm)", "bone err (mm)",
                                                                   "jitter", "body pen (cm³)", "accepted"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    fmt = lambda v, s=1.0, d=4: "ref" if v is None else f"{v * s:.{d}f}"  # noqa: E731
    for r in table:
        cells = [r["category"], r["data"], str(r["count"])] + [fmt(r[k]) for _, k in COLUMNS]
        cells += [fmt(r["contact_distance_error"], 1e3, 2), fmt(r["bone_length_error"], 1e3, 3),
                  fmt(r["jitter"], 1.0, 1), fmt(r["body_penetration"], 1e6, 2), f"{r['accepted']:.1%}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def rows_of(table: pa.Table) -> list[dict]:
    """Per-row dicts (sequence_id, source_sequence_id, category, kind, dataset, split, num_frames,
    object_id, accepted, reject_reason and the quality metrics) of a sequences table; reads no
    per-frame column."""
    kinds = pc.struct_field(table.column("provenance"), "kind").to_pylist()
    cols = {c: table.column(c).to_pylist() for c in ("sequence_id", "source_sequence_id", "object_category",
                                                     "dataset", "split", "num_frames", "object_id")}
    quality = table.column("quality").to_pylist()
    out = []
    for i, (k, q) in enumerate(zip(kinds, quality)):
        out.append({"sequence_id": cols["sequence_id"][i], "source_sequence_id": cols["source_sequence_id"][i],
                    "category": cols["object_category"][i], "kind": k, "dataset": cols["dataset"][i],
                    "split": cols["split"][i], "num_frames": cols["num_frames"][i],
                    "object_id": cols["object_id"][i], **q})
    return out


def reason_key(reason: str) -> str:
    """What a reject reason is about, without its numbers: "floating 0.054 > 0.05" -> "floating",
    "degenerate correspondence: mean confidence < 0.05" -> "degenerate correspondence"."""
    return re.split(r":|\s[-<>=\d.]", reason.strip(), maxsplit=1)[0].strip() or "unknown"


def rejection_reasons(rows: list[dict]) -> dict[str, int]:
    """Rejected rows per reason (the metric a reason names: "floating 0.054 > 0.05" -> floating);
    a row rejected for two reasons counts under both."""
    reasons: Counter = Counter()
    for r in rows:
        if not r["accepted"]:
            for part in (r["reject_reason"] or "unknown").split("; "):
                reasons[reason_key(part)] += 1
    return dict(sorted(reasons.items()))
