"""``light-hoi export``: a dataset in another trainer's layout (pipeline/export/)."""

from __future__ import annotations

from flows.console import Console


def cmd_export(args) -> int:
    from pipeline.export import Selection, export_dataset

    con = Console.of(args)
    selection = Selection(tuple(k.strip() for k in args.kinds.split(",") if k.strip()), args.split)
    con.say(f"export {args.dataset} ({args.format}) -> {args.out}")
    bar = None

    def progress(done: int, total: int) -> None:
        nonlocal bar
        bar = bar or con.progress(total, "rows", "row")
        bar.set(done)

    try:
        m = export_dataset(args.dataset, args.format, args.out, selection, smplh_dir=args.smplh_dir,
                           progress=progress)
    finally:
        if bar is not None:
            bar.close()
    rows = m["rows"]
    skipped = ", ".join(f"{n} {why}" for why, n in rows["skipped"].items()) or "none"
    con.say(f"done: {rows['exported']} rows exported ({skipped} passed over), {m['files']} files, "
            f"{m['bytes'] / 1e6:.1f} MB in {m['seconds']:.1f} s ({rows['exported'] / max(m['seconds'], 1e-9):.1f} rows/s)")
    for note in m.get("notes", []):
        con.say(f"  {note}")
    return 0


def register(sub, common) -> None:
    from pipeline.export import DEFAULT_KINDS, FORMATS, SPLIT_CHOICES

    s = sub.add_parser("export", help="write a dataset in another trainer's layout (LIGHT, HumanML3D, joints npz, "
                       "SMPL-H npz)", parents=[common])
    s.add_argument("dataset", help="the dataset: a folder or a store URI")
    s.add_argument("--format", required=True, help=f"one of {', '.join(FORMATS)}")
    s.add_argument("--out", required=True, help="a new (or empty) local folder; it appears whole when the export ends")
    s.add_argument("--kinds", default=",".join(DEFAULT_KINDS),
                   help=f"comma-separated row kinds to export (default {','.join(DEFAULT_KINDS)}); rejected rows never")
    s.add_argument("--split", default="all", choices=SPLIT_CHOICES, help="rows of one split, or all (default)")
    s.add_argument("--smplh-dir", help="folder of SMPL-H model files (format smplh: the body fit)")
    s.set_defaults(func=cmd_export)
