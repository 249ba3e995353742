"""``light-hoi ablate RECIPE``: the paper's comparisons from nothing — build the dataset, train the
evaluator and every (configuration, seed) model, sample the test rows, evaluate, write one table
per comparison. Wiring only (what each step computes lives in light_model); each step reuses
what an earlier run of the same recipe made when its inputs are unchanged:

- the dataset: the augment flow's incremental rebuild;
- the evaluator and each model: reused when its checkpoint names this dataset's lock and the same
  configuration (a model with fewer steps is resumed);
- a sample set: reused when its ``made-from.json`` names the same checkpoint sha256 and settings.

Everything goes under the recipe's ``output``: dataset/, evaluator.pt, runs/, samples/,
ablation.md, ablation.json. An ``output`` on a store takes the datasets (dataset/, samples/) and
the tables; the models and the evaluator, trained on this machine, go to the local ``work`` folder.
"""

from __future__ import annotations

import json
import shutil
import time
from dataclasses import asdict, replace
from pathlib import Path
from typing import Callable


def _train_run(spec, dataset: str, lock_sha: str, config_name: str, seed: int, root: Path, say) -> Path:
    from light_model.checkpoint import CHECKPOINT, load_checkpoint
    from light_model.config import train_config
    from light_model.train import train

    run_dir = root / "runs" / f"{config_name}-seed{seed}"
    config = train_config(spec.train_preset, spec.train_overrides_for(config_name, seed))
    ck = run_dir / CHECKPOINT
    if ck.is_file():
        c = load_checkpoint(ck)
        same = c["dataset"]["lock_sha256"] == lock_sha and c["config"] == config.to_dict()
        if same and c["step"] >= config.optim.steps:
            say(f"  {run_dir.name}: reused (step {c['step']})")
            return run_dir
        if same:
            say(f"  {run_dir.name}: resuming at step {c['step']}")
            train(dataset, run_dir, config, resume=True, say=lambda m: None)
            return run_dir
        shutil.rmtree(run_dir)
    t0 = time.perf_counter()
    r = train(dataset, run_dir, config, say=lambda m: None)
    say(f"  {run_dir.name}: trained {r.step} steps in {time.perf_counter() - t0:.0f} s "
        f"(validation x0 {r.validation.get('ema_x0', float('nan')) if r.validation else float('nan'):.3f})")
    return run_dir


def _sample_set(spec, dataset: str, run_dir: Path, mode: str, say) -> str:
    from light_model.checkpoint import load_run
    from light_model.generate import generate_for_dataset
    from light_model.guidance import preset
    from light_model.sample import SamplerConfig
    from pipeline.shards.files import atomic_write, delete_tree, is_file, join, read_bytes, resolve

    name = f"{run_dir.name}-{mode}"
    out = spec.place(f"samples/{name}")
    run = load_run(run_dir)
    g = replace(preset(spec.guidance_preset, **spec.guidance_overrides), mode=mode)
    sampler = SamplerConfig(steps=spec.sample_steps, guidance=g)
    made = {"checkpoint_sha256": run.sha256, "sampler": sampler.to_dict(), "repeats": spec.repeats, "dataset": dataset}
    fs, root = resolve(out)
    marker = join(root, "made-from.json")
    if is_file(fs, marker) and json.loads(read_bytes(fs, marker)) == made:
        say(f"  {name}: reused")
        return out
    delete_tree(fs, root)
    r = generate_for_dataset(run, dataset, out, sampler, num=spec.repeats, batch=spec.sample_batch, say=lambda m: None)
    atomic_write(fs, marker, json.dumps(made, indent=1).encode())
    say(f"  {name}: {r.samples} samples in {r.seconds:.0f} s")
    return out


