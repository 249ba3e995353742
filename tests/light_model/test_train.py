"""The trainer: its losses against slow, obvious code and known answers, the noise levels, the LR
schedule, learning (overfitting 4 windows), exact resume (in process and after SIGKILL mid-epoch),
two DDP processes, and bad input through the command line."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from conftest import ROOT, write_recipe
from light_model.data import Normaliser
from light_model.frame import FRAME
from light_model.schedule import NoiseSchedule, ScheduleConfig
from light_model.checkpoint import CHECKPOINT, load_checkpoint
from light_model.config import LossConfig, OptimConfig, config_from_dict, train_config
from light_model.loss import contact_error, denoising_weight, losses, velocity_error
from light_model.frame import feature_levels
from light_model.train import lr_factor, noisy_input, train
from pipeline.skeleton import FOOT_JOINTS
from pipeline.rotation import matrix_to_rot6d, rotation_about_y

IDENTITY = Normaliser(np.zeros(FRAME, np.float32), np.ones(FRAME, np.float32))
QUIET = {"log_every": 1, "val_windows": 8, "ckpt_every": 1000}


def _cli(*args, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "flows.cli", *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=600, **kw)


def _frames(joints, rot6d, trans) -> torch.Tensor:
    """(N, L, 195) frames of joints (N, L, 52, 3), object rot6d (N, L, 6), translation (N, L, 3)."""
    N, L = joints.shape[:2]
    x = torch.zeros(N, L, FRAME)
    x[..., :156] = joints.reshape(N, L, 156)
    x[..., 186:192], x[..., 192:195] = rot6d, trans
    return x


# ------------------------------------------------------------------------------ losses


def test_velocity_error_is_the_formula():
    g = torch.Generator().manual_seed(0)
    p, t = torch.randn(2, 6, 4, 3, generator=g), torch.randn(2, 6, 4, 3, generator=g)
    m = (torch.rand(2, 5, 4, generator=g) > 0.3).float()
    total, count = velocity_error(p, t, m)
    want = torch.zeros(2)
    for n in range(2):
        for s in range(1, 6):
            for j in range(4):
                d = (p[n, s, j] - p[n, s - 1, j]) - (t[n, s, j] - t[n, s - 1, j])
                want[n] += m[n, s - 1, j] * (d ** 2).sum()
    torch.testing.assert_close(total, want)
    torch.testing.assert_close(count, m.reshape(2, -1).sum(1))


def test_contact_error_measures_to_the_posed_object():
    R = torch.from_numpy(rotation_about_y(np.array([np.pi / 2]))[0]).float()  # x -> -z
    t = torch.tensor([1.0, 0.5, -2.0])
    points = torch.tensor([[[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]]])  # (1, 2, 3) in the object frame
    joints = torch.zeros(1, 3, 52, 3)
    on_second = R @ points[0, 1] + t
    joints[0, 0, 5] = on_second + torch.tensor([0.0, 0.1, 0.0])  # 0.1 above the second point
    joints[0, 1, 7] = t + torch.tensor([0.0, 0.0, 0.2])  # 0.2 from the first (nearer than the second: 1.02)
    joints[0, 2, 9] = on_second + 5.0  # far, but not in contact: not counted
    contacts = torch.zeros(1, 3, 52, dtype=torch.bool)
    contacts[0, 0, 5] = contacts[0, 1, 7] = True
    total, count = contact_error(joints, contacts, R.expand(1, 3, 3, 3), t.expand(1, 3, 3), points)
    torch.testing.assert_close(total, torch.tensor([0.1 ** 2 + 0.2 ** 2]))
    assert count.tolist() == [2.0]


def test_losses_count_real_frames_only_and_weight_as_the_paper():
    g = torch.Generator().manual_seed(1)
    N, L = 2, 7
    x0 = _frames(torch.randn(N, L, 52, 3, generator=g), torch.from_numpy(matrix_to_rot6d(
        rotation_about_y(np.zeros((N, L))))).float(), torch.randn(N, L, 3, generator=g))
    pred = x0 + 0.1 * torch.randn(N, L, FRAME, generator=g)
    mask = torch.ones(N, L, dtype=torch.bool)
    mask[1, 4:] = False
    pred[1, 4:] = 1e6  # padded frames: never counted
    contacts = torch.zeros(N, L, 52, dtype=torch.bool)
    contacts[:, :, 20] = True
    feet = torch.zeros(N, L, 4, dtype=torch.bool)
    feet[0, 3:] = True
    batch = {"mask": mask, "contacts": contacts, "foot_contacts": feet,
             "object_points": torch.randn(N, 16, 3, generator=g)}
    out = losses(pred, x0, batch, IDENTITY, LossConfig())
    assert all(np.isfinite(float(v)) for v in out.values())
    real = mask[..., None].expand(N, L, FRAME)
    torch.testing.assert_close(out["x0"], ((pred - x0)[real] ** 2).mean())
    torch.testing.assert_close(out["object"], ((pred - x0)[..., 186:][mask] ** 2).mean())
    # foot term by hand: sample 0, frames 3..6 in contact, pairs (2,3)..(5,6)
    pj, gj = pred[0, :, :156].reshape(L, 52, 3), x0[0, :, :156].reshape(L, 52, 3)
    terms = [((pj[t, f] - pj[t - 1, f]) - (gj[t, f] - gj[t - 1, f])).pow(2).sum()
             for t in range(3, L) for f in FOOT_JOINTS]
    torch.testing.assert_close(out["fs"], torch.stack(terms).mean())
    # velocity term by hand: over the pairs of real frames, the mean over (pair, joint) of the joints'
    # squared velocity error, plus the means over pairs of the translation's and the 6D rotation's
    P, G = pred.double(), x0.double()
    pairs = [(n, t) for n in range(N) for t in range(1, L) if mask[n, t] and mask[n, t - 1]]

    def vel(cols, n, t):
        return ((P[n, t, cols] - P[n, t - 1, cols]) - (G[n, t, cols] - G[n, t - 1, cols])).pow(2)

    joint_v = torch.stack([vel(slice(0, 156), n, t).reshape(52, 3).sum(1) for n, t in pairs]).mean()
    trans_v = torch.stack([vel(slice(192, 195), n, t).sum() for n, t in pairs]).mean()
    rot_v = torch.stack([vel(slice(186, 192), n, t).sum() for n, t in pairs]).mean()
    torch.testing.assert_close(out["v"].double(), joint_v + trans_v + rot_v, rtol=1e-5, atol=1e-7)
    # contact term by hand: joint 20 in contact in every real frame; the true pose is the identity
    # turn and x0's translation, so the points sit at points + t
    pts = batch["object_points"].double()
    cont = [((P[n, t, 60:63] - (pts[n] + G[n, t, 192:195])).pow(2).sum(1)).min()
            for n in range(N) for t in range(L) if mask[n, t]]
    torch.testing.assert_close(out["cont"].double(), torch.stack(cont).mean(), rtol=1e-5, atol=1e-7)
    c = LossConfig()
    torch.testing.assert_close(out["loss"], out["x0"] + c.fs * out["fs"] + c.v * out["v"] + c.cont * out["cont"])
    public = losses(pred, x0, batch, IDENTITY, replace(c, weighting="public"))
    torch.testing.assert_close(public["loss"], (out["body"] + out["hand"] + 0.6 * out["object"] + 0.3 * out["cont"]
                                                + 0.4 * out["fs"]) / 1.6)
    summed = losses(pred, x0, batch, IDENTITY, replace(c, reduction="sum"))
    torch.testing.assert_close(summed["fs"], torch.stack(terms).sum() / N)  # per sample sums, batch mean
    # a perfect prediction costs only the contact term (the joints are not on the random points)
    zero = losses(x0, x0, batch, IDENTITY, c)
    assert float(zero["x0"]) == 0 and float(zero["fs"]) == 0 and float(zero["v"]) == 0 and float(zero["cont"]) > 0
    torch.testing.assert_close(zero["loss"], c.cont * zero["cont"])
    # the bone term (off by default: not in the parts): over real frames and the 51 (child, parent)
    # bones, the mean squared difference of the lengths, by hand
    assert "bone" not in out
    boned = losses(pred, x0, batch, IDENTITY, replace(c, bone=10.0))
    from pipeline.skeleton import PARENTS

    def length(J, n, t, j):
        return (J[n, t, 3 * j:3 * j + 3] - J[n, t, 3 * int(PARENTS[j]):3 * int(PARENTS[j]) + 3]).norm()

    bone = torch.stack([(length(P, n, t, j) - length(G, n, t, j)) ** 2 for n in range(N) for t in range(L)
                        if mask[n, t] for j in range(1, 52)]).mean()
    torch.testing.assert_close(boned["bone"].double(), bone, rtol=1e-4, atol=1e-9)
    torch.testing.assert_close(boned["loss"], out["loss"] + 10.0 * boned["bone"])
    # the offsets term (off by default): the mean over real frames, bones and coordinates of the
    # squared bone-vector error, each coordinate divided by its spread, by hand
    assert "offsets" not in out
    spread = 0.01 + torch.rand(51, 3, generator=g)
    with pytest.raises(ValueError, match="offset_spread"):
        losses(pred, x0, batch, IDENTITY, replace(c, offsets=2.0))
    off = losses(pred, x0, batch, IDENTITY, replace(c, offsets=2.0), offset_spread=spread)

    def vec(J, n, t, j):
        return J[n, t, 3 * j:3 * j + 3] - J[n, t, 3 * int(PARENTS[j]):3 * int(PARENTS[j]) + 3]

    offsets = torch.stack([((vec(P, n, t, j) - vec(G, n, t, j)) / spread[j - 1].double()) ** 2 for n in range(N)
                           for t in range(L) if mask[n, t] for j in range(1, 52)]).mean()
    torch.testing.assert_close(off["offsets"].double(), offsets, rtol=1e-4, atol=1e-9)
    torch.testing.assert_close(off["loss"], out["loss"] + 2.0 * off["offsets"])


def test_the_v_loss_is_the_mse_of_v():
    """With prediction = "v" the denoising term, computed on x0, is the plain MSE between the v the
    heads predicted and the true v = sqrt(abar) eps - sqrt(1 - abar) x0 (written out here)."""
    g = torch.Generator().manual_seed(2)
    N, L = 2, 6
    sched = NoiseSchedule(ScheduleConfig(levels=50))
    x0 = torch.randn(N, L, FRAME, generator=g)
    eps = torch.randn(N, L, FRAME, generator=g)
    lv = torch.randint(1, 51, (N, 1, 3), generator=g).expand(N, L, 3)
    lf = feature_levels(lv, ((0, 66), (66, 186), (186, 195)))
    a = torch.as_tensor(sched.alpha_bar, dtype=torch.float32)[lf]
    x_t = a.sqrt() * x0 + (1 - a).sqrt() * eps
    v_pred = a.sqrt() * eps - (1 - a).sqrt() * x0 + 0.1 * torch.randn(N, L, FRAME, generator=g)
    x0_pred = a.sqrt() * x_t - (1 - a).sqrt() * v_pred
    batch = {"mask": torch.ones(N, L, dtype=torch.bool), "contacts": torch.zeros(N, L, 52, dtype=torch.bool),
             "foot_contacts": torch.zeros(N, L, 4, dtype=torch.bool), "object_points": torch.zeros(N, 4, 3)}
    c = LossConfig(fs=0, v=0, cont=0)
    slices = ((0, 66), (66, 186), (186, 195))
    weight = denoising_weight("v", sched, lv, slices, x0)
    out = losses(x0_pred, x0, batch, IDENTITY, c, weight)
    v_true = a.sqrt() * eps - (1 - a).sqrt() * x0
    torch.testing.assert_close(out["loss"], ((v_pred - v_true) ** 2).mean(), rtol=1e-3, atol=1e-6)
    torch.testing.assert_close(out["x0"], ((x0_pred - x0) ** 2).mean())  # logged unweighted
    assert denoising_weight("x0", sched, lv, slices, x0) is None
    capped = denoising_weight("v", sched, lv, slices, x0, cap=5.0)
    torch.testing.assert_close(capped, weight.clamp_max(5.0))
    assert float(weight.max()) > 5.0  # the cap bites on these levels


def test_noise_levels_are_per_modality_constant_in_time_and_maximal_on_padding():
    sched = NoiseSchedule(ScheduleConfig(levels=50))
    slices = ((0, 66), (66, 186), (186, 195))
    x0 = torch.randn(64, 9, FRAME)
    mask = torch.ones(64, 9, dtype=torch.bool)
    mask[:, 6:] = False
    gen = torch.Generator().manual_seed(3)
    x_t, lv = noisy_input(x0, mask, sched, 3, slices, gen)
    assert lv.shape == (64, 9, 3) and int(lv.min()) >= 1 and int(lv.max()) <= 50
    assert (lv[:, 6:] == 50).all() and (lv[:, :6] == lv[:, :1]).all()  # constant over the real frames
    assert len({tuple(r) for r in lv[:, 0].tolist()}) > 40  # the modalities' levels are drawn independently
    gen = torch.Generator().manual_seed(3)
    torch.randint(1, 51, (64, 1, 3), generator=gen)
    noise = torch.randn(x0.shape, generator=gen)
    ab = torch.as_tensor(sched.alpha_bar, dtype=torch.float32)[feature_levels(lv, slices)]
    torch.testing.assert_close(x_t, ab.sqrt() * x0 + (1 - ab).sqrt() * noise)
    assert feature_levels(lv, slices)[0, 0, 65] == lv[0, 0, 0] and feature_levels(lv, slices)[0, 0, 186] == lv[0, 0, 2]


def test_lr_warms_up_then_decays_to_the_floor():
    o = OptimConfig(lr=1e-3, warmup_steps=10, warmup_start=0.05, decay_steps=110, min_lr=1e-5)
    assert lr_factor(0, o) == pytest.approx(0.05) and lr_factor(5, o) == pytest.approx(0.525)
    assert lr_factor(10, o) == pytest.approx(1.0) and lr_factor(60, o) == pytest.approx((1e-5 + (1e-3 - 1e-5) / 2) / 1e-3)
    assert lr_factor(110, o) == pytest.approx(0.01) and lr_factor(500, o) == pytest.approx(0.01)


def test_config_overrides_are_checked():
    cfg = train_config("tiny", {"seed": 3, "model": {"width": 32}, "data": {"categories": ["box"]},
                                "run": {"val_levels": [10, 20]}})
    assert cfg.model.width == 32 and cfg.data.categories == ("box",) and cfg.run.val_levels == (10, 20)
    assert config_from_dict(cfg.to_dict()) == cfg
    assert train_config("paper").model.layers == 8 and train_config("paper").data.length == 300
    for bad, match in [({"modle": {}}, "unknown section 'modle'"), ({"optim": {"lr_": 1}}, r"config.optim: unknown field\(s\) \['lr_'\]"),
                       ({"optim": {"batch_size": 0}}, "optim.batch_size: must be a positive integer"),
                       ({"loss": {"weighting": "snr"}}, "loss.weighting"), ({"model": {"heads": 3}}, "model.width")]:
        with pytest.raises(ValueError, match=match):
            train_config("tiny", bad)


# ------------------------------------------------------------------------------ training runs


@pytest.fixture(scope="module")
def four_sequences(tmp_path_factory) -> Path:
    from pipeline.ingest import ingest
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    folder = tmp_path_factory.mktemp("four")
    recipe = write_recipe(folder, sources=[{"kind": "synthetic", "num_sequences": 4, "seed": 0}],
                          split={"by": "sequence", "test_fraction": 0.0})
    ingest(Recipe.load(recipe, CATEGORIES).with_output(folder / "ds"))
    return folder / "ds"


def _records(run: Path) -> list[dict]:
    return [json.loads(ln) for ln in (run / "metrics.jsonl").read_text().splitlines()]


class _Board:
    """Stands in for TensorBoard's SummaryWriter (the package is not a dependency)."""

    def __init__(self):
        self.scalars, self.closed = [], False

    def add_scalar(self, tag, value, step):
        self.scalars.append((tag, value, step))

    def flush(self):
        pass

    def close(self):
        self.closed = True


