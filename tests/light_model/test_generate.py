"""`light-hoi sample`: samples of a trained run written as a dataset that validate, info, the
report and the viewer read unchanged; a sample re-made alone from its recorded seed; a mesh given by
path; and bad input, each one line and nothing written."""

import json

import numpy as np
import pytest
import torch
import trimesh

from conftest import train_tiny_run
from flows.cli import main
from pipeline.records import records_from_table
from pipeline.shards.dataset import Dataset
from pipeline.validate import validate

STEPS = "4"


@pytest.fixture(scope="module")
def run(tiny_dataset, tmp_path_factory):
    return train_tiny_run(tiny_dataset, tmp_path_factory.mktemp("run") / "run")


@pytest.fixture(scope="module")
def box_id(tiny_dataset):
    t = Dataset.open(tiny_dataset).read("objects", columns=["object_id", "category"])
    return next(o for o, c in zip(t.column("object_id").to_pylist(), t.column("category").to_pylist(), strict=True) if c == "box")


def _sample(capsys, *args):
    code = main(["sample", *args])
    out, err = capsys.readouterr()
    return code, out, err


def test_samples_are_a_dataset_the_tools_read(run, box_id, tiny_dataset, tmp_path, capsys):
    out = tmp_path / "samples"
    code, stdout, err = _sample(capsys, "--ckpt", str(run), "--text", "a person lifts a box", "--object", box_id,
                                "--num", "3", "--steps", STEPS, "--frames", "20", "--preset", "interact",
                                "--seed", "7", "--out", str(out))
    assert code == 0, err
    assert "wrote 3 samples" in stdout
    assert validate(str(out)).ok
    ds = Dataset.open(out)
    recs = records_from_table(ds.read("sequences"))
    assert len(recs) == 3 and all(r.provenance.kind == "generated" and r.num_frames == 20 for r in recs)
    assert all(r.texts == ["a person lifts a box"] and r.object_id == box_id and r.split == "test" for r in recs)
    gens = [json.loads(r.provenance.generation) for r in recs]
    assert sorted(g["seed"] for g in gens) == [7, 8, 9]
    g = gens[0]
    assert g["step"] == 2 and g["weights"] == "ema" and len(g["checkpoint_sha256"]) == 64 and g["device"] == "cpu"
    assert g["sampler"]["guidance"]["delta"] == 100 and g["sampler"]["steps"] == 4
    # rotations are rotations; contacts and quality measured as for source rows
    for r in recs:
        np.testing.assert_allclose(np.einsum("tij,tkj->tik", r.obj_R, r.obj_R), np.broadcast_to(np.eye(3), (20, 3, 3)),
                                   atol=1e-5)
        assert r.contacts.shape == (20, 52) and r.quality.metrics["jitter"] is not None
    assert ds.stats is not None and ds.stats.lock_sha256 == ds.lock_sha256
    assert main(["info", str(out)]) == 0 and "generated" in capsys.readouterr()[0]
    assert main(["report", str(out), "--no-pictures"]) == 0
    capsys.readouterr()
    assert main(["view", str(out), recs[0].sequence_id, "--out", str(tmp_path / "v.html")]) == 0
    # the sample with seed 8, re-made alone, is the same motion
    again = tmp_path / "again"
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "a person lifts a box", "--object", box_id,
                           "--num", "1", "--steps", STEPS, "--frames", "20", "--preset", "interact",
                           "--seed", "8", "--out", str(again))
    assert code == 0, err
    alone = records_from_table(Dataset.open(again).read("sequences"))[0]
    twin = next(r for r, g in zip(recs, gens, strict=True) if g["seed"] == 8)
    np.testing.assert_allclose(alone.joints, twin.joints, atol=1e-4)


def test_a_mesh_given_by_path_is_prepared(run, tmp_path, capsys):
    mesh = tmp_path / "crate.obj"
    trimesh.creation.box((0.4, 0.3, 0.5)).export(mesh)
    out = tmp_path / "samples"
    code, _, err = _sample(capsys, "--ckpt", str(run), "--unconditional", "--object", str(mesh), "--category", "box",
                           "--num", "2", "--steps", STEPS, "--guidance", "cfg", "--out", str(out))
    assert code == 0, err
    objs = Dataset.open(out).read("objects", columns=["name", "category"])
    assert objs.column("name").to_pylist() == ["crate"] and objs.column("category").to_pylist() == ["box"]
    recs = records_from_table(Dataset.open(out).read("sequences"))
    assert [r.texts for r in recs] == [[""], [""]] and validate(str(out)).ok


