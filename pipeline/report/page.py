"""The report's HTML page: one self-contained file (inline CSS, inline SVG, PNG data URIs, no
script and nothing fetched), readable offline and in a mail attachment."""

from __future__ import annotations

import base64
from html import escape

from .charts import histogram_svg
from .quality import COLUMNS

CSS = """
body{font:14px/1.45 system-ui,-apple-system,Segoe UI,Helvetica,Arial,sans-serif;margin:0;color:#222;background:#fff}
header{background:#1f2a36;color:#fff;padding:14px 24px}header h1{margin:0;font-size:20px}
header .sub{opacity:.8;font-size:12px}nav{padding:6px 24px;background:#eef1f4;font-size:13px}
nav a{margin-right:14px;color:#1f4f82;text-decoration:none}main{padding:8px 24px 40px;max-width:1400px}
h2{border-bottom:2px solid #e3e6ea;padding-bottom:3px;margin-top:28px}h3{margin:18px 0 6px}
table{border-collapse:collapse;margin:6px 0 12px;font-size:13px}th,td{border:1px solid #dde1e5;padding:3px 8px;text-align:right}
th{background:#f4f6f8}td.l,th.l{text-align:left}tr.all td{font-weight:600;background:#fbfbf6}
.badge{display:inline-block;padding:1px 8px;border-radius:9px;font-weight:600;font-size:12px;color:#fff}
.pass{background:#2f8f5b}.warn{background:#d08a1e}.fail{background:#c0392b}.skip{background:#8a949e}
.big{font-size:16px;padding:3px 12px}.grid{display:flex;flex-wrap:wrap;gap:10px}
.card{border:1px solid #e3e6ea;border-radius:6px;padding:6px;background:#fcfcfb}.card img{display:block}
.cap{font-size:11px;color:#555;max-width:240px;overflow-wrap:anywhere}.mono{font-family:ui-monospace,Menlo,monospace;font-size:12px}
.pic{background-repeat:no-repeat}details{margin:6px 0}summary{cursor:pointer;color:#1f4f82}.note{color:#555;font-size:12px}
"""

# histogram metric -> the per-item gate threshold (schemas.recipe.QualitySpec) drawn on it
GATES = {"penetration": "max_penetration", "floating": "max_floating", "ch_f1": "min_ch_f1",
         "contact_distance_error": "max_contact_distance_error", "bone_length_error": "max_bone_length_error",
         "foot_skating": "max_foot_skating", "implausible_rest": "max_implausible_rest"}

SECTIONS = (("checks", "Checks"), ("overview", "Overview"), ("quality", "Augmentation quality"),
            ("distributions", "Distributions"), ("acceptance", "Acceptance"), ("worst", "Worst items"),
            ("gallery", "Objects"), ("changes", "Changes"), ("integrity", "Integrity"))


def _scaled(x, scale: float, digits: int) -> str:
    return _n(None if x is None else x * scale, digits)


def _n(x, digits: int = 4) -> str:
    if x is None:
        return "—"
    if isinstance(x, float):
        return f"{x:.{digits}f}" if abs(x) < 1e4 else f"{x:.4g}"
    return escape(str(x))


def _badge(status: str, big: bool = False) -> str:
    return f'<span class="badge {escape(status)}{" big" if big else ""}">{escape(status)}</span>'


def _img(data: bytes, alt: str) -> str:
    return f'<img alt="{escape(alt)}" src="data:image/png;base64,{base64.b64encode(data).decode()}">'


def _png_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a PNG's IHDR chunk."""
    return int.from_bytes(data[16:20], "big"), int.from_bytes(data[20:24], "big")


