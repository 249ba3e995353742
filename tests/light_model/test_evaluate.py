"""The evaluator and `light-hoi eval` end to end: an evaluator trained by the command line ranks
matching text above random text on its training rows; a dataset against itself gives FID 0 and
contact F1 1; samples made for a test set come back as a table with repeats, intervals and
multimodality; bad input is one line (exit 2) and nothing is written."""

import json
import shutil

import numpy as np
import pytest
import yaml

from conftest import train_tiny_run, write_recipe
from flows.cli import main
from pipeline.records import records_from_table
from pipeline.shards.dataset import Dataset

pytestmark = pytest.mark.slow  # trains an evaluator and a model


@pytest.fixture(scope="module")
def gt(tmp_path_factory):
    """48 synthetic sequences, a quarter of them test rows."""
    from pipeline.ingest import ingest
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    folder = tmp_path_factory.mktemp("evalgt")
    path = write_recipe(folder, sources=[{"kind": "synthetic", "num_sequences": 48, "seed": 3}],
                        split={"by": "sequence", "test_fraction": 0.25})
    out = folder / "ds"
    ingest(Recipe.load(path, CATEGORIES).with_output(out))
    return out


@pytest.fixture(scope="module")
def evaluator(gt, tmp_path_factory):
    folder = tmp_path_factory.mktemp("ev")
    cfg = folder / "ev.yaml"
    cfg.write_text(yaml.safe_dump({"width": 64, "ff": 128, "max_frames": 60, "warmup_steps": 20}))
    out = folder / "ev.pt"
    assert main(["evaluator", "train", "--dataset", str(gt), "--out", str(out), "--steps", "80",
                 "--config", str(cfg), "--quiet"]) == 0
    return out


@pytest.fixture(scope="module")
def run(gt, tmp_path_factory):
    return train_tiny_run(gt, tmp_path_factory.mktemp("run") / "run", length=40)


def test_the_evaluator_ranks_matching_text_above_random_text(evaluator, capsys):
    from pipeline.checkpoints import read_checkpoint

    ck = read_checkpoint(evaluator, "evaluator", "evaluator").payload
    rp = ck["training"]["r_precision_train"]
    assert rp is not None and len(rp) == 3
    assert rp[2] > 0.5  # top-3 at batch 32 (0.84 after these 80 steps here); chance is 3/32 = 0.094
    assert rp[0] <= rp[1] <= rp[2]
    assert ck["layout"]["features"] == 549 and ck["dataset"]["lock_sha256"]
    assert ck["config"]["max_frames"] == 60 and ck["config"]["steps"] == 80


def test_a_dataset_against_itself_scores_fid_zero_and_contact_f1_one(gt, evaluator, tmp_path, capsys):
    out = tmp_path / "self"
    assert main(["eval", "--dataset", str(gt), "--samples", str(gt), "--evaluator", str(evaluator),
                 "--out", str(out), "--rprecision-batch", "8"]) == 0
    printed = capsys.readouterr().out
    table = json.loads((tmp_path / "self.json").read_text())
    gt_row, row = table["rows"]
    assert row["metrics"]["fid"]["mean"] == pytest.approx(0.0, abs=1e-5)
    for k in ("c_prec", "c_rec", "c_f1", "ch_f1"):
        assert row["metrics"][k]["mean"] == 1.0 and gt_row["metrics"][k]["mean"] == 1.0
    for k in ("fsr", "penetration", "contact", "jitter", "bones", "mm_dist"):
        assert row["metrics"][k]["mean"] == pytest.approx(gt_row["metrics"][k]["mean"])
    assert gt_row["metrics"]["jitter"]["mean"] > 0 and gt_row["metrics"]["bones"]["mean"] == pytest.approx(0, abs=1e-3)
    assert "Top 1 (R@8)" in printed and "| Ground Truth |" in printed
    assert (tmp_path / "self.md").read_text().startswith("| Method |")