@pytest.mark.slow
def test_overfits_four_windows(four_sequences, tmp_path, monkeypatch):
    import light_model.train as train_module

    board = _Board()
    monkeypatch.setattr(train_module, "tensorboard_writer", lambda run_dir: board)
    steps = 120  # final loss 0.025, 0.021 of the first, here
    cfg = train_config("tiny", {"data": {"length": 64, "start": "first"}, "loss": {"text_dropout": 0.0},
                                "optim": {"batch_size": 4, "lr": 5e-3, "warmup_steps": 10, "decay_steps": steps},
                                "run": {"log_every": 10, "val_split": "none", "ckpt_every": steps}})
    r = train(four_sequences, tmp_path / "run", cfg, steps=steps, say=lambda m: None)
    logs = [x for x in _records(tmp_path / "run") if x["kind"] == "train"]
    first, final = logs[0]["loss"], logs[-1]["loss"]
    assert r.step == steps and final < 0.04 and final < 0.03 * first, (first, final)
    # the same scalars went to TensorBoard
    assert [(t, v, s) for t, v, s in board.scalars if t == "train/loss"] == [("train/loss", x["loss"], x["step"]) for x in logs]
    assert board.closed


def _short(**over) -> dict:
    """A tiny config that runs a step in a few hundredths of a second."""
    cfg = {"model": {"width": 32, "ff": 64}, "data": {"length": 40, "shuffle_groups": 1},
           "optim": {"batch_size": 4, "warmup_steps": 2, "decay_steps": 20}, "run": dict(QUIET)}
    for k, v in over.items():
        cfg.setdefault(k, {}).update(v)
    return cfg


