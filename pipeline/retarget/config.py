"""Settings of the retargeting optimisation, as one validated dataclass.

A recipe's ``retarget`` mapping is read by :meth:`RetargetConfig.from_dict`, which names the bad
field (``retarget.weights.con``); every field is hashed into the work-item keys.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
from dataclasses import dataclass, field
from typing import Any


class ConfigError(ValueError):
    """A retargeting setting is invalid; ``field`` names it."""

    def __init__(self, field_name: str, message: str):
        super().__init__(f"{field_name}: {message}")
        self.field = field_name


@dataclass(frozen=True)
class Weights:
    """Weights of the loss terms (FACTS §4 and the issue): contact distance, contact normals,
    collision, staying near the initial motion, smoothness, ground non-penetration, support, stable resting."""

    con: float = 100.0
    near: float = 500.0  # hand joints near the object keep their source distance (no contact the source lacks)
    normal: float = 1.0
    colli: float = 1000.0
    init: float = 1.0
    acc: float = 100.0
    ground: float = 1e4
    support: float = 1e4
    stable: float = 100.0  # a target set down keeps the stable pose its placement chose
    still: float = 1e4  # an object at rest that nothing touches does not move
    human: float = 1.0  # pull of the human's adjustments towards the source motion
    reach: float = 1e4  # legs must not over-stretch when the pelvis moves (the feet would slide)


@dataclass(frozen=True)
class RetargetConfig:
    """How one (sequence, target object) pair is re-solved.

    Bounds are in metres and radians; each human adjustment is a bounded parameter
    (``bound * tanh(raw)``), so the optimiser can never leave them.
    """

    weights: Weights = field(default_factory=Weights)
    iterations: int = 150
    lr: float = 0.02
    min_iterations: int = 40
    tolerance: float = 1e-3  # a pair stops when its loss changed by less than this (relative) over 10 iterations
    contact_threshold: float = 0.03  # metres, joint to source surface (FACTS §2)
    near_distance: float = 0.12  # metres: hand joints closer than this (not in contact) keep their distance
    object_points: int = 96  # target surface points tested against the body capsules
    colli_margin: float = 0.05  # metres: (frame, capsule) pairs farther than this are not tested
    refresh_every: int = 25  # iterations between refreshes of the culled collision pairs
    max_root_vertical: float = 0.25
    max_root_horizontal: float = 0.15
    max_arm_angle: float = 1.0  # radians, each of shoulder, elbow, wrist delta (per component)
    max_finger_angle: float = 0.5  # radians, each finger's base
    batch_size: int = 8  # pairs optimised together (of one frame bucket: with threads 1, results do not depend on it)
    threads: int = 1  # torch threads per optimisation; fixed so results do not depend on the machine
    min_mapped_spread: float = 0.25  # mapped contact spread / source spread below this: degenerate
    min_confidence: float = 0.05  # mean correspondence confidence of contacts below this: degenerate
    divergence_factor: float = 1e3  # loss above this times max(its initial value, 1): diverged

    @staticmethod
    def from_dict(raw: dict[str, Any] | None, where: str = "retarget") -> "RetargetConfig":
        raw = dict(raw or {})
        names = {f.name for f in dataclasses.fields(RetargetConfig)}
        unknown = sorted(set(raw) - names)
        if unknown:
            raise ConfigError(f"{where}.{unknown[0]}", f"unknown setting; expected one of {sorted(names)}")
        w_raw = raw.pop("weights", {}) or {}
        if not isinstance(w_raw, dict):
            raise ConfigError(f"{where}.weights", "must be a mapping of term -> weight")
        w_names = {f.name for f in dataclasses.fields(Weights)}
        for k, v in w_raw.items():
            if k not in w_names:
                raise ConfigError(f"{where}.weights.{k}", f"unknown term; expected one of {sorted(w_names)}")
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0 or v == float("inf"):
                raise ConfigError(f"{where}.weights.{k}", f"must be a finite number >= 0, got {v!r}")
        out = {}
        defaults = RetargetConfig()
        for k, v in raw.items():
            d = getattr(defaults, k)
            if isinstance(d, int) and not isinstance(d, bool):
                if isinstance(v, bool) or not isinstance(v, int) or v < (0 if k == "iterations" else 1):
                    raise ConfigError(f"{where}.{k}", f"must be a positive integer, got {v!r}")
            elif isinstance(v, bool) or not isinstance(v, (int, float)) or not 0 <= v < float("inf"):
                raise ConfigError(f"{where}.{k}", f"must be a finite number >= 0, got {v!r}")
            out[k] = type(d)(v)
        return RetargetConfig(weights=Weights(**{k: float(v) for k, v in w_raw.items()}), **out)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    def content_hash(self) -> str:
        """sha256 of the settings that shape a result (all of them)."""
        return hashlib.sha256(json.dumps(self.to_dict(), sort_keys=True).encode()).hexdigest()