def test_samples_for_a_test_set_come_back_as_a_table(gt, evaluator, run, tmp_path, capsys):
    samples = tmp_path / "s"
    assert main(["sample", "--ckpt", str(run), "--test-set", str(gt), "--num", "2", "--out", str(samples),
                 "--steps", "4", "--frames", "30", "--quiet"]) == 0
    rows = records_from_table(Dataset.open(samples).read("sequences"))
    test_ids = {r.sequence_id for r in records_from_table(Dataset.open(gt).read("sequences")) if r.split == "test"}
    gens = [json.loads(r.provenance.generation) for r in rows]
    assert len(rows) == 2 * len(test_ids)
    assert {g["reference"] for g in gens} == test_ids and {g["repeat"] for g in gens} == {0, 1}
    assert all(r.num_frames == 30 for r in rows)
    assert main(["eval", "--dataset", str(gt), "--samples", str(samples), str(gt), "--evaluator", str(evaluator),
                 "--rprecision-batch", "4", "--skating", "public", "--penetration", "public", "--quiet"]) == 0
    table = json.loads((samples / "eval.json").read_text())
    names = [r["name"] for r in table["rows"]]
    assert names[0] == "Ground Truth" and len(names) == 3
    s = table["rows"][1]
    assert s["repeats"] == 2 and s["motions"] == len(rows)
    for k in ("top1", "top3", "fid", "mm_dist", "diversity", "fsr", "penetration", "contact", "jitter", "bones", "c_f1"):
        m = s["metrics"][k]
        assert len(m["values"]) == 2 and m["ci95"] is not None and np.isfinite(m["mean"]), k
        # mean and 95% interval over the repeats, from the per-repeat values (the formula written out)
        v = np.asarray(m["values"], float)
        half = 1.96 * np.sqrt(((v - v.mean()) ** 2).sum() / (len(v) - 1)) / np.sqrt(len(v))
        assert m["mean"] == pytest.approx(v.sum() / len(v)) and m["ci95"] == pytest.approx(half), k
    assert s["metrics"]["fid"]["mean"] > 0
    assert s["metrics"]["multimodality"]["values"] and s["metrics"]["multimodality"]["mean"] > 0
    assert table["config"]["physical"] == {"skating": "public", "penetration": "public", "contact_threshold": 0.05}
    # the ground truth was cut where the samples end (30 frames), for every folder alike
    # the table's FID and R-precision recomputed from the evaluator's embeddings of the same motions
    from light_model.evaluate import distribution as dist
    from light_model.evaluate.evaluator import load_evaluator
    from light_model.evaluate.motions import read_motions

    ev = load_evaluator(evaluator)
    mine = [m for m in read_motions(samples, max_frames=ev.config.max_frames) if m.kind == "generated"]
    # the ground truth is cut where the longest compared motion ends; the ground truth itself was
    # the second samples folder above, so that is its own longest test row (within the evaluator's)
    whole = [m for m in read_motions(gt, splits=("test",), kinds=("source",), max_frames=ev.config.max_frames)
             if m.texts]
    cut = max(len(m.features) for m in mine + whole)
    truth = [m for m in read_motions(gt, splits=("test",), kinds=("source",), max_frames=cut) if m.texts]
    gt_emb = ev.embed_motions([m.features for m in truth])
    for r in (0, 1):
        part = [m for m in mine if m.repeat == r]
        emb = ev.embed_motions([m.features for m in part])
        assert s["metrics"]["fid"]["values"][r] == pytest.approx(dist.fid(gt_emb, emb), rel=1e-4, abs=1e-6)
        caps = [m.texts[0] for m in part]
        top = dist.r_precision(emb, ev.embed_texts(caps), caps, 4, np.random.default_rng([0, 1000 + r]))
        assert [s["metrics"][k]["values"][r] for k in ("top1", "top2", "top3")] == pytest.approx(list(top))
    md = (samples / "eval.md").read_text()
    assert "±" in md
    # one Markdown cell: the samples row's FID column holds its mean ± interval as the JSON has them
    head = next(ln for ln in md.splitlines() if ln.startswith("| Method"))
    col = [c.strip() for c in head.strip("|").split("|")].index("FID ↓")
    line = next(ln for ln in md.splitlines() if ln.startswith("| ") and ln.split("|")[1].strip() == names[1])
    cell = [c.strip() for c in line.strip("|").split("|")][col]
    fid = s["metrics"]["fid"]
    assert cell == f"{np.mean(fid['values']):.3f} ± {fid['ci95']:.3f}"


def _one_line(capsys, *args):
    code = main(list(args))
    out, err = capsys.readouterr()
    return code, err.strip()


def test_bad_input_is_one_line(gt, evaluator, tiny_dataset, run, tmp_path, capsys):
    empty = tmp_path / "empty"
    empty.mkdir()
    code, err = _one_line(capsys, "eval", "--dataset", str(gt), "--samples", str(empty), "--evaluator", str(evaluator))
    assert code == 2 and "\n" not in err and "--samples" in err and "lock.json" in err
    # samples of a newer format version (older ones are read, tests/pipeline/test_old_format.py)
    from schemas.arrow import FORMAT_VERSION

    old = tmp_path / "old"
    shutil.copytree(gt, old)
    lock = json.loads((old / "lock.json").read_text())
    lock["format_version"] = FORMAT_VERSION + 1
    (old / "lock.json").write_text(json.dumps(lock))
    code, err = _one_line(capsys, "eval", "--dataset", str(gt), "--samples", str(old), "--evaluator", str(evaluator))
    assert code == 2 and "\n" not in err and f"format version {FORMAT_VERSION + 1}" in err
    # an evaluator trained on another feature layout
    from pipeline.checkpoints import checkpoint_bytes, read_checkpoint

    ck = read_checkpoint(evaluator, "evaluator", "evaluator")
    ck.payload["layout"]["bps_points"] = 64
    other = tmp_path / "other.pt"
    other.write_bytes(checkpoint_bytes("evaluator", ck.format, ck.payload))
    code, err = _one_line(capsys, "eval", "--dataset", str(gt), "--samples", str(gt), "--evaluator", str(other))
    assert code == 2 and "\n" not in err and "another feature layout" in err and "bps_points" in err
    code, err = _one_line(capsys, "eval", "--dataset", str(gt), "--samples", str(gt), "--evaluator", str(gt / "lock.json"))
    assert code == 2 and "not an evaluator checkpoint" in err
    # samples made for another dataset's sequences
    samples = tmp_path / "s"
    assert main(["sample", "--ckpt", str(run), "--test-set", str(gt), "--out", str(samples), "--steps", "2",
                 "--frames", "8", "--limit", "3", "--quiet"]) == 0
    # (against the tiny dataset's train rows: how many of its 12 sequences the hash split makes test
    # rows depends on their ids, whose bytes differ in the last bits between CPUs)
    code, err = _one_line(capsys, "eval", "--dataset", str(tiny_dataset), "--samples", str(samples),
                          "--evaluator", str(evaluator), "--split", "train")
    assert code == 2 and "\n" not in err and "not train rows of" in err
    assert not (samples / "eval.json").exists()
    code, err = _one_line(capsys, "evaluator", "train", "--dataset", str(tiny_dataset), "--out", str(tmp_path / "e.pt"))
    assert code == 2 and "needs at least batch_size" in err and not (tmp_path / "e.pt").exists()
