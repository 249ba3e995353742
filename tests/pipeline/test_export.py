"""light-hoi export: the HumanML3D features against known answers and their own inverse, the
joints-npz round trip through ingest, and the common rules (selection, whole output, bad input).
The LIGHT layout is read back in tests/pipeline/test_export_light.py."""

import json
import shutil

import numpy as np
import pytest

from pipeline.export import ExportError, Selection, export_dataset
from pipeline.export import humanml3d as h
from pipeline.records import records_from_table
from pipeline.rotation import rotation_about_y
from pipeline.shards.dataset import Dataset


def rest_pose() -> np.ndarray:
    """22 joints with every bone along its T2M rest direction (facing +z), pelvis 1 m up."""
    from pipeline.skeleton import PARENTS

    p = np.zeros((22, 3))
    p[0] = [0, 1, 0]
    for j in range(1, 22):
        p[j] = p[PARENTS[j]] + 0.1 * h.REST_DIRECTIONS[j]
    return p


def walk(T: int = 60, speed: float = 1.0, turn: float = 0.0) -> np.ndarray:
    """The rest pose walking at ``speed`` m/s along its facing direction, turning ``turn`` rad/s, 20 fps."""
    yaw = turn * np.arange(T) / h.FPS
    heading = rotation_about_y(yaw)
    step = np.einsum("tij,j->ti", heading, [0, 0, speed / h.FPS])
    root = np.cumsum(step, axis=0) - step[0]
    return np.einsum("tij,kj->tki", heading, rest_pose() - rest_pose()[0]) + root[:, None] + [0, 1, 0]


def canonical(joints):
    R, o = h.canonical_transform(joints)
    return (joints - o) @ R.T


def test_features_of_a_straight_walk_are_the_known_answers():
    f = h.features(canonical(walk(speed=1.2)))
    assert f.shape == (59, 263)
    np.testing.assert_allclose(f[:, h.ROOT_YAW], 0, atol=1e-12)
    np.testing.assert_allclose(f[:, h.ROOT_XZ], np.tile([0, 1.2 / 20], (59, 1)), atol=1e-12)
    np.testing.assert_allclose(f[:, h.ROOT_Y], 1.0 - rest_pose()[:, 1].min() + 0 * f[:, h.ROOT_Y], atol=1e-12)
    identity6 = np.tile([1, 0, 0, 0, 1, 0], (59, 21))
    np.testing.assert_allclose(f[:, h.ROT], identity6, atol=1e-9)  # every bone along its rest direction
    vel = f[:, h.VEL].reshape(59, 22, 3)
    np.testing.assert_allclose(vel, np.broadcast_to([0, 0, 1.2 / 20], vel.shape), atol=1e-12)
    assert (f[:, h.FOOT] == 0).all()  # 6 cm a frame: no foot rests
    still = h.features(canonical(walk(speed=0.0)))
    assert (still[:, h.FOOT] == 1).all()


def test_a_turning_walk_stores_half_the_heading_change():
    turn = 0.8  # rad/s, left (counter-clockwise seen from above)
    f = h.features(canonical(walk(T=300, speed=1.0, turn=turn)))
    inner = f[90:210, h.ROOT_YAW]  # beyond the facing smoothing's reach (4 sigma) of the ends
    np.testing.assert_allclose(inner, -turn / h.FPS / 2, rtol=1e-6)


def test_features_do_not_depend_on_where_the_motion_starts_or_faces():
    m = walk(T=50, speed=0.9, turn=0.5) + np.random.default_rng(0).normal(scale=0.01, size=(50, 22, 3))
    moved = m @ rotation_about_y(2.1).T + [3.0, 0.2, -1.5]
    np.testing.assert_allclose(h.features(canonical(moved)), h.features(canonical(m)), atol=1e-9)