def _shared_pictures(images: dict[str, bytes]) -> tuple[str, dict[str, str]]:
    """CSS rules holding each picture once, and per key the element that shows it: an item that
    is among the worst by several metrics is embedded once however often it is shown."""
    rules, tags = [], {}
    for n, (key, data) in enumerate(sorted(images.items())):
        w, h = _png_size(data)
        rules.append(f".p{n}{{background-image:url(data:image/png;base64,{base64.b64encode(data).decode()})}}")
        tags[key] = f'<div class="pic p{n}" role="img" aria-label="{escape(key)}" style="width:{w}px;height:{h}px"></div>'
    return "".join(rules), tags


def _table(head: list[str], rows: list[list[str]], left: int = 1, classes: list[str] | None = None) -> str:
    th = "".join(f'<th class="l">{h}</th>' if i < left else f"<th>{h}</th>" for i, h in enumerate(head))
    th = f"<tr>{th}</tr>" if any(head) else ""
    body = []
    for k, r in enumerate(rows):
        cls = f' class="{classes[k]}"' if classes and classes[k] else ""
        body.append(f"<tr{cls}>" + "".join(f'<td class="l">{c}</td>' if i < left else f"<td>{c}</td>"
                                           for i, c in enumerate(r)) + "</tr>")
    return f"<table>{th}{''.join(body)}</table>"


def _checks(s: dict) -> str:
    rows = [[f"<b>{escape(c['name'])}</b><br><span class=note>{escape(c['description'])}</span>",
             _n(c["observed"]), c["direction"], _n(c["warn"]), _n(c["fail"]), _badge(c["status"]),
             escape(c["detail"])] for c in s["checks"]]
    return _table(["check", "observed", "kind", "warn", "fail", "status", "detail"], rows, left=1)


def _kv(d: dict) -> str:
    return ", ".join(f"{escape(str(k))} {escape(str(v))}" for k, v in d.items()) or "—"


def _overview(s: dict) -> str:
    c = s["counts"]
    rows = [["sequences", _n(c.get("sequences"))], ["frames", _n(c.get("frames"))],
            ["hours", _n(c.get("hours"))], ["objects", _n(c.get("objects"))],
            ["bytes", f"{c.get('bytes', 0):,} ({c.get('bytes', 0) / 1e6:.1f} MB)"],
            ["by kind", _kv(c.get("by_kind", {}))], ["by split", _kv(c.get("by_split", {}))],
            ["by source", _kv(c.get("by_source", {}))],
            ["accepted augmented", _n(c.get("augmented_accepted"))],
            ["rejected augmented", _n(c.get("augmented_rejected"))], ["rejected inputs", _n(c.get("rejected_inputs"))],
            ["sources without contact (not augmented)", _n(c.get("sources_without_contact", 0))]]
    sizes = (s.get("quality_gate") or {}).get("size_ratio")
    if sizes:  # the target keeps its real size; how far it may go from the source's is the recipe's
        rows.append(["target size / source size (bounding-box diagonal)",
                     escape(", ".join(f"{k}: {lo:g}–{hi:g}×" for k, (lo, hi) in sizes.items()))])
    cats = sorted(set(c.get("by_category", {})) | set(c.get("objects_by_category", {})))
    by_cat = _table(["category", "sequences", "objects"],
                    [[escape(k), _n(c.get("by_category", {}).get(k, 0)), _n(c.get("objects_by_category", {}).get(k, 0))]
                     for k in cats])
    return f'<div class="grid"><div>{_table(["", ""], rows)}</div><div>{by_cat}</div></div>'


