from conftest import write_recipe
from flows.cli import main
from pipeline.ingest import ingest
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe


def test_train_and_eval_commands(tmp_path, capsys):
    recipe = write_recipe(tmp_path, objects=[{"kind": "synthetic", "instances_per_category": 4, "categories": ["mug"]}],
                          sources=[{"kind": "synthetic", "num_sequences": 1, "seed": 0}])
    out = tmp_path / "ds"
    ingest(Recipe.load(recipe, CATEGORIES).with_output(out))
    ckpt = tmp_path / "mug.pt"
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "mug", "--out", str(ckpt),
                 "--steps", "20", "--held-out", "1"]) == 0
    assert ckpt.is_file() and "model corr-" in capsys.readouterr().out
    assert main(["correspondence", "eval", "--dataset", str(out), "--ckpt", str(ckpt), "--pairs", "3"]) == 0
    text = capsys.readouterr().out
    assert "| mug | 3 |" in text and "network" in text and "canonical angle" in text
    assert main(["correspondence", "train", "--dataset", str(out), "--category", "sofa", "--out",
                 str(tmp_path / "x.pt")]) == 2
    assert "sofa" in capsys.readouterr().err
