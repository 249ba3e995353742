"""Build-level checks: each an observed value, its warn / fail thresholds (from the recipe's
``checks``, :class:`schemas.checks.ChecksSpec`) and a status pass / warn / fail (or skip, when
the build has nothing to measure, such as acceptance in a build without augmentation).

Thresholded checks (over the augmented rows; "accepted" = passed the per-item quality gate):

- ``acceptance_rate``: accepted augmented rows / augmented rows.
- ``category_acceptance_rate``: the lowest acceptance rate of any target category.
- ``mean_penetration``: mean Pene (FACTS §3) of the accepted augmented rows.
- ``mean_penetration_increase``: mean over accepted augmented rows of Pene minus their source
  sequence's Pene.
- ``mean_floating``, ``mean_ch_f1``: means over the accepted augmented rows.
- ``rejected_inputs``: input files the build could not use (count).
- ``empty_splits``: how many of the train and test splits hold no accepted row.
- ``implausible_rest_rate``: accepted augmented rows whose object, resting on the ground unheld,
  stands in a pose it could not rest in (its centre of mass off its support), or in another
  resting pose than the source's carried by the correspondence, in any frame: the row's
  ``implausible_rest`` (:func:`pipeline.metrics.implausible_rest`) above 0. Convention-free: it
  looks at the world's vertical only, so libraries with other mesh axes and symmetric turns of an
  object are judged alike.

Integrity checks, always fail-level: ``schema`` (the shards' and the lock's schemas are this
code's), ``checksums`` (every file the lock lists reads back with its size and sha256),
``values`` (:func:`pipeline.validate.validate_files`: finite values, frame counts, bone lengths,
rotations, object references).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from schemas.checks import ChecksSpec

from .quality import mean_present

STATUSES = ("pass", "skip", "warn", "fail")  # in order of severity

DESCRIPTIONS = {
    "acceptance_rate": "accepted augmented rows / augmented rows",
    "category_acceptance_rate": "lowest acceptance rate of a target category",
    "mean_penetration": "mean Pene of accepted augmented rows",
    "mean_penetration_increase": "mean Pene increase of accepted augmented rows over their source",
    "mean_floating": "mean Floating of accepted augmented rows",
    "mean_ch_f1": "mean CH_F1 of accepted augmented rows",
    "rejected_inputs": "input files rejected by the build",
    "empty_splits": "of the train and test splits, those without an accepted row (a model cannot train or be tested)",
    "implausible_rest_rate": "accepted augmented rows with the object resting off a stable pose in some frame",
    "schema": "schema problems (lock and shards against this code's schemas)",
    "checksums": "files missing, truncated or differing from the lock's sha256",
    "values": "value problems (NaN, frame counts, bone lengths, rotations, references)",
}


@dataclass(frozen=True)
class CheckResult:
    name: str
    description: str
    direction: str  # "min" | "max"
    observed: float | None
    warn: float | None
    fail: float | None
    status: str
    detail: str = ""

    def to_dict(self) -> dict:
        return asdict(self)


def status_of(observed: float | None, direction: str, warn: float | None, fail: float | None) -> str:
    """pass / warn / fail of ``observed`` against the thresholds (skip when nothing observed)."""
    if observed is None or observed != observed:
        return "skip"
    worse = (lambda x, t: x < t) if direction == "min" else (lambda x, t: x > t)
    if fail is not None and worse(observed, fail):
        return "fail"
    if warn is not None and worse(observed, warn):
        return "warn"
    return "pass"


def worst(statuses) -> str:
    """The most severe of ``statuses`` ("pass" for none)."""
    return max(statuses, key=STATUSES.index, default="pass")


def observe(rows: list[dict], rejected_inputs: int) -> dict[str, tuple[float | None, str]]:
    """Observed value and a detail line of every thresholded check.

    rows: per-sequence dicts with sequence_id, source_sequence_id, kind, category, accepted and the
    quality metrics (as :func:`pipeline.report.quality.rows_of` makes them), and for augmented rows
    ``implausible_rest`` when measured."""
    aug = [r for r in rows if r["kind"] == "augmented"]
    acc = [r for r in aug if r["accepted"]]
    out: dict[str, tuple[float | None, str]] = {}
    none = "no augmented rows" if not aug else "no accepted augmented rows"
    out["acceptance_rate"] = (len(acc) / len(aug), f"{len(acc)} of {len(aug)}") if aug else (None, none)
    by_cat: dict[str, list[bool]] = {}
    for r in aug:
        by_cat.setdefault(r["category"], []).append(bool(r["accepted"]))
    if by_cat:
        rates = {c: float(np.mean(v)) for c, v in by_cat.items()}
        c = min(rates, key=lambda k: (rates[k], k))
        out["category_acceptance_rate"] = (rates[c], f"{c}: {sum(by_cat[c])} of {len(by_cat[c])}")
    else:
        out["category_acceptance_rate"] = (None, none)
    for name, key in (("mean_penetration", "penetration"), ("mean_floating", "floating"), ("mean_ch_f1", "ch_f1")):
        m = mean_present([r.get(key) for r in acc])
        out[name] = (m, f"over {len(acc)} rows" if m is not None else none)
    src = {r["sequence_id"]: r for r in rows if r["kind"] == "source"}
    inc = [r["penetration"] - src[r["source_sequence_id"]]["penetration"] for r in acc
           if r["source_sequence_id"] in src and r.get("penetration") is not None
           and src[r["source_sequence_id"]].get("penetration") is not None]
    out["mean_penetration_increase"] = ((float(np.mean(inc)), f"over {len(inc)} rows") if inc else (None, none))
    out["rejected_inputs"] = (float(rejected_inputs), f"{rejected_inputs} files")
    if rows:
        empty = [s for s in ("train", "test") if not any(r.get("split") == s and r["accepted"] for r in rows)]
        out["empty_splits"] = (float(len(empty)), "no " + " and no ".join(empty) + " rows" if empty else "train and test rows")
    else:
        out["empty_splits"] = (None, "no rows")
    rests = [r["implausible_rest"] for r in acc if r.get("implausible_rest") is not None]
    if rests:
        n = sum(v > 0 for v in rests)
        out["implausible_rest_rate"] = (n / len(rests), f"{n} of {len(rests)} rows resting unheld")
    else:
        out["implausible_rest_rate"] = (None, none if not acc else "no accepted row rests unheld (or not measured)")
    return out


def evaluate(rows: list[dict], rejected_inputs: int, spec: ChecksSpec,
             problems: dict[str, list[str]]) -> list[CheckResult]:
    """Every check. problems: integrity problems by kind (schema, checksum, values), as
    :class:`pipeline.validate.ValidationResult` sorts them."""
    out = []
    for name, (observed, detail) in observe(rows, rejected_inputs).items():
        th = spec.get(name)
        out.append(CheckResult(name, DESCRIPTIONS[name], th.direction, observed, th.warn, th.fail,
                               status_of(observed, th.direction, th.warn, th.fail), detail))
    for name, kind in (("schema", "schema"), ("checksums", "checksum"), ("values", "values")):
        found = problems.get(kind, [])
        detail = "; ".join(found[:3]) + (f" (and {len(found) - 3} more)" if len(found) > 3 else "")
        out.append(CheckResult(name, DESCRIPTIONS[name], "max", float(len(found)), None, 0.0,
                               status_of(float(len(found)), "max", None, 0.0), detail))
    return out
