"""Build-level check thresholds of a recipe (``checks:``), validated at the recipe boundary.

Only the report reads them (:mod:`pipeline.report.checks`): they shape no row, so the code version
leaves this module out and a threshold change recomputes nothing.
"""

from __future__ import annotations

from dataclasses import dataclass

from .errors import RecipeError
from .fields import check_keys as _check_keys
from .fields import parse_float as _float


# Build-level checks (the report's): name -> (direction, default warn, default fail, range).
# "min" checks fail when the observed value is below the threshold, "max" when above; a
# threshold of None disables that level. Names and meanings: pipeline.report.checks.
CHECK_DEFAULTS: dict[str, tuple[str, float | None, float | None, tuple[float, float]]] = {
    "acceptance_rate": ("min", 0.9, 0.5, (0.0, 1.0)),
    "category_acceptance_rate": ("min", 0.75, None, (0.0, 1.0)),
    "mean_penetration": ("max", 0.005, 0.02, (0.0, 1.0)),
    "mean_penetration_increase": ("max", 0.002, 0.01, (-1.0, 1.0)),
    "mean_floating": ("max", 0.02, 0.05, (0.0, 1.0)),
    "mean_ch_f1": ("min", 0.95, 0.9, (0.0, 1.0)),
    "rejected_inputs": ("max", 0.0, None, (0.0, 1e9)),
    "implausible_rest_rate": ("max", 0.02, None, (0.0, 1.0)),
    "empty_splits": ("max", 0.0, None, (0.0, 2.0)),
}


@dataclass(frozen=True)
class CheckThreshold:
    direction: str  # "min" | "max"
    warn: float | None
    fail: float | None


@dataclass(frozen=True)
class ChecksSpec:
    """Thresholds of the build-level checks: ``checks: {acceptance_rate: {warn: 0.9, fail: 0.5}}``.
    A check the recipe leaves out keeps its default; ``null`` turns a level off."""

    thresholds: tuple[tuple[str, CheckThreshold], ...] = tuple(
        (k, CheckThreshold(d, w, f)) for k, (d, w, f, _) in CHECK_DEFAULTS.items())

    def get(self, name: str) -> CheckThreshold:
        return dict(self.thresholds)[name]

    @staticmethod
    def from_dict(where: str, raw: dict) -> "ChecksSpec":
        _check_keys(where, raw, set(CHECK_DEFAULTS))
        out = []
        for name, (direction, warn, fail, (lo, hi)) in CHECK_DEFAULTS.items():
            given = raw.get(name, {})
            _check_keys(f"{where}.{name}", given, {"warn", "fail"})
            levels = {}
            for level, default in (("warn", warn), ("fail", fail)):
                v = given.get(level, default)
                levels[level] = None if v is None else _float(f"{where}.{name}.{level}", v, lo, hi)
            w, f = levels["warn"], levels["fail"]
            if w is not None and f is not None and (w < f if direction == "min" else w > f):
                raise RecipeError(f"{where}.{name}", f"warn ({w}) must be {'above' if direction == 'min' else 'below'} "
                                  f"fail ({f}) for a {direction} check: a warning comes before a failure")
            out.append((name, CheckThreshold(direction, w, f)))
        return ChecksSpec(tuple(out))