def test_bad_input_is_one_line_and_writes_nothing(run, box_id, tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)  # the same answer on a machine with a GPU
    sheet = tmp_path / "sheet.obj"
    sheet.write_text("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2 3\nf 2 4 3\n")
    foreign = tmp_path / "foreign.pt"
    torch.save({"weights": 1}, foreign)
    base = ["--ckpt", str(run), "--num", "1", "--steps", STEPS]
    cases = [
        (["--text", "lift", "--object", "obj-0000000000000000"], "no such object id"),
        (["--text", "lift", "--object", str(sheet)], "failed preparation"),
        (["--text", "lift", "--object", box_id, "--ckpt", str(foreign)], "not a run checkpoint of this project"),
        (["--text", "  ", "--object", box_id], "non-empty"),
        (["--object", box_id], "give a prompt"),
        (["--text", "lift", "--object", box_id, "--m1", "body,hand,object"], "must split"),
        (["--text", "lift", "--object", box_id, "--m1", "body,face"], "must split"),
        (["--text", "lift", "--object", box_id, "--delta", "501"], "guidance.delta: must be in [0, 500]"),
        (["--text", "lift", "--object", box_id, "--delta", "-1"], "guidance.delta"),
        (["--text", "lift", "--object", box_id, "--frames", "1000"], "longer than the model's 24-frame training window"),
        (["--text", "lift", "--object", box_id, "--device", "gpu"], "--device: must be 'auto', 'cpu' or 'cuda', got 'gpu'"),
        (["--text", "lift", "--object", box_id, "--device", "cuda"], "--device: 'cuda' asked for, but torch sees no GPU"),
    ]
    for i, (args, match) in enumerate(cases):
        out = tmp_path / f"out-{i}"
        code, _, err = _sample(capsys, *base, *args, "--out", str(out))
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and match in lines[0], (args, err)
        assert not out.exists()
    # an existing, non-empty output is refused and left as it was
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    code, _, err = _sample(capsys, *base, "--text", "lift", "--object", box_id, "--out", str(busy))
    assert code == 2 and "not empty" in err and [p.name for p in busy.iterdir()] == ["keep.txt"]
    # a prompt longer than the encoder takes is cut, with a warning, and sampled
    long = " ".join(["lift the box"] * 40)
    code, stdout, err = _sample(capsys, *base, "--text", long, "--object", box_id, "--out", str(tmp_path / "long"))
    assert code == 0 and "warning: prompt 1 has" in stdout and "the rest is cut" in stdout


def test_a_given_object_motion_or_first_frames_are_kept(run, tiny_dataset, tmp_path, capsys):
    src = records_from_table(Dataset.open(tiny_dataset).read("sequences"))[0]
    for given in ("object", "first:5"):
        out = tmp_path / given.replace(":", "-")
        code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "carry it", "--given", given,
                               "--from-sequence", src.sequence_id, "--num", "2", "--steps", STEPS,
                               "--frames", "20", "--out", str(out))
        assert code == 0, err
        recs = records_from_table(Dataset.open(out).read("sequences"))
        for r in recs:
            assert r.object_id == src.object_id and r.num_frames == 20
            if given == "object":  # the object's motion is the source's (to float32 round trips)
                np.testing.assert_allclose(r.obj_t, src.obj_t[:20], atol=1e-4)
                np.testing.assert_allclose(r.obj_R, src.obj_R[:20], atol=1e-4)
                assert np.abs(r.joints - src.joints[:20]).max() > 1e-3  # the human is generated
            else:
                np.testing.assert_allclose(r.joints[:5], src.joints[:5], atol=1e-4)
                np.testing.assert_allclose(r.obj_t[:5], src.obj_t[:5], atol=1e-4)
        assert "given " + given in json.loads(recs[0].provenance.generation)["task"]
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "x", "--given", "middle:3", "--from-sequence",
                           src.sequence_id, "--out", str(tmp_path / "bad"))
    assert code == 2 and "--given: expected object, human, first:K or last:K" in err and not (tmp_path / "bad").exists()


def test_a_run_whose_dataset_is_gone_still_samples(tiny_dataset, tmp_path, capsys):
    """Normalisation and the model live in the checkpoint: with the training dataset deleted a
    mesh file still samples, and an object id names the missing dataset in one line."""
    import shutil

    data = tmp_path / "data"
    shutil.copytree(tiny_dataset, data)
    run = train_tiny_run(data, tmp_path / "run")
    oid = Dataset.open(data).read("objects", columns=["object_id"]).column("object_id")[0].as_py()
    shutil.rmtree(data)
    mesh = tmp_path / "crate.obj"
    trimesh.creation.box((0.4, 0.3, 0.5)).export(mesh)
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "lift the crate", "--object", str(mesh),
                           "--num", "1", "--steps", STEPS, "--out", str(tmp_path / "ok"))
    assert code == 0, err
    assert validate(str(tmp_path / "ok")).ok
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "lift it", "--object", oid,
                           "--num", "1", "--steps", STEPS, "--out", str(tmp_path / "no"))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1 and str(data) in lines[0], err
    assert not (tmp_path / "no").exists()


