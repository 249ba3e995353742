"""Building datasets from recipes: deterministic bytes, validation, bad inputs kept with their
reason, and an earlier dataset that survives an interrupted build."""

import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import trimesh

from conftest import ROOT, write_recipe, write_still_npz
from pipeline import ingest as ingest_mod
from pipeline.ingest import ingest
from pipeline.records import objects_from_table, sequence_arrays
from pipeline.shards.dataset import Dataset
from pipeline.shards.lease import BuildLease, BuildLocked
from pipeline.synthetic.shapes import CATEGORIES
from pipeline.validate import validate
from schemas.recipe import Recipe


def load(path, out=None):
    r = Recipe.load(path, CATEGORIES)
    return r.with_output(out) if out else r


def data_files(root: Path) -> dict[str, bytes]:
    return {p.relative_to(root).as_posix(): p.read_bytes() for p in sorted(root.rglob("*.parquet"))}


def test_two_ingests_give_byte_identical_shards(tiny_recipe_path, tiny_dataset, tmp_path):
    ingest(load(tiny_recipe_path, tmp_path / "again"))
    a, b = data_files(tiny_dataset), data_files(tmp_path / "again")
    assert a.keys() == b.keys() and a == b
    assert (tiny_dataset / "lock.json").read_text() == (tmp_path / "again" / "lock.json").read_text()


def test_the_source_rows_do_not_depend_on_the_mapper(tmp_path):
    """The jobs of the sources stage spread as the flow spreads them (contiguous parts, here run
    last part first, each job and result through pickle as across a process boundary): the same
    objects, rows, rejections and repairs, in the same order, as in this process -- with a mesh
    library that has a bad mesh and a repaired one beside the synthetic objects and sequences."""
    import pickle

    from pipeline.augment import partition
    from pipeline.records import objects_table, sequences_table

    lib = tmp_path / "meshes" / "box"
    lib.mkdir(parents=True)
    trimesh.creation.box(extents=[0.3, 0.2, 0.4]).export(lib / "good.obj")
    (lib / "garbage.ply").write_bytes(b"ply\nthis is not a mesh\x00\x01")
    holed = trimesh.creation.box(extents=[0.4, 0.3, 0.2])
    trimesh.Trimesh(holed.vertices, holed.faces[1:], process=False).export(lib / "holed.obj")  # a missing face
    recipe = load(write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 1,
                                                   "categories": ["box", "mug"]},
                                                  {"kind": "mesh_folder", "path": "meshes"}],
                               sources=[{"kind": "synthetic", "num_sequences": 5, "seed": 0}]))
    calls = []

    def spread(fn, jobs):
        parts = partition(jobs, 3)
        calls.append((fn.__name__, [len(p) for p in parts]))
        done = {i: pickle.loads(pickle.dumps(ingest_mod.run_jobs(fn, pickle.loads(pickle.dumps(p)))))
                for i, p in reversed(list(enumerate(parts)))}
        return [r for i in range(len(parts)) for r in done[i]]

    runs = {}
    for name, mapper in (("here", ingest_mod.run_jobs), ("spread", spread)):
        rejected, repairs = [], []
        lib_, records, inputs = ingest_mod.source_records(recipe, rejected, repairs, None, mapper=mapper)
        runs[name] = (objects_table(list(lib_.objects.values())), sequences_table(records), inputs, rejected, repairs)
    assert [c[0] for c in calls] == ["synthetic_object", "read_object", "_synthetic_job", "source_record"]
    here, spread_ = runs["here"], runs["spread"]
    assert here[0].equals(spread_[0]) and here[1].equals(spread_[1])
    assert here[2:] == spread_[2:]
    assert [Path(r.origin).name for r in here[3]] == ["garbage.ply"] and here[4]  # refused; repaired
    assert here[1].num_rows == 5 and len(here[0]) == 4


def test_tiny_dataset_validates_and_reads_back(tiny_dataset):
    res = validate(str(tiny_dataset))
    assert res.ok, res.problems
    ds = Dataset.open(tiny_dataset)
    assert ds.info.counts["sequences"] == 12 and ds.info.counts["objects"] == 12
    assert not ds.warnings
    seq = ds.read("sequences")
    assert set(seq.column("split").to_pylist()) <= {"train", "test"}
    rows = sequence_arrays(seq.select(["joints", "obj_rot6d", "obj_trans"]))
    objs = {o.object_id: o for o in objects_from_table(ds.read("objects"))}
    assert set(seq.column("object_id").to_pylist()) <= set(objs)
    assert all(r["joints"].shape[1:] == (52, 3) for r in rows)
    kinds = {p["kind"] for p in seq.column("provenance").to_pylist()}
    assert kinds == {"source"}
    q = seq.column("quality").to_pylist()
    assert all(x["accepted"] and x["penetration"] is not None and x["penetration"] < 0.01 for x in q)
    # objects carry parametric coordinates and a full SDF grid
    o = next(iter(objs.values()))
    assert o.surface_params.shape == (4096, 4) and o.sdf_grid.shape == (32, 32, 32)
    stats = ds.stats.features["joints"]
    assert stats.count == ds.info.counts["frames"] and len(stats.mean) == 156


