"""`light-hoi ablate RECIPE`: from nothing to one table per comparison, by one command; a second
run reuses every step; a recipe that cannot make the comparisons is refused in one line."""

import json

import yaml

from flows.cli import main

RECIPE = {
    "name": "ablate-micro",
    "output": "out",
    "dataset": {
        "seed": 0,
        "objects": [{"kind": "synthetic", "instances_per_category": 3, "categories": ["box", "bottle", "mug"]}],
        "sources": [{"kind": "synthetic", "num_sequences": 12}],
        "category_map": {"box": ["box"], "bottle": ["bottle"], "mug": ["mug"]},
        "targets_per_sequence": 1,
        "split": {"by": "object", "held_out": ["mug", "box_000", "bottle_000"]},
        "correspondence": {"steps": 5},
        "retarget": {"iterations": 10, "min_iterations": 5},
        "shards": {"target_bytes": 1 << 20, "row_group_rows": 4},
        "checks": {name: {"warn": w, "fail": None} for name, w in
                   (("acceptance_rate", 0.9), ("mean_ch_f1", 0.95), ("mean_penetration", 0.005),
                    ("mean_penetration_increase", 0.002), ("mean_floating", 0.02))},
    },
    "train": {"steps": 3, "seeds": [0, 1], "overrides": {"model": {"width": 32, "ff": 64}, "data": {"length": 24},
                                                          "optim": {"batch_size": 4, "warmup_steps": 1},
                                                          "run": {"val_split": "none"}}},
    "evaluator": {"overrides": {"steps": 5, "batch_size": 4, "max_frames": 24, "width": 32, "ff": 64, "split": "all"}},
    "sample": {"steps": 3, "repeats": 2},
    "eval": {"rprecision_batch": 2},
}


def test_one_command_makes_every_comparison_and_reruns_reuse_it(prefect_harness, tmp_path, capsys):
    path = tmp_path / "ablate.yaml"
    path.write_text(yaml.safe_dump(RECIPE))
    assert main(["ablate", str(path), "--runner", "threads", "--workers", "2"]) == 0
    out = capsys.readouterr().out
    md = (tmp_path / "out" / "ablation.md").read_text()
    for title in ("Pace-induced guidance", "Token separation", "Augmented training data on unseen objects"):
        assert md.count(title) == 1
    assert md.count(f"`light-hoi ablate {path}`") == 3  # the command under each table
    for row in ("w/o guidance (text CFG) (2 seeds)", "w/ guidance (2 seeds)", "merged human token (2 seeds)",
                "| in-category | w/o augmentation", "| cross-category | w/ augmentation"):
        assert row in md
    data = json.loads((tmp_path / "out" / "ablation.json").read_text())
    sub = data["subsets"]
    assert sub["in-category"] and sub["cross-category"]
    assert set(sub["all"]) == set(sub["in-category"]) | set(sub["cross-category"])
    assert len(data["results"]["separate+aug|light|all"]) == 2  # one table per seed
    assert set(data["verdicts"]) == {"guidance", "tokens", "augmentation"}
    assert set(data["verdicts"]["augmentation"]) == {"in-category", "cross-category"}
    for name, subsets in data["verdicts"].items():
        for subset, v in subsets.items():
            assert v["verdict"] in ("confirmed", "contradicted", "undecided")
            assert f"**Claim ({subset}): {v['verdict']}**" in md
    assert "trained 3 steps" in out
    assert main(["ablate", str(path), "--runner", "threads", "--workers", "2"]) == 0
    again = capsys.readouterr().out
    assert "items computed 0" in again and "trained" not in again
    # the build ("reused N" items), the evaluator, 3 configurations x 2 seeds, 4 sample sets x 2 seeds
    assert again.count("reused") == 1 + 1 + 6 + 8
    assert "### Models" in md and md.count("| n/a (no validation to judge by) |") == 6  # these models never validate
    assert "Its models at their plateau: unknown (no validation) merged+aug-seed0, merged+aug-seed1, separate+aug" in md
    # a recipe naming one comparison makes (here: reuses) only the models and sample sets it needs
    path.write_text(yaml.safe_dump({**RECIPE, "comparisons": ["guidance"]}))
    assert main(["ablate", str(path), "--runner", "threads", "--workers", "2"]) == 0
    one = capsys.readouterr().out
    assert "1 configurations x 2 seeds" in one and one.count("reused") == 1 + 1 + 2 + 4
    md = (tmp_path / "out" / "ablation.md").read_text()
    assert "Pace-induced guidance" in md and "Token separation" not in md and "Augmented training" not in md
    assert set(json.loads((tmp_path / "out" / "ablation.json").read_text())["verdicts"]) == {"guidance"}


