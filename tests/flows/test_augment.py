"""The augment flow: full build, incremental rebuilds (compared with from-scratch builds),
resume after SIGKILL, Dask, a second build refused, bad recipes refused before any work."""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from conftest import AUGMENT_RECIPE, write_augment_recipe, write_box
from flows.augment import run_augment
from pipeline.augment import STAGING
from pipeline.shards.dataset import Dataset
from pipeline.shards.lease import BuildLease, BuildLocked
from pipeline.synthetic.shapes import CATEGORIES
from schemas.errors import RecipeError
from schemas.recipe import Recipe

BASE = AUGMENT_RECIPE  # conftest: 3 synthetic boxes and bottles, a mesh library of one box (the crate)


def _recipe(folder: Path, **over) -> Recipe:
    return Recipe.load(write_augment_recipe(folder, **over), CATEGORIES)


def _build(recipe: Recipe, runner: str = "threads", workers: int = 2) -> dict:
    return run_augment(recipe, runner, workers)


def _files(out) -> list[tuple[str, str]]:
    """Every shard and model of the dataset with its sha256 (from the lock)."""
    lock = Dataset.open(str(out)).lock
    return [(f.path, f.sha256) for f in lock.files] + [(e.origin, e.content_hash) for e in lock.inputs
                                                       if e.kind == "model"]


def _items(out) -> dict:
    return {e.key: e for e in Dataset.open(str(out)).lock.items}


def _scratch(tmp_path: Path, name: str, **over) -> list[tuple[str, str]]:
    folder = tmp_path / name
    if (tmp_path / "main" / "meshes").exists():
        shutil.copytree(tmp_path / "main" / "meshes", folder / "meshes")
    r = _recipe(folder, **over)
    _build(r)
    return _files(r.output)


@pytest.fixture(scope="module")
def built(augmented_dataset, tmp_path_factory, prefect_harness):
    """The base recipe's build (conftest's augmented_dataset, built once for the run with threads
    and 2 workers) copied for this module, whose tests change it; the last item is the built files,
    kept from before any change."""
    tmp = tmp_path_factory.mktemp("aug")
    shutil.copytree(augmented_dataset, tmp / "main")
    recipe = Recipe.load(tmp / "main" / "recipe.yaml", CATEGORIES)
    r = json.loads((tmp / "main" / "build.json").read_text())
    return tmp, recipe, r, _files(recipe.output)


def test_full_build_writes_dataset_lock_and_report(built):
    tmp, recipe, r, _ = built
    ds = Dataset.open(str(recipe.output))
    c = r["counts"]
    assert c["by_kind"] == {"augmented": 8, "source": 4}
    assert c["augmented_accepted"] + c["augmented_rejected"] == 8 and r["computed"] == 8
    assert (recipe.output / "reports" / "summary.json").is_file()
    assert len([e for e in ds.lock.inputs if e.kind == "model"]) == 2
    assert not (recipe.output / STAGING).exists()  # staging is gone after the commit
    kinds = {e.kind for e in ds.lock.items}
    assert kinds == {"source", "augmented"}
    from pipeline.validate import validate

    assert validate(str(recipe.output)).ok