def test_the_inverse_recovers_the_canonical_joints():
    m = walk(T=70, speed=1.1, turn=-0.6) + np.random.default_rng(1).normal(scale=0.02, size=(70, 22, 3))
    c = canonical(m)
    np.testing.assert_allclose(h.recover_joints(h.features(c)), c[:-1], atol=1e-9)
    with pytest.raises(ValueError, match=r"features: expected shape \(N, 263\)"):
        h.recover_joints(np.zeros((4, 262)))
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 22, 3\)"):
        h.features(np.zeros((5, 52, 3)))


def test_captions_in_humanml3d_form():
    line = h.caption_line("A person lifts the box-like crate #2, then sets it down.")
    caption, tokens, start, end = line.split("#")
    assert caption == "A person lifts the box-like crate 2, then sets it down." and (start, end) == ("0.0", "0.0")
    assert tokens.split() == [f"{w}/OTHER" for w in ["a", "person", "lifts", "the", "boxlike", "crate", "then", "sets", "it", "down"]]


def resampled(joints: np.ndarray, fps: float, to: float) -> np.ndarray:
    """Linear resampling written out (the test's own): frame i of the output at time i / to."""
    T = len(joints)
    t = np.arange(int(np.floor((T - 1) / fps * to + 1e-9)) + 1) / to * fps
    i0 = np.minimum(np.floor(t).astype(int), T - 1)
    i1 = np.minimum(i0 + 1, T - 1)
    w = (t - i0)[:, None, None]
    return joints[i0] * (1 - w) + joints[i1] * w


def rigid_fit(a: np.ndarray, b: np.ndarray):
    """Kabsch: R, o with b ~ (a - o) R^T... returned as (R, t) for b = a R^T + t."""
    ca, cb = a.mean(0), b.mean(0)
    U, _, Vt = np.linalg.svd((a - ca).T @ (b - cb))
    d = np.sign(np.linalg.det(Vt.T @ U.T))
    R = Vt.T @ np.diag([1, 1, d]) @ U.T
    return R, cb - ca @ R.T


def test_humanml3d_export_of_a_dataset(tiny_dataset, tmp_path):
    out = tmp_path / "h3d"
    m = export_dataset(str(tiny_dataset), "humanml3d", out)
    rows = records_from_table(Dataset.open(str(tiny_dataset)).read("sequences"))
    assert m["rows"] == {"exported": 12, "skipped": {}} and m["format"] == "humanml3d"
    assert m["dataset_lock_sha256"] == Dataset.open(str(tiny_dataset)).lock_sha256
    assert json.loads((out / "manifest.json").read_text()) == m
    for r in rows:
        joints = np.load(out / "new_joints" / f"{r.sequence_id}.npy")
        feats = np.load(out / "new_joint_vecs" / f"{r.sequence_id}.npy")
        assert feats.shape == (len(joints), 263) and feats.dtype == np.float32
        # the format's own inverse gives the exported joints back
        assert np.abs(h.recover_joints(feats) - joints).max() < 1e-3
        # the exported joints are the row's, at 20 fps, moved rigidly (a turn about y and a shift)
        src = resampled(r.joints[:, :22], r.fps, 20.0)[: len(joints)]
        R, t = rigid_fit(src.reshape(-1, 3), joints.reshape(-1, 3).astype(np.float64))
        assert np.abs(src @ R.T + t - joints).max() < 1e-3
        assert abs(R[1, 1] - 1) < 1e-6  # about y only
        assert np.abs(joints[0, 0, [0, 2]]).max() < 1e-5 and abs(joints[..., 1].min()) < 1e-5
        obj = np.load(out / "object_motion" / f"{r.sequence_id}_object.npy")
        assert obj.shape == (len(joints), 9)
        t_src = np.array([np.interp(np.arange(len(joints)) / 20 * r.fps, np.arange(r.num_frames), r.obj_t[:, k])
                          for k in range(3)]).T
        np.testing.assert_allclose(obj[:, 6:], t_src @ R.T + t, atol=1e-3)
        lines = (out / "texts" / f"{r.sequence_id}.txt").read_text().splitlines()
        assert [ln.split("#")[0] for ln in lines] == list(r.texts) and all(ln.count("#") == 3 for ln in lines)
    by_split = {s: sorted(r.sequence_id for r in rows if r.split == s) for s in {r.split for r in rows}}
    for s, ids in by_split.items():
        assert sorted((out / f"{s}.txt").read_text().split()) == ids
    train = np.concatenate([np.load(out / "new_joint_vecs" / f"{i}.npy") for i in by_split["train"]]).astype(np.float64)
    np.testing.assert_allclose(np.load(out / "Mean.npy"), train.mean(0), rtol=1e-4, atol=1e-6)
    std = np.load(out / "Std.npy")
    np.testing.assert_allclose(std[h.RIC], train[:, h.RIC].std(0).mean(), rtol=1e-4)
    assert len(np.unique(std[h.ROT])) == 1


