"""Checkpoints are read with the weights-only unpickler (pipeline.checkpoints): a file whose
pickle would run code is refused by every loader -- trainer runs, evaluators, correspondence
models -- without running it; the plain values older checkpoints hold still load."""

import os

import numpy as np
import pytest
import torch

from pipeline.checkpoints import load_checkpoint_data


class _RunsCode:
    """Unpickling this calls os.makedirs(marker): what a hostile checkpoint could do."""

    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


@pytest.fixture
def hostile(tmp_path):
    marker = tmp_path / "it-ran"
    path = tmp_path / "checkpoint.pt"
    torch.save({"format": 1, "step": 0, "model": _RunsCode(str(marker))}, path)
    # the file really is hostile: an unrestricted load runs it
    torch.load(path, weights_only=False)
    assert marker.is_dir()
    marker.rmdir()
    return path, marker


def test_every_loader_refuses_a_checkpoint_that_would_run_code(hostile, tmp_path):
    from light_model.checkpoint import load_checkpoint, load_run
    from light_model.evaluate.evaluator import load_evaluator
    from pipeline.correspondence.train import Checkpoint

    path, marker = hostile
    for load in (load_checkpoint, load_evaluator, load_run, Checkpoint.load):
        with pytest.raises(ValueError, match="refused"):
            load(path)
        assert not marker.exists(), load
    with pytest.raises(ValueError, match="refused"):
        Checkpoint.from_bytes(path.read_bytes(), "model.pt")
    assert not marker.exists()


def test_plain_values_of_older_checkpoints_still_load(tmp_path):
    path = tmp_path / "old.pt"
    torch.save({"torch": torch.__version__, "mean": np.arange(3, dtype=np.float32),
                "std": np.ones(2), "w": torch.ones(2)}, path)
    data = load_checkpoint_data(path, "old.pt")
    assert data["torch"] == str(torch.__version__)
    np.testing.assert_array_equal(data["mean"], [0, 1, 2])
    assert torch.equal(data["w"], torch.ones(2))
    with pytest.raises(ValueError, match="unreadable"):
        load_checkpoint_data(b"not a torch file", "junk.pt")


# --------------------------------------------------------------------------- the one format

def _header(path) -> dict:
    """What anyone can read of a checkpoint without this project's code."""
    import json

    raw = torch.load(path, map_location="cpu", weights_only=True)
    assert set(raw) == {"light_hoi", "tensors"}
    assert all(isinstance(v, torch.Tensor) for v in raw["tensors"].values())
    return json.loads(raw["light_hoi"])


@pytest.fixture(scope="module")
def three_kinds(tiny_dataset, tmp_path_factory):
    """A run, an evaluator and a correspondence model, each written by its own code."""
    from conftest import train_tiny_run
    from light_model.evaluate.evaluator import EvaluatorConfig, train_evaluator
    from pipeline.correspondence.model import Canonicaliser
    from pipeline.correspondence.train import Checkpoint, TrainConfig

    d = tmp_path_factory.mktemp("kinds")
    run = train_tiny_run(tiny_dataset, d / "run") / "checkpoint.pt"
    evaluator = d / "evaluator.pt"
    train_evaluator(tiny_dataset, evaluator, EvaluatorConfig(width=32, ff=64, layers=1, heads=4, latent=16, steps=3,
                                                             batch_size=4, warmup_steps=1))
    config = TrainConfig()
    torch.manual_seed(0)
    corr = d / "corr.pt"
    Checkpoint(Canonicaliser(config.model), "box", ["box-a", "box-b"], config, "v-test", [1.0, 0.5], 2.0).save(corr)
    return {"run": run, "evaluator": evaluator, "correspondence": corr}


def _loaders():
    from light_model.checkpoint import load_run
    from light_model.evaluate.evaluator import load_evaluator
    from pipeline.correspondence.train import Checkpoint

    return {"run": lambda p: load_run(p).older, "evaluator": lambda p: load_evaluator(p).meta["older"],
            "correspondence": lambda p: Checkpoint.load(p).older}


