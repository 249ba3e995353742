"""The quality gate: which augmented items may enter a dataset as accepted data.

Thresholds come from the recipe (:class:`schemas.recipe.QualitySpec`). A rejected item keeps its
motion and metrics and is written with ``accepted = False`` and the reasons, never dropped.
"""

from __future__ import annotations

from schemas.recipe import QualitySpec


def gate_reasons(metrics: dict[str, float | None], source: dict[str, float | None],
                 spec: QualitySpec) -> list[str]:
    """Every threshold an augmented item's ``metrics`` break, as readable reasons (empty: accepted).

    ``source`` are the source sequence's metrics (for the penetration increases). The body collision
    increase is gated when both are measured (a source of an older dataset may lack it);
    ``implausible_rest`` when the object rests unheld at all (None: never); ``tilt``
    (:func:`pipeline.metrics.tilt_degrees`, degrees) when present and ``max_tilt`` < 90."""
    out = []

    def over(name: str, value: float | None, limit: float, label: str | None = None) -> None:
        if value is None or not value == value:  # None or NaN
            out.append(f"{label or name} not measured")
        elif value > limit:
            out.append(f"{label or name} {value:.4g} > {limit:.4g}")

    over("penetration", metrics.get("penetration"), spec.max_penetration)
    pen, src_pen = metrics.get("penetration"), source.get("penetration")
    if pen is not None and src_pen is not None:
        over("penetration increase", pen - src_pen, spec.max_penetration_increase)
    body, src_body = metrics.get("body_penetration"), source.get("body_penetration")
    if body is not None and src_body is not None:
        over("body_penetration increase", body - src_body,
             spec.max_body_penetration_increase * src_body + spec.body_penetration_slack)
    if metrics.get("implausible_rest") is not None:
        over("implausible_rest", metrics["implausible_rest"], spec.max_implausible_rest)
    over("floating", metrics.get("floating"), spec.max_floating)
    f1 = metrics.get("ch_f1")
    if f1 is None or not f1 == f1:
        out.append("ch_f1 not measured")
    elif f1 < spec.min_ch_f1:
        out.append(f"ch_f1 {f1:.4g} < {spec.min_ch_f1:.4g}")
    over("contact_distance_error", metrics.get("contact_distance_error"), spec.max_contact_distance_error)
    over("bone_length_error", metrics.get("bone_length_error"), spec.max_bone_length_error)
    over("foot_skating", metrics.get("foot_skating"), spec.max_foot_skating)
    if metrics.get("tilt") is not None and spec.max_tilt < 90.0:
        over("tilt", metrics["tilt"], spec.max_tilt)
    return out
