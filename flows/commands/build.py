"""The augmented build (``augment``, the Prefect flow) and one pair (``retarget``)."""

from __future__ import annotations

from flows.commands import lease_options, quiet_prefect, recipe_at, yaml_mapping
from flows.console import Console


def cmd_augment(args) -> int:
    from pipeline.augment import check_recipe

    con = Console.of(args)
    recipe = recipe_at(args.recipe, args.out)
    check_recipe(recipe)  # refuse a bad recipe before Prefect starts
    quiet_prefect()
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


def cmd_retarget(args) -> int:
    import time

    from pipeline.retarget import RetargetConfig, pair_item, retarget
    from pipeline.retarget.dataset import category_model, find, load_dataset, write_result
    from schemas.recipe import QualitySpec

    con = Console.of(args)
    settings = yaml_mapping(args.settings, "--settings", "'retarget' and 'quality' settings")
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


def register(sub, common) -> None:
    """Add this group's subcommands to ``sub`` (each with the ``common`` options)."""
    s = sub.add_parser("augment", help="build (or rebuild incrementally) the augmented dataset of a recipe", parents=[common])
    s.add_argument("recipe")
    s.add_argument("--out", help="dataset location: a folder or a store URI (overrides the recipe's output)")
    s.add_argument("--runner", choices=("threads", "processes", "dask"), default="processes")
    s.add_argument("--workers", type=int, default=None, help="local workers (default: all cores)")
    s.add_argument("--dask-address", help="scheduler address for --runner dask (default: a local cluster)")
    lease_options(s)
    s.set_defaults(func=cmd_augment)
    s = sub.add_parser("retarget", help="retarget one source sequence onto a target object", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--sequence", required=True, help="source sequence id")
    s.add_argument("--target", required=True, help="target object id")
    s.add_argument("--out", required=True, help="result file: .parquet (one sequence row) or .npz")
    s.add_argument("--model", help="correspondence checkpoint of the source's category (default: train one)")
    s.add_argument("--target-model", help="checkpoint for the target's category when it differs")
    s.add_argument("--settings", help="YAML with 'retarget' and 'quality' mappings as in a recipe")
    s.set_defaults(func=cmd_retarget)
