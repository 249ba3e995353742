import shutil

from flows.cli import main


def test_info_and_validate(tiny_dataset, capsys):
    assert main(["info", str(tiny_dataset)]) == 0
    out = capsys.readouterr().out
    assert "sequences 12" in out and "sequences by category" in out and "synthetic" in out
    assert main(["validate", str(tiny_dataset)]) == 0
    assert "OK: 12 sequences" in capsys.readouterr().out


def test_validate_exits_non_zero_on_a_bad_shard(tiny_dataset, tmp_path, capsys):
    copy = tmp_path / "ds"
    shutil.copytree(tiny_dataset, copy)
    shard = sorted((copy / "objects").glob("*.parquet"))[0]
    shard.write_bytes(shard.read_bytes()[:1000])
    assert main(["validate", str(copy)]) == 1
    assert shard.name in capsys.readouterr().out


def test_ingest_with_out_and_bad_recipe(tiny_recipe_path, tmp_path, capsys):
    assert main(["ingest", str(tiny_recipe_path), "--out", str(tmp_path / "o")]) == 0
    assert "done: 12 sequences" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("name: x\noutput: o\nsources: [{kind: synthetic, num_sequences: -3}]\n")
    assert main(["ingest", str(bad)]) == 2
    assert "sources[0].num_sequences" in capsys.readouterr().err
    assert main(["info", str(tmp_path / "nothing")]) == 2
