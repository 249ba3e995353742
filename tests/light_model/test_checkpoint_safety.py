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
