"""The model's commands: ``train``, ``sample``, ``evaluator train``, ``eval``, ``ablate``."""

from __future__ import annotations

import os

from flows.commands import quiet_prefect, yaml_mapping
from flows.console import Console


def _inside(location: str, name: str) -> str:
    """``name`` inside the folder ``location`` (a local path or a store URI)."""
    from pipeline.sources.remote import child
    from schemas.recipe import is_uri

    return child(location, name) if is_uri(location) else os.path.join(location, name)


def cmd_train(args) -> int:
    from light_model.config import train_config
    from light_model.train import train

    con = Console.of(args)
    overrides = yaml_mapping(args.config, "--config", "sections (model, data, optim, ...)")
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
    result = train(args.dataset, args.out, config, resume=args.resume, steps=args.steps, say=con.say,
                   progress=con.bars, run={"workers": args.workers} if args.workers is not None else None)
    return 0 if result.signal is None else 128 + result.signal  # stopped early (checkpoint written): as the shell counts it


def cmd_sample(args) -> int:
    from dataclasses import replace

    from light_model.checkpoint import load_run
    from light_model.device import pick_device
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
    run = load_run(args.ckpt, args.weights, pick_device(args.device, "--device"))
    say = con.say
    if run.older:
        say(f"{run.path}: {run.older}")
    if args.test_set is not None:
        from light_model.generate import generate_for_dataset

        r = generate_for_dataset(run, args.test_set, args.out, sampler, split=args.split, num=args.num,
                                 max_frames=args.frames, seed=args.seed, batch=args.batch, limit=args.limit,
                                 fit_body=args.fit_body, skeleton_fit=args.skeleton_fit, say=say)
        say(f"wrote {r.samples} samples for the {args.split} rows of {args.test_set} to {r.location} in "
            f"{r.seconds:.1f} s (guidance {g.mode})" + _fitted_line(r))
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
                 fit_body=args.fit_body, skeleton_fit=args.skeleton_fit, say=say)
    say(f"wrote {r.samples} samples to {r.location} in {r.seconds:.1f} s "
        f"({r.evaluations} network evaluations per sample over the batches; guidance {g.mode})" + _fitted_line(r))
    return 0


def _fitted_line(r) -> str:
    return "" if r.skeleton_fit is None else f"; held to one skeleton at {r.skeleton_fit} (evaluate both side by side)"


def cmd_evaluator_train(args) -> int:
    from light_model.evaluate.evaluator import evaluator_config, train_evaluator

    con = Console.of(args)
    overrides = yaml_mapping(args.config, "--config", "evaluator fields")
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
    if ev.meta.get("older"):
        con.say(f"{args.evaluator}: {ev.meta['older']}")
    table = evaluate(args.dataset, args.samples, ev, config, say=con.say)
    md, js = write(table, args.out or _inside(args.samples[0], "eval"))
    con.say(markdown(table))
    con.say(f"wrote {md} and {js}")
    return 0


def cmd_ablate(args) -> int:
    con = Console.of(args)
    quiet_prefect()
    from flows.ablate import run_ablation

    r = run_ablation(args.recipe, args.out, say=con.say, runner=args.runner, workers=args.workers, work=args.work)
    con.say(r.markdown)
    con.say(f"wrote {r.path} in {r.seconds / 60:.1f} min")
    return 0


def register(sub, common) -> None:
    """Add this group's subcommands to ``sub`` (each with the ``common`` options)."""
    s = sub.add_parser("train", help="train the diffusion-forcing model on a dataset (torchrun for several processes)", parents=[common])
    s.add_argument("--dataset", required=True)
    s.add_argument("--out", help="run folder: config.yaml, metrics.jsonl, checkpoint.pt (required unless --dry-run)")
    s.add_argument("--preset",
                   help="model and recipe: tiny (learns in minutes on a CPU), cpu (the tiny model's plausible-sample "
                        "recipe, 23 minutes on 2 cores on the demo), paper (for GPUs); default tiny, with --resume the run's")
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
    s.add_argument("--device", default="auto",
                   help="where the network runs: auto (the GPU when torch sees one; default), cpu or cuda")
    s.add_argument("--test-set", help="a dataset: sample for each of its --split source rows, with the row's "
                   "caption, object and length (the evaluation protocol; --num repeats)")
    s.add_argument("--split", default="test", help="with --test-set: the rows sampled for (default test)")
    s.add_argument("--limit", type=int, help="with --test-set: the first N rows only")
    s.add_argument("--fit-body", metavar="SMPLH_DIR",
                   help="fit SMPL-H (the model files in this folder) to each sample's joints; the rows carry the body")
    s.add_argument("--skeleton-fit", metavar="OUT2",
                   help="also write the samples here with their joints held to one skeleton (the row's or source's "
                   "bone lengths, else each sample's median) by a least-squares fit; the raw samples stay at --out")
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