def test_npz_round_trip_through_ingest(tiny_dataset, tmp_path):
    from pipeline.ingest import ingest
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    out = tmp_path / "npz"
    m = export_dataset(str(tiny_dataset), "npz", out)
    assert m["rows"]["exported"] == 12 and len(list((out / "sequences").glob("*.npz"))) == 12
    ingest(Recipe.load(out / "recipe.yaml", CATEGORIES).with_output(tmp_path / "again"))
    before = records_from_table(Dataset.open(str(tiny_dataset)).read("sequences"))
    after = records_from_table(Dataset.open(str(tmp_path / "again")).read("sequences"))
    assert len(after) == len(before)
    key = lambda r: (tuple(r.texts), round(float(r.joints[0, 0, 0]), 5))
    pairs = dict(zip(map(key, after), after, strict=True))
    for r in before:
        a = pairs[key(r)]
        np.testing.assert_allclose(a.joints, r.joints, atol=1e-6)
        np.testing.assert_allclose(a.obj_t, r.obj_t, atol=1e-6)
        np.testing.assert_allclose(a.obj_R, r.obj_R, atol=1e-6)
        np.testing.assert_allclose(a.hand_rot, r.hand_rot, atol=1e-6)
        assert a.object_category == r.object_category and a.texts == r.texts


def test_the_selection_and_what_it_passes_over(tiny_dataset, tmp_path):
    m = export_dataset(str(tiny_dataset), "npz", tmp_path / "a", Selection(("source",), "test"))
    rows = records_from_table(Dataset.open(str(tiny_dataset)).read("sequences"))
    tests = sum(r.split == "test" for r in rows)
    assert m["rows"] == {"exported": tests, "skipped": {"split train": 12 - tests}} and tests > 0
    m = export_dataset(str(tiny_dataset), "npz", tmp_path / "b", Selection(("augmented",)))
    assert m["rows"] == {"exported": 0, "skipped": {"kind source": 12}}
    for kinds, split, field in (((), "all", "--kinds"), (("made-up",), "all", "--kinds"), (("source",), "half", "--split")):
        with pytest.raises(ExportError, match=field):
            Selection(kinds, split)


def test_bad_requests_leave_everything_untouched(tiny_dataset, tmp_path, monkeypatch):
    with pytest.raises(ExportError, match="--format: must be one of"):
        export_dataset(str(tiny_dataset), "bvh", tmp_path / "x")
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "mine.txt").write_text("keep")
    with pytest.raises(ExportError, match="exists and is not an empty folder"):
        export_dataset(str(tiny_dataset), "npz", taken)
    assert [p.name for p in taken.iterdir()] == ["mine.txt"]
    newer = tmp_path / "newer"
    shutil.copytree(tiny_dataset, newer)
    lock = json.loads((newer / "lock.json").read_text())
    lock["format_version"] += 1
    (newer / "lock.json").write_text(json.dumps(lock))
    with pytest.raises(Exception, match="format version"):
        export_dataset(str(newer), "npz", tmp_path / "y")
    assert not (tmp_path / "y").exists() and not (tmp_path / "x").exists()
    # an export that fails half-way leaves no output and no staging folder
    from pipeline.export.npz import NpzWriter

    calls = []

    def failing(self, rec, tally):
        calls.append(rec.sequence_id)
        if len(calls) == 5:
            raise OSError(28, "No space left on device")
        return original(self, rec, tally)

    original = NpzWriter.add
    monkeypatch.setattr(NpzWriter, "add", failing)
    with pytest.raises(OSError):
        export_dataset(str(tiny_dataset), "npz", tmp_path / "half")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["newer", "taken"]


