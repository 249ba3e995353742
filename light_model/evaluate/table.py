"""Samples folders against a ground truth, in the layout of the paper's Table 1: R-precision
top-1/2/3 (at the batch size printed beside it), FID, MM-Dist, Diversity, Multimodality, FSR,
penetration, contact ratio, frame-wise contact matching, and (not in the paper's table) the raw
output's jitter and bone-length spread, each mean ± 95% confidence interval over repeats.

A repeat is one sample per ground-truth sequence: a samples folder made with ``num`` samples per
reference holds ``num`` repeats (sample r of every reference is repeat r). R-precision batches and
diversity pairs are drawn afresh each repeat (seed, repeat). The ground-truth row uses caption r
of each sequence in repeat r. Multimodality needs two or more samples per reference; it is one
number per folder (the spread between a prompt's samples), without an interval.

Rows of a samples folder: its generated rows (each naming, in ``provenance.generation``, the
ground-truth sequence it was made for), or, in a folder with none, its rows of the split: augmented
rows are matched with their source sequence, source rows with the ground-truth row of their own id
(so a dataset evaluated against itself gives FID 0 and contact F1 1).
"""

from __future__ import annotations

import json
import os
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from light_model.evaluate import distribution as dist
from light_model.evaluate.evaluator import Evaluator
from light_model.evaluate.motions import EvalMotion, read_motions
from light_model.evaluate.physical import PhysicalConfig, contact_matching

METRICS = ("top1", "top2", "top3", "fid", "mm_dist", "diversity", "multimodality", "fsr", "penetration", "contact",
           "jitter", "bones", "speed", "c_prec", "c_rec", "c_f1", "ch_prec", "ch_rec", "ch_f1")
PHYSICAL = ("fsr", "penetration", "contact", "jitter", "bones", "speed")  # per sequence (physical.sequence_physical)
HEADERS = {"top1": "Top 1", "top2": "Top 2", "top3": "Top 3", "fid": "FID ↓", "mm_dist": "MM Dist ↓",
           "diversity": "Diversity →", "multimodality": "MModality ↑", "fsr": "FSR ↓", "penetration": "Pene ↓",
           "contact": "Contact →", "jitter": "Jitter mm/f² ↓", "bones": "Bones mm ↓", "speed": "Speed m/s →",
           "c_prec": "C_prec", "c_rec": "C_rec", "c_f1": "C_F1", "ch_prec": "CH_prec", "ch_rec": "CH_rec", "ch_f1": "CH_F1"}


@dataclass(frozen=True)
class EvalConfig:
    split: str = "test"  # the ground truth's rows compared against
    gt_kinds: tuple[str, ...] = ("source",)
    rprecision_batch: int = 32  # 32 or 256 (the paper) or any >= 2
    diversity_pairs: int = 300
    multimodality_pairs: int = 10
    repeats: int | None = None  # None: as many as the samples hold (at least 1)
    max_frames: int | None = None  # None: the evaluator's, and no longer than the longest sample
    physical: PhysicalConfig = field(default_factory=PhysicalConfig)
    seed: int = 0

    def to_dict(self) -> dict:
        d = asdict(self)
        d["gt_kinds"] = list(self.gt_kinds)
        return d


@dataclass
class Row:
    name: str
    path: str
    motions: int
    repeats: int
    values: dict[str, list[float]]  # metric -> one value per repeat (empty: not applicable)
    notes: list[str] = field(default_factory=list)

    def summary(self, metric: str) -> tuple[float | None, float | None]:
        v = self.values.get(metric) or []
        if not v:
            return None, None
        a = np.asarray(v, float)
        ci = float(1.96 * a.std(ddof=1) / np.sqrt(len(a))) if len(a) > 1 else None
        return float(a.mean()), ci


def _repeat_rows(motions: list[EvalMotion], repeats: int | None) -> list[list[EvalMotion]]:
    by: dict[int, list[EvalMotion]] = {}
    for m in motions:
        by.setdefault(m.repeat, []).append(m)
    keys = sorted(by)
    if repeats is not None:
        keys = keys[:repeats]
    return [by[k] for k in keys]


def _distribution(ev: Evaluator, gt_emb: np.ndarray, emb: np.ndarray, captions: list[str],
                  cfg: EvalConfig, rng: np.random.Generator) -> tuple[dict[str, float], list[str]]:
    """The distribution metrics of motions embedded as ``emb`` (N, L) with their ``captions``."""
    txt = ev.embed_texts(captions)
    out, notes = {}, []
    if len(emb) >= cfg.rprecision_batch:
        for k, v in zip(("top1", "top2", "top3"), dist.r_precision(emb, txt, captions, cfg.rprecision_batch, rng)):
            out[k] = float(v)
    else:
        notes.append(f"R-precision needs {cfg.rprecision_batch} motions per repeat, has {len(emb)}")
    out["fid"] = dist.fid(gt_emb, emb) if len(emb) >= 2 else float("nan")
    out["mm_dist"] = dist.mm_dist(emb, txt)
    out["diversity"] = dist.diversity(emb, rng, cfg.diversity_pairs) if len(emb) >= 2 else float("nan")
    return out, notes