def test_a_recipe_without_unseen_objects_is_refused_in_one_line(tmp_path, capsys):
    raw = json.loads(json.dumps(RECIPE))
    raw["dataset"]["split"] = {"by": "sequence", "test_fraction": 0.25}
    path = tmp_path / "bad.yaml"
    path.write_text(yaml.safe_dump(raw))
    assert main(["ablate", str(path)]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and "dataset.split" in err and not (tmp_path / "out").exists()
    raw = json.loads(json.dumps(RECIPE))
    raw["train"]["typo"] = 1
    path.write_text(yaml.safe_dump(raw))
    assert main(["ablate", str(path)]) == 2
    assert "train: unknown key(s) ['typo']" in capsys.readouterr().err
    for bad in (["guidance", "speed"], [["guidance"]], [], "guidance"):
        path.write_text(yaml.safe_dump({**RECIPE, "comparisons": bad}))
        assert main(["ablate", str(path)]) == 2
        assert "recipe.comparisons: must be a list of distinct names of" in capsys.readouterr().err


def test_an_ablation_onto_a_store_keeps_its_datasets_there(prefect_harness, s3, tmp_path, capsys):
    """With an S3 output the build, the sample sets and the tables are on the store, the models and
    the evaluator in the local work folder; without a work folder it is refused in one line."""
    raw = json.loads(json.dumps(RECIPE))
    raw["train"].update(steps=1, seeds=[0])
    raw["sample"]["repeats"] = 1
    path = tmp_path / "ablate.yaml"
    path.write_text(yaml.safe_dump(raw))
    uri = s3.uri("ablate", "micro")
    assert main(["ablate", str(path), "--out", uri]) == 2
    assert "--work" in capsys.readouterr().err
    assert main(["ablate", str(path), "--out", uri, "--work", str(tmp_path / "work"),
                 "--runner", "threads", "--workers", "2"]) == 0
    capsys.readouterr()
    keys = s3.keys("ablate", "micro")
    assert "Token separation" in keys["ablation.md"].decode() and "ablation.json" in keys
    assert "dataset/lock.json" in keys and len([k for k in keys if k.endswith("/made-from.json")]) == 4
    assert (tmp_path / "work" / "evaluator.pt").is_file() and len(list((tmp_path / "work" / "runs").iterdir())) == 3


def test_the_one_reuse_rule_compares_what_the_files_keep():
    from flows.ablate import reusable

    wanted = {"lock_sha256": "ab", "config": {"run": {"val_levels": (50, 250)}, "lr": 3e-3}}
    assert reusable({"lock_sha256": "ab", "config": {"run": {"val_levels": [50, 250]}, "lr": 3e-3}}, wanted)
    assert not reusable(None, wanted)  # nothing readable: made again
    assert not reusable({"lock_sha256": "ac", "config": wanted["config"]}, wanted)  # another dataset
    assert not reusable({"lock_sha256": "ab", "config": {"run": {"val_levels": [50, 251]}, "lr": 3e-3}}, wanted)


def test_a_model_is_reused_resumed_or_trained_anew(tiny_dataset, tmp_path):
    """_train_run on one (configuration, seed): reused at its steps, resumed from the newest copy
    that loads when stopped short (a damaged newest copy passed over, the good ones kept), trained
    anew when the weights' settings change."""
    from types import SimpleNamespace

    from flows.ablate import BuiltDataset, _train_run
    from light_model.checkpoint import CHECKPOINT, kept_checkpoints, load_checkpoint
    from pipeline.shards.dataset import Dataset

    over = {"model": {"width": 32, "ff": 64}, "data": {"length": 24},
            "optim": {"batch_size": 4, "warmup_steps": 1, "decay_steps": 10},
            "run": {"val_split": "none", "ckpt_every": 1, "keep": 3}}
    spec = SimpleNamespace(train_preset="tiny", train_overrides_for=lambda name, seed: {
        **over, "optim": {**over["optim"], "steps": spec.steps}, "seed": seed})
    data = BuiltDataset(str(tiny_dataset), Dataset.open(tiny_dataset).lock_sha256, {})
    said: list[str] = []
    spec.steps = 2
    run = _train_run(spec, data, "separate+aug", 0, tmp_path, said.append)
    assert "trained 2 steps" in said[-1]
    assert _train_run(spec, data, "separate+aug", 0, tmp_path, said.append) == run and "reused (step 2)" in said[-1]
    (run / CHECKPOINT).write_bytes(b"damaged")  # the newest copy; checkpoint-00000001.pt is good
    spec.steps = 3
    _train_run(spec, data, "separate+aug", 0, tmp_path, said.append)
    assert "resuming at step 1" in said[-1] and load_checkpoint(run / CHECKPOINT)["step"] == 3
    assert len(kept_checkpoints(run)) >= 2
    over["model"]["width"] = 48  # other weights: the run is made again
    _train_run(spec, data, "separate+aug", 0, tmp_path, said.append)
    assert "trained 3 steps" in said[-1]