def run_ablation(recipe_path: str, out: str | None = None, say: Callable[[str], None] = print,
                 runner: str = "processes", workers: int | None = None, work: str | None = None) -> dict:
    """Run (or bring up to date) the ablation of ``recipe_path``; returns ``markdown``, ``path``
    (ablation.md), ``seconds`` and the per-step ``timings``. ``runner``, ``workers``: the
    dataset build's task runner (as ``light-hoi augment``); ``out`` / ``work``: the recipe's
    output (a folder or a store URI) and local work folder, overridden."""
    from flows.augment import run_augment
    from light_model.evaluate import ablate as A
    from light_model.evaluate.evaluator import evaluator_config, load_evaluator, train_evaluator
    from light_model.evaluate.table import EvalConfig, evaluate
    from pipeline.shards.dataset import Dataset

    t0 = time.perf_counter()
    from pipeline.shards.files import atomic_write, resolve

    spec = A.AblationSpec.load(recipe_path)
    if out or work:
        spec = spec.with_output(out or spec.output, work)
    root = spec.work_folder()
    root.mkdir(parents=True, exist_ok=True)
    timings = {}
    recipe = spec.recipe()
    dataset = str(recipe.output)
    say(f"1/5 dataset {dataset}")
    t = time.perf_counter()
    r = run_augment(recipe, runner, workers, say=lambda m: None)
    c = r["counts"]
    say(f"  {c['sequences']} sequences ({c['by_kind'].get('source', 0)} source, {c['augmented_accepted']} augmented "
        f"accepted); items computed {r['computed']}, reused {r['reused']}; checks {r['status']}")
    timings["build"] = time.perf_counter() - t
    ds = Dataset.open(dataset)
    lock_sha = ds.lock_sha256

    say("2/5 evaluator")
    t = time.perf_counter()
    ev_path = root / "evaluator.pt"
    ev_config = evaluator_config(spec.evaluator_preset, spec.evaluator_overrides)
    ev = None
    if ev_path.is_file():
        try:
            ev = load_evaluator(ev_path)
        except ValueError:
            ev = None
        if ev is not None and (ev.meta["dataset"]["lock_sha256"] != lock_sha or asdict(ev.config) != asdict(ev_config)):
            ev = None
    if ev is None:
        res = train_evaluator(dataset, ev_path, ev_config, say=lambda m: None)
        say(f"  trained {res.steps} steps in {res.seconds:.0f} s; R-precision top-3 (batch 32) on its training rows "
            f"{res.r_precision_train[2] if res.r_precision_train else float('nan'):.3f}")
        ev = load_evaluator(ev_path)
    else:
        say("  reused")
    timings["evaluator"] = time.perf_counter() - t

    say(f"3/5 models: {len(A.CONFIGS)} configurations x {len(spec.seeds)} seeds, {spec.train_steps} steps each")
    t = time.perf_counter()
    runs = {(name, seed): _train_run(spec, dataset, lock_sha, name, seed, root, say)
            for name in A.CONFIGS for seed in spec.seeds}
    timings["train"] = time.perf_counter() - t

    say(f"4/5 samples: {spec.repeats} per test row")
    t = time.perf_counter()
    samples = {(name, mode, seed): _sample_set(spec, dataset, runs[(name, seed)], mode, say)
               for name, mode in A.SAMPLE_SETS for seed in spec.seeds}
    timings["sample"] = time.perf_counter() - t

    say("5/5 evaluation")
    t = time.perf_counter()
    rows = [(sid, split, cat) for b in ds.iter_batches("sequences", ["sequence_id", "split", "object_category", "provenance"])
            for sid, split, cat, prov in zip(*(b.column(i).to_pylist() for i in range(4))) if prov["kind"] == "source"]
    subsets = A.unseen_subsets(rows)
    cfg = EvalConfig(rprecision_batch=spec.rprecision_batch)
    cache: dict = {}
    results: dict = {}
    gt: dict = {}
    wanted = {(cfg_name, mode, subset) for comp in A.COMPARISONS.values() for _, cfg_name, mode in comp["rows"]
              for subset in comp["subsets"]}
    for cfg_name, mode, subset in sorted(wanted):
        tables = []
        for seed in spec.seeds:
            tab = evaluate(dataset, [str(samples[(cfg_name, mode, seed)])], ev, cfg, say=lambda m: None,
                           only=subsets[subset], cache=cache)
            tables.append(tab)
        results[(cfg_name, mode, subset)] = tables
        gt[subset] = tables[0]
    timings["evaluate"] = time.perf_counter() - t
    command = f"light-hoi ablate {recipe_path}" + (f" --out {out}" if out else "")
    parts = [f"# Ablations: {spec.name}", "",
             f"Dataset {dataset}: test rows {len(subsets['all'])} ({len(subsets['in-category'])} unseen objects of seen "
             f"categories, {len(subsets['cross-category'])} of unseen categories); models {spec.train_preset}, "
             f"{spec.train_steps} steps, seeds {list(spec.seeds)}; {spec.repeats} samples per test row, "
             f"{spec.sample_steps} DDIM steps, guidance preset {spec.guidance_preset}; evaluator {ev_path}.", ""]
    for name in A.COMPARISONS:
        parts.append(A.comparison_markdown(name, results, gt, command, spec.rprecision_batch))
    verdicts = {name: A.claim_verdicts(name, results) for name in A.COMPARISONS}
    seconds = time.perf_counter() - t0
    parts.append("Timings: " + ", ".join(f"{k} {v / 60:.1f} min" for k, v in timings.items()) + f"; total {seconds / 60:.1f} min.")
    md = "\n".join(parts) + "\n"
    path = spec.place("ablation.md")
    fs, md_path = resolve(path)
    atomic_write(fs, md_path, md.encode())
    fs, js_path = resolve(spec.place("ablation.json"))
    atomic_write(fs, js_path, json.dumps({
        "recipe": str(spec.path), "dataset": dataset, "lock_sha256": lock_sha, "timings": timings, "seconds": seconds,
        "subsets": {k: sorted(v) for k, v in subsets.items()},
        "verdicts": verdicts, "results": {"|".join(k): v for k, v in results.items()}}, indent=1).encode())
    return {"markdown": md, "path": path, "seconds": seconds, "timings": timings, "verdicts": verdicts}