def _physical(motions: list[EvalMotion], refs: dict[str, EvalMotion], itself: bool = False) -> dict[str, float]:
    """Means over ``motions`` of the per-sequence metrics, and of the contact matching against
    each one's reference in ``refs`` (``itself``: against the motion itself, the ground-truth row)."""
    out = {k: float(np.mean([m.physical[k] for m in motions])) for k in PHYSICAL}
    pairs = [(m, m if itself else refs.get(m.reference)) for m in motions]
    cm = [contact_matching(ref.distances, m.distances) for m, ref in pairs if ref is not None]
    if cm:
        out.update({k: float(np.mean([c[k] for c in cm])) for k in cm[0]})
    return out


def evaluate(gt: str | os.PathLike, samples: list[str | os.PathLike], evaluator: Evaluator,
             config: EvalConfig = EvalConfig(), say: Callable[[str], None] = lambda message: None,
             only: set[str] | None = None, cache: dict | None = None) -> dict:
    """The table (a dict: ``rows``, ``config``, ``evaluator``, ``ground_truth``) of ``samples``
    folders against the ``config.split`` rows of ``gt`` (``only``: those of these sequence ids,
    and the samples made for them). ValueError (one line) for a folder that is not a dataset, of
    another format or skeleton, or samples made for other sequences. ``cache``: a dict shared
    between calls so that a folder read once (features, physical metrics) is not read again."""
    cfg = config

    def read(path, **kw):
        key = (str(path), repr(sorted(kw.items())))
        if cache is None:
            return read_motions(path, **kw)
        if key not in cache:
            cache[key] = read_motions(path, **kw)
        return cache[key]

    if not isinstance(cfg.rprecision_batch, int) or cfg.rprecision_batch < 2:
        raise ValueError(f"--rprecision-batch: must be an integer >= 2, got {cfg.rprecision_batch!r}")
    if cfg.repeats is not None and cfg.repeats < 1:
        raise ValueError(f"--repeats: must be >= 1, got {cfg.repeats!r}")
    max_frames = cfg.max_frames or evaluator.config.max_frames
    sets = []
    for path in samples:
        say(f"samples {path}: reading")
        mo = read(path, what="--samples", max_frames=max_frames, physical=cfg.physical)
        gen = [m for m in mo if m.kind == "generated"]
        if not gen:
            mo = [m for m in mo if m.split == cfg.split]
            for m in mo:
                if m.kind == "source":  # a source row is compared with the ground-truth row of its id
                    m.reference = m.sequence_id
        mo = [m for m in (gen or mo) if m.texts and (only is None or m.reference is None or m.reference in only)]
        if not mo:
            raise ValueError(f"--samples {path}: no captioned generated rows (nor rows of split {cfg.split!r})")
        sets.append((path, mo))
    if cfg.max_frames is None:  # the ground truth cut where the samples end (they are made at most this long)
        max_frames = min(max_frames, max(len(m.features) for _, mo in sets for m in mo))
    say(f"ground truth {gt}: reading the {cfg.split} rows (at most {max_frames} frames each)")
    gt_m = [m for m in read(gt, what="--dataset", splits=(cfg.split,), kinds=cfg.gt_kinds, max_frames=max_frames,
                            physical=cfg.physical) if m.texts and (only is None or m.sequence_id in only)]
    if len(gt_m) < 2:
        raise ValueError(f"--dataset {gt}: {len(gt_m)} captioned {'/'.join(cfg.gt_kinds)} rows in split {cfg.split!r}; "
                         "need at least 2")
    refs = {m.sequence_id: m for m in gt_m}
    for path, mo in sets:
        missing = sorted({m.reference for m in mo if m.reference is not None and m.reference not in refs})
        if missing:
            raise ValueError(f"--samples {path}: {len(missing)} samples were made for sequences that are not "
                             f"{cfg.split} rows of {gt} (e.g. {missing[0]}); evaluate them against the dataset they came from")
    gt_emb = evaluator.embed_motions([m.features for m in gt_m])
    rows = []
    repeats = cfg.repeats or max([1] + [len(_repeat_rows(mo, None)) for _, mo in sets])
    gt_row = Row("Ground Truth", str(gt), len(gt_m), repeats, {k: [] for k in METRICS})
    for r in range(repeats):
        rng = np.random.default_rng([cfg.seed, r])
        caps = [m.texts[r % len(m.texts)] for m in gt_m]
        d, notes = _distribution(evaluator, gt_emb, gt_emb, caps, cfg, rng)
        for k, v in {**d, **_physical(gt_m, refs, itself=True)}.items():
            gt_row.values[k].append(v)
        gt_row.notes = notes
    rows.append(gt_row)
    for path, mo in sets:
        parts = _repeat_rows(mo, cfg.repeats)
        emb = evaluator.embed_motions([m.features for m in mo])  # once: the repeats and multimodality share it
        at = {id(m): i for i, m in enumerate(mo)}
        row = Row(Path(path).name or str(path), str(path), len(mo), len(parts), {k: [] for k in METRICS})
        for r, part in enumerate(parts):
            rng = np.random.default_rng([cfg.seed, 1000 + r])
            d, notes = _distribution(evaluator, gt_emb, emb[[at[id(m)] for m in part]], [m.texts[0] for m in part],
                                     cfg, rng)
            for k, v in {**d, **_physical(part, refs)}.items():
                row.values[k].append(v)
            row.notes = notes
        mm_rng = np.random.default_rng([cfg.seed, 2000])
        refs_of = [m.reference for m in mo]
        if any(g is not None for g in refs_of):
            groups = [g if g is not None else m.sequence_id for g, m in zip(refs_of, mo)]
            mmod = dist.multimodality(emb, groups, mm_rng, cfg.multimodality_pairs)
            if mmod is not None:
                row.values["multimodality"] = [mmod]
            else:
                row.notes.append("multimodality needs two or more samples per reference")
        rows.append(row)
    return {"ground_truth": str(gt), "split": cfg.split, "config": cfg.to_dict(),
            "evaluator": {"path": evaluator.meta.get("path"), "sha256": evaluator.meta.get("sha256"),
                          "trained_on": evaluator.meta.get("dataset")},
            "rprecision_batch": cfg.rprecision_batch,
            "rows": [{"name": r.name, "path": r.path, "motions": r.motions, "repeats": r.repeats, "notes": r.notes,
                      "metrics": {k: dict(zip(("mean", "ci95"), r.summary(k)), values=r.values[k]) for k in METRICS}}
                     for r in rows]}


