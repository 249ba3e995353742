"""Cost of LIGHT's guided sampler (light_model.sample), each configuration in a fresh process on one
model (the ``tiny`` preset, or a run's checkpoint) and one step count:

(a) no guidance, (b) text CFG, (c) LIGHT at the paper's defaults (no window), (d) LIGHT with the
InterAct preset's window, (e) (d) without truncating pass 1 and keeping every pass-1 state (the
public code's way): wall time (the five interleaved in one process, so the machine's drifts hit
them alike), network evaluations per sample, calls, pass-1 steps, pass-1 states held (and their
bytes), and the ratios to (b); peak RSS of (b), (d) and (e) each alone in a fresh process. Then the wall time of (b) and (d) at 500,
100 and 50 strided steps, and samples per second of (b) for a large batch.

    python benchmarks/bench_sampler.py [--ckpt RUN_DIR] [--batch 16] [--frames 120] [--repeats 2]
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time

CONFIGS = {
    "a": ("no guidance", {"mode": "none"}, {}),
    "b": ("text CFG", {"mode": "cfg"}, {}),
    "c": ("LIGHT, paper defaults, no window", {"preset": "paper"}, {}),
    "d": ("LIGHT, InterAct window", {"preset": "interact"}, {}),
    "e": ("(d) without truncation, all states kept", {"preset": "interact"}, {"truncate": False, "keep_read_only": False}),
}


def _setup(ckpt: str | None, batch: int, frames: int):
    import torch

    from light_model.model import DiffusionForcingTransformer
    from light_model.model import preset as model_preset
    from light_model.sample import Condition
    from light_model.schedule import NoiseSchedule

    if ckpt:
        from light_model.checkpoint import load_run

        run = load_run(ckpt)
        model, schedule = run.model, run.schedule
    else:
        torch.manual_seed(0)
        model, schedule = DiffusionForcingTransformer(model_preset("tiny")).eval(), NoiseSchedule()
    c = model.config
    gen = torch.Generator().manual_seed(0)
    cond = Condition(torch.randn(batch, 12, c.text_dim, generator=gen), torch.ones(batch, 12, dtype=torch.bool),
                     torch.randn(batch, c.bps_dim, generator=gen), torch.randn(batch, 13, generator=gen),
                     torch.ones(batch, frames, dtype=torch.bool))
    return model, schedule, cond


def _sampler(model, schedule, key: str, steps: int | None):
    from light_model.guidance import GuidanceConfig, preset
    from light_model.sample import Sampler, SamplerConfig

    _, g, extra = CONFIGS[key]
    g = dict(g)
    guidance = preset(g.pop("preset")) if "preset" in g else GuidanceConfig(**g)
    return Sampler(model, schedule, SamplerConfig(steps=steps, guidance=guidance, **extra))


def child(ckpt: str | None, keys: list[str], batch: int, frames: int, steps: int | None, rounds: int) -> dict:
    """Each configuration of ``keys`` sampled ``rounds`` times, the configurations interleaved
    (so that the machine's drifts hit them alike); the fastest round of each."""
    model, schedule, cond = _setup(ckpt, batch, frames)
    samplers = {k: _sampler(model, schedule, k, steps) for k in keys}
    res: dict[str, dict] = {}
    for _ in range(rounds):
        for k in keys:
            t0 = time.perf_counter()
            out = samplers[k].sample(cond, 0)
            secs = time.perf_counter() - t0
            r = res.setdefault(k, {"seconds": float("inf")})
            r.update(seconds=min(r["seconds"], secs), evaluations=out.evaluations, calls=out.calls,
                     pass1_steps=out.pass1_steps, states=out.states_kept,
                     state_mb=out.states_kept * batch * frames * 195 * 4 / 2**20)
    for r in res.values():
        r["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return res


def _run(args, keys: str, batch: int, frames: int, steps: int | None, rounds: int) -> dict:
    cmd = [sys.executable, __file__, "--child", keys, str(batch), str(frames), str(steps or 0), str(rounds)]
    if args.ckpt:
        cmd += ["--ckpt", args.ckpt]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--ckpt")
    ap.add_argument("--batch", type=int, default=16)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--big-batch", type=int, default=64)
    ap.add_argument("--big-frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=2, help="samplings per configuration (the fastest counts)")
    ap.add_argument("--child", nargs=5)
    args = ap.parse_args()
    if args.child:
        keys, b, f, s, r = args.child
        print(json.dumps(child(args.ckpt, keys.split(","), int(b), int(f), int(s) or None, int(r))))
        return
    B, T, R = args.batch, args.frames, args.repeats
    print(f"model {'checkpoint ' + args.ckpt if args.ckpt else 'tiny (random weights)'}, {B} samples x {T} frames, "
          f"500 steps; the five configurations interleaved in one process, fastest of {R} rounds\n")
    print("| config | wall s | evaluations / sample | calls | pass-1 steps | pass-1 states held (MB) | "
          "wall / (b) | evaluations / (b) |")
    print("|---|---|---|---|---|---|---|---|")
    res = _run(args, ",".join(CONFIGS), B, T, None, R)
    for key, (name, _, _) in CONFIGS.items():
        r, b = res[key], res["b"]
        print(f"| ({key}) {name} | {r['seconds']:.1f} | {r['evaluations']} | {r['calls']} | {r['pass1_steps']} | "
              f"{r['states']} ({r['state_mb']:.1f}) | {r['seconds'] / b['seconds']:.3f} | "
              f"{r['evaluations'] / b['evaluations']:.3f} |", flush=True)
    mem = {k: _run(args, k, B, T, None, 1)[k]["peak_rss_mb"] for k in ("b", "d", "e")}
    print(f"\npeak RSS, each alone in a fresh process: (b) {mem['b']:.0f} MB, (d) {mem['d']:.0f} MB, (e) {mem['e']:.0f} MB")
    print("\n| steps | (b) text CFG s | (d) LIGHT InterAct s | (d) / (b) | evaluations (b) / (d) |\n|---|---|---|---|---|")
    for steps in (500, 100, 50):
        r = res if steps == 500 else _run(args, "b,d", B, T, steps, R)
        print(f"| {steps} | {r['b']['seconds']:.2f} | {r['d']['seconds']:.2f} | {r['d']['seconds'] / r['b']['seconds']:.2f} | "
              f"{r['b']['evaluations']} / {r['d']['evaluations']} |", flush=True)
    big = _run(args, "b", args.big_batch, args.big_frames, 50, 1)["b"]
    print(f"\ntext CFG, {args.big_batch} x {args.big_frames} frames, 50 steps: {big['seconds']:.1f} s, "
          f"{args.big_batch / big['seconds']:.2f} samples/s, peak RSS {big['peak_rss_mb']:.0f} MB")


if __name__ == "__main__":
    main()
