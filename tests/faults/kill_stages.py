"""SIGKILL inside each stage of an augment build, then the next attempt (test_kill.py runs it).

    python tests/faults/kill_stages.py RECIPE STAGE [STAGE ...]

The modules are imported once; each attempt is a fork of this process (before any Prefect client
or thread exists) in which one stage's step is wrapped to kill the process right after it, so the
kill lands inside that stage, not at a time that depends on the machine's speed. After every
attempt the parent prints one JSON line: the stage, how the child ended, the committed lock's
sha256, whether ``validate`` passes and what the dataset warns. A last attempt runs unharmed.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from flows.augment import run_augment  # noqa: E402
from pipeline import augment as A  # noqa: E402
from pipeline import report as R  # noqa: E402
from pipeline.shards import dataset as D  # noqa: E402
from pipeline.synthetic.shapes import CATEGORIES  # noqa: E402
from pipeline.validate import validate  # noqa: E402
from schemas.recipe import Recipe  # noqa: E402


def _die() -> None:
    os.kill(os.getpid(), signal.SIGKILL)


def _kill_after(module, name: str, calls: int = 1, when=lambda *a, **k: True) -> None:
    """``module.name`` wrapped: the ``calls``-th call that ``when`` accepts returns, then the process dies."""
    original, seen = getattr(module, name), [0]

    def wrapped(*args, **kwargs):
        result = original(*args, **kwargs)
        if when(*args, **kwargs):
            seen[0] += 1
            if seen[0] >= calls:
                _die()
        return result

    setattr(module, name, wrapped)


# the step after which each stage is killed: its work done, its result not yet passed on
STAGES = {
    "sources": lambda: _kill_after(A, "_write_part"),  # a part of the rows staged, the stage not complete
    "models": lambda: _kill_after(A, "train_canonicaliser"),  # trained, not saved
    "retarget": lambda: _kill_after(A, "retarget", calls=2),  # one item staged, the second computed
    "write": lambda: _kill_after(A, "write_build"),  # every shard written, nothing committed
    "report": lambda: _kill_after(R, "stage_report"),  # the report staged, the commit not begun
    # inside the commit: the new lock written, info and stats not yet
    "commit": lambda: _kill_after(D, "atomic_write", when=lambda fs, path, data: path.endswith(D.LOCK_FILE)),
}


def _state(out: Path) -> dict:
    lock = out / "lock.json"
    state = {"lock": hashlib.sha256(lock.read_bytes()).hexdigest() if lock.is_file() else None}
    if state["lock"]:
        result = validate(str(out))
        state["valid"], state["problems"] = result.ok, result.problems
        state["warnings"] = D.Dataset.open(str(out)).warnings
    return state


def main() -> None:
    recipe = Recipe.load(sys.argv[1], CATEGORIES)
    for stage in sys.argv[2:] + ["none"]:
        pid = os.fork()
        if pid == 0:
            if stage != "none":
                STAGES[stage]()
            try:
                run_augment(recipe, "threads", 1)
            except BaseException:  # noqa: BLE001 -- reported by the exit code
                os._exit(3)
            os._exit(0)
        _, status = os.waitpid(pid, 0)
        end = f"signal {os.WTERMSIG(status)}" if os.WIFSIGNALED(status) else f"exit {os.WEXITSTATUS(status)}"
        print(json.dumps({"stage": stage, "end": end, **_state(recipe.output)}), flush=True)


if __name__ == "__main__":
    main()