def _cell(m: dict) -> str:
    if m["mean"] is None or not np.isfinite(m["mean"]):
        return "n/a"
    return f"{m['mean']:.3f}" + (f" ± {m['ci95']:.3f}" if m["ci95"] is not None else "")


def markdown(table: dict, columns: tuple[str, ...] = METRICS, title: str | None = None) -> str:
    """The table as Markdown (one row per folder, mean ± 95% CI), with what it was measured on."""
    b = table["rprecision_batch"]
    head = ["Method"] + [f"{HEADERS[k]} (R@{b})" if k.startswith("top") else HEADERS[k] for k in columns]
    lines = [f"### {title}", ""] if title else []
    lines += ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in table["rows"]:
        lines.append("| " + " | ".join([r["name"]] + [_cell(r["metrics"][k]) for k in columns]) + " |")
    c = table["config"]
    lines += ["", f"Ground truth: {table['ground_truth']} ({table['split']} rows); evaluator {table['evaluator']['path']} "
              f"(sha256 {str(table['evaluator']['sha256'])[:12]}); R-precision batch {b}; repeats: "
              + ", ".join(f"{r['name']} {r['repeats']}" for r in table["rows"])
              + f"; FSR {c['physical']['skating']}, penetration {c['physical']['penetration']}, contact "
              f"< {c['physical']['contact_threshold']} m; jitter (mean |second difference| of the joints, "
              "mm/frame²), bones (bone-length spread, mm) and speed (the joints' mean speed, m/s) raw; ± is the 95% "
              "interval over repeats."]
    for r in table["rows"]:
        for n in r["notes"]:
            lines.append(f"- {r['name']}: {n}")
    return "\n".join(lines) + "\n"


def write(table: dict, out: str | os.PathLike, title: str | None = None) -> tuple[Path | str, Path | str]:
    """``out``.md and ``out``.json (``out`` without suffix, or a folder: eval.md / eval.json in it;
    a store URI names the prefix of two objects)."""
    from schemas.recipe import is_uri

    if is_uri(out):
        from pipeline.shards.files import write_file
        from pipeline.sources.remote import plain

        base, names = str(out), {}
        for suffix, text in ((".md", markdown(table, title=title)), (".json", json.dumps(table, indent=1))):
            head, _, query = base.partition("?")
            loc = head + suffix + (f"?{query}" if query else "")
            write_file(loc, text.encode())
            names[suffix] = plain(loc)
        return names[".md"], names[".json"]
    out = Path(out)
    if out.suffix in (".md", ".json"):
        out = out.with_suffix("")
    elif out.is_dir() or not out.suffix and str(out).endswith(os.sep):
        out = out / "eval"
    from pipeline.shards.files import write_file

    md, js = out.with_suffix(".md"), out.with_suffix(".json")
    write_file(md, markdown(table, title=title).encode())
    write_file(js, json.dumps(table, indent=1).encode())
    return md, js
