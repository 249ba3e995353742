"""The fault matrix's SIGKILL row: an incremental build killed inside each stage in turn (sources,
models, retarget, write, report, commit), each attempt resuming the last. Until the commit the
committed dataset is the previous one, byte for byte and valid; a kill inside the commit leaves the
new lock with a stale info, which readers are warned about and validate names, and the next attempt
heals it; the end result has the bytes of an uninterrupted build."""

import json
import os
import shutil
import signal
import subprocess
import sys
from pathlib import Path

import yaml

from flows.augment import run_augment
from pipeline.shards.dataset import Dataset
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe

HERE = Path(__file__).resolve().parent
STAGES = ["sources", "models", "retarget", "write", "report", "commit"]
RECIPE = {"name": "kill", "output": "out", "seed": 0, "targets_per_sequence": 0,  # the committed build: sources
          "objects": [{"kind": "synthetic", "instances_per_category": 2, "categories": ["box", "bottle"]}],
          "sources": [{"kind": "synthetic", "num_sequences": 2}], "correspondence": {"steps": 3},
          "retarget": {"iterations": 4, "min_iterations": 2}, "shards": {"target_bytes": 1 << 20, "row_group_rows": 4}}
# the next build: a new sequence (sources), correspondence models to train, items to retarget
CHANGED = {**RECIPE, "sources": [{"kind": "synthetic", "num_sequences": 3}], "targets_per_sequence": 1}


def _files(out: Path) -> list:
    lock = Dataset.open(str(out)).lock
    return [(f.path, f.sha256) for f in lock.files] + sorted((e.id, e.content_hash) for e in lock.inputs)


def test_a_build_killed_in_each_stage_keeps_the_committed_dataset_then_completes(prefect_harness, tmp_path):
    from prefect.settings import PREFECT_API_URL

    path = tmp_path / "recipe.yaml"
    path.write_text(yaml.safe_dump(RECIPE))
    run_augment(Recipe.load(path, CATEGORIES), "threads", 1)
    out = tmp_path / "out"
    before = Dataset.open(str(out)).lock_sha256
    path.write_text(yaml.safe_dump(CHANGED))
    env = dict(os.environ, PREFECT_API_URL=PREFECT_API_URL.value())  # the harness's server
    proc = subprocess.Popen([sys.executable, str(HERE / "kill_stages.py"), str(path), *STAGES], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    # meanwhile, on the other core, the uninterrupted build of the changed recipe to compare with
    other = tmp_path / "uninterrupted"
    other.mkdir()
    (other / "recipe.yaml").write_text(yaml.safe_dump(CHANGED))
    try:
        run_augment(Recipe.load(other / "recipe.yaml", CATEGORIES), "threads", 1)
        stdout, stderr = proc.communicate(timeout=600)
    finally:
        if proc.poll() is None:  # with the attempt it forked (its own process group)
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()
    attempts = [json.loads(ln) for ln in stdout.splitlines() if ln.startswith("{")]
    assert [a["stage"] for a in attempts] == STAGES + ["none"], stdout + stderr[-3000:]
    for a in attempts[:-1]:
        assert a["end"] == f"signal {signal.SIGKILL}", a  # each attempt died where it was meant to
    for a in attempts[:STAGES.index("commit")]:
        assert a["lock"] == before and a["valid"] and not a["warnings"], a
    killed_in_commit = attempts[STAGES.index("commit")]
    assert killed_in_commit["lock"] != before, killed_in_commit
    # the new lock's files are all there (written before it); validate names the stale info
    assert any("stale" in w for w in killed_in_commit["warnings"]), killed_in_commit
    assert killed_in_commit["problems"] and all("stale" in p for p in killed_in_commit["problems"]), killed_in_commit
    last = attempts[-1]
    assert last["end"] == "exit 0" and last["valid"] and not last["warnings"], last
    assert _files(out) == _files(other / "out")
    shutil.rmtree(other)