def test_each_kind_is_tensors_plus_a_json_of_config_provenance_and_format(three_kinds):
    from light_model.checkpoint import load_checkpoint

    run = _header(three_kinds["run"])
    assert (run["kind"], run["format"]) == ("run", 2)
    assert run["payload"]["config"]["model"]["width"] == 32 and run["payload"]["step"] == 2
    assert run["payload"]["code_version"] and run["payload"]["dataset"]["lock_sha256"]
    assert run["payload"]["model"]  # the weights are references into the tensors
    assert all(set(v) == {"$tensor"} for v in run["payload"]["model"].values())
    ev = _header(three_kinds["evaluator"])
    assert (ev["kind"], ev["format"]) == ("evaluator", 2) and ev["payload"]["config"]["width"] == 32
    corr = _header(three_kinds["correspondence"])
    assert (corr["kind"], corr["format"]) == ("correspondence", 2)
    assert corr["payload"]["category"] == "box" and corr["payload"]["code_version"] == "v-test"
    for kind, load in _loaders().items():
        assert load(three_kinds[kind]) is None, kind  # the current format: nothing to name
    # the optimiser state's integer keys and the scheduler's state come back as written
    ckpt = load_checkpoint(three_kinds["run"])
    assert all(isinstance(k, int) for k in ckpt["optimiser"]["state"])
    assert isinstance(ckpt["optimiser"]["state"][0]["exp_avg"], torch.Tensor)


def test_older_checkpoints_of_each_kind_still_load_and_are_named(three_kinds, tmp_path):
    from light_model.checkpoint import load_checkpoint, load_run
    from light_model.evaluate.evaluator import load_evaluator
    from pipeline.checkpoints import read_checkpoint

    # what each kind's code wrote before the JSON header: its nested dict, straight into torch.save
    run = load_checkpoint(three_kinds["run"])
    torch.save({"format": 1, **run}, tmp_path / "run.pt")
    ev = read_checkpoint(three_kinds["evaluator"], "evaluator", "ev").payload
    torch.save({"format": "light-hoi-evaluator/1", **ev}, tmp_path / "evaluator.pt")
    corr = read_checkpoint(three_kinds["correspondence"], "correspondence", "corr").payload
    torch.save(corr, tmp_path / "correspondence.pt")
    for kind, load in _loaders().items():
        older = load(tmp_path / f"{kind}.pt")
        assert older and older.startswith(f"an older {kind} checkpoint of this project"), (kind, older)
    old, new = load_run(tmp_path / "run.pt"), load_run(three_kinds["run"])
    for k, v in new.model.state_dict().items():
        assert torch.equal(v, old.model.state_dict()[k]), k
    assert load_evaluator(tmp_path / "evaluator.pt").config == load_evaluator(three_kinds["evaluator"]).config


def test_a_checkpoint_of_another_kind_or_damaged_is_named(three_kinds, tmp_path):
    import json

    from pipeline.checkpoints import checkpoint_bytes

    loaders = _loaders()
    with pytest.raises(ValueError, match="an evaluator checkpoint, not a run checkpoint"):
        loaders["run"](three_kinds["evaluator"])
    with pytest.raises(ValueError, match="a run checkpoint, not a correspondence checkpoint"):
        loaders["correspondence"](three_kinds["run"])
    raw = torch.load(three_kinds["evaluator"], weights_only=True)
    missing = dict(raw, tensors={k: v for i, (k, v) in enumerate(raw["tensors"].items()) if i})
    extra = dict(raw, tensors={**raw["tensors"], "stray": torch.zeros(1)})
    header = json.loads(raw["light_hoi"])
    newer = dict(raw, light_hoi=json.dumps({**header, "format": 9}))
    for name, bad, match in (("missing", missing, "names tensor"), ("extra", extra, "does not name"),
                             ("junk", dict(raw, light_hoi="{"), "JSON header"), ("newer", newer, "format 9")):
        torch.save(bad, tmp_path / f"{name}.pt")
        with pytest.raises(ValueError, match=match):
            loaders["evaluator"](tmp_path / f"{name}.pt")
    odd = dict(raw, light_hoi=json.dumps({**header, "payload": {"w": {"$tensor": [1]}, "p": {"$pairs": 3}}}))
    torch.save(odd, tmp_path / "odd.pt")
    with pytest.raises(ValueError, match="odd.pt: damaged"):  # a ValueError, so that --resume passes it over
        loaders["evaluator"](tmp_path / "odd.pt")
    big = torch.arange(1000.0)
    assert len(checkpoint_bytes("run", 2, {"w": big[:2]})) == len(checkpoint_bytes("run", 2, {"w": big[:2].clone()}))
    with pytest.raises(TypeError, match="field config/when: date is neither"):
        import datetime

        checkpoint_bytes("run", 2, {"config": {"when": datetime.date(2026, 1, 1)}})
    assert checkpoint_bytes("run", 2, {"w": torch.ones(2)}) == checkpoint_bytes("run", 2, {"w": torch.ones(2)})