def _same_weights(a: Path, b: Path) -> None:
    ca, cb = load_checkpoint(a / CHECKPOINT), load_checkpoint(b / CHECKPOINT)
    assert ca["step"] == cb["step"] and ca["samplers"] == cb["samplers"]
    for part in ("model", "ema"):
        for k in ca[part]:
            assert torch.equal(ca[part][k], cb[part][k]), (part, k)
    sa, sb = ca["optimiser"]["state"], cb["optimiser"]["state"]
    assert all(torch.equal(sa[i]["exp_avg_sq"], sb[i]["exp_avg_sq"]) for i in sa)


def _train_logs(run: Path) -> list[dict]:
    return [{k: v for k, v in x.items() if k not in ("windows_per_s", "seconds")} for x in _records(run) if x["kind"] == "train"]


def test_resume_continues_exactly(tiny_dataset, tmp_path):
    cfg = train_config("tiny", _short())
    quiet = lambda m: None  # noqa: E731
    train(tiny_dataset, tmp_path / "whole", cfg, steps=10, say=quiet)
    half = train(tiny_dataset, tmp_path / "half", cfg, steps=5, say=quiet)
    assert half.step == 5
    state = load_checkpoint(tmp_path / "half" / CHECKPOINT)["samplers"][0]
    assert state["position"] > 0  # stopped inside an epoch
    # resumed with other workers (the run section may change): the same windows, the same bits
    train(tiny_dataset, tmp_path / "half", None, resume=True, steps=10, run={"workers": 1}, say=quiet)
    _same_weights(tmp_path / "whole", tmp_path / "half")
    assert _train_logs(tmp_path / "whole") == _train_logs(tmp_path / "half")


