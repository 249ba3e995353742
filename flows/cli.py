"""The ``light-hoi`` command line: thin wiring over the library."""

from __future__ import annotations

import argparse
import os
import sys

from flows.console import Console
from schemas.errors import ContractError


def _recipe(path: str, out: str | None):
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    recipe = Recipe.load(path, CATEGORIES)
    return recipe.with_output(out) if out else recipe


def cmd_ingest(args) -> int:
    from pipeline.ingest import ingest

    con = Console.of(args)
    recipe = _recipe(args.recipe, args.out)
    con.say(f"ingest {recipe.name} -> {recipe.output}")
    report = ingest(recipe, progress=lambda msg: con.detail(f"  {msg}"), lease=not args.no_lease,
                    lease_ttl=args.lease_ttl)
    for r in report.rejected:
        con.say(f"  rejected {r.origin}: {r.reason}")
    for r in report.repairs:
        con.say(f"  repaired {r}")
    c = report.info.counts
    con.say(f"done: {c['sequences']} sequences, {c['objects']} objects, {c['frames']} frames, "
            f"{len(report.rejected)} rejected, {c['bytes'] / 1e6:.1f} MB in {report.seconds:.1f} s")
    return 0


def _table(con, title: str, counts: dict) -> None:
    con.say(f"{title}:")
    for k, v in counts.items():
        con.say(f"  {k:<24} {v}")


def cmd_info(args) -> int:
    from pipeline.shards.dataset import Dataset

    con = Console.of(args)
    ds = Dataset.open(args.dataset)
    for w in ds.warnings:
        con.say(f"warning: {w}")
    info = ds.info
    c = info.counts if info else {}
    con.say(f"dataset {args.dataset}  recipe {ds.lock.recipe_name}  code {ds.lock.code_version}")
    con.say(f"sequences {c.get('sequences')}  objects {c.get('objects')}  frames {c.get('frames')} "
            f"({c.get('hours')} h)  bytes {c.get('bytes')}  files {len(ds.lock.files)}")
    for key, title in (("by_category", "sequences by category"), ("by_source", "sequences by source"),
                       ("by_kind", "sequences by kind"), ("by_split", "sequences by split"),
                       ("objects_by_category", "objects by category")):
        _table(con, title, c.get(key, {}))
    if ds.lock.rejected_inputs:
        con.say(f"rejected inputs: {len(ds.lock.rejected_inputs)}")
        for r in ds.lock.rejected_inputs:
            con.say(f"  {r.origin}: {r.reason}")
    return 0


def cmd_validate(args) -> int:
    from pipeline.validate import validate

    con = Console.of(args)
    result = validate(args.dataset)
    if result.ok:
        con.say(f"OK: {result.sequences} sequences, {result.objects} objects, {result.files_checked} files verified")
        return 0
    for p in result.problems:
        con.say(f"FAIL {p}")
    con.say(f"{len(result.problems)} problem(s) in {args.dataset}")
    return 1


