"""What every configuration of the model side shares: a preset with overrides, where an unknown
field is named in one line (with the fields there are) instead of a TypeError."""

from __future__ import annotations

from dataclasses import fields, replace


def with_overrides(base, overrides: dict | None, where: str, exclude: tuple[str, ...] = ()):
    """``base`` (a dataclass instance) with ``overrides`` ({field: value}) replaced. ValueError
    naming ``where`` and the unknown fields; the dataclass's own checks (``__post_init__``) run as
    usual. ``exclude``: fields that may not be overridden (set by the code, not the user)."""
    overrides = dict(overrides or {})
    known = {f.name for f in fields(base)} - set(exclude)
    unknown = sorted(set(overrides) - known)
    if unknown:
        raise ValueError(f"{where}: unknown field(s) {unknown} (fields: {sorted(known)})")
    try:
        return replace(base, **overrides)
    except TypeError as exc:
        raise ValueError(f"{where}: {exc}") from None
