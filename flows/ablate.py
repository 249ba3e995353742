"""``light-hoi ablate RECIPE``: the paper's comparisons from nothing, in five named steps —
:func:`build_dataset`, :func:`ready_evaluator`, :func:`train_models`, :func:`sample_sets`,
:func:`evaluate_sets` — and the tables (:func:`write_tables`). Wiring only: what each step
computes lives in light_model and the augment flow.

Each step reuses what an earlier run of the same recipe made by one rule (:func:`reusable`): the
output records what it was made from, and it is kept when that equals what this run would make
it from:

- the dataset: the augment flow's incremental rebuild (its own item-level reuse);
- the evaluator: its checkpoint's dataset lock sha256 and configuration;
- each model: its newest checkpoint that loads, by lock sha256 and the settings that decide the
  weights (one stopped short of its steps is resumed, one with more trained anew);
- a sample set: its ``made-from.json`` (checkpoint sha256, sampler settings, repeats, dataset).

Everything goes under the recipe's ``output``: dataset/, evaluator.pt, runs/, samples/,
ablation.md, ablation.json. An ``output`` on a store takes the datasets (dataset/, samples/) and
the tables; the models and the evaluator, trained on this machine, go to the local ``work`` folder.
"""

from __future__ import annotations

import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

STEPS = ("dataset", "evaluator", "models", "samples", "evaluation")


@dataclass(frozen=True)
class BuiltDataset:
    """The ablation's dataset after :func:`build_dataset`."""

    location: str
    lock_sha256: str
    counts: dict  # the augment flow's counts (sequences, by kind, augmented accepted)


@dataclass(frozen=True)
class Evaluation:
    """What :func:`evaluate_sets` found: each (configuration, guidance mode, subset) -> one
    table per seed, the ground truth's table per subset, and the subsets' sequence ids."""

    results: dict
    ground_truth: dict
    subsets: dict


@dataclass(frozen=True)
class AblationResult:
    """One ablation run: the tables (``markdown``, written to ``path``), per-claim ``verdicts``
    (:func:`light_model.evaluate.ablate.claim_verdicts`), and seconds in all and per step."""

    markdown: str
    path: str
    seconds: float
    timings: dict
    verdicts: dict
    plateaus: dict  # model run name -> light_model.evaluate.ablate.plateau's dict


def reusable(recorded: dict | None, wanted: dict) -> bool:
    """The reuse rule of every step: an earlier output is kept when what it records it was made
    from (None: nothing readable) equals what this run would make it from, both as JSON (what a
    checkpoint's header and ``made-from.json`` keep: a tuple reads back as a list)."""
    return recorded is not None and json.loads(json.dumps(recorded)) == json.loads(json.dumps(wanted))


def build_dataset(spec, runner: str, workers: int | None, say: Callable[[str], None]) -> BuiltDataset:
    """Step 1: the recipe's dataset, built or brought up to date by the augment flow."""
    from flows.augment import run_augment
    from pipeline.shards.dataset import Dataset

    recipe = spec.recipe()
    r = run_augment(recipe, runner, workers, say=lambda m: None)
    c = r["counts"]
    say(f"  {c['sequences']} sequences ({c['by_kind'].get('source', 0)} source, {c['augmented_accepted']} augmented "
        f"accepted); items computed {r['computed']}, reused {r['reused']}; checks {r['status']}")
    location = str(recipe.output)
    return BuiltDataset(location, Dataset.open(location).lock_sha256, c)


def ready_evaluator(spec, data: BuiltDataset, root: Path, say: Callable[[str], None]):
    """Step 2: the text-motion evaluator at ``root/evaluator.pt``, trained unless reusable."""
    from light_model.evaluate.evaluator import evaluator_config, load_evaluator, train_evaluator

    path = root / "evaluator.pt"
    config = evaluator_config(spec.evaluator_preset, spec.evaluator_overrides)
    wanted = {"lock_sha256": data.lock_sha256, "config": asdict(config)}
    recorded = None
    if path.is_file():
        try:
            ev = load_evaluator(path)
            recorded = {"lock_sha256": ev.meta["dataset"]["lock_sha256"], "config": asdict(ev.config)}
        except ValueError:
            pass
    if reusable(recorded, wanted):
        say("  reused")
        return ev
    res = train_evaluator(data.location, path, config, say=lambda m: None)
    say(f"  trained {res.steps} steps in {res.seconds:.0f} s; R-precision top-3 (batch 32) on its training rows "
        f"{res.r_precision_train[2] if res.r_precision_train else float('nan'):.3f}")
    return load_evaluator(path)