def cmd_corr_train(args) -> int:
    from pipeline.correspondence import TrainConfig, clouds_from_dataset, train_canonicaliser

    con = Console.of(args)
    if args.threads < 1:
        raise ValueError(f"--threads: must be at least 1, got {args.threads}")
    clouds = clouds_from_dataset(args.dataset, args.category)
    held = args.held_out if args.held_out is not None else (len(clouds) // 5 if len(clouds) >= 5 else 0)
    if held < 0 or held >= len(clouds):
        raise ValueError(f"--held-out: must be in [0, {len(clouds) - 1}] for {len(clouds)} {args.category} objects")
    train = clouds[: len(clouds) - held]
    con.say(f"training the {args.category} canonicaliser on {len(train)} objects ({held} held out)")
    with con.progress(args.steps, f"{args.category} canonicaliser", "step") as bar:
        def report(step, loss):
            bar.set(step, f"loss {loss:.4f}")
            con.detail(f"  step {step}: loss {loss:.4f}")

        ck = train_canonicaliser(train, TrainConfig(steps=args.steps, seed=args.seed, threads=args.threads),
                                 progress=report)
    ck.save(args.out)
    con.say(f"done in {ck.seconds:.1f} s: model {ck.model_id} -> {args.out}")
    return 0


def cmd_corr_eval(args) -> int:
    from pipeline.correspondence import Checkpoint, clouds_from_dataset
    from pipeline.correspondence.evaluate import evaluate_category, format_table, self_consistency

    con = Console.of(args)
    ck = Checkpoint.load(args.ckpt)
    clouds = clouds_from_dataset(args.dataset, ck.category)
    trained = set(ck.object_ids)
    train = [c for c in clouds if c.object_id in trained]
    test = [c for c in clouds if c.object_id not in trained]
    con.say(f"model {ck.model_id}: {ck.category}, trained on {len(ck.object_ids)} objects "
            f"({len(train)} in this dataset), {len(test)} held out, code {ck.code_version}")
    if test and train and all(c.params is not None for c in clouds):
        rep = evaluate_category(ck.model, train, test, seed=args.seed, max_pairs=args.pairs)
        con.say("mean correspondence error, normalised units (AABB diagonal 1), best over the target's symmetries:")
        con.say(format_table([rep]))
        con.say(f"inference {rep.seconds_per_pair:.2f} s per pair")
        return 0
    if len(clouds) < 2:
        raise ValueError(f"dataset has {len(clouds)} {ck.category} objects: nothing to evaluate")
    con.say("no parametric ground truth (read meshes) or no held-out objects: ground-truth-free figures")
    pool = test if len(test) >= 2 else clouds
    for k, v in self_consistency(ck.model, pool, seed=args.seed, max_pairs=args.pairs).items():
        con.say(f"  {k:<18} {v:.3f}" if isinstance(v, float) else f"  {k:<18} {v}")
    return 0


def cmd_retarget(args) -> int:
    import time

    from pipeline.retarget import RetargetConfig, pair_item, retarget
    from pipeline.retarget.dataset import category_model, find, load_dataset, write_result
    from schemas.recipe import QualitySpec

    con = Console.of(args)
    settings = _yaml_mapping(args.settings, "--settings", "'retarget' and 'quality' settings")
    config = RetargetConfig.from_dict(settings.get("retarget", {}))
    quality = QualitySpec.from_dict("quality", settings.get("quality", {}))
    records, objects = load_dataset(args.dataset)
    rec, src, tgt = find(records, objects, args.sequence, args.target)
    if tgt.category != src.category:
        con.say(f"note: target category {tgt.category} differs from the source's {src.category}")
    t0 = time.perf_counter()
    for cat, ckpt in {src.category: args.model, tgt.category: args.target_model}.items():
        if ckpt is None:
            con.say(f"training the {cat} correspondence model on the dataset's {cat} objects "
                    f"(pass --model / --target-model to reuse one)")
    m_src = category_model(objects, src.category, args.model)
    m_tgt = m_src if tgt.category == src.category else category_model(objects, tgt.category, args.target_model)
    item = pair_item(rec, src, tgt, m_src.model, m_tgt.model, m_src.model_id)
    t1 = time.perf_counter()
    result = retarget([item], config, quality)[0]
    t2 = time.perf_counter()
    write_result(result.record, args.out)
    q = result.record.quality
    con.say(f"{rec.sequence_id} ({rec.num_frames} frames, {src.name}) -> {tgt.name}: {result.contacts} contacts")
    if result.solution is not None:
        s = result.solution
        con.say(f"optimisation: {s.iterations} iterations, {'converged' if s.converged else 'iteration limit'}")
        con.say("  term      initial     final")
        for k in s.losses:
            con.say(f"  {k:<8} {s.initial_losses[k]:>9.5f} {s.losses[k]:>9.5f}")
    con.say("  metric                    source    result")
    for k, v in q.metrics.items():
        sv = result.source_metrics.get(k)
        fmt = lambda x: "      --" if x is None else f"{x:>8.4f}"  # noqa: E731
        con.say(f"  {k:<24} {fmt(sv)}  {fmt(v)}")
    con.say(("accepted" if q.accepted else f"rejected: {q.reject_reason}")
            + f"; correspondence {t1 - t0:.1f} s, retargeting {t2 - t1:.1f} s -> {args.out}")
    return 0


def _quiet_prefect() -> None:
    """Prefect settings for a command-line run, unless the user set them: an ephemeral server that
    stops with the process, no analytics, quiet logs."""
    import tempfile

    os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
    os.environ.setdefault("PREFECT_LOGGING_LEVEL", "ERROR")
    os.environ.setdefault("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")
    if "PREFECT_API_URL" not in os.environ:
        os.environ.setdefault("PREFECT_RESULTS_PERSIST_BY_DEFAULT", "false")
        if "PREFECT_RESULTS_LOCAL_STORAGE_PATH" not in os.environ:
            import atexit
            import shutil

            results = tempfile.mkdtemp(prefix="light-hoi-results-")
            atexit.register(shutil.rmtree, results, ignore_errors=True)  # this process's only: gone with it
            os.environ["PREFECT_RESULTS_LOCAL_STORAGE_PATH"] = results


def cmd_augment(args) -> int:
    from pipeline.augment import check_recipe

    con = Console.of(args)
    recipe = _recipe(args.recipe, args.out)
    check_recipe(recipe)  # refuse a bad recipe before Prefect starts
    _quiet_prefect()
    from flows.augment import run_augment

    con.say(f"augment {recipe.name} -> {recipe.output} (runner {args.runner})")
    bars: dict = {}

    def progress(stage, done, total, note):
        if stage not in bars:
            bars[stage] = con.progress(total, {"retarget": "retargeted", "models": "correspondence models"}.get(stage, stage))
        bars[stage].set(done, note)
        if done >= total:
            bars.pop(stage).close()

    r = run_augment(recipe, args.runner, args.workers, args.dask_address, say=con.say, progress=progress,
                    lease=not args.no_lease, lease_ttl=args.lease_ttl)
    c = r["counts"]
    con.say(f"done: {c['sequences']} sequences ({c['by_kind'].get('source', 0)} source, "
            f"{c['augmented_accepted']} augmented accepted, {c['augmented_rejected']} rejected); "
            f"items reused {r['reused']}, resumed {r['resumed']}, computed {r['computed']}, removed {r['removed']}; "
            f"{r['models_trained']} models trained; {r['seconds']:.1f} s; checks {r['status']}; "
            f"report {r['report']}/index.html")
    return 0


def cmd_report(args) -> int:
    from dataclasses import asdict

    from pipeline.report import report_dataset

    con = Console.of(args)
    spec = gate = None
    if args.recipe:
        recipe = _recipe(args.recipe, None)
        spec, gate = recipe.checks, asdict(recipe.quality)
    bar = None

    def progress(done, total):
        nonlocal bar
        bar = bar or con.progress(total, "pictures")
        bar.set(done)

    report, paths = report_dataset(args.dataset, spec, gate, args.out, pictures=not args.no_pictures, progress=progress)
    if bar is not None:
        bar.close()
    for c in report.summary["checks"]:
        if c["status"] != "pass":
            con.say(f"  {c['status']:<4} {c['name']}: {c['observed']} ({c['detail']})")
    from pipeline.shards.files import is_uri, resolve
    from pipeline.sources.remote import plain

    where = str(args.out or args.dataset)
    fs, root = resolve(where)
    index = paths["index.html"]
    size = fs.get_file_info(index).size or 0
    named = plain(where).rstrip("/") + index[len(root):] if is_uri(where) else index
    con.say(f"report {report.status}: {named} ({size / 1e6:.2f} MB, {report.seconds:.1f} s)")
    return 1 if report.status == "fail" else 0


def cmd_view(args) -> int:
    from pipeline.viewer import from_dataset, write_animation

    con = Console.of(args)
    seq = from_dataset(args.dataset, args.sequence_id, args.smplh_dir)
    size = tuple(int(x) for x in args.size.lower().split("x"))
    if len(size) != 2 or min(size) < 16:
        raise ValueError(f"--size: expected WIDTHxHEIGHT of at least 16x16, got {args.size!r}")
    path = write_animation(seq, args.out, args.fps, size)
    con.say(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB, {seq.num_frames} frames)")
    return 0


def _inside(location: str, name: str) -> str:
    """``name`` inside the folder ``location`` (a local path or a store URI)."""
    from pipeline.sources.remote import child
    from schemas.recipe import is_uri

    return child(location, name) if is_uri(location) else os.path.join(location, name)


def _yaml_mapping(path: str | None, option: str, what: str) -> dict:
    """The mapping in YAML file ``path`` ({} when None); ValueError naming ``option`` otherwise."""
    import yaml

    if not path:
        return {}
    with open(path) as f:
        raw = yaml.safe_load(f) or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{option}: {path} must hold a mapping of {what}")
    return raw


def cmd_train(args) -> int:
    from light_model.config import train_config
    from light_model.train import train

    con = Console.of(args)
    overrides = _yaml_mapping(args.config, "--config", "sections (model, data, optim, ...)")
    preset = args.preset or overrides.get("preset")
    config = None
    if preset is not None or overrides or not args.resume:
        config = train_config(preset or "tiny", overrides)
    if args.dry_run:
        from light_model.profile import profile

        if config is None:
            raise ValueError("--dry-run: give --preset or --config (the run's own config is not read)")
        for line in profile(config, args.dataset, say=con.say).lines():
            print(line)
        return 0
    if args.out is None:
        raise ValueError("--out: required (the run folder), unless --dry-run")
    train(args.dataset, args.out, config, resume=args.resume, steps=args.steps, say=con.say, progress=con.bars,
          run={"workers": args.workers} if args.workers is not None else None)
    return 0


def cmd_sample(args) -> int:
    from dataclasses import replace

    from light_model.checkpoint import load_run
    from light_model.generate import generate, resolve_object
    from light_model.guidance import GuidanceConfig, preset
    from light_model.sample import SamplerConfig

    con = Console.of(args)
    if args.test_set is not None:
        if args.text is not None or args.prompts or args.unconditional or args.object or args.given:
            raise ValueError("--test-set: takes each row's caption and object; leave out --text, --prompts, "
                             "--unconditional, --object and --given")
    elif args.text is not None and args.prompts:
        raise ValueError("--text, --prompts: give one of them")
    if args.test_set is None and args.text is None and not args.prompts and not args.unconditional:
        raise ValueError("--text, --prompts: give a prompt (or --unconditional)")
    if args.prompts:
        with open(args.prompts) as f:
            prompts = [ln.strip() for ln in f if ln.strip()]
        if not prompts:
            raise ValueError(f"--prompts: {args.prompts} holds no prompt")
    else:
        prompts = [] if args.text is None else [args.text]
    g = preset(args.preset) if args.preset else GuidanceConfig()
    g = replace(g, mode=args.guidance)
    over = {k: getattr(args, k) for k in ("delta", "text_weight", "pace_weight") if getattr(args, k) is not None}
    if args.m1:
        m1 = tuple(m.strip() for m in args.m1.split(","))
        over.update(m1=m1, m2=tuple(m for m in ("body", "hand", "object") if m not in m1))
    if over:
        g = replace(g, **over)
    sampler = SamplerConfig(steps=args.steps, eta=args.eta, guidance=g)
    run = load_run(args.ckpt, args.weights)
    say = con.say
    if args.test_set is not None:
        from light_model.generate import generate_for_dataset

        r = generate_for_dataset(run, args.test_set, args.out, sampler, split=args.split, num=args.num,
                                 max_frames=args.frames, seed=args.seed, batch=args.batch, limit=args.limit,
                                 fit_body=args.fit_body, say=say)
        say(f"wrote {r.samples} samples for the {args.split} rows of {args.test_set} to {r.location} in "
            f"{r.seconds:.1f} s (guidance {g.mode})")
        return 0
    dataset = args.dataset or run.dataset
    source = None
    if args.given or args.from_sequence:
        if not (args.given and args.from_sequence):
            raise ValueError("--given, --from-sequence: give both (what to hold, and the sequence to take it from)")
        from light_model.generate import find_sequence

        source = find_sequence(dataset, args.from_sequence)
    if args.object is None and source is None:
        raise ValueError("--object: give an object id or a mesh file (or --from-sequence)")
    obj, origin = resolve_object(args.object or source.object_id, dataset, args.category)
    r = generate(run, prompts, obj, origin, args.num, args.out, sampler, frames=args.frames, seed=args.seed,
                 batch=args.batch, unconditional=args.unconditional, given=args.given, source=source,
                 fit_body=args.fit_body, say=say)
    say(f"wrote {r.samples} samples to {r.location} in {r.seconds:.1f} s "
        f"({r.evaluations} network evaluations per sample over the batches; guidance {g.mode})")
    return 0


def cmd_evaluator_train(args) -> int:
    from light_model.evaluate.evaluator import evaluator_config, train_evaluator

    con = Console.of(args)
    overrides = _yaml_mapping(args.config, "--config", "evaluator fields")
    preset = args.preset or overrides.pop("preset", "tiny")
    if args.steps is not None:
        overrides["steps"] = args.steps
    config = evaluator_config(preset, overrides)
    with con.progress(config.steps, "evaluator", "step") as bar:
        def progress(step, steps, loss):
            bar.set(step, f"loss {loss:.4f}")
            con.detail(f"  step {step}/{steps}: loss {loss:.4f}")

        r = train_evaluator(args.dataset, args.out, config, say=con.say, progress=progress)

    def rp(v):
        return "n/a (fewer than 32 rows)" if v is None else " / ".join(f"{x:.3f}" for x in v)

    con.say(f"wrote {r.path}: {r.steps} steps in {r.seconds:.0f} s, final loss {r.final_loss:.3f}; "
            f"R-precision top-1/2/3 at batch 32: training rows {rp(r.r_precision_train)}, test rows {rp(r.r_precision_test)} "
            f"(chance 0.031 / 0.062 / 0.094)")
    return 0


def cmd_eval(args) -> int:
    from light_model.evaluate.evaluator import load_evaluator
    from light_model.evaluate.physical import PhysicalConfig
    from light_model.evaluate.table import EvalConfig, evaluate, markdown, write

    con = Console.of(args)
    config = EvalConfig(split=args.split, rprecision_batch=args.rprecision_batch, repeats=args.repeats,
                        max_frames=args.max_frames, seed=args.seed,
                        physical=PhysicalConfig(skating=args.skating, penetration=args.penetration))
    ev = load_evaluator(args.evaluator)
    table = evaluate(args.dataset, args.samples, ev, config, say=con.say)
    md, js = write(table, args.out or _inside(args.samples[0], "eval"))
    con.say(markdown(table))
    con.say(f"wrote {md} and {js}")
    return 0


def cmd_ablate(args) -> int:
    con = Console.of(args)
    _quiet_prefect()
    from flows.ablate import run_ablation

    r = run_ablation(args.recipe, args.out, say=con.say, runner=args.runner, workers=args.workers, work=args.work)
    con.say(r["markdown"])
    con.say(f"wrote {r['path']} in {r['seconds'] / 60:.1f} min")
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="light-hoi", description=__doc__)
    common = argparse.ArgumentParser(add_help=False)  # every subcommand: --quiet | --verbose
    g = common.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true", help="print nothing but errors")
    g.add_argument("--verbose", action="store_true",
                   help="every step's line (training steps, library stages) instead of progress bars")
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("ingest", help="build a dataset of source sequences and objects from a recipe", parents=[common])
    s.add_argument("recipe")
    s.add_argument("--out", help="dataset location: a folder or a store URI (overrides the recipe's output)")
    _lease_options(s)
    s.set_defaults(func=cmd_ingest)
    s = sub.add_parser("info", help="counts of a dataset", parents=[common])
    s.add_argument("dataset")
    s.set_defaults(func=cmd_info)
    s = sub.add_parser("validate", help="check schema, checksums and values; non-zero exit on any problem", parents=[common])
    s.add_argument("dataset")
    s.set_defaults(func=cmd_validate)
    corr = sub.add_parser("correspondence", help="per-category canonicaliser: train, evaluate")
    csub = corr.add_subparsers(dest="corr_command", required=True)
    s = csub.add_parser("train", help="train a category's canonicaliser on a dataset's objects", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--category", required=True)
    s.add_argument("--out", required=True, help="checkpoint file to write")
    s.add_argument("--steps", type=int, default=400)
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--held-out", type=int, default=None,
                   help="objects (last by name) kept out of training for evaluation; default 20%% from 5 objects up")
    s.add_argument("--threads", type=int, default=2,
                   help="torch threads (default 2: the same bits on any machine; another count may change them)")
    s.set_defaults(func=cmd_corr_train)
    s = csub.add_parser("eval", help="correspondence error against the ground truth, with baselines", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--ckpt", required=True)
    s.add_argument("--pairs", type=int, default=24)
    s.add_argument("--seed", type=int, default=1)
    s.set_defaults(func=cmd_corr_eval)
    s = sub.add_parser("augment", help="build (or rebuild incrementally) the augmented dataset of a recipe", parents=[common])
    s.add_argument("recipe")
    s.add_argument("--out", help="dataset location: a folder or a store URI (overrides the recipe's output)")
    s.add_argument("--runner", choices=("threads", "processes", "dask"), default="processes")
    s.add_argument("--workers", type=int, default=None, help="local workers (default: all cores)")
    s.add_argument("--dask-address", help="scheduler address for --runner dask (default: a local cluster)")
    _lease_options(s)
    s.set_defaults(func=cmd_augment)
    s = sub.add_parser("report", help="(re)make a dataset's data-quality report; exit 1 when a fail-level check fails", parents=[common])
    s.add_argument("dataset")
    s.add_argument("--recipe", help="take check thresholds and quality gates from this recipe "
                   "(default: those of the dataset's last report)")
    s.add_argument("--out", help="folder to write into (default: DATASET/reports)")
    s.add_argument("--no-pictures", action="store_true", help="numbers only (no keyframes, no gallery)")
    s.set_defaults(func=cmd_report)
    s = sub.add_parser("view", help="animation (.gif, .mp4) or interactive page (.html) of one sequence", parents=[common])
    s.add_argument("dataset")
    s.add_argument("sequence_id", help="any row: source, augmented or generated")
    s.add_argument("--out", required=True, help="file to write: .html, .gif or .mp4")
    s.add_argument("--fps", type=float, default=None, help="animation frame rate (default: 15 for GIF, the sequence's for MP4)")
    s.add_argument("--size", default="400x300", help="animation size WIDTHxHEIGHT (default 400x300)")
    s.add_argument("--smplh-dir", help="SMPL-H model files: draw the body's surface (the row's SMPL-H parameters, "
                   "or fitted to its joints) instead of the bones")
    s.set_defaults(func=cmd_view)
    s = sub.add_parser("retarget", help="retarget one source sequence onto a target object", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--sequence", required=True, help="source sequence id")
    s.add_argument("--target", required=True, help="target object id")
    s.add_argument("--out", required=True, help="result file: .parquet (one sequence row) or .npz")
    s.add_argument("--model", help="correspondence checkpoint of the source's category (default: train one)")
    s.add_argument("--target-model", help="checkpoint for the target's category when it differs")
    s.add_argument("--settings", help="YAML with 'retarget' and 'quality' mappings as in a recipe")
    s.set_defaults(func=cmd_retarget)
    s = sub.add_parser("train", help="train the diffusion-forcing model on a dataset (torchrun for several processes)", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--out", help="run folder: config.yaml, metrics.jsonl, checkpoint.pt (required unless --dry-run)")
    s.add_argument("--preset", choices=("tiny", "paper"), help="model and recipe (default tiny; with --resume, the run's)")
    s.add_argument("--config", help="YAML of overrides by section: seed, model, data, schedule, optim, loss, text, run")
    s.add_argument("--steps", type=int, help="stop after this many steps in all (default: the preset's optim.steps)")
    s.add_argument("--resume", action="store_true", help="continue the run in --out from its checkpoint")
    s.add_argument("--workers", type=int, help="DataLoader worker processes (default: the config's run.workers)")
    s.add_argument("--dry-run", action="store_true",
                   help="train nothing: parameters, FLOPs per window, a measured CPU step, the loader's windows/s "
                        "with 0, 2, 4 workers, and the GPU time of the configured run")
    s.set_defaults(func=cmd_train)
    s = sub.add_parser("sample", help="generate HOI samples from a trained run into a new dataset (kind generated)", parents=[common])
    s.add_argument("--ckpt", required=True, help="run folder (or its checkpoint.pt)")
    s.add_argument("--text", help="one prompt")
    s.add_argument("--prompts", help="a file of prompts, one per line")
    s.add_argument("--unconditional", action="store_true", help="no text (the text-dropped model)")
    s.add_argument("--object", help="an object id of the dataset, or a mesh file (default with --from-sequence: its object)")
    s.add_argument("--given", help="hold part of --from-sequence clean: object, human, first:K or last:K (frames)")
    s.add_argument("--from-sequence", help="the sequence id (in --dataset) that --given takes from")
    s.add_argument("--category", help="category of a mesh given by path (default 'unknown')")
    s.add_argument("--dataset", help="where object ids are looked up (default: the run's training dataset)")
    s.add_argument("--num", type=int, default=1, help="samples per prompt")
    s.add_argument("--out", required=True, help="new dataset folder")
    s.add_argument("--guidance", choices=("light", "cfg", "none"), default="light")
    s.add_argument("--preset", choices=("paper", "omomo", "behave", "interact"),
                   help="guidance settings (default: the paper's)")
    s.add_argument("--delta", type=int, help="δ, levels")
    s.add_argument("--text-weight", type=float, help="ω1")
    s.add_argument("--pace-weight", type=float, help="ω2")
    s.add_argument("--m1", help="modalities fed their cleaner pass-1 state, e.g. body,hand (m2: the rest)")
    s.add_argument("--steps", type=int, help="denoising steps (default: every level)")
    s.add_argument("--eta", type=float, default=0.0)
    s.add_argument("--frames", type=int, help="frames per sample (default: the run's window length)")
    s.add_argument("--seed", type=int, default=0)
    s.add_argument("--batch", type=int, default=64)
    s.add_argument("--weights", choices=("ema", "model"), default="ema")
    s.add_argument("--test-set", help="a dataset: sample for each of its --split source rows, with the row's "
                   "caption, object and length (the evaluation protocol; --num repeats)")
    s.add_argument("--split", default="test", help="with --test-set: the rows sampled for (default test)")
    s.add_argument("--limit", type=int, help="with --test-set: the first N rows only")
    s.add_argument("--fit-body", metavar="SMPLH_DIR",
                   help="fit SMPL-H (the model files in this folder) to each sample's joints; the rows carry the body")
    s.set_defaults(func=cmd_sample)
    ev = sub.add_parser("evaluator", help="the text-motion evaluator the distribution metrics use")
    esub = ev.add_subparsers(dest="evaluator_command", required=True)
    s = esub.add_parser("train", help="train an evaluator (symmetric InfoNCE) on a dataset's training rows", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--out", required=True, help="checkpoint file to write")
    s.add_argument("--preset", choices=("tiny", "paper"), help="size (default tiny)")
    s.add_argument("--steps", type=int, help="training steps (default: the preset's)")
    s.add_argument("--config", help="YAML of evaluator fields to override (split, kinds, lr, latent, ...)")
    s.set_defaults(func=cmd_evaluator_train)
    s = sub.add_parser("eval", help="samples folders against a ground truth: the paper's Table 1 (Markdown + JSON)", parents=[common])
    s.add_argument("--dataset", required=True, help="the ground-truth dataset")
    s.add_argument("--samples", required=True, nargs="+", help="samples folders (datasets), one table row each")
    s.add_argument("--evaluator", required=True, help="evaluator checkpoint (light-hoi evaluator train)")
    s.add_argument("--out", help="file prefix or folder for the .md and .json (default: FIRST_SAMPLES/eval)")
    s.add_argument("--split", default="test", help="ground-truth rows compared against (default test)")
    s.add_argument("--rprecision-batch", type=int, default=32, help="R-precision batch size (the paper: 256)")
    s.add_argument("--repeats", type=int, help="repeats to use (default: as many as the samples hold)")
    s.add_argument("--max-frames", type=int, help="cut every motion at this many frames (default: the evaluator's)")
    s.add_argument("--skating", choices=("paper", "public"), default="paper", help="foot-skating definition")
    s.add_argument("--penetration", choices=("paper", "public"), default="paper", help="penetration definition")
    s.add_argument("--seed", type=int, default=0)
    s.set_defaults(func=cmd_eval)
    s = sub.add_parser("ablate", help="the paper's comparisons from nothing: build, train, sample, evaluate", parents=[common])
    s.add_argument("recipe", help="ablation recipe (data_manifests/ablate-cpu.yaml)")
    s.add_argument("--out", help="folder (or store URI) for everything it makes (overrides the recipe's output)")
    s.add_argument("--work", help="local folder for the models and the evaluator when the output is a store "
                   "(overrides the recipe's work)")
    s.add_argument("--runner", choices=("threads", "processes", "dask"), default="processes",
                   help="the dataset build's task runner")
    s.add_argument("--workers", type=int, default=None, help="the build's local workers (default: all cores)")
    s.set_defaults(func=cmd_ablate)
    from flows import export

    export.register(sub, common)
    return p


def _lease_options(s) -> None:
    from pipeline.shards.lease import DEFAULT_TTL

    s.add_argument("--no-lease", action="store_true",
                   help="build without claiming the output (for stores with no exclusive create: make sure "
                        "no other build writes there)")
    s.add_argument("--lease-ttl", type=float, default=DEFAULT_TTL,
                   help=f"seconds a killed build's claim on the output lasts after its last heartbeat "
                        f"(default {DEFAULT_TTL:.0f})")


def main(argv: list[str] | None = None) -> int:
    from pipeline.report import ChecksFailed

    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ChecksFailed as exc:  # the build ran and its checks failed: exit 1, not a usage error
        print(f"FAILED: {exc}", file=sys.stderr)
        return 1
    except (ContractError, ValueError, KeyError) as exc:
        print(f"error: {exc.args[0] if isinstance(exc, KeyError) and exc.args else exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a clear line for known failure kinds, not a traceback
        from pipeline.shards.lease import BuildLocked
        from pipeline.sources.smplh import SmplhUnavailable

        if isinstance(exc, (BuildLocked, SmplhUnavailable, FileNotFoundError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        if isinstance(exc, OSError):  # the file system refused: no space, read-only, not a folder, permissions
            print(f"error: {_os_error(exc)}", file=sys.stderr)
            return 2
        raise


def _os_error(exc: OSError) -> str:
    """One line for a failed file operation: what the system said and where. pyarrow's errors
    carry no filename; their own first line names the path."""
    import re

    if exc.filename:
        return f"{os.strerror(exc.errno) if exc.errno else exc.strerror}: {exc.filename}"
    return re.sub(r"^\[Errno \d+\] ", "", str(exc).splitlines()[0] if str(exc) else type(exc).__name__)


if __name__ == "__main__":
    sys.exit(main())
