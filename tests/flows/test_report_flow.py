"""The build's data-quality report, fail-level checks stopping a commit, `light-hoi report` and
`light-hoi view`."""

import json
import os
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import write_augment_recipe, write_recipe
from flows.augment import run_augment
from flows.cli import main
from pipeline.augment import STAGING
from pipeline.report import ChecksFailed
from pipeline.shards.dataset import Dataset
from pipeline.synthetic.shapes import CATEGORIES
from pipeline.validate import validate
from schemas.recipe import Recipe

SECTIONS = ("checks", "overview", "quality", "distributions", "acceptance", "worst", "gallery", "changes",
            "integrity")
# a check no build passes: the mean Pene increase over the source is always above -1 m
IMPOSSIBLE = {"mean_penetration_increase": {"warn": -1.0, "fail": -1.0}}


def _copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst)
    return dst


def _shards(out: Path) -> set[str]:
    return {f"{d.name}/{p.name}" for d in (out / "sequences", out / "objects") for p in d.iterdir()}


def test_build_writes_a_self_contained_report(augmented_dataset):
    reports = augmented_dataset / "out" / "reports"
    html = (reports / "index.html").read_text()
    for sec in SECTIONS:
        assert f'<section id="{sec}">' in html
    # offline: nothing is fetched -- no remote or relative resources, pictures are data URIs
    assert not re.search(r'(src|href)="(?!data:|#)', html)
    assert "http://" not in html and "https://" not in html and "@import" not in html
    checks = json.loads((reports / "checks.json").read_text())
    names = [c["name"] for c in checks["checks"]]
    assert {"acceptance_rate", "mean_ch_f1", "implausible_rest_rate", "schema", "checksums", "values"} <= set(names)
    for c in checks["checks"]:
        assert c["status"] in ("pass", "warn", "fail", "skip") and "observed" in c and "fail" in c
    assert checks["committed"] is True and checks["status"] != "fail"
    s = json.loads((reports / "summary.json").read_text())
    ds = Dataset.open(str(augmented_dataset / "out"))
    assert s["lock_sha256"] == ds.info.lock_sha256
    assert s["counts"]["by_kind"] == {"augmented": 8, "source": 4}
    # the paper's table: source, augmented and accepted rows, per category and overall
    rows = {(r["category"], r["data"]) for r in s["quality"]}
    assert {("all", "source"), ("all", "augmented"), ("box", "augmented")} <= rows
    # one picture per distinct worst item, one per rejected row (at the frame that shows why) and one
    # thumbnail per object
    worst = {it["sequence_id"] for items in s["worst"].values() for it in items}
    rejected = s["rejected_items"]
    assert len(rejected) == s["counts"]["by_kind"]["augmented"] - sum(
        1 for r in ds.read("sequences").to_pylist() if r["provenance"]["kind"] == "augmented" and r["quality"]["accepted"])
    assert all(isinstance(it["frame"], int) for it in rejected)
    assert html.count("data:image/png;base64,") == len(worst) + len(rejected) + s["counts"]["objects"]
    for it in rejected:
        assert f'{it["sequence_id"]}@{it["frame"]}' in html and it["group"] in html
    assert s["changes"] is None  # a first build