def _train_run(spec, data: BuiltDataset, config_name: str, seed: int, root: Path, say) -> Path:
    from light_model.checkpoint import newest_checkpoint
    from light_model.config import config_from_dict, train_config
    from light_model.train import train

    run_dir = root / "runs" / f"{config_name}-seed{seed}"
    config = train_config(spec.train_preset, spec.train_overrides_for(config_name, seed))
    # what decides the weights (all but where the run stops and the run section): a model of the
    # same weights and fewer steps is resumed, one of as many reused, any other trained anew
    wanted = {"lock_sha256": data.lock_sha256, "weights": config.weights_dict()}
    recorded, step = None, 0
    if run_dir.is_dir():
        try:
            _, c = newest_checkpoint(run_dir)  # a damaged newest copy is passed over for the one before
            recorded = {"lock_sha256": c["dataset"]["lock_sha256"], "weights": config_from_dict(c["config"]).weights_dict()}
            step = int(c["step"])
        except (ValueError, KeyError, TypeError):
            recorded = None
    same = reusable(recorded, wanted)
    if same and step == config.optim.steps:
        say(f"  {run_dir.name}: reused (step {step})")
        return run_dir
    if same and step < config.optim.steps:
        say(f"  {run_dir.name}: resuming at step {step}")
        train(data.location, run_dir, config, resume=True, say=lambda m: None)
        return run_dir
    shutil.rmtree(run_dir, ignore_errors=True)
    t0 = time.perf_counter()
    r = train(data.location, run_dir, config, say=lambda m: None)
    x0 = r.validation.get("ema_x0", float("nan")) if r.validation else float("nan")
    say(f"  {run_dir.name}: trained {r.step} steps in {time.perf_counter() - t0:.0f} s (validation x0 {x0:.3f})")
    return run_dir


def train_models(spec, data: BuiltDataset, root: Path, say: Callable[[str], None]) -> dict:
    """Step 3: every (configuration, seed) model the recipe's comparisons need, under ``root/runs``;
    (name, seed) -> run folder."""
    from light_model.evaluate.ablate import needed

    return {(name, seed): _train_run(spec, data, name, seed, root, say)
            for name in needed(spec.comparisons)[0] for seed in spec.seeds}


def _sample_set(spec, dataset: str, run_dir: Path, mode: str, say) -> str:
    from light_model.checkpoint import load_run
    from light_model.device import pick_device
    from light_model.generate import generate_for_dataset
    from light_model.guidance import preset
    from light_model.sample import SamplerConfig
    from pipeline.shards.files import atomic_write, delete_tree, is_file, join, read_bytes, resolve

    name = f"{run_dir.name}-{mode}"
    out = spec.place(f"samples/{name}")
    run = load_run(run_dir, device=pick_device("auto", "sample"))  # where the models trained: the GPU when there is one
    g = replace(preset(spec.guidance_preset, **spec.guidance_overrides), mode=mode)
    sampler = SamplerConfig(steps=spec.sample_steps, guidance=g)
    wanted = {"checkpoint_sha256": run.sha256, "sampler": sampler.to_dict(), "repeats": spec.repeats, "dataset": dataset}
    fs, root = resolve(out)
    marker = join(root, "made-from.json")
    recorded = json.loads(read_bytes(fs, marker)) if is_file(fs, marker) else None
    if reusable(recorded, wanted):
        say(f"  {name}: reused")
        return out
    delete_tree(fs, root)
    r = generate_for_dataset(run, dataset, out, sampler, num=spec.repeats, batch=spec.sample_batch, say=lambda m: None)
    atomic_write(fs, marker, json.dumps(wanted, indent=1).encode())
    say(f"  {name}: {r.samples} samples in {r.seconds:.0f} s")
    return out


def sample_sets(spec, data: BuiltDataset, runs: dict, say: Callable[[str], None]) -> dict:
    """Step 4: ``spec.repeats`` samples per test row of each sample set (configuration, guidance
    mode) and seed; (name, mode, seed) -> the sample dataset's location."""
    from light_model.evaluate.ablate import needed

    return {(name, mode, seed): _sample_set(spec, data.location, runs[(name, seed)], mode, say)
            for name, mode in needed(spec.comparisons)[1] for seed in spec.seeds}


def evaluate_sets(spec, data: BuiltDataset, samples: dict, evaluator) -> Evaluation:
    """Step 5: each sample set that a comparison needs, evaluated on each of its subsets of the
    test rows (all, unseen objects of seen categories, unseen categories), one table per seed."""
    from light_model.evaluate import ablate as A
    from light_model.evaluate.table import EvalConfig, evaluate
    from pipeline.shards.dataset import Dataset

    ds = Dataset.open(data.location)
    rows = [(sid, split, cat) for b in ds.iter_batches("sequences", ["sequence_id", "split", "object_category", "provenance"])
            for sid, split, cat, prov in zip(*(b.column(i).to_pylist() for i in range(4)), strict=True)
            if prov["kind"] == "source"]
    subsets = A.unseen_subsets(rows)
    cfg = EvalConfig(rprecision_batch=spec.rprecision_batch)
    cache: dict = {}
    results: dict = {}
    gt: dict = {}
    wanted = {(cfg_name, mode, subset) for name in spec.comparisons for _, cfg_name, mode in A.COMPARISONS[name]["rows"]
              for subset in A.COMPARISONS[name]["subsets"]}
    for cfg_name, mode, subset in sorted(wanted):
        results[(cfg_name, mode, subset)] = [
            evaluate(data.location, [str(samples[(cfg_name, mode, seed)])], evaluator, cfg, say=lambda m: None,
                     only=subsets[subset], cache=cache) for seed in spec.seeds]
        gt[subset] = results[(cfg_name, mode, subset)][0]
    return Evaluation(results, gt, subsets)