def _quality(s: dict) -> str:
    head = ["category", "data", "rows"] + [k for k, _ in COLUMNS] + ["contact dist err (mm)", "foot skating",
                                                                     "body pen (cm³)", "body pen max (mm)",
                                                                     "accepted"]
    rows, classes = [], []
    for r in s["quality"]:
        rows.append([escape(r["category"]), escape(r["data"]), _n(r["count"])]
                    + [("ref" if r[k] is None and r["data"] == "source" else _n(r[k])) for _, k in COLUMNS]
                    + [_n(None if r["contact_distance_error"] is None else r["contact_distance_error"] * 1e3, 2),
                       _n(r["foot_skating"]), _scaled(r.get("body_penetration"), 1e6, 2),
                       _scaled(r.get("body_penetration_max"), 1e3, 1), f"{r['accepted']:.1%}"])
        classes.append("all" if r["category"] == "all" else "")
    note = ("<p class=note>The paper's augmentation-quality table (FACTS §3): Pene = mean penetration of "
            "hand joints into the object (m), Pene_body = the body-proxy penetration, Floating = fraction of "
            "contact frames with the hand off the surface, CH_prec/rec/F1 = hand-contact agreement of the "
            "augmented motion with its source. <i>augmented</i> = every retargeted pair, <i>accepted</i> = "
            "those that passed the quality gate and go to training.</p>")
    return note + _table(head, rows, left=2, classes=classes)


def _distributions(s: dict, values: dict) -> str:
    gate = s.get("quality_gate") or {}
    limits = {m: gate.get(k) for m, k in GATES.items()}
    charts = [histogram_svg(m, groups, limits.get(m)) for m, groups in values.items() if groups]
    return '<div class="grid">' + "".join(f'<div class="card">{c}</div>' for c in charts) + "</div>"


def _rejected(items: list[dict], pictures: dict[str, str]) -> str:
    """Every rejected row, grouped by its first reason and then by category pair: the measures
    against their thresholds and, where drawn, the source (top) and the row (bottom) at the frame
    that shows the failure."""
    if not items:
        return ""
    parts = [f"<h3>Rejected rows ({len(items)})</h3><p class=note>Grouped by the first reason, then by category "
             "pair. Each picture: the source (top) and the rejected row (bottom) at one frame -- the deepest body "
             "overlap, the first frame floating or resting off a stable pose, the frame whose hand contacts differ "
             "most from the source's, else the first hand contact; green dots are joints in contact.</p>"]
    groups: dict[str, dict[str, list[dict]]] = {}
    for it in items:
        pair = f'{it.get("source_category") or "?"} → {it["category"]}'
        groups.setdefault(it.get("group", "unknown"), {}).setdefault(pair, []).append(it)
    for group, pairs in groups.items():
        n = sum(len(v) for v in pairs.values())
        parts.append(f"<details open><summary><b>{escape(group)}</b> · {_n(n)} rows</summary>")
        for pair, rows in pairs.items():
            cards = []
            for it in rows:
                frame = it.get("frame")
                pic = pictures.get(f'{it["sequence_id"]}@{frame}', "") if frame is not None else ""
                at = f" · frame {frame}" if frame is not None else ""
                cards.append(f'<div class="card">{pic}<div class="cap"><b>{escape(it["reason"] or "")}</b>{at}<br>'
                             f'<span class=mono>{escape(it["sequence_id"])}</span> from '
                             f'<span class=mono>{escape(it["source_sequence_id"] or "")}</span></div></div>')
            parts.append(f"<h4>{escape(pair)} · {_n(len(rows))}</h4><div class=\"grid\">{''.join(cards)}</div>")
        parts.append("</details>")
    return "".join(parts)