def test_loader_workers_are_kept_across_epochs_and_read_each_epochs_windows(tiny_dataset, tmp_path, monkeypatch):
    """run.workers 2 over several epochs: one DataLoader for the whole run with persistent workers
    (not started again each epoch), and the same windows, in the same order, with the same bits, as
    without workers: a kept worker reads the epoch each index names."""
    import light_model.train as train_module

    made = []

    class Counted(torch.utils.data.DataLoader):
        def __init__(self, *args, **kw):
            made.append(kw)
            super().__init__(*args, **kw)

    monkeypatch.setattr(train_module.torch.utils.data, "DataLoader", Counted)

    def seen(workers):
        cfg = train_config("tiny", _short(optim={"steps": 12}, run={"workers": workers, "val_split": "none"}))
        t = train_module.Trainer.create(tiny_dataset, tmp_path / f"w{workers}", cfg)
        got = []
        t.run(on_batch=lambda step, b: got.append((t.batches.sampler.epoch, b["sequence_id"], b["start"], b["x"])))
        t.close()
        return got

    with_workers = seen(2)
    assert len(made) == 1 and made[0]["num_workers"] == 2 and made[0]["persistent_workers"] is True
    without = seen(0)
    assert len(made) == 2 and made[1]["persistent_workers"] is False
    assert len({e for e, *_ in without}) >= 3  # the run spans several epochs
    assert len(with_workers) == len(without) == 12
    for (ea, ida, sa, xa), (eb, idb, sb, xb) in zip(with_workers, without, strict=True):
        assert (ea, ida) == (eb, idb)
        assert torch.equal(sa, sb) and torch.equal(xa, xb)


def test_the_last_checkpoints_are_kept_and_resume_takes_the_newest_that_loads(tiny_dataset, tmp_path):
    """run.keep 3 with a checkpoint every 2 steps: checkpoint.pt (step 10) and the copies of steps
    8 and 6. A damaged newest copy (a bad late save) is passed over, named: the run resumes from
    step 8 and ends with the uninterrupted run's weights."""
    from light_model.checkpoint import kept_checkpoints

    quiet = lambda m: None  # noqa: E731
    cfg = train_config("tiny", _short(run={"ckpt_every": 2, "keep": 3}))
    train(tiny_dataset, tmp_path / "whole", cfg, steps=10, say=quiet)
    kept = kept_checkpoints(tmp_path / "whole")
    assert [p.name for p in kept] == [CHECKPOINT, "checkpoint-00000008.pt", "checkpoint-00000006.pt"]
    assert [load_checkpoint(p)["step"] for p in kept] == [10, 8, 6]
    shutil.copytree(tmp_path / "whole", tmp_path / "damaged")
    newest = tmp_path / "damaged" / CHECKPOINT
    newest.write_bytes(newest.read_bytes()[:1000])  # cut short
    said = []
    train(tiny_dataset, tmp_path / "damaged", None, resume=True, steps=10, say=said.append)
    assert any("passed over" in m and CHECKPOINT in m for m in said)
    assert load_checkpoint(newest)["step"] == 10
    _same_weights(tmp_path / "whole", tmp_path / "damaged")
    # keep 1: only checkpoint.pt
    train(tiny_dataset, tmp_path / "one", train_config("tiny", _short(run={"ckpt_every": 2, "keep": 1})), steps=6,
          say=quiet)
    assert [p.name for p in kept_checkpoints(tmp_path / "one")] == [CHECKPOINT]
    for name in ("checkpoint-00000008.pt", "checkpoint-00000006.pt"):
        (tmp_path / "damaged" / name).write_bytes(b"junk")
    newest.write_bytes(b"junk")
    with pytest.raises(ValueError, match="no checkpoint .* loads"):
        train(tiny_dataset, tmp_path / "damaged", None, resume=True, steps=12, say=quiet)


@pytest.mark.slow
def _inside_an_epoch(ckpt: dict) -> bool:
    return ckpt["step"] >= 6 and ckpt["samplers"][0]["position"] > 0