def test_samples_carry_a_fitted_body(run, box_id, tmp_path, capsys):
    """--fit-body: each sample gets SMPL-H parameters fitted to its raw joints (a made-up model
    here), the fit's error in its generation record; the joints stay the model's."""
    import sys
    from pathlib import Path

    sys.path.insert(0, str(Path(__file__).parents[1] / "pipeline"))
    from made_up_smplh import write_smplh_model

    from pipeline.sources.smplh import smplh_joints

    import smplx  # noqa: F401  a dev dependency: a broken install fails, it does not skip
    models = tmp_path / "models"
    write_smplh_model(models, "neutral")
    args = ["--ckpt", str(run), "--text", "a person lifts a box", "--object", box_id, "--num", "2",
            "--steps", STEPS, "--frames", "20", "--seed", "3"]
    code, _, err = _sample(capsys, *args, "--out", str(tmp_path / "plain"))
    assert code == 0, err
    code, _, err = _sample(capsys, *args, "--fit-body", str(models), "--out", str(tmp_path / "bodies"))
    assert code == 0, err
    plain = {r.joints.tobytes(): r for r in records_from_table(Dataset.open(tmp_path / "plain").read("sequences"))}
    for r in records_from_table(Dataset.open(tmp_path / "bodies").read("sequences")):
        assert r.joints.tobytes() in plain and plain[r.joints.tobytes()].body_poses is None
        assert r.body_poses.shape == (20, 156) and r.body_trans.shape == (20, 3) and r.gender == "neutral"
        fit = json.loads(r.provenance.generation)["body_fit"]
        err = np.linalg.norm(smplh_joints(models, r.body_poses, r.betas, r.body_trans) - r.joints, axis=-1)
        assert fit["mean_mm"] == pytest.approx(err.mean() * 1e3, abs=0.01)
    assert validate(str(tmp_path / "bodies")).ok
    code, _, err = _sample(capsys, *args, "--fit-body", str(tmp_path / "nothing"), "--out", str(tmp_path / "none"))
    assert code == 2 and "--fit-body:" in err and not (tmp_path / "none").exists()