def test_a_failing_check_leaves_the_previous_build_committed(augmented_dataset, prefect_harness, tmp_path):
    folder = _copy(augmented_dataset, tmp_path / "b")
    out = folder / "out"
    lock_before = (out / "lock.json").read_bytes()
    summary_before = (out / "reports" / "summary.json").read_bytes()
    shards_before = _shards(out)
    bigger = {"sources": [{"kind": "synthetic", "num_sequences": 5}]}
    recipe = Recipe.load(write_augment_recipe(folder, checks=IMPOSSIBLE, **bigger), CATEGORIES)
    with pytest.raises(ChecksFailed, match="mean_penetration_increase") as err:
        run_augment(recipe, "threads", 2)
    assert Path(err.value.folder) == out / "reports" / "failed-build"
    # not committed: the old lock, report and shards, still valid; the new build's report kept aside
    assert (out / "lock.json").read_bytes() == lock_before
    assert (out / "reports" / "summary.json").read_bytes() == summary_before
    assert _shards(out) == shards_before and validate(str(out)).ok
    failed = json.loads((out / "reports" / "failed-build" / "checks.json").read_text())
    assert failed["status"] == "fail" and failed["committed"] is False
    assert (out / "reports" / "failed-build" / "index.html").is_file()
    assert len(list((out / STAGING / "items").glob("*.parquet"))) == 2  # the new source's items

    # thresholds fixed: the staged items are reused, the build commits, the failed report goes
    recipe = Recipe.load(write_augment_recipe(folder, **bigger), CATEGORIES)
    r = run_augment(recipe, "threads", 2)
    assert (r["resumed"], r["computed"], r["reused"]) == (2, 0, 8)
    assert not (out / "reports" / "failed-build").exists()
    assert (out / "reports" / "previous" / "lock.json").read_bytes() == lock_before
    ch = json.loads((out / "reports" / "summary.json").read_text())["changes"]
    assert ch["comparable"] and (ch["items_reused"], ch["items_computed"], ch["items_removed"]) == (8, 2, 0)
    assert (ch["sources_added"], ch["sources_removed"]) == (1, 0)
    assert {m["metric"] for m in ch["metric_shifts"]} >= {"penetration", "ch_f1"}
    html = (out / "reports" / "index.html").read_text()
    assert "augmented items reused" in html


