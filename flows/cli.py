"""The ``light-hoi`` command line: thin wiring over the library."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from schemas.errors import ContractError


def _recipe(path: str, out: str | None):
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    recipe = Recipe.load(path, CATEGORIES)
    return recipe.with_output(out) if out else recipe


def cmd_ingest(args) -> int:
    from pipeline.ingest import ingest

    recipe = _recipe(args.recipe, args.out)
    print(f"ingest {recipe.name} -> {recipe.output}")
    report = ingest(recipe, progress=lambda msg: print(f"  {msg}", flush=True))
    for r in report.rejected:
        print(f"  rejected {r.origin}: {r.reason}")
    for r in report.repairs:
        print(f"  repaired {r}")
    c = report.info.counts
    print(f"done: {c['sequences']} sequences, {c['objects']} objects, {c['frames']} frames, "
          f"{len(report.rejected)} rejected, {c['bytes'] / 1e6:.1f} MB in {report.seconds:.1f} s")
    return 0


def _table(title: str, counts: dict) -> None:
    print(f"{title}:")
    for k, v in counts.items():
        print(f"  {k:<24} {v}")


def cmd_info(args) -> int:
    from pipeline.shards.dataset import Dataset

    ds = Dataset.open(args.dataset)
    for w in ds.warnings:
        print(f"warning: {w}")
    info = ds.info
    c = info.counts if info else {}
    print(f"dataset {args.dataset}  recipe {ds.lock.recipe_name}  code {ds.lock.code_version}")
    print(f"sequences {c.get('sequences')}  objects {c.get('objects')}  frames {c.get('frames')} "
          f"({c.get('hours')} h)  bytes {c.get('bytes')}  files {len(ds.lock.files)}")
    for key, title in (("by_category", "sequences by category"), ("by_source", "sequences by source"),
                       ("by_kind", "sequences by kind"), ("by_split", "sequences by split"),
                       ("objects_by_category", "objects by category")):
        _table(title, c.get(key, {}))
    if ds.lock.rejected_inputs:
        print(f"rejected inputs: {len(ds.lock.rejected_inputs)}")
        for r in ds.lock.rejected_inputs:
            print(f"  {r.origin}: {r.reason}")
    return 0


def cmd_validate(args) -> int:
    from pipeline.validate import validate

    result = validate(args.dataset)
    if result.ok:
        print(f"OK: {result.sequences} sequences, {result.objects} objects, {result.files_checked} files verified")
        return 0
    for p in result.problems:
        print(f"FAIL {p}")
    print(f"{len(result.problems)} problem(s) in {args.dataset}")
    return 1


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="light-hoi", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)
    s = sub.add_parser("ingest", help="build a dataset of source sequences and objects from a recipe")
    s.add_argument("recipe")
    s.add_argument("--out", help="dataset location (overrides the recipe's output)")
    s.set_defaults(func=cmd_ingest)
    s = sub.add_parser("info", help="counts of a dataset")
    s.add_argument("dataset")
    s.set_defaults(func=cmd_info)
    s = sub.add_parser("validate", help="check schema, checksums and values; non-zero exit on any problem")
    s.add_argument("dataset")
    s.set_defaults(func=cmd_validate)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args)
    except ContractError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:  # a clear line for known failure kinds, not a traceback
        from pipeline.shards.dataset import BuildLocked
        from pipeline.sources.smplh import SmplhUnavailable

        if isinstance(exc, (BuildLocked, SmplhUnavailable, FileNotFoundError)):
            print(f"error: {exc}", file=sys.stderr)
            return 2
        raise


if __name__ == "__main__":
    sys.exit(main())