def test_skeleton_fit_writes_a_second_dataset_beside_the_raw_one(run, box_id, tiny_dataset, tmp_path, capsys):
    """--skeleton-fit OUT2: the raw samples at --out as always, and the same samples at OUT2 with
    every bone at its reference row's length in every frame; each fitted row names its raw row and
    how far the joints moved; the object and hands are the raw ones."""
    from pipeline.skeleton import bone_lengths

    args = ["--ckpt", str(run), "--test-set", str(tiny_dataset), "--split", "train", "--limit", "2", "--num", "2",
            "--steps", STEPS]
    code, stdout, err = _sample(capsys, *args, "--out", str(tmp_path / "raw"), "--skeleton-fit", str(tmp_path / "fit"))
    assert code == 0, err
    assert "held to one skeleton at" in stdout and "held 4/4 samples to one skeleton" in stdout
    assert validate(str(tmp_path / "raw")).ok and validate(str(tmp_path / "fit")).ok
    raw = {r.sequence_id: r for r in records_from_table(Dataset.open(tmp_path / "raw").read("sequences"))}
    fitted = records_from_table(Dataset.open(tmp_path / "fit").read("sequences"))
    refs = {r.sequence_id: r for r in records_from_table(Dataset.open(tiny_dataset).read("sequences"))}
    assert len(fitted) == len(raw) == 4
    for f in fitted:
        gen = json.loads(f.provenance.generation)
        fit = gen.pop("skeleton_fit")
        r = raw[fit["raw_sequence_id"]]
        assert gen == json.loads(r.provenance.generation) and fit["lengths"] == "reference"
        want = bone_lengths(refs[gen["reference"]].joints.astype(float)).mean(0)
        np.testing.assert_allclose(bone_lengths(f.joints.astype(float)), np.broadcast_to(want, (f.num_frames, 51)),
                                   atol=1e-5)
        assert bone_lengths(r.joints.astype(float)).std(0).mean() > 1e-4  # the raw rows were not held
        moved = np.linalg.norm(f.joints.astype(float) - r.joints, axis=-1)
        assert fit["moved_mean_mm"] == pytest.approx(moved.mean() * 1e3, abs=1e-3)
        assert fit["moved_max_mm"] == pytest.approx(moved.max() * 1e3, abs=1e-3)
        np.testing.assert_allclose(f.obj_R, r.obj_R, atol=1e-5)
        np.testing.assert_array_equal(f.obj_t, r.obj_t)
        np.testing.assert_array_equal(f.hand_rot, r.hand_rot)
    # the raw samples are the ones a run without --skeleton-fit writes
    code, _, err = _sample(capsys, *args, "--out", str(tmp_path / "alone"))
    assert code == 0, err
    alone = {r.sequence_id: r for r in records_from_table(Dataset.open(tmp_path / "alone").read("sequences"))}
    assert alone.keys() == raw.keys()
    assert all(np.array_equal(alone[k].joints, raw[k].joints) for k in raw)
    # a row that cannot be fitted is kept as sampled, saying why
    from dataclasses import replace

    from light_model.generate import skeleton_fit_records
    from pipeline.records import objects_from_table

    objects = {o.object_id: o for o in objects_from_table(Dataset.open(tmp_path / "raw").read("objects"))}
    bad = next(iter(raw.values()))
    bad = replace(bad, joints=np.where(np.arange(bad.num_frames)[:, None, None] == 3, np.nan, bad.joints))
    [kept] = skeleton_fit_records([bad], [None], objects, "0" * 64)
    assert "joints: not finite" in json.loads(kept.provenance.generation)["skeleton_fit"]["not_fitted"]
    assert np.array_equal(kept.joints, bad.joints, equal_nan=True)
    # one output for both (spelled another way, or one inside the other), or a fitted one that is
    # not empty: one line, nothing written
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "keep.txt").write_text("mine")
    cases = [(tmp_path / "same", f"{tmp_path}/x/../same/", "is --out or holds it"),
             (tmp_path / "outer", str(tmp_path / "outer" / "fit"), "is --out or holds it"),
             (tmp_path / "inner" / "raw", str(tmp_path / "inner"), "is --out or holds it"),
             (tmp_path / "raw-busy", str(busy), "--skeleton-fit:"),
             (tmp_path / "raw-empty", " ", "--skeleton-fit: give the location")]
    for out, where, match in cases:
        code, _, err = _sample(capsys, *args, "--out", str(out), "--skeleton-fit", where)
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert code == 2 and len(lines) == 1 and match in lines[0], (where, err)
        assert not out.exists()
    assert [p.name for p in busy.iterdir()] == ["keep.txt"]
    # a prompt and an object, no row to take a body from: each sample's own median bone lengths
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "lift the box", "--object", box_id, "--num", "1",
                           "--steps", STEPS, "--frames", "20", "--out", str(tmp_path / "p"), "--skeleton-fit",
                           str(tmp_path / "pf"))
    assert code == 0, err
    [r] = records_from_table(Dataset.open(tmp_path / "p").read("sequences"))
    [f] = records_from_table(Dataset.open(tmp_path / "pf").read("sequences"))
    assert json.loads(f.provenance.generation)["skeleton_fit"]["lengths"] == "own median"
    np.testing.assert_allclose(bone_lengths(f.joints.astype(float)),
                               np.broadcast_to(np.median(bone_lengths(r.joints.astype(float)), 0), (20, 51)), atol=1e-5)


def test_a_failed_skeleton_fit_keeps_the_raw_samples(run, box_id, tmp_path, capsys, monkeypatch):
    """The raw samples are committed before the fit starts: a fit or a write of the fitted copy that
    fails is one line naming where the raw samples are, and they validate."""
    import light_model.generate as generate

    def full_disk(*args, **kwargs):
        raise OSError("No space left on device")

    monkeypatch.setattr(generate, "skeleton_fit_records", full_disk)
    code, _, err = _sample(capsys, "--ckpt", str(run), "--text", "lift the box", "--object", box_id, "--num", "2",
                           "--steps", STEPS, "--frames", "20", "--out", str(tmp_path / "raw"), "--skeleton-fit",
                           str(tmp_path / "fit"))
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert "No space left on device" in lines[0] and f"the raw samples are committed at {tmp_path / 'raw'}" in lines[0]
    assert validate(str(tmp_path / "raw")).ok
    assert len(records_from_table(Dataset.open(tmp_path / "raw").read("sequences"))) == 2
    assert not (tmp_path / "fit").exists()