def test_validate_names_a_flipped_byte_and_a_truncation(tiny_dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    shard = sorted((copy / "sequences").glob("*.parquet"))[0]
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0x01
    shard.write_bytes(bytes(data))
    res = validate(str(copy))
    assert not res.ok and any(shard.name in p and "corrupt" in p for p in res.problems)
    shard.write_bytes(bytes(data[:-100]))
    res = validate(str(copy))
    assert any(shard.name in p and "truncated" in p for p in res.problems)


def test_value_checks_find_nan_stretched_bones_and_bad_rotations(tiny_dataset):
    import pyarrow as pa

    from pipeline.validate import _check_sequences

    ds = Dataset.open(tiny_dataset)
    t = ds.read("sequences")
    objects = set(ds.read("objects", columns=["object_id"]).column("object_id").to_pylist())
    clean: list[str] = []
    _check_sequences("s.parquet", t, objects, clean)
    assert clean == []

    def with_values(name, width, edit):
        col = t.column(name).combine_chunks()
        flat = col.values.values.to_numpy(zero_copy_only=False).copy()
        edit(flat)
        new = pa.ListArray.from_arrays(col.offsets, pa.FixedSizeListArray.from_arrays(pa.array(flat), width))
        return t.set_column(t.column_names.index(name), name, new.cast(t.schema.field(name).type))

    def stretch(flat):
        flat[5 * 156 + 3 * 4 + 1] += 0.05  # row 0, frame 5: the left knee moves 5 cm
        flat[9 * 156] = np.nan  # row 0, frame 9

    out: list[str] = []
    _check_sequences("s.parquet", with_values("joints", 156, stretch), objects, out)
    assert any("joints contains NaN" in p for p in out)
    out = []
    _check_sequences("s.parquet", with_values("joints", 156, lambda f: f.__setitem__(5 * 156 + 13, f[5 * 156 + 13] + 0.05)),
                     objects, out)
    assert any("bone lengths vary by" in p for p in out), out
    out = []
    _check_sequences("s.parquet", with_values("obj_rot6d", 6, lambda f: f.__setitem__(slice(0, 6), 2.0)), objects, out)
    assert any("not orthonormal" in p for p in out)
    out = []
    _check_sequences("s.parquet", t, set(), out)
    assert any("not in the objects table" in p for p in out)


def test_mixed_good_and_broken_meshes(tmp_path):
    lib = tmp_path / "meshes"
    (lib / "box").mkdir(parents=True)
    (lib / "bottle").mkdir()
    trimesh.creation.box(extents=[0.3, 0.2, 0.4]).export(lib / "box" / "good_box.obj")
    trimesh.creation.cylinder(radius=0.04, height=0.25).export(lib / "bottle" / "good_bottle.stl")
    (lib / "box" / "empty.obj").write_text("# nothing here\n")
    (lib / "box" / "garbage.ply").write_bytes(b"ply\nthis is not a mesh\x00\x01")
    trimesh.creation.box(extents=[300, 200, 400]).export(lib / "box" / "in_millimetres.obj")
    nan = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    v = nan.vertices.copy()
    v[0, 0] = np.nan
    (lib / "box" / "nan.ply").write_bytes(trimesh.Trimesh(v, nan.faces, process=False).export(file_type="ply"))
    sheet = [[0, 0, 0], [0.3, 0, 0], [0.3, 0, 0.3], [0, 0, 0.3], [0.15, 0, 0.15]]  # flat: no volume to wrap
    trimesh.Trimesh(sheet, [[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]).export(lib / "box" / "flat_sheet.obj")
    # one sequence on the good box, in the npz interchange format
    seqs = tmp_path / "seqs"
    seqs.mkdir()
    write_still_npz(seqs / "s.npz", "../meshes/box/good_box.obj", 40)
    np.savez(seqs / "broken.npz", joints=np.zeros((3, 10, 3)))
    recipe = write_recipe(tmp_path, objects=[{"kind": "mesh_folder", "path": "meshes"}],
                          sources=[{"kind": "joints_npz", "path": "seqs"}])
    report = ingest(load(recipe))
    rejected = {Path(r.origin).name: r.reason for r in report.rejected}
    assert set(rejected) == {"empty.obj", "garbage.ply", "in_millimetres.obj", "nan.ply", "flat_sheet.obj", "broken.npz"}
    assert "implausible size" in rejected["in_millimetres.obj"] and "non-finite" in rejected["nan.ply"]
    assert "flat sheet" in rejected["flat_sheet.obj"] and "missing key" in rejected["broken.npz"]
    ds = Dataset.open(report.location)
    names = sorted(ds.read("objects", columns=["name"]).column("name").to_pylist())
    assert names == ["good_bottle", "good_box"]
    assert ds.info.counts["sequences"] == 1 and ds.info.counts["rejected_inputs"] == 6
    assert validate(report.location).ok
    assert len(ds.lock.rejected_inputs) == 6


def test_interrupted_build_leaves_the_earlier_dataset(tiny_dataset, tiny_recipe_path, tmp_path, monkeypatch):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    before = (copy / "lock.json").read_text()
    bigger = write_recipe(tmp_path / "r2", sources=[{"kind": "synthetic", "num_sequences": 14, "seed": 0}])

    def die(*a, **k):
        raise KeyboardInterrupt("killed before the commit")

    monkeypatch.setattr(ingest_mod, "commit", die)
    with pytest.raises(KeyboardInterrupt):
        ingest(load(bigger, copy))
    assert (copy / "lock.json").read_text() == before
    assert validate(str(copy)).ok
    assert not (copy / ".build.lock").exists()


@pytest.mark.slow
def test_sigkilled_build_leaves_a_readable_dataset(tiny_dataset, tmp_path):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    # new objects and many small shards: the build spends a while writing files before its commit
    # (30 files in about a second here, against a poll every 20 ms)
    bigger = write_recipe(tmp_path / "r2", sources=[{"kind": "synthetic", "num_sequences": 12, "seed": 0}],
                          objects=[{"kind": "synthetic", "instances_per_category": 3, "seed": 0}],
                          shards={"target_bytes": 16384, "row_group_rows": 1})
    old_files = set(data_files(copy))
    before = (copy / "lock.json").read_text()
    proc = subprocess.Popen([sys.executable, "-m", "flows.cli", "ingest", str(bigger), "--out", str(copy)],
                            cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.time() + 120
    # kill it half-way: once it has written a data file of the new build, before its commit
    seen = False
    while time.time() < deadline and proc.poll() is None:
        if set(data_files(copy)) - old_files:
            seen = True
            break
        time.sleep(0.02)
    assert seen, "the build never wrote a shard of its own (it died or hung before writing)"
    assert proc.poll() is None, "the build ended before it could be killed"
    os.kill(proc.pid, signal.SIGKILL)
    assert proc.wait() == -signal.SIGKILL
    assert (copy / "lock.json").read_text() == before, "the build committed before it could be killed"
    res = validate(str(copy))
    assert res.ok, res.problems
    # the stale claim of the killed build does not block the next one
    with BuildLease(copy):
        pass


def test_second_build_on_the_same_output_is_refused(tiny_recipe_path, tmp_path):
    out = tmp_path / "busy"
    with BuildLease(out):
        with pytest.raises(BuildLocked, match="another build"):
            ingest(load(tiny_recipe_path, out))


def test_targets_keep_to_the_recipes_size_range(tmp_path):
    """plan_items pairs a source only with targets whose size (bounding-box diagonal) over the
    source object's is within the recipe's size_ratio: no two-hand box lift put on a tiny cube."""
    import dataclasses

    from pipeline.augment import ModelPlan, SourceRow, object_size, plan_items, settings_of
    from pipeline.objects import prepare_object

    boxes = {}
    for edge in (0.45, 0.5, 0.3, 0.04, 1.2):  # metres
        b = trimesh.creation.box(extents=[edge] * 3)
        o = prepare_object(b.vertices, b.faces, name=f"cube{edge}", category="box", source="t", licence="t",
                           num_samples=256, sdf_resolution=8)
        boxes[o.object_id] = o
    src = next(o for o in boxes.values() if o.name == "cube0.45")
    rec = SourceRow("s", "train", 4, src.object_id, "box", accepted=True, has_contact=True)
    recipe = write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 1}],
                          sources=[{"kind": "synthetic", "num_sequences": 1}])
    recipe = dataclasses.replace(load(recipe), targets_per_sequence=10)
    models = {"box": ModelPlan("box", "m", tuple(boxes))}
    names = lambda r: sorted(boxes[i.target_id].name for i in plan_items(r, settings_of(r), [rec], boxes, models))  # noqa: E731
    assert names(recipe) == ["cube0.3", "cube0.5"]  # 0.04 / 0.45 and 1.2 / 0.45 are out of 0.5-2x
    wide = dataclasses.replace(recipe, size_ratio={"default": (0.5, 2.0), "box": (0.05, 3.0)})
    assert names(wide) == ["cube0.04", "cube0.3", "cube0.5", "cube1.2"]
    assert object_size(src) == pytest.approx(0.45 * 3 ** 0.5)
