"""Inline SVG charts for the HTML report (no plotting library, no script): histograms of a
metric for several groups of rows, overlaid, with an optional threshold line."""

from __future__ import annotations

from html import escape

import numpy as np

PALETTE = {"source": "#6b7b8c", "augmented": "#d68c40", "accepted": "#2f8f5b"}


def histogram_counts(values: np.ndarray, bins: int, lo: float, hi: float) -> np.ndarray:
    """Counts of ``values`` (N,) in ``bins`` equal bins over [lo, hi]; values outside are clipped
    into the end bins, so every value is counted."""
    v = np.clip(np.asarray(values, float), lo, hi)
    if hi <= lo:
        return np.array([len(v)] + [0] * (bins - 1))
    idx = np.minimum(((v - lo) / (hi - lo) * bins).astype(int), bins - 1)
    return np.bincount(idx, minlength=bins)


def _fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) >= 1e-3 or x == 0 else f"{x:.1e}"


def histogram_svg(title: str, groups: dict[str, list[float]], threshold: float | None = None,
                  bins: int = 24, width: int = 320, height: int = 170) -> str:
    """An SVG histogram: one outline per group (name -> values, None and NaN left out), shared
    bins over the values' range (and the threshold's), y = fraction of the group's rows."""
    clean = {k: np.asarray([x for x in v if x is not None and x == x], float) for k, v in groups.items()}
    clean = {k: v for k, v in clean.items() if len(v)}
    head = f'<svg width="{width}" height="{height}" role="img">' \
           f'<title>{escape(title)}</title>'
    if not clean:
        return head + f'<text x="8" y="20" font-size="12">{escape(title)}: no values</text></svg>'
    allv = np.concatenate(list(clean.values()))
    lo, hi = float(allv.min()), float(allv.max())
    if threshold is not None:
        lo, hi = min(lo, threshold), max(hi, threshold)
    if hi - lo < 1e-12:
        lo, hi = lo - 0.5 * max(abs(lo), 1e-3), hi + 0.5 * max(abs(hi), 1e-3)
    left, right, top, bottom = 34, 8, 22, 30
    pw, ph = width - left - right, height - top - bottom
    fracs = {k: histogram_counts(v, bins, lo, hi) / len(v) for k, v in clean.items()}
    ymax = max(float(f.max()) for f in fracs.values()) or 1.0
    parts = [head, f'<text x="{left}" y="14" font-size="12" font-weight="600">{escape(title)}</text>',
             f'<rect x="{left}" y="{top}" width="{pw}" height="{ph}" fill="#fafaf8" stroke="#ccc"/>']
    for k, f in fracs.items():
        colour = PALETTE.get(k, "#555")
        pts = [(left, top + ph)]
        for b, y in enumerate(f):
            x0, x1 = left + pw * b / bins, left + pw * (b + 1) / bins
            yy = top + ph - ph * y / ymax
            pts += [(x0, yy), (x1, yy)]
        pts.append((left + pw, top + ph))
        d = " ".join(f"{x:.1f},{y:.1f}" for x, y in pts)
        parts.append(f'<polyline points="{d}" fill="{colour}" fill-opacity="0.18" stroke="{colour}" stroke-width="1.5"/>')
    if threshold is not None:
        x = left + pw * (threshold - lo) / (hi - lo)
        near_right = x > left + 0.7 * pw
        parts.append(f'<line x1="{x:.1f}" y1="{top}" x2="{x:.1f}" y2="{top + ph}" stroke="#c0392b" '
                     f'stroke-dasharray="4 3"/><text x="{x - 3 if near_right else x + 3:.1f}" y="{top + 11}" '
                     f'font-size="10" fill="#c0392b" text-anchor="{"end" if near_right else "start"}">'
                     f'gate {_fmt(threshold)}</text>')
    parts.append(f'<text x="{left}" y="{height - 16}" font-size="10">{_fmt(lo)}</text>'
                 f'<text x="{left + pw}" y="{height - 16}" font-size="10" text-anchor="end">{_fmt(hi)}</text>'
                 f'<text x="4" y="{top + 8}" font-size="10">{ymax:.0%}</text>')
    x = left
    for k, v in clean.items():
        parts.append(f'<rect x="{x}" y="{height - 10}" width="9" height="9" fill="{PALETTE.get(k, "#555")}"/>'
                     f'<text x="{x + 12}" y="{height - 2}" font-size="10">{escape(k)} ({len(v)})</text>')
        x += 16 + 6 * (len(k) + len(str(len(v))) + 3)
    parts.append("</svg>")
    return "".join(parts)
