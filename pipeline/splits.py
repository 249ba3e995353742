"""Train / val / test assignment (DESIGN §5): by sequence, or by object or category for the
unseen-object protocols. Deterministic from the recipe seed and content ids, never from order."""

from __future__ import annotations

import hashlib

from schemas.recipe import SplitSpec


def _unit(key: str, seed: int) -> float:
    """A uniform number in [0, 1) fixed by ``key`` and ``seed``."""
    h = hashlib.sha256(f"{seed}:{key}".encode()).digest()
    return int.from_bytes(h[:8], "big") / 2**64


def _by_fraction(u: float, spec: SplitSpec) -> str:
    if u < spec.test_fraction:
        return "test"
    if u < spec.test_fraction + spec.val_fraction:
        return "val"
    return "train"


def held_out_objects(spec: SplitSpec, objects: dict[str, tuple[str, str]], seed: int) -> set[str]:
    """Object ids reserved for evaluation. ``objects``: id -> (name, category).

    by object: those named (by id or name) in ``held_out``, and every object of a category named
    there (so one split holds out single objects of seen categories and whole unseen categories),
    else a ``test_fraction`` of them drawn by id; by category: every object of the categories in
    ``held_out``, else of a drawn fraction of the categories. Empty for the by-sequence protocol."""
    if spec.by == "sequence":
        return set()
    if spec.by == "object":
        if spec.held_out:
            wanted = set(spec.held_out)
            return {i for i, (name, cat) in objects.items() if i in wanted or name in wanted or cat in wanted}
        return {i for i in objects if _unit(i, seed) < spec.test_fraction}
    cats = sorted({c for _, c in objects.values()})
    chosen = set(spec.held_out) if spec.held_out else {c for c in cats if _unit(c, seed) < spec.test_fraction}
    return {i for i, (_, c) in objects.items() if c in chosen}


def sequence_split(spec: SplitSpec, source_sequence_id: str, object_id: str, held_out: set[str],
                   seed: int) -> str:
    """The split of a source sequence (augmented items inherit their source's)."""
    if spec.by == "sequence":
        return _by_fraction(_unit(source_sequence_id, seed), spec)
    if object_id in held_out:
        return "test"
    # the remaining sequences are divided between train and val only
    u = _unit(source_sequence_id, seed)
    return "val" if u < spec.val_fraction else "train"
