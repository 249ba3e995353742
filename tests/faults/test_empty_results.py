"""The fault matrix's first rows (issue: fault and bad-input matrix): degenerate builds that are
legitimate end with a committed, valid dataset whose report says so — never a traceback. One table
of cases; each runs every dataset command on the build's output and asserts its exit code."""

import json

import numpy as np
import pytest
import yaml

from flows.cli import main


def _every_source_rejected(folder):
    """Targets of the category exist, but the one source sequence's object mesh is degenerate
    (rejected at ingest): no items, and correspondence models planned but never needed (this
    crashed the build in write-shards with FileNotFoundError for an untrained model)."""
    seqs = folder / "seqs"
    seqs.mkdir(parents=True)
    (seqs / "bad.obj").write_text("v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n")  # zero area
    T = 10
    np.savez(seqs / "s1.npz", joints=np.zeros((T, 52, 3)) + [0, 1, 0], obj_rot=np.tile(np.eye(3), (T, 1, 1)),
             obj_trans=np.zeros((T, 3)), fps=30.0, up_axis="y", object="bad.obj", object_category="box",
             texts=np.array(["a person lifts a box"]))
    return {"objects": [{"kind": "synthetic", "instances_per_category": 3, "categories": ["box", "bottle"]}],
            "sources": [{"kind": "joints_npz", "path": "seqs"}]}


# case: (recipe parts, expected counts, checks expected to read "skip")
CASES = {
    "every source rejected, targets present": (_every_source_rejected, {"sequences": 0, "objects": 6},
                                               ("acceptance_rate", "mean_ch_f1", "mean_penetration")),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_a_degenerate_build_commits_a_valid_dataset_that_says_so(case, prefect_harness, tmp_path, capsys):
    make, counts, skipped = CASES[case]
    raw = {"name": "fault", "output": "out", "seed": 0, "targets_per_sequence": 2, "correspondence": {"steps": 5},
           "retarget": {"iterations": 10, "min_iterations": 5}, **make(tmp_path)}
    recipe = tmp_path / "recipe.yaml"
    recipe.write_text(yaml.safe_dump(raw))
    out = str(tmp_path / "out")
    assert main(["augment", str(recipe), "--runner", "threads", "--workers", "1"]) == 0
    said = capsys.readouterr()
    assert "Traceback" not in said.out + said.err
    for command in (["validate", out], ["info", out], ["report", out, "--no-pictures"]):
        assert main(command) == 0, command
    printed = capsys.readouterr().out
    assert f"sequences {counts['sequences']}  objects {counts['objects']}" in printed
    checks = {c["name"]: c["status"] for c in json.loads((tmp_path / "out" / "reports" / "checks.json").read_text())["checks"]}
    assert all(checks[name] == "skip" for name in skipped), checks
    assert checks["rejected_inputs"] == "warn"  # the rejected source is reported, not dropped
