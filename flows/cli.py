"""The light-hoi command line: thin wiring over the library.

Each group of subcommands is a module of :mod:`flows.commands` that registers its options next to
its handlers."""

from __future__ import annotations

import argparse
import os
import sys

from flows.commands import build, correspondence, data, export, model
from schemas.errors import ContractError


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="light-hoi", description=__doc__.splitlines()[0])
    common = argparse.ArgumentParser(add_help=False)  # every subcommand: --quiet | --verbose
    g = common.add_mutually_exclusive_group()
    g.add_argument("--quiet", action="store_true", help="print nothing but errors")
    g.add_argument("--verbose", action="store_true",
                   help="every step's line (training steps, library stages) instead of progress bars")
    sub = p.add_subparsers(dest="command", required=True)
    for group in (data, correspondence, build, model, export):  # the order of `light-hoi --help`
        group.register(sub, common)
    return p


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