def test_incremental_rebuilds_equal_from_scratch_builds(built, tmp_path):
    tmp, recipe, first, _ = built
    out = recipe.output
    before = _items(out)

    # nothing changed: nothing recomputed or retrained, every item reused, not a file rewritten
    files = _files(out)
    r = _build(recipe)
    assert (r["computed"], r["models_trained"], r["removed"], r["resumed"]) == (0, 0, 0, 0)
    assert r["reused"] == len([e for e in before.values() if e.kind == "augmented"])
    assert _items(out) == before and _files(out) == files

    # one object mesh changed and one source sequence added, in one build: exactly that object's
    # items and the new sequence's computed, every other item reused. Compared with a from-scratch
    # build of both changes: a stale reused row or a wrong recomputed one shows here.
    crate = tmp / "main" / "meshes" / "box" / "crate.obj"
    crate_ids = {o.object_id for o in _objects(out) if o.name == "crate"}
    uses_crate = [k for k, e in before.items() if e.kind == "augmented" and e.object_id in crate_ids]
    assert uses_crate, "the test needs items that target the crate"
    write_box(crate, (0.5, 0.26, 0.36))
    recipe = _recipe(tmp / "main", sources=[{"kind": "synthetic", "num_sequences": 5}])
    r = _build(recipe)
    assert r["removed"] == len(uses_crate) and r["computed"] == len(uses_crate) + 2
    assert r["reused"] == 8 - len(uses_crate) and r["models_trained"] == 0
    assert _files(out) == _scratch(tmp, "scratch_seq", sources=[{"kind": "synthetic", "num_sequences": 5}])

    # a retargeting weight changed and an object removed, in one build: every other item
    # recomputed (none reused), the object's rows gone, models reused; compared with a
    # from-scratch build (every row left was computed in this step)
    crate_ids = {o.object_id for o in _objects(out) if o.name == "crate"}
    assert any(e.kind == "augmented" and e.object_id in crate_ids for e in _items(out).values())
    rt = {**BASE["retarget"], "weights": {"colli": 150.0}}
    recipe = _recipe(tmp / "main", sources=[{"kind": "synthetic", "num_sequences": 5}], retarget=rt)
    crate.unlink()
    r = _build(recipe)
    ds = Dataset.open(str(out))
    left = [e for e in ds.lock.items if e.kind == "augmented"]
    assert (r["computed"], r["reused"], r["models_trained"]) == (len(left), 0, 0), r
    assert not crate_ids & {e.object_id for e in ds.lock.items}
    assert not crate_ids & {o.object_id for o in _objects(out)}
    shutil.rmtree(tmp / "main" / "meshes")
    (tmp / "main" / "meshes" / "box").mkdir(parents=True)
    assert _files(out) == _scratch(tmp, "scratch_removed", sources=[{"kind": "synthetic", "num_sequences": 5}],
                                   retarget=rt)


def _objects(out):
    from pipeline.records import objects_from_table

    return objects_from_table(Dataset.open(str(out)).read("objects"))


def test_sigkill_half_way_then_resume_equals_an_uninterrupted_build(built, tmp_path):
    """The base recipe built in a child process killed after two items, then resumed here: the
    same bytes as the module's uninterrupted build of that recipe."""
    recipe = _recipe(tmp_path)
    from prefect.settings import PREFECT_API_URL

    env = dict(os.environ, PREFECT_API_URL=PREFECT_API_URL.value())  # the harness's server: nothing to orphan
    cmd = [sys.executable, "-m", "flows.cli", "augment", str(tmp_path / "recipe.yaml"), "--runner", "threads",
           "--workers", "1"]
    proc = subprocess.Popen(cmd, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            cwd=Path(__file__).resolve().parents[2])
    staged = recipe.output / STAGING / "items"
    deadline = time.time() + 240
    while time.time() < deadline and (not staged.is_dir() or len(list(staged.glob("*.parquet"))) < 2):
        if proc.poll() is not None:
            pytest.fail(f"the build ended before it could be killed: {proc.stdout.read().decode()[-2000:]}")
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    done = len(list(staged.glob("*.parquet")))
    assert 2 <= done < 8
    r = _build(recipe)
    assert r["resumed"] == done and r["computed"] == 8 - done
    assert _files(recipe.output) == built[3]


def test_the_dask_runner_is_a_local_cluster_of_single_threaded_processes_or_a_scheduler():
    """``--runner dask``: a local cluster of ``--workers`` processes of one thread each, or the
    scheduler at ``--dask-address`` (test_store builds on such a cluster, with workers started
    apart, and compares the bytes with the threads runner's)."""
    from flows.augment import task_runner

    local = task_runner("dask", 3)
    assert local.cluster_class is not None and local.cluster_kwargs["n_workers"] == 3
    assert local.cluster_kwargs["threads_per_worker"] == 1 and local.cluster_kwargs["processes"]
    assert task_runner("dask", 3, "tcp://10.0.0.1:8786").address == "tcp://10.0.0.1:8786"