def test_a_build_whose_checks_fail_prints_one_line_and_no_traceback(augmented_dataset, prefect_harness, tmp_path):
    """Through the command line in its own process (the test harness keeps Prefect's log to itself),
    with none of the tests' Prefect settings, as a user runs it: Prefect's own temporary server in
    a Prefect home of its own. Exit 1, one line naming the failed check and the report's path,
    nothing from Prefect."""
    import subprocess
    import sys

    from prefect.settings import PREFECT_SERVER_DATABASE_CONNECTION_URL

    from conftest import ROOT, copy_sqlite

    folder = _copy(augmented_dataset, tmp_path / "c")
    recipe = write_augment_recipe(folder, checks=IMPOSSIBLE)
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_")}
    env["PREFECT_HOME"] = str(tmp_path / "prefect")
    # the home of a user who has run a build before: its database holds the harness's migrated
    # schema (a first run's migration costs 20-40 s and prints nothing with or without it)
    (tmp_path / "prefect").mkdir()
    copy_sqlite(PREFECT_SERVER_DATABASE_CONNECTION_URL.value().split(":///", 1)[1], tmp_path / "prefect" / "prefect.db")
    r = subprocess.run([sys.executable, "-m", "flows.cli", "augment", str(recipe), "--runner", "threads"],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert r.returncode == 1 and len(lines) == 1, r.stderr
    assert lines[0].startswith("FAILED: checks failed") and "mean_penetration_increase" in lines[0]
    assert str(folder / "out" / "reports" / "failed-build") in lines[0] and "Traceback" not in r.stdout


def test_report_command_regenerates_and_fails_on_a_failing_check(augmented_dataset, tmp_path, capsys):
    ds = str(augmented_dataset / "out")
    assert main(["report", ds, "--out", str(tmp_path / "r1")]) == 0
    built = json.loads((augmented_dataset / "out" / "reports" / "checks.json").read_text())
    again = json.loads((tmp_path / "r1" / "checks.json").read_text())
    assert again == built  # same dataset, same thresholds (taken from its last report), same checks
    out = capsys.readouterr().out
    assert again["status"] in ("pass", "warn") and f"report {again['status']}:" in out  # exit 0: no fail
    flagged = [c for c in again["checks"] if c["status"] != "pass"]
    assert (again["status"] == "warn") == any(c["status"] == "warn" for c in flagged)
    for c in flagged:  # every check that did not pass is printed with its status
        assert f"  {c['status']:<4} {c['name']}:" in out, c["name"]
    strict = tmp_path / "strict.yaml"
    raw = yaml.safe_load((augmented_dataset / "recipe.yaml").read_text())
    raw["objects"] = [{**o, "path": str(augmented_dataset / o["path"])} if "path" in o else o for o in raw["objects"]]
    strict.write_text(yaml.safe_dump({**raw, "checks": IMPOSSIBLE}))
    assert main(["report", ds, "--recipe", str(strict), "--out", str(tmp_path / "r2"), "--no-pictures"]) == 1
    out = capsys.readouterr().out
    assert "fail mean_penetration_increase" in out and "report fail" in out
    assert "data:image/png" not in (tmp_path / "r2" / "index.html").read_text()


def test_bad_check_thresholds_are_refused(tmp_path):
    from schemas.errors import RecipeError

    for checks, field in (({"acceptance": {"fail": 0.5}}, r"checks\.acceptance"),
                          ({"mean_ch_f1": {"warn": 0.8, "fail": 0.9}}, r"checks\.mean_ch_f1"),
                          ({"mean_floating": {"fail": 2}}, r"checks\.mean_floating\.fail")):
        with pytest.raises(RecipeError, match=field):
            Recipe.load(write_augment_recipe(tmp_path, checks=checks), CATEGORIES)
    r = Recipe.load(write_augment_recipe(tmp_path, checks={"acceptance_rate": {"fail": None}}), CATEGORIES)
    assert r.checks.get("acceptance_rate").fail is None and r.checks.get("acceptance_rate").warn == 0.9


def test_view_writes_html_gif_and_mp4(augmented_dataset, tmp_path, capsys):
    from PIL import Image

    ds = str(augmented_dataset / "out")
    lock = Dataset.open(ds).lock
    aug = next(e.sequence_id for e in lock.items if e.kind == "augmented")
    src = next(e.sequence_id for e in lock.items if e.kind == "source")
    assert main(["view", ds, aug, "--out", str(tmp_path / "a.html")]) == 0
    page = (tmp_path / "a.html").read_text()
    assert 'id="frame"' in page and 'id="play"' in page and aug in page and "https://" not in page
    assert main(["view", ds, src, "--out", str(tmp_path / "s.gif"), "--fps", "10", "--size", "160x120"]) == 0
    gif = Image.open(tmp_path / "s.gif")
    n = Dataset.open(ds).read("sequences", columns=["sequence_id", "num_frames"]).to_pylist()
    frames = {r["sequence_id"]: r["num_frames"] for r in n}[src]
    assert gif.size == (160, 120) and 2 <= gif.n_frames <= len(range(0, frames, 3))
    total = 0
    for k in range(gif.n_frames):  # Pillow merges repeated frames into longer ones: add the durations
        gif.seek(k)
        total += gif.info["duration"]
    assert total == 100 * len(range(0, frames, 3))  # 30 fps -> every 3rd frame at 10 fps
    assert main(["view", ds, aug, "--out", str(tmp_path / "a.mp4"), "--size", "160x120"]) == 0
    assert (tmp_path / "a.mp4").read_bytes()[4:8] == b"ftyp"
    capsys.readouterr()
    assert main(["view", ds, "seq-missing", "--out", str(tmp_path / "x.gif")]) == 2
    assert "sequence_id: no sequence 'seq-missing'" in capsys.readouterr().err
    assert main(["view", ds, aug, "--out", str(tmp_path / "x.avi")]) == 2
    assert not (tmp_path / "x.gif").exists() and not (tmp_path / "x.avi").exists()


def test_view_shows_a_generated_row(tiny_dataset, tmp_path):
    """Rows of kind "generated" (a model's samples written as a dataset) view like any other."""
    from dataclasses import replace

    from pipeline.ingest import write_dataset
    from pipeline.records import objects_from_table, records_from_table
    from pipeline.viewer import from_dataset, html_page

    ds = Dataset.open(str(tiny_dataset))
    rec = records_from_table(ds.read("sequences"))[0]
    gen = replace(rec, sequence_id="gen-0001", provenance=replace(rec.provenance, kind="generated"))
    recipe = Recipe.load(write_recipe(tmp_path / "r"), CATEGORIES)
    write_dataset(recipe, str(tmp_path / "gen"), [gen], objects_from_table(ds.read("objects")), [], [])
    seq = from_dataset(str(tmp_path / "gen"), "gen-0001")
    assert seq.caption[0].startswith("generated") and seq.num_frames == rec.num_frames
    np.testing.assert_allclose(seq.joints, rec.joints, atol=1e-6)
    assert "gen-0001" in html_page(seq)


def test_ingest_is_checked_too_and_a_failed_first_build_leaves_nothing_committed(tmp_path, capsys):
    (tmp_path / "meshes" / "box").mkdir(parents=True)
    (tmp_path / "meshes" / "box" / "broken.obj").write_text("v 0 0 nonsense\nf 1 2 9\n")
    path = write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 2, "seed": 0},
                                           {"kind": "mesh_folder", "path": "meshes"}],
                        sources=[{"kind": "synthetic", "num_sequences": 4, "seed": 0}],
                        checks={"rejected_inputs": {"warn": 0, "fail": 0}})
    assert main(["ingest", str(path)]) == 1
    err = capsys.readouterr().err
    assert "FAILED: checks failed, build not committed: rejected_inputs 1" in err
    out = tmp_path / "out"
    assert not (out / "lock.json").exists()
    assert not list((out / "sequences").glob("*.parquet")) and not list((out / "objects").glob("*.parquet"))
    failed = json.loads((out / "reports" / "failed-build" / "checks.json").read_text())
    assert [c["name"] for c in failed["checks"] if c["status"] == "fail"] == ["rejected_inputs"]
    # warn-level only: the same build commits, with its report
    path = write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 2, "seed": 0},
                                           {"kind": "mesh_folder", "path": "meshes"}],
                        sources=[{"kind": "synthetic", "num_sequences": 4, "seed": 0}])
    assert main(["ingest", str(path)]) == 0
    checks = json.loads((out / "reports" / "checks.json").read_text())
    assert checks["status"] == "warn" and checks["committed"]
    assert {c["name"]: c["status"] for c in checks["checks"]}["acceptance_rate"] == "skip"  # nothing augmented
    assert validate(str(out)).ok and not (out / "reports" / "failed-build").exists()
    assert not (out / STAGING).exists()


