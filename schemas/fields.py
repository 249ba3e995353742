"""Field checks shared by the recipe's sections: each raises RecipeError naming the field."""

from __future__ import annotations

from typing import Any

from .errors import RecipeError


def check_keys(where: str, raw: dict, allowed: set[str]) -> None:
    if not isinstance(raw, dict):
        raise RecipeError(where, f"must be a mapping, got {type(raw).__name__}")
    unknown = sorted(set(raw) - allowed)
    if unknown:
        raise RecipeError(f"{where}.{unknown[0]}" if where else unknown[0],
                          f"unknown field; expected one of {sorted(allowed)}")


def parse_float(where: str, value: Any, lo: float | None = None, hi: float | None = None) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise RecipeError(where, f"must be a number, got {value!r}")
    value = float(value)
    if (lo is not None and value < lo) or (hi is not None and value > hi):
        raise RecipeError(where, f"must be in [{lo}, {hi}], got {value}")
    return value