def test_a_run_killed_mid_epoch_resumes_exactly(tiny_dataset, tmp_path):
    cfg = tmp_path / "cfg.yaml"
    cfg.write_text(yaml.safe_dump(_short(run={"ckpt_every": 3, "log_every": 3, "val_every": 1000})))
    steps = 30  # a kill lands near step 6; a step takes ~0.1 s here
    common = ["--dataset", str(tiny_dataset), "--config", str(cfg), "--steps", str(steps), "--quiet"]
    # the uninterrupted run goes on beside the one to kill (their numbers do not depend on timing),
    # each process on one of the two cores (every run of the test with the same thread count)
    env = dict(os.environ, OMP_NUM_THREADS="1")
    whole = subprocess.Popen([sys.executable, "-m", "flows.cli", "train", "--out", str(tmp_path / "whole"), *common],
                             cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    run = tmp_path / "killed"
    child = subprocess.Popen([sys.executable, "-m", "flows.cli", "train", "--out", str(run), *common], cwd=ROOT,
                             env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:  # neither process outlives a failed assertion
        deadline = time.time() + 300
        while time.time() < deadline and child.poll() is None:
            if (run / CHECKPOINT).exists() and _inside_an_epoch(load_checkpoint(run / CHECKPOINT)):
                # frozen before it is looked at again: it may have written the next (an epoch's end) meanwhile
                child.send_signal(signal.SIGSTOP)
                if _inside_an_epoch(load_checkpoint(run / CHECKPOINT)):
                    break
                child.send_signal(signal.SIGCONT)
            time.sleep(0.02)
        assert child.poll() is None, "the run ended before it could be killed"
        child.send_signal(signal.SIGKILL)
        assert child.wait(60) == -signal.SIGKILL
        ckpt = load_checkpoint(run / CHECKPOINT)
        assert 6 <= ckpt["step"] < steps and ckpt["samplers"][0]["position"] > 0, ckpt["samplers"]
        again = _cli("train", "--out", str(run), "--dataset", str(tiny_dataset), "--resume", "--quiet", env=env)
        assert again.returncode == 0, again.stderr
        assert whole.wait(300) == 0, whole.stderr.read()
    finally:
        for p in (whole, child):
            if p.poll() is None:
                p.kill()
                p.wait()
    _same_weights(tmp_path / "whole", run)
    assert _train_logs(tmp_path / "whole") == _train_logs(run)  # steps logged after the checkpoint are dropped


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.slow
def test_two_ddp_processes_agree_and_read_disjoint_windows(tiny_dataset, tmp_path):
    script = tmp_path / "ddp.py"
    script.write_text(
        "import json, os, sys, torch\n"
        "from light_model.config import train_config\nfrom light_model.train import Trainer\n"
        "cfg = train_config('tiny', json.loads(sys.argv[3]))\n"
        "seen = []\n"
        "t = Trainer.create(sys.argv[1], sys.argv[2], cfg, say=lambda m: None)\n"
        "t.run(on_batch=lambda step, b: seen.extend((t.batches.sampler.epoch, s) for s in b['sequence_id']))\n"
        "torch.save({'model': t.model.state_dict(), 'seen': seen}, os.path.join(sys.argv[2], f\"rank-{t.dist.rank}.pt\"))\n"
        "t.close()\n")
    over = _short(data={"length": 40, "shuffle_groups": 1}, optim={"batch_size": 2, "steps": 4})
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nnodes", "1", "--nproc-per-node", "2",
                        "--master-addr", "127.0.0.1", "--master-port", str(_free_port()), str(script),
                        str(tiny_dataset), str(tmp_path / "run"), json.dumps(over)],
                       cwd=ROOT, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr[-3000:]
    ranks = [torch.load(tmp_path / "run" / f"rank-{i}.pt", weights_only=False) for i in (0, 1)]
    for k in ranks[0]["model"]:
        assert torch.equal(ranks[0]["model"][k], ranks[1]["model"][k]), k
    assert len(ranks[0]["seen"]) == len(ranks[1]["seen"]) == 8
    for epoch in {e for e, _ in ranks[0]["seen"]}:  # each epoch's windows are split between the ranks
        part = [{s for e, s in x["seen"] if e == epoch} for x in ranks]
        assert part[0] and not part[0] & part[1], epoch
    ckpt = load_checkpoint(tmp_path / "run" / CHECKPOINT)
    assert len(ckpt["samplers"]) == 2 and ckpt["step"] == 4
    assert torch.equal(ckpt["model"][next(iter(ckpt["model"]))], ranks[0]["model"][next(iter(ckpt["model"]))])


# ------------------------------------------------------------------------------ bad input


def test_bad_input_is_one_line_and_writes_nothing(tiny_dataset, tmp_path, capsys):
    from flows.cli import main

    def run_cli(*args):
        code = main(["train", *args])
        out, err = capsys.readouterr()
        return subprocess.CompletedProcess(args, code, out, err)

    def _one_line_error(r, match):
        lines = [ln for ln in r.stderr.strip().splitlines() if ln.strip()]
        assert r.returncode == 2 and len(lines) == 1 and lines[0].startswith("error: ") and match in lines[0], r.stderr

    def copy(name):
        d = tmp_path / name
        shutil.copytree(tiny_dataset, d)
        return d

    def cfg(**over):
        p = tmp_path / f"cfg-{len(list(tmp_path.glob('cfg-*')))}.yaml"
        p.write_text(yaml.safe_dump(over))
        return str(p)

    no_stats = copy("no-stats")
    (no_stats / "stats.json").unlink()
    newer = copy("newer")
    lock = json.loads((newer / "lock.json").read_text())
    lock["format_version"] = 99
    (newer / "lock.json").write_text(json.dumps(lock))
    cases = [
        (["--dataset", str(no_stats)], "stats.json"),
        (["--dataset", str(newer)], "format"),
        (["--dataset", str(tiny_dataset), "--config", cfg(data={"length": 100000})], "longer than every selected sequence"),
        (["--dataset", str(tiny_dataset), "--config", cfg(data={"categories": ["sofa"]})], "no accepted"),
        (["--dataset", str(tiny_dataset), "--config", cfg(data={"split": "val"})], "split 'val'"),
        (["--dataset", str(tiny_dataset), "--config", cfg(optim={"batch_size": 1000})], "optim.batch_size"),
        (["--dataset", str(tiny_dataset), "--config", cfg(optim={"momentum": 0.9})], "config.optim: unknown field"),
        (["--dataset", str(tmp_path / "nowhere")], "nowhere"),
    ]
    for i, (args, match) in enumerate(cases):
        out = tmp_path / f"run-{i}"
        _one_line_error(run_cli("--out", str(out), "--steps", "1", *args), match)
        assert not out.exists(), args
    # a run, then --resume with another model configuration, and a second run into the same folder
    run = tmp_path / "run"
    ok = run_cli("--dataset", str(tiny_dataset), "--out", str(run), "--steps", "2", "--quiet",
              "--config", cfg(**_short()))
    assert ok.returncode == 0 and ok.stdout == "" and ok.stderr == "", ok.stderr
    before = (run / CHECKPOINT).read_bytes()
    _one_line_error(run_cli("--dataset", str(tiny_dataset), "--out", str(run), "--resume", "--steps", "4",
                         "--config", cfg(**_short(model={"width": 64}))), "model.width: 32 != 64")
    _one_line_error(run_cli("--dataset", str(tiny_dataset), "--out", str(run), "--steps", "4"), "--resume")
    _one_line_error(run_cli("--dataset", str(tiny_dataset), "--out", str(tmp_path / "none"), "--resume"),
                    "no checkpoint.pt")
    assert (run / CHECKPOINT).read_bytes() == before


def test_resume_drops_log_lines_after_the_checkpoint_and_a_cut_line(tmp_path):
    from light_model.train import _truncate_log

    log = tmp_path / "metrics.jsonl"
    log.write_text('{"step": 1, "kind": "train"}\n{"step": 3, "kind": "validation"}\n{"step": 4, "kind": "train"}\n'
                   '{"step": 5, "ki')
    _truncate_log(log, 3)
    assert [json.loads(ln)["step"] for ln in log.read_text().splitlines()] == [1, 3]


def test_the_penetration_term_counts_only_depth_beyond_the_truths():
    """loss.pen (off by default): over the real frames taken and the object points, the sum of
    relu(depth - true depth)^2, depth inside the body's capsules (no hands), against
    pipeline.metrics' k-d tree depths; zero at the truth and for a body moved away; a body moved
    into the object pays, and the gradient takes it out. In losses(): the mean over a random
    PEN_POINTS of the points and every PEN_STRIDE-th frame, weighted by loss.pen."""
    from pipeline.body import BODY_CAPSULES
    from pipeline.metrics import capsule_depths
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence
    from light_model.loss import PEN_POINTS, PEN_STRIDE, penetration_error

    every = slice(None, None, 2)

    seq = synthetic_sequence(0, synthetic_objects(1, categories=("box",)), seed=0)
    N, L = 2, 9
    J = torch.tensor(seq.joints[:L], dtype=torch.float64)
    gj = torch.stack([J, J + torch.tensor([0.3, 0.0, 0.0], dtype=torch.float64)])  # (N, L, 52, 3)
    g = torch.Generator().manual_seed(4)
    # object points in a 30 cm cube 7-37 cm from the pelvis of frame 0 along z (the truth's body
    # already a little inside), in an object frame turned about its centre and moved per frame
    pts = (torch.rand(N, 80, 3, generator=g, dtype=torch.float64) - 0.5) * 0.3
    angle = torch.linspace(0, 0.5, L, dtype=torch.float64)
    R = torch.zeros(L, 3, 3, dtype=torch.float64)
    R[:, 0, 0], R[:, 0, 2], R[:, 1, 1], R[:, 2, 0], R[:, 2, 2] = angle.cos(), angle.sin(), 1, -angle.sin(), angle.cos()
    R = R[None].expand(N, L, 3, 3)
    t = gj[:, :1, 0].expand(N, L, 3) + torch.tensor([0.0, 0.0, 0.22], dtype=torch.float64)
    mask = torch.ones(N, L)
    mask[1, 6:] = 0
    shift = torch.tensor([0.0, 0.0, 0.12], dtype=torch.float64)  # the body 12 cm toward the object
    pj = gj + shift
    total, count = penetration_error(pj, R, t, gj, R, t, pts, mask, every)

    def depth(n, joints):  # (L', P): the slow k-d tree depths of the real frames taken
        frames = [f for f in range(0, L, 2) if mask[n, f]]
        return capsule_depths(pts[n].numpy(), R[n, frames].numpy(), t[n, frames].numpy(),
                              joints[n, frames].numpy(), BODY_CAPSULES)

    for n in range(N):
        assert (depth(n, gj) > 0).sum() > 20  # the truth's own depth is not penalised
        want = (np.clip(depth(n, pj) - depth(n, gj), 0, None) ** 2).sum()
        assert want > 0
        np.testing.assert_allclose(float(total[n]), want, rtol=1e-6)
    assert count.tolist() == [5 * 80, 3 * 80]
    zero, _ = penetration_error(gj, R, t, gj, R, t, pts, mask, every)
    away, _ = penetration_error(gj - shift, R, t, gj, R, t, pts, mask, every)
    assert zero.abs().max() == 0 and away.abs().max() == 0
    moved = pj.clone().requires_grad_(True)
    penetration_error(moved, R, t, gj, R, t, pts, mask, every)[0].sum().backward()
    assert moved.grad[..., 2].sum() > 0  # descent moves the body back (-z)
    step = moved.detach() - 1e-3 * moved.grad / moved.grad.abs().max()
    assert penetration_error(step, R, t, gj, R, t, pts, mask, every)[0].sum() < total.sum()
    # in losses(): only when asked, weighted by loss.pen, from the frames' joints and object pose
    x0 = torch.zeros(N, L, FRAME)
    x0[..., :156] = gj.reshape(N, L, 156).float()
    x0[..., 186:192] = torch.cat([R[..., :, 0], R[..., :, 1]], -1).float()  # 6D: the first two columns
    x0[..., 192:195] = t.float()
    pred = x0.clone()
    pred[..., :156] = pj.reshape(N, L, 156).float()
    batch = {"mask": mask.bool(), "contacts": torch.zeros(N, L, 52, dtype=torch.bool),
             "foot_contacts": torch.zeros(N, L, 4, dtype=torch.bool), "object_points": pts.float()}
    c = LossConfig()
    off = losses(pred, x0, batch, IDENTITY, c)
    assert "pen" not in off
    torch.manual_seed(7)
    on = losses(pred, x0, batch, IDENTITY, replace(c, pen=5.0))
    torch.manual_seed(7)  # the subset losses() draws: the same calls on the same generator
    pick, first = torch.randperm(80)[:PEN_POINTS], int(torch.randint(0, PEN_STRIDE, ()))
    frames = range(first, L, PEN_STRIDE)

    def want(pred_t):  # the mean over the terms, the prediction's object at pred_t (N, L, 3)
        total = sum((np.clip(capsule_depths(pts[n, pick].numpy(), R[n, f].numpy(), pred_t[n, f].numpy(),
                                            pj[n, f].numpy(), BODY_CAPSULES)
                             - capsule_depths(pts[n, pick].numpy(), R[n, f].numpy(), t[n, f].numpy(),
                                              gj[n, f].numpy(), BODY_CAPSULES), 0, None) ** 2).sum()
                    for n in range(N) for f in [[f for f in frames if mask[n, f]]])
        assert total > 0
        return total / (sum(len([f for f in frames if mask[n, f]]) for n in range(N)) * PEN_POINTS)

    np.testing.assert_allclose(float(on["pen"]), want(t), rtol=1e-4)
    torch.testing.assert_close(on["loss"], off["loss"] + 5.0 * on["pen"])
    # the predicted object 12 cm nearer the body still: loss.pen_pose "truth" (the default) places
    # the object by the truth's pose, "predicted" by the prediction's
    nearer = pred.clone()
    nearer[..., 192:195] -= shift.float()
    for pose, at in (("truth", t), ("predicted", t - shift)):
        torch.manual_seed(7)
        out = losses(nearer, x0, batch, IDENTITY, replace(c, pen=5.0, pen_pose=pose))
        np.testing.assert_allclose(float(out["pen"]), want(at), rtol=1e-4)
    assert want(t - shift) > 1.1 * want(t)  # the two differ


def test_an_epoch_without_a_full_batch_is_an_error_not_an_endless_loop(tiny_dataset, tmp_path, monkeypatch):
    """Epoch 0 checked when the run is made, a later epoch shorter than a batch (a rank's share
    can change from epoch to epoch) stops the run with the epoch named, instead of asking the
    loader for it again and again."""
    from light_model.data import WindowDataset

    made = WindowDataset.set_epoch

    def short_later(self, epoch):
        made(self, epoch)
        if epoch >= 1:
            p = self._plan
            p.rows, p.starts, p.caption_seeds = p.rows[:3], p.starts[:3], p.caption_seeds[:3]

    monkeypatch.setattr(WindowDataset, "set_epoch", short_later)
    before = signal.signal(signal.SIGALRM, lambda *a: pytest.fail("the run went on asking for epoch 1"))
    signal.alarm(120)
    try:
        with pytest.raises(ValueError, match="optim.batch_size: 4 is more than the 3 windows of epoch 1"):
            train(tiny_dataset, tmp_path / "run", train_config("tiny", _short(run={"val_split": "none"})),
                  steps=50, say=lambda m: None)
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, before)