def test_a_second_build_on_the_same_output_is_refused(built):
    _, recipe, _, _ = built
    with BuildLease(str(recipe.output)):
        with pytest.raises(BuildLocked, match="build"):
            _build(recipe)


@pytest.mark.parametrize("over, field", [
    ({"category_map": {"sofa": ["box"]}}, "category_map.sofa"),
    ({"category_map": {"box": ["box", "lamp"]}}, "category_map.box[1]"),
    ({"targets_per_sequence": -1}, "targets_per_sequence"),
    ({"sources": [{"kind": "joints_npz", "path": "nowhere"}]}, "sources[0].path"),
    ({"quality": {"min_ch_f1": 1.5}}, "quality.min_ch_f1"),
    ({"retarget": {"weights": {"con": -1}}}, "retarget.weights.con"),
    ({"correspondence": {"steps": 0}}, "correspondence.steps"),
])
def test_bad_recipes_are_refused_before_any_work(tmp_path, over, field):
    folder = tmp_path / "r"
    folder.mkdir()
    write_box(folder / "meshes" / "box" / "crate.obj", (0.4, 0.2, 0.3))
    (folder / "recipe.yaml").write_text(yaml.safe_dump({**BASE, **over}))
    with pytest.raises(RecipeError, match=field.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        recipe = Recipe.load(folder / "recipe.yaml", CATEGORIES)
        run_augment(recipe, "threads", 1)
    assert not (folder / "out").exists()


def test_items_reused_with_a_model_retrained_to_other_bytes_are_computed(tmp_path):
    """A deleted model is retrained; if its bytes differ from the previous build's, the items
    that used it are not reused (their rows came from the old model)."""
    import hashlib
    from types import SimpleNamespace

    from pipeline import augment as A
    from schemas.manifest import InputEntry

    out = str(tmp_path)
    Path(A.model_path(out, "m-same")).parent.mkdir(parents=True)
    Path(A.model_path(out, "m-same")).write_bytes(b"same")
    Path(A.model_path(out, "m-new")).write_bytes(b"retrained")
    previous = SimpleNamespace(lock=SimpleNamespace(inputs=[
        InputEntry("model", "m-same", hashlib.sha256(b"same").hexdigest()),
        InputEntry("model", "m-new", hashlib.sha256(b"old bytes").hexdigest())]))
    items = [A.Item(k, "s", "t", "box", sm, tm) for k, sm, tm in
             (("a", "m-same", "m-same"), ("b", "m-same", "m-new"), ("c", "m-other", "m-other"))]
    plan = A.BuildPlan(items, reuse=list(items), compute=[])
    moved = A.recompute_if_retrained_differs(out, plan, previous, ["m-same", "m-new"])
    assert [i.key for i in moved] == ["b"]
    assert [i.key for i in plan.reuse] == ["a", "c"] and [i.key for i in plan.compute] == ["b"]
    assert A.recompute_if_retrained_differs(out, plan, None, ["m-new"]) == []


def test_retarget_tasks_hold_one_frame_bucket_each_longest_first():
    from pipeline import augment as A
    from pipeline.retarget.optimise import padded_frames

    rng = np.random.default_rng(0)
    frames = rng.integers(60, 300, size=40)
    items = [A.Item(f"k{n:02d}", "s", "t", "box", "m", "m", int(f)) for n, f in zip(rng.permutation(40), frames, strict=True)]
    tasks = A.retarget_tasks(items, 4)
    assert sorted(i.key for t in tasks for i in t) == sorted(i.key for i in items)  # each item once
    assert all(1 <= len(t) <= 4 for t in tasks)
    buckets = [padded_frames(t[0].frames) for t in tasks]
    assert all(padded_frames(i.frames) == b for t, b in zip(tasks, buckets, strict=True) for i in t)
    assert buckets == sorted(buckets, reverse=True)
    for b in set(buckets):  # a bucket's items in key order, cut into as few tasks as fit
        run = [i for t, tb in zip(tasks, buckets, strict=True) if tb == b for i in t]
        assert [i.key for i in run] == sorted(i.key for i in run)
        assert buckets.count(b) == -(-len(run) // 4)
    assert A.retarget_tasks([], 4) == []
