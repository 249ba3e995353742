"""Dataset commands: ``ingest``, ``info``, ``validate``, ``report``, ``view``."""

from __future__ import annotations

from flows.commands import lease_options, print_counts, recipe_at
from flows.console import Console


def cmd_ingest(args) -> int:
    from pipeline.ingest import ingest

    con = Console.of(args)
    recipe = recipe_at(args.recipe, args.out)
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
        print_counts(con, title, c.get(key, {}))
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


def cmd_report(args) -> int:
    from dataclasses import asdict

    from pipeline.report import report_dataset

    con = Console.of(args)
    spec = gate = None
    if args.recipe:
        recipe = recipe_at(args.recipe, None)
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


def register(sub, common) -> None:
    """Add this group's subcommands to ``sub`` (each with the ``common`` options)."""
    s = sub.add_parser("ingest", help="build a dataset of source sequences and objects from a recipe", parents=[common])
    s.add_argument("recipe")
    s.add_argument("--out", help="dataset location: a folder or a store URI (overrides the recipe's output)")
    lease_options(s)
    s.set_defaults(func=cmd_ingest)
    s = sub.add_parser("info", help="counts of a dataset", parents=[common])
    s.add_argument("dataset")
    s.set_defaults(func=cmd_info)
    s = sub.add_parser("validate", help="check schema, checksums and values; non-zero exit on any problem", parents=[common])
    s.add_argument("dataset")
    s.set_defaults(func=cmd_validate)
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