def _nan_at(monkeypatch, bad_steps):
    """losses() whose total is NaN at the training steps ``bad_steps`` (counted from 1)."""
    import light_model.train as train_module

    real, calls = train_module.losses, []

    def losses(*args, **kw):
        parts = real(*args, **kw)
        calls.append(1)
        if len(calls) in bad_steps:
            parts["loss"] = parts["loss"] * float("nan")
        return parts

    monkeypatch.setattr(train_module, "losses", losses)


def test_a_step_with_a_non_finite_gradient_changes_no_weight(tiny_dataset, tmp_path, monkeypatch):
    cfg = train_config("tiny", _short(run={"val_split": "none"}))
    quiet = lambda m: None  # noqa: E731
    train(tiny_dataset, tmp_path / "clean", cfg, steps=2, say=quiet)
    _nan_at(monkeypatch, {3, 4})
    train(tiny_dataset, tmp_path / "nan", cfg, steps=4, say=quiet)
    a, b = load_checkpoint(tmp_path / "clean" / CHECKPOINT), load_checkpoint(tmp_path / "nan" / CHECKPOINT)
    assert b["step"] == 4 and all(torch.isfinite(v).all() for v in b["model"].values())
    for part in ("model", "ema"):
        for k in a[part]:
            assert torch.equal(a[part][k], b[part][k]), (part, k)
    sa, sb = a["optimiser"]["state"], b["optimiser"]["state"]
    assert all(torch.equal(sa[i]["exp_avg"], sb[i]["exp_avg"]) for i in sa)
    logged = {r["step"]: r["skipped"] for r in _records(tmp_path / "nan") if r["kind"] == "train"}
    assert logged == {1: 0, 2: 0, 3: 1, 4: 1}