def test_a_killed_exports_staging_folder_is_cleared_by_the_next(tiny_dataset, tmp_path):
    import subprocess
    import sys

    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True, check=True)
    from pipeline.export.common import _HOST

    stale = tmp_path / f".out.partial-{_HOST}-{int(dead.stdout)}"
    elsewhere = tmp_path / f".out.partial-otherhost-{int(dead.stdout)}"  # another machine's: not ours to judge
    elsewhere.mkdir()
    (stale / "sequences").mkdir(parents=True)
    (stale / "sequences" / "half.npz").write_bytes(b"PK")
    export_dataset(str(tiny_dataset), "npz", tmp_path / "out")
    assert sorted(p.name for p in tmp_path.iterdir()) == [elsewhere.name, "out"]
    assert (tmp_path / "out" / "manifest.json").is_file()


def test_export_command(tiny_dataset, tmp_path, capsys):
    from flows.cli import main

    assert main(["export", str(tiny_dataset), "--format", "humanml3d", "--out", str(tmp_path / "o")]) == 0
    assert "12 rows exported" in capsys.readouterr().out
    assert main(["export", str(tiny_dataset), "--format", "humanml3d", "--out", str(tmp_path / "o")]) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert main(["export", str(tiny_dataset), "--format", "fbx", "--out", str(tmp_path / "p")]) == 2
    assert "--format: must be one of light, humanml3d, npz, smplh" in capsys.readouterr().err
    assert main(["export", str(tiny_dataset), "--format", "npz", "--kinds", "source,dreamt", "--out", str(tmp_path / "q")]) == 2
    assert "--kinds" in capsys.readouterr().err


@pytest.fixture(scope="module")
def mixed_dataset(tiny_dataset, tmp_path_factory):
    """The tiny dataset's rows as written by other stages: one augmented row the quality gate
    rejected, one generated row whose joints are not finite, one source row whose captions hold
    no words, the rest sources."""
    from dataclasses import replace

    from pipeline.shards.tables import write_tables
    from pipeline.records import Quality
    from pipeline.shards.dataset import commit
    from pipeline.shards.files import resolve
    from schemas.recipe import ShardSpec

    ds = Dataset.open(str(tiny_dataset))
    rows = records_from_table(ds.read("sequences"))
    from pipeline.records import objects_from_table

    objects = objects_from_table(ds.read("objects"))
    bad = rows[1].joints.copy()
    bad[3, 5] = np.nan
    rows[0] = replace(rows[0], provenance=replace(rows[0].provenance, kind="augmented"),
                      quality=Quality(dict(rows[0].quality.metrics), False, "body collision 0.03 > 0.02"))
    rows[1] = replace(rows[1], joints=bad, provenance=replace(rows[1].provenance, kind="generated"))
    rows[2] = replace(rows[2], texts=["#", "..."])  # no caption of words
    location = str(tmp_path_factory.mktemp("mixed") / "ds")
    lock, counts, stats = write_tables(location, "mixed", "0" * 16, ShardSpec(), rows, objects, [], [])
    commit(*resolve(location), lock, counts, stats)
    return location


def test_rejected_and_non_finite_rows_are_passed_over_and_counted(mixed_dataset, tmp_path):
    m = export_dataset(mixed_dataset, "humanml3d", tmp_path / "a", Selection(("source", "augmented", "generated")))
    assert m["rows"] == {"exported": 9, "skipped": {"motion not finite": 1, "no caption with words": 1,
                                                    "rejected by the quality gate": 1}}
    assert len(list((tmp_path / "a" / "new_joint_vecs").glob("*.npy"))) == 9
    m = export_dataset(mixed_dataset, "npz", tmp_path / "b")
    assert m["rows"] == {"exported": 10, "skipped": {"kind generated": 1, "rejected by the quality gate": 1}}