def test_the_report_is_attached_to_the_flow_run_as_artifacts(augmented_dataset, prefect_harness, tmp_path):
    """A rebuild here (everything reused; under xdist the shared build may have run on another
    worker's Prefect server) attaches its report to its flow run on this one."""
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    keys = ["data-quality-report", "data-quality-checks"]

    def artifacts():
        with get_client(sync_client=True) as client:
            return client.read_artifacts(artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=keys)))

    earlier = {a.id for a in artifacts()}  # other tests' builds on this server
    folder = _copy(augmented_dataset, tmp_path / "a")
    assert run_augment(Recipe.load(folder / "recipe.yaml", CATEGORIES), "threads", 1)["computed"] == 0
    arts = [a for a in artifacts() if a.id not in earlier]
    md = [a for a in arts if a.key == keys[0] and "# aug-report" in a.data]
    tables = [a for a in arts if a.key == keys[1]]
    assert len(md) == 1 and md[0].type == "markdown" and md[0].flow_run_id is not None
    assert "| mean_ch_f1 |" in md[0].data and "| all | accepted |" in md[0].data
    assert len(tables) == 1 and tables[0].type == "table" and tables[0].flow_run_id == md[0].flow_run_id
    rows = json.loads(tables[0].data) if isinstance(tables[0].data, str) else tables[0].data
    assert {"acceptance_rate", "checksums"} <= {r["name"] for r in rows}
