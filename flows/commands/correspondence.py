"""``correspondence train`` and ``correspondence eval``: the per-category canonicaliser."""

from __future__ import annotations

from flows.console import Console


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
    if ck.older:
        con.say(f"{args.ckpt}: {ck.older}")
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


def register(sub, common) -> None:
    """Add this group's subcommands to ``sub`` (each with the ``common`` options)."""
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