def write_tables(spec, data: BuiltDataset, found: Evaluation, runs: dict, command: str, timings: dict,
                 seconds: float, evaluator_path: Path) -> AblationResult:
    """``ablation.md`` (one table per comparison, its verdicts, the command under it, whether its
    models reached their plateau; then each model's validation record) and ``ablation.json``
    (every per-seed table, the subsets, verdicts, plateaus, timings) under the output."""
    from light_model.evaluate import ablate as A
    from light_model.train import validations
    from pipeline.shards.files import atomic_write, resolve

    plateaus = {run_dir.name: A.plateau(validations(run_dir)) for run_dir in runs.values()}

    s = found.subsets
    parts = [f"# Ablations: {spec.name}", "",
             f"Dataset {data.location}: test rows {len(s['all'])} ({len(s['in-category'])} unseen objects of seen "
             f"categories, {len(s['cross-category'])} of unseen categories); models {spec.train_preset}, "
             f"{spec.train_steps} steps, seeds {list(spec.seeds)}; {spec.repeats} samples per test row, "
             f"{spec.sample_steps} DDIM steps, guidance preset {spec.guidance_preset}; evaluator {evaluator_path}.", ""]
    for name in spec.comparisons:
        parts.append(A.comparison_markdown(name, found.results, found.ground_truth, command, spec.rprecision_batch))
        used = {cfg for _, cfg, _ in A.COMPARISONS[name]["rows"]}
        state = {r.name: plateaus[r.name]["reached"] for (c, _), r in runs.items() if c in used}
        short = sorted(n for n, ok in state.items() if ok is False)
        unknown = sorted(n for n, ok in state.items() if ok is None)
        said = ([f"not {', '.join(short)}"] if short else []) + ([f"unknown (no validation) {', '.join(unknown)}"]
                                                                  if unknown else [])
        parts += [f"Its models at their plateau: {'; '.join(said) or 'all'} (see Models below).", ""]
    parts.append(A.plateau_markdown(plateaus))
    verdicts = {name: A.claim_verdicts(name, found.results) for name in spec.comparisons}
    parts.append("Timings: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items()) + f"; total {seconds / 60:.1f} min.")
    md = "\n".join(parts) + "\n"
    path = spec.place("ablation.md")
    fs, md_path = resolve(path)
    atomic_write(fs, md_path, md.encode())
    fs, js_path = resolve(spec.place("ablation.json"))
    atomic_write(fs, js_path, json.dumps({
        "recipe": str(spec.path), "dataset": data.location, "lock_sha256": data.lock_sha256, "timings": timings,
        "seconds": seconds, "subsets": {k: sorted(v) for k, v in s.items()},
        "verdicts": verdicts, "plateaus": plateaus, "results": {"|".join(k): v for k, v in found.results.items()}},
        indent=1).encode())
    return AblationResult(md, path, seconds, timings, verdicts, plateaus)


def run_ablation(recipe_path: str, out: str | None = None, say: Callable[[str], None] = lambda message: None,
                 runner: str = "processes", workers: int | None = None, work: str | None = None) -> AblationResult:
    """Run (or bring up to date) the ablation of ``recipe_path``, step by step (:data:`STEPS`).
    ``runner``, ``workers``: the dataset build's task runner (as ``light-hoi augment``); ``out`` /
    ``work``: the recipe's output (a folder or a store URI) and local work folder, overridden."""
    from light_model.evaluate import ablate as A

    t0 = time.perf_counter()
    spec = A.AblationSpec.load(recipe_path)
    if out or work:
        spec = spec.with_output(out or spec.output, work)
    root = spec.work_folder()
    root.mkdir(parents=True, exist_ok=True)
    timings: dict = {}

    def step(name: str, detail: str, run: Callable):
        say(f"{STEPS.index(name) + 1}/{len(STEPS)} {name}{detail}")
        t = time.perf_counter()
        value = run()
        timings[name] = time.perf_counter() - t
        return value

    data = step("dataset", f" {spec.recipe().output}", lambda: build_dataset(spec, runner, workers, say))
    evaluator = step("evaluator", "", lambda: ready_evaluator(spec, data, root, say))
    configs = A.needed(spec.comparisons)[0]
    runs = step("models", f": {len(configs)} configurations x {len(spec.seeds)} seeds, {spec.train_steps} steps each",
                lambda: train_models(spec, data, root, say))
    samples = step("samples", f": {spec.repeats} per test row", lambda: sample_sets(spec, data, runs, say))
    found = step("evaluation", "", lambda: evaluate_sets(spec, data, samples, evaluator))
    command = f"light-hoi ablate {recipe_path}" + (f" --out {out}" if out else "")
    return write_tables(spec, data, found, runs, command, timings, time.perf_counter() - t0, root / "evaluator.pt")