def _acceptance(s: dict, pictures: dict[str, str]) -> str:
    fmt = lambda v, scale=1.0, d=4: "—" if v is None else f"{v * scale:.{d}f}"  # noqa: E731
    acc = _table(["source category", "target category", "items", "accepted", "rejected", "CH_F1",
                  "contact err (mm)", "unstable rest", "rest pose changed"],
                 [[escape(a["source_category"]), escape(a["target_category"]), _n(a["items"]), _n(a["accepted"]),
                   _n(a["rejected"]), fmt(a.get("ch_f1")), fmt(a.get("contact_distance_error"), 1e3, 2),
                   fmt(a.get("implausible_rest"), 1.0, 3), fmt(a.get("rest_pose_changed"), 1.0, 3)]
                  for a in s["acceptance"]], left=2)
    acc += ("<p class=note>CH_F1, contact error, unstable rest (the fraction of the frames the object rests "
            "unheld on the ground in no pose it can be left in: centre of mass off its support, too little tilt "
            "to spare, or on a side it rolls off; with <code>quality.rest_pose: as_source</code> also in another "
            "pose than the source's) and rest pose changed (the fraction of those frames in another stable pose "
            "than the one the source's maps to, and not one alike): means over the pair's accepted rows.</p>")
    reasons = _table(["reason", "rows"], [[escape(k), _n(v)] for k, v in s["rejections"].items()]) \
        if s["rejections"] else "<p>No rejected rows.</p>"
    listing = _rejected(s["rejected_items"], pictures)
    inputs = ""
    if s["rejected_inputs"]:
        inputs = "<h3>Rejected inputs</h3>" + _table(["input", "reason"], [[escape(r["origin"]), escape(r["reason"])]
                                                                           for r in s["rejected_inputs"]], left=2)
    return (f'<div class="grid"><div><h3>By category pair</h3>{acc}</div><div><h3>Rejection reasons</h3>{reasons}'
            f"</div></div>{listing}{inputs}")


def _worst(s: dict, images: dict[str, str]) -> str:
    parts = ["<p class=note>The accepted augmented rows with the worst value of each metric (body_penetration: "
             "m³ of body-object overlap per frame; implausible_rest: the fraction of resting frames off a stable "
             "pose). Each picture: the source "
             "sequence (top) and the augmented one (bottom) at the same keyframes (spread over the frames with "
             "hand contact), each column from one fixed camera; green dots are joints in contact.</p>"]
    for metric, items in s["worst"].items():
        parts.append(f"<h3>{escape(metric)}</h3>")
        if not items:
            parts.append("<p class=note>Every accepted row has the best possible value.</p>")
            continue
        cards = []
        for it in items:
            pic = images.get(it["sequence_id"], "")
            cards.append(f'<div class="card">{pic}<div class="cap"><b>{escape(metric)} = {_n(it["value"])}</b> · '
                         f'{escape(it["category"])}<br><span class=mono>{escape(it["sequence_id"])}</span> from '
                         f'<span class=mono>{escape(it["source_sequence_id"])}</span></div></div>')
        parts.append('<div class="grid">' + "".join(cards) + "</div>")
    return "".join(parts)


def _gallery(objects: list[dict], thumbs: dict[str, bytes]) -> str:
    parts = []
    for cat in sorted({o["category"] for o in objects}):
        objs = sorted((o for o in objects if o["category"] == cat), key=lambda o: (o["name"], o["object_id"]))
        shown = [o for o in objs if o["object_id"] in thumbs]
        cards = "".join(f'<div class="card">{_img(thumbs[o["object_id"]], o["name"])}<div class="cap">'
                        f'{escape(o["name"])}<br>{_size(o.get("size"))}</div></div>' for o in shown)
        more = f'<p class=note>and {len(objs) - len(shown)} more</p>' if len(objs) > len(shown) else ""
        parts.append(f"<h3>{escape(cat)} ({len(objs)})</h3><div class=grid>{cards}</div>{more}")
    return "".join(parts) or "<p>No objects.</p>"


def _size(size) -> str:
    return "" if not size else "×".join(f"{x:.2f}" for x in size) + " m"


