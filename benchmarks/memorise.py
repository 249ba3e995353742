"""Memorisation: a model trained on 8 sequences (64-frame windows from frame 0) and asked for exactly
those 8 captions, objects, body shapes and lengths should give them back. Prints, per sampler
setting, the mean joint error (cm), the jitter (mean |second difference| of the joints) as a
multiple of the originals', and the bone-length variation (standard deviation over frames, mean
over bones, mm) -- raw model output.

    python benchmarks/memorise.py [--steps 1500] [--config '{"model": {"width": 128}}'] [--out DIR]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch
import yaml

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))


def dataset(folder: Path, sequences: int = 8) -> Path:
    from pipeline.ingest import ingest
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    raw = {"name": "memorise", "output": "ds", "seed": 0,
           "objects": [{"kind": "synthetic", "instances_per_category": 2, "seed": 0}],
           "sources": [{"kind": "synthetic", "num_sequences": sequences, "seed": 0}],
           "split": {"by": "sequence", "test_fraction": 0.0},
           "shards": {"target_bytes": 1 << 20, "row_group_rows": 8}}
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "recipe.yaml").write_text(yaml.safe_dump(raw))
    ingest(Recipe.load(folder / "recipe.yaml", CATEGORIES).with_output(folder / "ds"))
    return folder / "ds"


def config(steps: int, extra: dict):
    from light_model.config import train_config

    over = {"data": {"length": 64, "start": "first", "shuffle_groups": 1}, "loss": {"text_dropout": 0.1},
            "optim": {"steps": steps, "batch_size": 8, "lr": 3e-3, "warmup_steps": 50, "decay_steps": steps},
            "run": {"log_every": 100, "val_split": "none", "ckpt_every": steps}}
    for k, v in extra.items():
        over[k] = {**over.get(k, {}), **v} if isinstance(v, dict) else v
    return train_config("tiny", over)


def evaluate(run_dir: Path, ds_path: Path, settings: dict[str, dict], weights: str = "ema") -> dict[str, dict]:
    from light_model.data import WindowConfig, WindowDataset
    from light_model.evaluate.physical import bone_length_spread as bone_spread
    from light_model.evaluate.physical import second_difference
    from light_model.checkpoint import load_run
    from light_model.frame import JOINTS
    from light_model.guidance import GuidanceConfig
    from light_model.sample import Condition, Sampler, SamplerConfig
    from light_model.text import TextEncoder

    run = load_run(run_dir, weights)
    ds = WindowDataset(ds_path, WindowConfig(length=64, start="first", kinds="source", shuffle_groups=1,
                                             frame=run.config.data.frame, joints=run.config.data.joints), run.normaliser)
    ds.set_epoch(0)
    items = [ds[i] for i in range(len(ds))]
    enc = TextEncoder(run.config.text.encoder, run.config.text.max_tokens)
    text, mask = enc.encode([it["caption"] for it in items])
    n = len(items)
    stack = lambda k: torch.stack([it[k] for it in items])  # noqa: E731
    cond = Condition(text, mask, stack("bps"), stack("body_shape"), stack("mask"))
    truth = run.normaliser.denormalise(stack("x").numpy())[..., JOINTS].reshape(n, 64, 52, 3)
    out = {}
    # one-shot: the network's x0 from the true x0 noised to one level (all tokens), no sampling chain
    for level in (1, 10, 100, 250, 500):
        gen = torch.Generator().manual_seed(level)
        x0n = stack("x")
        lv = torch.full((n, 64, run.model.tokens_per_frame), level)
        x_t = run.schedule.add_noise(x0n, torch.randn(x0n.shape, generator=gen), lv[..., :1].expand(n, 64, 195).clone())
        with torch.no_grad():
            pred = run.model(x_t, lv, cond.frame_mask, cond.text, cond.text_mask, cond.bps, cond.body_shape)
        j = run.normaliser.denormalise(pred.numpy())[..., JOINTS].reshape(n, 64, 52, 3)
        e = np.linalg.norm(j - truth, axis=-1)
        out[f"oneshot@{level}"] = {"joint_error_cm": float(e.mean() * 100), "max_cm": float(e.max() * 100),
                                   "jitter_ratio": float(np.mean([second_difference(a) / max(second_difference(b), 1e-9)
                                                                  for a, b in zip(j, truth)])),
                                   "bone_mm": float(np.mean([bone_spread(a) for a in j]) * 1000),
                                   "truth_bone_mm": 0.0, "seconds": 0.0}
    for name, s in settings.items():
        sampler = Sampler(run.model, run.schedule, SamplerConfig(steps=s["steps"], guidance=GuidanceConfig(**s["guidance"])))
        t0 = time.perf_counter()
        x = sampler.sample(cond, list(range(n))).x0
        joints = run.normaliser.denormalise(x.numpy())[..., JOINTS].reshape(n, 64, 52, 3)
        err = np.linalg.norm(joints - truth, axis=-1)
        out[name] = {"joint_error_cm": float(err.mean() * 100), "max_cm": float(err.max() * 100),
                     "jitter_ratio": float(np.mean([second_difference(a) / max(second_difference(b), 1e-9)
                                                    for a, b in zip(joints, truth)])),
                     "bone_mm": float(np.mean([bone_spread(a) for a in joints]) * 1000),
                     "truth_bone_mm": float(np.mean([bone_spread(b) for b in truth]) * 1000),
                     "seconds": time.perf_counter() - t0}
    return out


SETTINGS = {
    "none@50": {"steps": 50, "guidance": {"mode": "none"}},
    "light@50": {"steps": 50, "guidance": {"mode": "light"}},
    "none@500": {"steps": 500, "guidance": {"mode": "none"}},
    "light@500": {"steps": 500, "guidance": {"mode": "light"}},
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--steps", type=int, default=1500)
    ap.add_argument("--config", default="{}", help="JSON overrides by section")
    ap.add_argument("--out", help="work folder (default: a temporary one)")
    ap.add_argument("--settings", default=",".join(SETTINGS))
    ap.add_argument("--weights", default="ema", choices=("ema", "model"))
    args = ap.parse_args()
    torch.set_num_threads(int(os.environ.get("THREADS", "2")))
    work = Path(args.out or tempfile.mkdtemp(prefix="memorise-"))
    ds = work / "ds" if (work / "ds" / "lock.json").exists() else dataset(work)
    from light_model.train import train

    cfg = config(args.steps, json.loads(args.config))
    run_dir = work / ("run-" + hashlib.sha256(json.dumps(cfg.to_dict(), sort_keys=True, default=str).encode()).hexdigest()[:10])
    t0 = time.perf_counter()
    if not (run_dir / "checkpoint.pt").exists():
        r = train(ds, run_dir, cfg, say=lambda m: None)
        print(f"trained {r.step} steps in {r.seconds:.0f} s, last loss {r.last['loss']:.4f} "
              f"(x0 {r.last['x0']:.4f}, body {r.last['body']:.4f}, hand {r.last['hand']:.4f}, object {r.last['object']:.4f})")
    else:
        print(f"reusing {run_dir}")
    res = evaluate(run_dir, ds, {k: SETTINGS[k] for k in args.settings.split(",") if k}, args.weights)
    print(f"{'setting':<10} {'err cm':>7} {'max cm':>7} {'jitter x':>8} {'bone mm':>8}")
    for k, v in res.items():
        print(f"{k:<10} {v['joint_error_cm']:7.2f} {v['max_cm']:7.2f} {v['jitter_ratio']:8.2f} {v['bone_mm']:8.2f}"
              f"   ({v['seconds']:.0f} s; data's bone spread {v['truth_bone_mm']:.2f} mm)")
    print(f"total {time.perf_counter() - t0:.0f} s; {json.dumps(args.config)}")


if __name__ == "__main__":
    main()