def test_non_finite_gradients_in_a_row_stop_the_run_and_keep_the_checkpoint(tiny_dataset, tmp_path, monkeypatch):
    cfg = train_config("tiny", _short(optim={"nonfinite_patience": 3}, run={"val_split": "none", "ckpt_every": 2}))
    _nan_at(monkeypatch, set(range(4, 100)))
    with pytest.raises(ValueError, match=r"not finite for 3 steps in a row \(steps 4-6, loss nan\)"):
        train(tiny_dataset, tmp_path / "run", cfg, steps=20, say=lambda m: None)
    kept = load_checkpoint(tmp_path / "run" / CHECKPOINT)
    assert kept["step"] == 4 and all(torch.isfinite(v).all() for v in kept["model"].values())


def test_sigterm_finishes_the_step_writes_a_checkpoint_and_resume_goes_on_exactly(tiny_dataset, tmp_path):
    cfg = train_config("tiny", _short(run={"val_split": "none"}))
    quiet = lambda m: None  # noqa: E731
    before = signal.getsignal(signal.SIGTERM)
    train(tiny_dataset, tmp_path / "whole", cfg, steps=10, say=quiet)

    def notice(step, batch):
        if step == 3:  # and a copy of it (torchrun passes on a signal that its processes got too)
            os.kill(os.getpid(), signal.SIGTERM)
            os.kill(os.getpid(), signal.SIGTERM)

    said = []
    stopped = train(tiny_dataset, tmp_path / "half", cfg, steps=10, say=said.append, on_batch=notice)
    assert stopped.signal == signal.SIGTERM and stopped.step == 4
    assert signal.getsignal(signal.SIGTERM) is before  # the handler as it was
    assert any("stopped by SIGTERM after step 4: checkpoint written" in m for m in said)
    assert load_checkpoint(tmp_path / "half" / CHECKPOINT)["step"] == 4  # ckpt_every 1000: written for the stop
    done = train(tiny_dataset, tmp_path / "half", None, resume=True, steps=10, say=quiet)
    assert done.signal is None and done.step == 10
    _same_weights(tmp_path / "whole", tmp_path / "half")
    assert _train_logs(tmp_path / "whole") == _train_logs(tmp_path / "half")