def _changes(s: dict) -> str:
    ch = s["changes"]
    if ch is None:
        return "<p>First build of this dataset: nothing to compare with.</p>"
    if not ch["comparable"]:
        return f"<p>The previous build was of another recipe ({escape(ch['previous_recipe'])}); no comparison.</p>"
    rows = [["augmented items reused", _n(ch["items_reused"])], ["augmented items computed", _n(ch["items_computed"])],
            ["augmented items removed", _n(ch["items_removed"])],
            ["accepted augmented rows", f"{ch['accepted_before']} → {ch['accepted_now']}"],
            ["source sequences added / removed", f"{ch['sources_added']} / {ch['sources_removed']}"],
            ["objects added / removed", f"{ch['objects_added']} / {ch['objects_removed']}"],
            ["recipe changed", "yes" if ch["recipe_changed"] else "no"],
            ["previous code version", escape(ch["previous_code_version"])]]
    shifts = _table(["data", "metric", "before", "now", "change"],
                    [[escape(m["data"]), escape(m["metric"]), _n(m["before"]), _n(m["now"]), f"{m['change']:+.4f}"]
                     for m in ch["metric_shifts"]], left=2) if ch["metric_shifts"] else \
        "<p class=note>No metrics of the previous build to compare.</p>"
    return f'<div class="grid"><div>{_table(["", ""], rows)}</div><div><h3>Metric shifts (all categories)</h3>{shifts}</div></div>'


def _integrity(s: dict) -> str:
    i = s["integrity"]
    rows = [["format version", f"{i['format_version']} (this code: {i['code_format_version']})"],
            ["schema hashes", _kv({k: v[:12] for k, v in i["schema_hashes"].items()}) +
             (" — match this code" if i["schemas_match"] else " — <b>differ from this code</b>")],
            ["files verified", f"{i['files_verified']} of {len(i['files'])} (size and sha256)"],
            ["lock sha256", f'<span class=mono>{escape(s["lock_sha256"])}</span>'],
            ["recipe hash", f'<span class=mono>{escape(s["recipe_hash"])}</span>'],
            ["code version", escape(s["code_version"])],
            ["committed", "yes" if s["committed"] else "<b>no</b> (a fail-level check failed, or not yet)"]]
    files = _table(["file", "table", "rows", "bytes", "sha256"],
                   [[f'<span class=mono>{escape(f["path"])}</span>', escape(f["table"]), _n(f["rows"]), f"{f['bytes']:,}",
                     f'<span class=mono>{escape(f["sha256"][:16])}…</span>'] for f in i["files"]], left=2)
    problems = ("<p>Validation: no problems.</p>" if not i["problems"] else
                "<h3>Problems</h3><ul>" + "".join(f"<li>{escape(p)}</li>" for p in i["problems"][:200]) + "</ul>")
    return _table(["", ""], rows) + files + problems


def page(s: dict, metric_values: dict, images: dict[str, bytes], thumbs: dict[str, bytes], objects: list[dict]) -> str:
    """The whole HTML document of summary ``s`` (see :func:`pipeline.report.build.summarise`)."""
    picture_css, pictures = _shared_pictures(images)
    body = {"checks": _checks(s), "overview": _overview(s), "quality": _quality(s),
            "distributions": _distributions(s, metric_values), "acceptance": _acceptance(s, pictures),
            "worst": _worst(s, pictures), "gallery": _gallery(objects, thumbs), "changes": _changes(s),
            "integrity": _integrity(s)}
    nav = "".join(f'<a href="#{k}">{t}</a>' for k, t in SECTIONS)
    sections = "".join(f'<section id="{k}"><h2>{t}</h2>{body[k]}</section>' for k, t in SECTIONS)
    c = s["counts"]
    sub = (f"{_n(c.get('sequences'))} sequences · {_n(c.get('objects'))} objects · {_n(c.get('hours'))} h · "
           f"lock {escape(s['lock_sha256'][:12])} · code {escape(s['code_version'])}")
    return (f'<!DOCTYPE html><html lang="en"><head><meta charset="utf-8"><meta name="viewport" '
            f'content="width=device-width, initial-scale=1"><title>{escape(s["recipe"])} — data-quality report</title>'
            f"<style>{CSS}{picture_css}</style></head><body><header><h1>{escape(s['recipe'])} — data-quality report "
            f"{_badge(s['status'], True)}</h1><div class=sub>{sub}</div></header><nav>{nav}</nav>"
            f"<main>{sections}</main></body></html>\n")
