"""The paper's comparisons at a size one machine can run (``light-hoi ablate RECIPE``): what an
ablation recipe says, which models and sample sets it needs, and how their evaluations become one
table per comparison. The running (build, train, sample, evaluate, reusing what is already made)
is wiring in :mod:`flows.ablate`.

One dataset serves every comparison: a build whose split holds out single objects of categories
that keep others for training (unseen objects of seen categories) and whole categories (unseen
categories), so the augmentation comparison is made on both kinds of unseen objects (paper Table
"with / without augmentation"), and guidance and token separation are compared on all the test
rows. Three model configurations, each trained with every seed:

- ``separate+aug``: separate body / hand / object tokens, trained on source and augmented rows;
- ``merged+aug``: one human token per frame (``model.tokens = merged_human``), same data;
- ``separate+source``: separate tokens, source rows only (no augmentation).

Sample sets: each configuration with LIGHT's guidance, and ``separate+aug`` also without it
(text CFG only). A recipe may name fewer ``comparisons``; then only the models and sample sets
they need are made (:func:`needed`), so that each model can train longer in the same time.

Whether a model trained long enough is read off its validation record (:func:`plateau`): a
comparison between models short of their plateau says so beside its verdict.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from schemas.recipe import is_uri, location

CONFIGS = {
    "separate+aug": {"model": {"tokens": "separate"}, "data": {"kinds": "source+augmented"}},
    "merged+aug": {"model": {"tokens": "merged_human"}, "data": {"kinds": "source+augmented"}},
    "separate+source": {"model": {"tokens": "separate"}, "data": {"kinds": "source"}},
}
# (configuration, guidance mode) sample sets
SAMPLE_SETS = (("separate+aug", "light"), ("separate+aug", "cfg"), ("merged+aug", "light"), ("separate+source", "light"))
# each comparison: its rows (the baseline first, then what the paper claims is better), the test
# subsets it is made on, and the metrics its claim is judged by (the paper's tables report them improved)
COMPARISONS = {
    "guidance": {"title": "Pace-induced guidance (paper Table 1: LIGHT w/ and w/o guidance)",
                 "rows": [("w/o guidance (text CFG)", "separate+aug", "cfg"), ("w/ guidance", "separate+aug", "light")],
                 "subsets": ("all",), "claim": ("top3", "fid", "c_f1", "penetration")},
    "tokens": {"title": "Token separation (paper Table \"ablation of token separation\")",
               "rows": [("merged human token", "merged+aug", "light"), ("separate body / hand / object", "separate+aug", "light")],
               "subsets": ("all",), "claim": ("top3", "fid", "c_f1")},
    "augmentation": {"title": "Augmented training data on unseen objects (paper Table \"with / without augmentation\")",
                     "rows": [("w/o augmentation", "separate+source", "light"), ("w/ augmentation", "separate+aug", "light")],
                     "subsets": ("in-category", "cross-category"), "claim": ("top3", "fid", "c_f1", "penetration")},
}
# which way is better, for the metrics a claim can be judged by
BETTER = {"top1": 1, "top2": 1, "top3": 1, "fid": -1, "mm_dist": -1, "fsr": -1, "penetration": -1,
          "c_prec": 1, "c_rec": 1, "c_f1": 1}
DECISIVE_SDS = 2.0  # a difference decides when it exceeds this many pooled seed standard deviations
PLATEAU_TOLERANCE = 0.05  # at its plateau: x0 at 3/4 of the steps and at the end within this of the best


def needed(comparisons: tuple[str, ...]) -> tuple[list[str], list[tuple[str, str]]]:
    """The configurations (in :data:`CONFIGS` order) and the (configuration, guidance mode) sample
    sets (in :data:`SAMPLE_SETS` order) that ``comparisons`` (names of :data:`COMPARISONS`) use."""
    sets = {(cfg, mode) for name in comparisons for _, cfg, mode in COMPARISONS[name]["rows"]}
    return [c for c in CONFIGS if any(c == cfg for cfg, _ in sets)], [s for s in SAMPLE_SETS if s in sets]


def plateau(validations: list[tuple[int, float]], tolerance: float = PLATEAU_TOLERANCE) -> dict:
    """Whether a model trained to its plateau, from its validations [(step, validation x0)] in
    step order: yes when the x0 of its last validation at or before three quarters of its last
    step, and its last x0, are within ``tolerance`` of the best it reached (what came after three
    quarters gained less than that, and the weights it ends with are about its best).
    Returns {steps, best, three_quarters, final, reached}, ``three_quarters`` being that
    validation's x0. ``reached`` is None with fewer than 2 validations or none before the last
    (nothing to judge by), False when a validation is not finite (the run diverged)."""
    v = [(int(s), float(x)) for s, x in validations]
    none = {"steps": v[-1][0] if v else None, "best": None, "three_quarters": None, "final": None, "reached": None}
    if len(v) < 2:
        return none
    last = v[-1][0]
    if not all(np.isfinite(x) for _, x in v):
        return {**none, "final": v[-1][1], "reached": False}
    before = [x for s, x in v if s <= 0.75 * last]
    if not before:
        return none
    best = min(x for _, x in v)
    return {"steps": last, "best": best, "three_quarters": before[-1], "final": v[-1][1],
            "reached": bool(max(before[-1], v[-1][1]) <= (1 + tolerance) * best)}


def validation_every(steps: int, most: int = 100) -> int:
    """The validation cadence of an ablation's model of ``steps`` steps: the largest interval of
    at most ``most`` steps that divides both ``steps`` and three quarters of it, so that
    :func:`plateau` reads a validation at exactly three quarters (with the trainer's default of
    100 steps, a 600-step run validated at 400 and 500: its "three quarters" was at two thirds).
    Where ``steps`` is not a multiple of 4, the largest interval of at most ``most`` that divides
    ``steps`` (the rule then reads the validation before three quarters). ValueError for steps or
    most below 1."""
    if steps < 1 or most < 1:
        raise ValueError(f"validation_every: steps and most must be >= 1, got {steps}, {most}")
    span = steps // 4 if steps % 4 == 0 else steps
    return max(k for k in range(1, min(most, span) + 1) if span % k == 0)


def plateau_markdown(plateaus: dict[str, dict]) -> str:
    """One line per model run (name -> :func:`plateau`'s dict): its validation x0 (EMA weights)."""
    lines = ["### Models", "", "| Model | Steps | Validation x0: best | at 3/4 of the steps | last | At its plateau |",
             "|---|---|---|---|---|---|"]
    f = lambda x: "n/a" if x is None else f"{x:.4f}"  # noqa: E731
    for name, p in plateaus.items():
        state = {True: "yes", False: "no", None: "n/a (no validation to judge by)"}[p["reached"]]
        lines.append(f"| {name} | {'n/a' if p['steps'] is None else p['steps']} | {f(p['best'])} | "
                     f"{f(p['three_quarters'])} | {f(p['final'])} | {state} |")
    lines += ["", f"At its plateau: its validation x0 at three quarters of its steps (the last validation there "
              f"or before) and its last one within {PLATEAU_TOLERANCE:.0%} of the best it reached; a run whose "
              "validation x0 is not finite is not.", ""]
    return "\n".join(lines) + "\n"


COLUMNS = ("top1", "top2", "top3", "fid", "mm_dist", "diversity", "multimodality", "fsr", "penetration", "contact",
           "c_prec", "c_rec", "c_f1")


def _section(where: str, raw: Any, keys: set[str]) -> dict:
    if raw is None:
        return {}
    if not isinstance(raw, dict):
        raise ValueError(f"{where}: must be a mapping")
    bad = sorted(set(raw) - keys)
    if bad:
        raise ValueError(f"{where}: unknown key(s) {bad}; known: {sorted(keys)}")
    return dict(raw)


@dataclass(frozen=True)
class AblationSpec:
    name: str
    output: Path | str  # a local folder, or a store URI (then the datasets go there, the models to ``work``)
    dataset: dict  # a dataset recipe's body (no name / output)
    base: Path  # the recipe file's folder (relative paths in ``dataset`` are from there)
    train_preset: str = "tiny"
    train_steps: int = 400
    seeds: tuple[int, ...] = (0, 1)
    train_overrides: dict = field(default_factory=dict)
    evaluator_preset: str = "tiny"
    evaluator_overrides: dict = field(default_factory=dict)
    sample_steps: int | None = 50
    repeats: int = 2
    guidance_preset: str = "paper"
    guidance_overrides: dict = field(default_factory=dict)
    sample_batch: int = 64
    rprecision_batch: int = 32
    comparisons: tuple[str, ...] = tuple(COMPARISONS)  # which of COMPARISONS to make
    path: Path | None = None
    work: Path | None = None  # where models and the evaluator are trained (default: ``output`` when local)

    @staticmethod
    def load(path: str | Path) -> "AblationSpec":
        """Read and check an ablation recipe (YAML). ValueError naming the bad field."""
        import yaml

        p = Path(path).resolve()
        if not p.is_file():
            raise ValueError(f"recipe: file not found: {p}")
        raw = yaml.safe_load(p.read_text()) or {}
        raw = _section("recipe", raw, {"name", "output", "work", "dataset", "train", "evaluator", "sample", "eval",
                                       "comparisons"})
        for k in ("name", "output", "dataset"):
            if k not in raw:
                raise ValueError(f"recipe.{k}: missing")
        ds = _section("dataset", raw["dataset"], set(_DATASET_KEYS))
        split = ds.get("split") or {}
        if split.get("by") != "object" or not split.get("held_out"):
            raise ValueError("dataset.split: must be by 'object' with held_out naming single objects (unseen objects "
                             "of seen categories) and whole categories (unseen categories)")
        tr = _section("train", raw.get("train"), {"preset", "steps", "seeds", "overrides"})
        ev = _section("evaluator", raw.get("evaluator"), {"preset", "overrides"})
        sa = _section("sample", raw.get("sample"), {"steps", "repeats", "guidance", "guidance_overrides", "batch"})
        e = _section("eval", raw.get("eval"), {"rprecision_batch"})
        seeds = tuple(tr.get("seeds", (0, 1)))
        if not seeds or not all(isinstance(s, int) for s in seeds):
            raise ValueError(f"train.seeds: must be a non-empty list of integers, got {seeds!r}")
        comparisons = raw.get("comparisons", list(COMPARISONS))
        if (not isinstance(comparisons, list) or not comparisons or not all(isinstance(c, str) for c in comparisons)
                or len(set(comparisons)) != len(comparisons) or not set(comparisons) <= set(COMPARISONS)):
            raise ValueError(f"recipe.comparisons: must be a list of distinct names of {list(COMPARISONS)}, "
                             f"got {comparisons!r}")
        spec = AblationSpec(
            name=str(raw["name"]), output=location(str(raw["output"]), p.parent), dataset=ds, base=p.parent,
            work=None if raw.get("work") is None else Path(location(str(raw["work"]), p.parent)),
            train_preset=tr.get("preset", "tiny"), train_steps=int(tr.get("steps", 400)), seeds=seeds,
            train_overrides=_section("train.overrides", tr.get("overrides"), {"model", "data", "schedule", "optim", "loss",
                                                                               "text", "run"}),
            evaluator_preset=ev.get("preset", "tiny"), evaluator_overrides=dict(ev.get("overrides") or {}),
            sample_steps=sa.get("steps", 50), repeats=int(sa.get("repeats", 2)),
            guidance_preset=sa.get("guidance", "paper"), guidance_overrides=dict(sa.get("guidance_overrides") or {}),
            sample_batch=int(sa.get("batch", 64)), rprecision_batch=int(e.get("rprecision_batch", 32)),
            comparisons=tuple(c for c in COMPARISONS if c in comparisons), path=p)
        if spec.repeats < 1:
            raise ValueError(f"sample.repeats: must be >= 1, got {spec.repeats}")
        if spec.train_steps < 1:
            raise ValueError(f"train.steps: must be >= 1, got {spec.train_steps}")
        return spec

    def with_output(self, output: str | Path, work: str | Path | None = None) -> "AblationSpec":
        from dataclasses import replace

        return replace(self, output=location(output), work=self.work if work is None else Path(location(work)))

    def place(self, name: str) -> str:
        """The location of ``name`` (``dataset``, ``samples/<set>``, ``ablation.md``) in the output."""
        if is_uri(self.output):
            from pipeline.sources.remote import child

            return child(str(self.output), name)
        return str(Path(self.output) / name)

    def work_folder(self) -> Path:
        """The local folder of the runs and the evaluator: ``work``, else the (local) output;
        ValueError when the output is a store and no work folder is given."""
        if self.work is not None:
            return self.work
        if is_uri(self.output):
            raise ValueError(f"recipe.work: the output {self.output} is a store; give a local folder for the models "
                             "and the evaluator (--work DIR, or work: in the recipe)")
        return Path(self.output)

    def recipe(self):
        """The dataset recipe (schemas.recipe.Recipe), written to ``output/dataset``."""
        from pipeline.synthetic.shapes import CATEGORIES
        from schemas.recipe import Recipe

        return Recipe.from_dict({**self.dataset, "name": f"{self.name}-data", "output": self.place("dataset")},
                                self.base, CATEGORIES, self.path)

    def train_overrides_for(self, config: str, seed: int) -> dict:
        """The train config overrides of ``config`` with ``seed`` (deep-merged over the recipe's)."""
        out = {k: dict(v) if isinstance(v, dict) else v for k, v in self.train_overrides.items()}
        for section, values in CONFIGS[config].items():
            out.setdefault(section, {}).update(values)
        out.setdefault("data", {})["seed"] = seed
        out["seed"] = seed
        out.setdefault("optim", {}).update(steps=self.train_steps, decay_steps=self.train_steps)
        if "val_every" not in out.get("run", {}):  # the plateau rule's validation at three quarters
            from light_model.config import TRAIN_PRESETS

            most = TRAIN_PRESETS[self.train_preset].run.val_every if self.train_preset in TRAIN_PRESETS else 100
            out.setdefault("run", {})["val_every"] = validation_every(self.train_steps, most)
        return out


_DATASET_KEYS = ("seed", "objects", "sources", "category_map", "targets_per_sequence", "split", "quality", "shards",
                 "checks", "correspondence", "retarget")


def unseen_subsets(rows: list[tuple[str, str, str]]) -> dict[str, set[str]]:
    """Test sequence ids by kind of unseen object. rows: (sequence_id, split, category) of every
    source row. A test row is "in-category" when its category has training rows, else
    "cross-category"; "all" holds both."""
    train_cats = {c for _, s, c in rows if s == "train"}
    test = [(i, c) for i, s, c in rows if s == "test"]
    return {"all": {i for i, _ in test}, "in-category": {i for i, c in test if c in train_cats},
            "cross-category": {i for i, c in test if c not in train_cats}}


def pooled(tables: list[dict], row_index: int) -> dict[str, tuple[float | None, float | None, int]]:
    """A metric's mean over seeds and repeats of row ``row_index`` of ``tables`` (one per training
    seed), with the seed-to-seed spread: (mean, standard deviation of the per-seed means, seeds)."""
    out = {}
    for k in COLUMNS:
        per_seed = [np.mean(t["rows"][row_index]["metrics"][k]["values"]) for t in tables
                    if t["rows"][row_index]["metrics"][k]["values"]]
        if not per_seed:
            out[k] = (None, None, 0)
        else:
            out[k] = (float(np.mean(per_seed)), float(np.std(per_seed, ddof=1)) if len(per_seed) > 1 else None, len(per_seed))
    return out


def verdict(base: tuple[float | None, float | None, int], new: tuple[float | None, float | None, int],
            better: int) -> tuple[str, float | None]:
    """Whether ``new`` beats ``base`` on a metric whose better direction is ``better`` (+1 higher,
    -1 lower). Each is (mean over seeds, standard deviation of the per-seed means, seeds), as
    :func:`pooled` gives. The rule: the difference of the means against the pooled seed standard
    deviation sqrt((sd_a^2 + sd_b^2) / 2); "confirmed" when it is larger than
    ``DECISIVE_SDS`` of them in the better direction, "contradicted" when in the other,
    "undecided" otherwise or with fewer than 2 seeds on either side. Returns the verdict and the
    difference in pooled standard deviations (None when there is no spread to measure it by)."""
    (ma, sa, na), (mb, sb, nb) = base, new
    if ma is None or mb is None or not (np.isfinite(ma) and np.isfinite(mb)) or na < 2 or nb < 2:
        return "undecided", None
    sd = float(np.sqrt((sa ** 2 + sb ** 2) / 2))
    diff = (mb - ma) * better
    if sd == 0:
        return ("undecided", None) if diff == 0 else ("confirmed" if diff > 0 else "contradicted", None)
    z = diff / sd
    if z > DECISIVE_SDS:
        return "confirmed", z
    if z < -DECISIVE_SDS:
        return "contradicted", z
    return "undecided", z


def claim_verdicts(name: str, results: dict[tuple[str, str, str], list[dict]]) -> dict[str, dict]:
    """Per subset of comparison ``name``: the verdict of each claim metric and of the claim:
    "confirmed" when some metric confirms it and none contradicts it, "contradicted" the other
    way round, else "undecided"."""
    comp = COMPARISONS[name]
    (_, cfg_a, mode_a), (_, cfg_b, mode_b) = comp["rows"]
    out = {}
    for subset in comp["subsets"]:
        a, b = pooled(results[(cfg_a, mode_a, subset)], 1), pooled(results[(cfg_b, mode_b, subset)], 1)
        per = {k: verdict(a[k], b[k], BETTER[k]) for k in comp["claim"]}
        kinds = {v for v, _ in per.values()}
        overall = ("confirmed" if "confirmed" in kinds and "contradicted" not in kinds
                   else "contradicted" if "contradicted" in kinds and "confirmed" not in kinds else "undecided")
        out[subset] = {"verdict": overall, "metrics": {k: {"verdict": v, "sds": z} for k, (v, z) in per.items()}}
    return out


def comparison_markdown(name: str, results: dict[tuple[str, str, str], list[dict]], gt: dict[str, dict],
                        command: str, batch: int) -> str:
    """One comparison's table: per subset, the ground truth and each row (mean over seeds and
    repeats ± the seed-to-seed standard deviation). ``results[(config, mode, subset)]`` holds the
    evaluation tables of each seed (their row 1 is the samples, row 0 the ground truth)."""
    comp = COMPARISONS[name]
    head = ["Subset", "Model"] + [f"{k.replace('top', 'R@')} (b={batch})" if k.startswith("top") else k for k in COLUMNS]
    lines = [f"### {comp['title']}", "", f"`{command}`", "", "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]

    def cell(v):
        mean, sd, n = v
        if mean is None or not np.isfinite(mean):
            return "n/a"
        return f"{mean:.3f}" + (f" ± {sd:.3f}" if sd is not None else "")

    for subset in comp["subsets"]:
        g = gt[subset]
        lines.append("| " + " | ".join([subset, f"ground truth ({g['rows'][0]['motions']})"]
                                       + [cell((g["rows"][0]["metrics"][k]["mean"], None, 1)) for k in COLUMNS]) + " |")
        for label, config, mode in comp["rows"]:
            tabs = results[(config, mode, subset)]
            p = pooled(tabs, 1)
            lines.append("| " + " | ".join([subset, f"{label} ({len(tabs)} seeds)"] + [cell(p[k]) for k in COLUMNS]) + " |")
    lines += ["", "Mean over training seeds and sampling repeats; ± is the standard deviation between the seeds' "
              "means (the spread that decides whether a difference is real at this size).", ""]
    for subset, v in claim_verdicts(name, results).items():
        detail = ", ".join(f"{k.replace('top', 'R@')} {m['verdict']}" + (f" ({m['sds']:+.1f} sd)" if m["sds"] is not None else "")
                           for k, m in v["metrics"].items())
        lines.append(f"**Claim ({subset}): {v['verdict']}** — {detail}. Rule: a metric decides when the means differ "
                     f"by more than {DECISIVE_SDS:g} pooled seed standard deviations (+: the paper's direction).")
    return "\n".join(lines) + "\n"