@pytest.fixture
def default_sigint():
    """SIGINT with Python's own handler during the test, as a terminal's Ctrl-C finds it; the
    worker's handler put back after. The trainer leaves an ignored SIGINT ignored, and a test suite
    started as a background job of a non-interactive shell (`cmd &` in a script) inherits SIGINT
    ignored: this test went red that way (2026-12-25)."""
    was = signal.signal(signal.SIGINT, signal.default_int_handler)
    yield
    signal.signal(signal.SIGINT, was)


def test_ctrl_c_twice_at_once_is_one_notice_and_after_the_grace_stops_at_once(tiny_dataset, tmp_path, monkeypatch,
                                                                              default_sigint):
    import light_model.train as train_module

    before = signal.getsignal(signal.SIGINT)

    def twice(step, batch):
        if step == 2:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(0.01)
            os.kill(os.getpid(), signal.SIGINT)

    cfg = train_config("tiny", _short(run={"val_split": "none"}))
    quiet = lambda m: None  # noqa: E731
    stopped = train(tiny_dataset, tmp_path / "soon", cfg, steps=10, say=quiet, on_batch=twice)  # within GRACE_S
    assert stopped.signal == signal.SIGINT and stopped.step == 3
    assert load_checkpoint(tmp_path / "soon" / CHECKPOINT)["step"] == 3
    monkeypatch.setattr(train_module._StopSignals, "GRACE_S", 0.0)
    with pytest.raises(KeyboardInterrupt):
        train(tiny_dataset, tmp_path / "late", cfg, steps=10, say=quiet, on_batch=twice)
    assert signal.getsignal(signal.SIGINT) is before


def test_sigterm_to_the_process_group_stops_the_cli_run_with_its_loader_workers_and_keeps_it(tiny_dataset, tmp_path):
    """SIGTERM to the whole process group (a scheduler ending the job: the trainer and its 2
    DataLoader workers, which torch's own handler would report as killed): the run stops after its
    step with a checkpoint, exit 143, and resumes."""
    out = tmp_path / "run"
    over = tmp_path / "over.yaml"
    over.write_text(yaml.safe_dump(_short(run={"val_split": "none", "log_every": 1})))
    p = subprocess.Popen([sys.executable, "-m", "flows.cli", "train", "--dataset", str(tiny_dataset), "--out", str(out),
                          "--config", str(over), "--steps", "100000", "--workers", "2", "--verbose"], cwd=ROOT,
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, start_new_session=True)
    try:
        deadline = time.monotonic() + 300
        while not (out / "metrics.jsonl").exists() or '"kind": "train"' not in (out / "metrics.jsonl").read_text():
            assert p.poll() is None and time.monotonic() < deadline, p.communicate()
            time.sleep(0.2)
        os.killpg(p.pid, signal.SIGTERM)
        stdout, stderr = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
    assert p.returncode == 128 + signal.SIGTERM, stderr[-3000:]
    step = load_checkpoint(out / CHECKPOINT)["step"]
    assert 1 <= step < 100000 and f"stopped by SIGTERM after step {step}" in stdout + stderr
    assert "Traceback" not in stderr
    r = _cli("train", "--dataset", str(tiny_dataset), "--out", str(out), "--resume", "--steps", str(step + 2))
    assert r.returncode == 0, r.stderr[-3000:]
    assert load_checkpoint(out / CHECKPOINT)["step"] == step + 2


def test_resuming_a_place_in_the_data_that_this_code_would_not_have_reached_is_named(tiny_dataset, tmp_path,
                                                                                      monkeypatch):
    """A checkpoint whose sampler position leaves no full batch in its epoch (written by code that
    shared the row groups otherwise): one line naming the rank, the place and the code version."""
    from light_model.data import ResumableBatchSampler

    cfg = train_config("tiny", _short(run={"val_split": "none"}))
    train(tiny_dataset, tmp_path / "run", cfg, steps=2, say=lambda m: None)
    real = ResumableBatchSampler.load_state_dict
    monkeypatch.setattr(ResumableBatchSampler, "load_state_dict",
                        lambda self, state: real(self, {**state, "position": 1000}))
    with pytest.raises(ValueError, match=r"--resume: rank 0's place in the data \(window 1000 of epoch \d+\) leaves "
                                         r"no full batch .* \(version "):
        train(tiny_dataset, tmp_path / "run", None, resume=True, steps=4, say=lambda m: None)


def test_validation_runs_with_a_window_longer_than_every_validation_row(tiny_dataset, tmp_path):
    """The tiny set's one test row has 228 frames and its training rows up to 269: a 240-frame
    window pads the test row as any shorter row is padded. Validation used to be switched off, with
    "the dataset has no val or test rows" as the reason."""
    from light_model.data import WindowConfig, WindowDataset

    def lengths(split):
        return [r.num_frames for r in WindowDataset(tiny_dataset, WindowConfig(length=2, kinds="source", split=split)).rows]
    assert max(lengths("test")) < 240 <= max(lengths("train"))  # else this test checks nothing
    said = []
    cfg = train_config("tiny", _short(data={"length": 240}, run={"val_every": 1}))
    train(tiny_dataset, tmp_path / "run", cfg, steps=2, say=said.append)
    log = [json.loads(line) for line in (tmp_path / "run" / "metrics.jsonl").read_text().splitlines()]
    val = [r for r in log if r["kind"] == "validation"]
    assert [r["step"] for r in val] == [0, 1, 2] and all(np.isfinite(r["x0"]) and r["x0"] > 0 for r in val)
    assert not any("validation: off" in m for m in said), said
    # a split with no rows named by hand is still an error naming it
    with pytest.raises(ValueError, match="run.val_split: data: no accepted source rows .* split 'val'"):
        train(tiny_dataset, tmp_path / "named", train_config("tiny", _short(run={"val_split": "val"})),
              steps=1, say=said.append)
