"""Memorisation (issue 30, part 1): the `tiny` model trained on 8 sequences (64-frame windows from
frame 0, batch 8, lr 3e-3) in canonical frames with the bone term (`data.frame: canonical`,
`loss.bone: 30`, 6,000 steps: about 5.5 minutes on 2 cores) and asked for exactly those captions,
objects, body shapes and lengths gives them back, raw: at 50 and 500 DDIM steps, without guidance
and with LIGHT's, mean joint error <= 1.5 cm without guidance and <= 2.5 cm with it, jitter <= 1.3x
the originals', bone-length variation <= 3 mm.

The longest test of ``make test`` (about 6 minutes on one core, as an xdist worker runs it):
marked ``first``, so that one worker starts it while the other runs the rest;
``make test-memorise`` runs it alone."""

import sys
from pathlib import Path

import pytest

from conftest import ROOT

pytestmark = [pytest.mark.slow, pytest.mark.first]


def test_a_memorised_run_gives_its_motions_back(tmp_path):
    sys.path.insert(0, str(ROOT / "benchmarks"))
    import memorise
    from light_model.train import train

    ds = memorise.dataset(tmp_path / "work")
    config = memorise.config(6000, {"data": {"frame": "canonical"}, "loss": {"bone": 30.0}})
    train(ds, tmp_path / "run", config, say=lambda m: None)
    found = memorise.evaluate(Path(tmp_path / "run"), ds, memorise.SETTINGS)
    for name, r in found.items():
        if name.startswith("oneshot"):
            continue
        bound = 1.5 if name.startswith("none") else 2.5
        assert r["joint_error_cm"] <= bound, (name, r)
        assert r["jitter_ratio"] <= 1.3, (name, r)
        assert r["bone_mm"] <= 3.0, (name, r)
