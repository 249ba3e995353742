"""The command line's subcommands, one module per group, each registering its options next to its
handlers (``register(sub, common)``); what several groups share is here."""

from __future__ import annotations

import os


def recipe_at(path: str, out: str | None):
    """The recipe at ``path``, written to ``out`` instead of its own output when given."""
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    recipe = Recipe.load(path, CATEGORIES)
    return recipe.with_output(out) if out else recipe


def print_counts(con, title: str, counts: dict) -> None:
    """``title`` and one aligned line per (key, value) of ``counts`` to the console ``con``."""
    con.say(f"{title}:")
    for k, v in counts.items():
        con.say(f"  {k:<24} {v}")


def yaml_mapping(path: str | None, option: str, what: str) -> dict:
    """The mapping in YAML file ``path`` ({} when None); ValueError naming ``option`` otherwise."""
    import yaml

    if not path:
        return {}
    with open(path) as f:
        raw = yaml.safe_load(f) or {}
    if not isinstance(raw, dict):
        raise ValueError(f"{option}: {path} must hold a mapping of {what}")
    return raw


def quiet_prefect() -> None:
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


def lease_options(s) -> None:
    """The build lease's options (``--no-lease``, ``--lease-ttl``) on the subparser ``s``."""
    from pipeline.shards.lease import DEFAULT_TTL

    s.add_argument("--no-lease", action="store_true",
                   help="build without claiming the output (for stores with no exclusive create: make sure "
                        "no other build writes there)")
    s.add_argument("--lease-ttl", type=float, default=DEFAULT_TTL,
                   help=f"seconds a killed build's claim on the output lasts after its last heartbeat "
                        f"(default {DEFAULT_TTL:.0f})")
