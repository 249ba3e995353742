import numpy as np
import pyarrow.parquet as pq
import pytest
import yaml

from flows.cli import main
from pipeline.records import records_from_table
from pipeline.retarget.dataset import load_dataset


@pytest.mark.slow
def test_retarget_one_pair_writes_the_row_and_reports(tiny_dataset, tmp_path, capsys):
    records, objects = load_dataset(tiny_dataset)
    rec = next(r for r in records if r.object_category == "bottle")
    tgt = next(o for o in objects.values() if o.category == "bottle" and o.object_id != rec.object_id)
    ckpt = tmp_path / "bottle.pt"
    assert main(["correspondence", "train", "--dataset", str(tiny_dataset), "--category", "bottle",
                 "--out", str(ckpt), "--steps", "10", "--held-out", "0", "--threads", "1"]) == 0
    settings = tmp_path / "s.yaml"
    settings.write_text(yaml.safe_dump({"retarget": {"iterations": 60}}))
    out = tmp_path / "r.parquet"
    capsys.readouterr()
    assert main(["retarget", "--dataset", str(tiny_dataset), "--sequence", rec.sequence_id, "--target",
                 tgt.object_id, "--out", str(out), "--model", str(ckpt), "--settings", str(settings)]) == 0
    text = capsys.readouterr().out
    assert "term" in text
    row = records_from_table(pq.read_table(out))[0]
    # the printed verdict and metrics are the written row's
    verdict = "accepted" if row.quality.accepted else f"rejected: {row.quality.reject_reason}"
    assert text.splitlines()[-1].startswith(verdict + ";"), text.splitlines()[-1]
    f1 = next(ln for ln in text.splitlines() if ln.strip().startswith("ch_f1 "))
    assert abs(float(f1.split()[-1]) - row.quality.metrics["ch_f1"]) <= 1e-4
    assert row.object_id == tgt.object_id and row.source_sequence_id == rec.sequence_id
    assert row.provenance.kind == "augmented" and row.num_frames == rec.num_frames
    assert np.isfinite(row.joints).all()
    npz = tmp_path / "r.npz"
    assert main(["retarget", "--dataset", str(tiny_dataset), "--sequence", rec.sequence_id, "--target",
                 tgt.object_id, "--out", str(npz), "--model", str(ckpt), "--settings", str(settings)]) == 0
    assert np.load(npz)["joints"].shape == (rec.num_frames, 52, 3)


def test_retarget_refuses_bad_arguments(tiny_dataset, tmp_path, capsys):
    records, objects = load_dataset(tiny_dataset)
    oid = next(iter(objects))
    assert main(["retarget", "--dataset", str(tiny_dataset), "--sequence", "seq-nope", "--target", oid,
                 "--out", str(tmp_path / "x.parquet")]) == 2
    assert "seq-nope" in capsys.readouterr().err
    bad = tmp_path / "bad.yaml"
    bad.write_text(yaml.safe_dump({"retarget": {"weights": {"conn": 1}}}))
    assert main(["retarget", "--dataset", str(tiny_dataset), "--sequence", records[0].sequence_id, "--target", oid,
                 "--out", str(tmp_path / "x.parquet"), "--settings", str(bad)]) == 2
    assert "retarget.weights.conn" in capsys.readouterr().err
