"""What a training configuration costs, measured before a GPU is rented (``light-hoi train
--dry-run``): parameters, FLOPs per window (counted by torch's FLOP counter on one forward pass),
the measured CPU time of a training step, the data loader's windows per second with several worker
counts, and, from the FLOPs and stated GPU assumptions, the windows per second a GPU would consume
and the GPU-hours of the configured run.

GPU assumptions (dense bf16 peak of the tensor cores; the fraction of it a model of this size
reaches, its model-FLOPs utilisation, is an assumption, not a measurement): A100 312 TFLOP/s,
H100 (SXM) 989 TFLOP/s, utilisation 0.30. A training step costs three forward passes (forward,
and a backward of about twice the forward).

Shapes: N windows, L window frames, 195 frame width, S text tokens.
"""

from __future__ import annotations

import time
import warnings
from dataclasses import dataclass, field, replace

import torch

from light_model.data import WindowDataset
from light_model.frame import FRAME
from light_model.model import DiffusionForcingTransformer, count_parameters

GPUS = {"A100": 312e12, "H100": 989e12}  # dense bf16 peak FLOP/s
UTILISATION = 0.30  # assumed model-FLOPs utilisation on a GPU
BACKWARD_FACTOR = 3.0  # a training step's FLOPs per forward pass's


@dataclass
class Profile:
    parameters: int
    window: int  # frames per window the FLOPs and the step were measured at
    text_tokens: int
    forward_flops: float  # per window
    cpu_step_s: float  # one training step of ``cpu_batch`` windows on this machine's CPU
    cpu_batch: int
    batch: int  # the configuration's windows per step and process
    steps: int  # the configuration's optim.steps
    loader_window: int  # frames per window the loader was measured at
    loader: dict[int, float] = field(default_factory=dict)  # workers -> windows/s
    notes: list[str] = field(default_factory=list)

    @property
    def step_flops(self) -> float:
        """FLOPs of one training step of ``batch`` windows."""
        return BACKWARD_FACTOR * self.forward_flops * self.batch

    def gpu_windows_per_s(self, gpu: str) -> float:
        return GPUS[gpu] * UTILISATION / (BACKWARD_FACTOR * self.forward_flops)

    def gpu_hours(self, gpu: str) -> float:
        return self.steps * self.step_flops / (GPUS[gpu] * UTILISATION) / 3600

    def lines(self) -> list[str]:
        out = [f"parameters: {self.parameters / 1e6:.2f} M (trainable; the text encoder is frozen, not counted)",
               f"forward FLOPs per window of {self.window} frames ({self.text_tokens} text tokens): "
               f"{self.forward_flops / 1e9:.1f} GFLOP; a training step of {self.batch} windows: {self.step_flops / 1e12:.2f} TFLOP",
               f"CPU training step of {self.cpu_batch} windows: {self.cpu_step_s:.2f} s "
               f"({self.cpu_batch * BACKWARD_FACTOR * self.forward_flops / self.cpu_step_s / 1e9:.1f} GFLOP/s), "
               f"{self.cpu_step_s / self.cpu_batch * self.batch:.1f} s for a step of {self.batch}"]
        rates = ", ".join(f"{w} workers {r:.0f}" for w, r in sorted(self.loader.items()))
        out.append(f"loader at {self.loader_window} frames: windows/s {rates}")
        for gpu in GPUS:
            need = self.gpu_windows_per_s(gpu)
            best = max(self.loader.values()) if self.loader else 0.0
            out.append(f"{gpu} (bf16 {GPUS[gpu] / 1e12:.0f} TFLOP/s x {UTILISATION:.2f} utilisation) consumes "
                       f"{need:.0f} windows/s ({self.batch / need:.3f} s a step of {self.batch}); the loader's best "
                       f"here is {best / need:.2f}x that; {self.steps:,} steps: {self.gpu_hours(gpu):.1f} GPU-hours")
        return out + self.notes


def forward_flops(model: DiffusionForcingTransformer, window: int, text_tokens: int) -> float:
    """FLOPs of one forward pass of one window (N = 1) with ``text_tokens`` text tokens, as torch's
    FLOP counter counts them (matrix products and attention; the CPU's fused attention kernel,
    which the counter does not know, is counted as the GPU kernels are: two matrix products)."""
    from torch.utils.flop_counter import FlopCounterMode, sdpa_flop_count

    def cpu_attention(query_shape, key_shape, value_shape, *args, out_shape=None, **kwargs):
        return sdpa_flop_count(query_shape, key_shape, value_shape)

    aten = torch.ops.aten
    inputs = _inputs(model, 1, window, text_tokens)
    was = model.training
    model.eval()
    mapping = {aten._scaled_dot_product_flash_attention_for_cpu: cpu_attention}
    with torch.no_grad(), FlopCounterMode(display=False, custom_mapping=mapping) as counter:
        model(*inputs)
    model.train(was)
    return float(counter.get_total_flops())


def _inputs(model: DiffusionForcingTransformer, N: int, L: int, S: int, gen: torch.Generator | None = None) -> tuple:
    c = model.config
    gen = gen or torch.Generator().manual_seed(0)
    x = torch.randn(N, L, FRAME, generator=gen)
    levels = torch.randint(1, c.levels + 1, (N, model.tokens_per_frame), generator=gen)
    return (x, levels, torch.ones(N, L, dtype=torch.bool), torch.randn(N, S, c.text_dim, generator=gen),
            torch.ones(N, S, dtype=torch.bool), torch.randn(N, c.bps_dim, generator=gen), torch.randn(N, c.shape_dim, generator=gen))


def step_seconds(model: DiffusionForcingTransformer, batch: int, window: int, text_tokens: int, steps: int = 2,
                 bf16: bool = False) -> float:
    """Median wall time of a training step (forward, MSE on x0, backward, AdamW) of ``batch``
    random windows on the device ``model`` is on (bf16 autocast when ``bf16``), after one warm-up
    step; on a GPU each step is timed to its last kernel."""
    device = next(model.parameters()).device
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    opt = torch.optim.AdamW(model.parameters(), lr=1e-4)
    inputs = tuple(t.to(device) for t in _inputs(model, batch, window, text_tokens))
    model.train()
    times = []
    for i in range(steps + 1):
        sync()
        t0 = time.perf_counter()
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=bf16):
            pred = model(*inputs)
        loss = (pred.float() - inputs[0]).pow(2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sync()
        if i:
            times.append(time.perf_counter() - t0)
    return sorted(times)[len(times) // 2]


def loader_rate(dataset: str, data_config, batch: int, workers: int, windows: int) -> float:
    """Windows per second a DataLoader with ``workers`` processes yields from ``dataset`` (batches of
    ``batch``, ``windows`` windows of epoch 0's plan, cycled when it has fewer; the workers' start
    included)."""
    ds = WindowDataset(dataset, data_config)
    ds.set_epoch(0)
    order = [i % len(ds) for i in range(windows)]  # epoch 0's windows, again and again on a small dataset
    t0 = time.perf_counter()
    with warnings.catch_warnings():  # torch warns when asked for more workers than cores: measured anyway
        warnings.simplefilter("ignore", UserWarning)
        loader = torch.utils.data.DataLoader(ds, batch_size=batch, sampler=order, num_workers=workers)
        got = sum(len(b["x"]) for b in loader)
    return got / (time.perf_counter() - t0)


def profile(config, dataset: str | None, cpu_batch: int = 2, workers: tuple[int, ...] = (0, 2, 4),
            loader_windows: int = 2048, text_tokens: int = 16, say=lambda m: None) -> Profile:
    """The cost of training ``config`` (a :class:`light_model.config.TrainConfig`); the loader is
    measured on ``dataset`` when one is given. The model is built with random weights; nothing is
    written."""
    torch.manual_seed(0)
    model = DiffusionForcingTransformer(config.model, config.schedule)
    L = config.data.length
    say(f"counting the FLOPs of one {L}-frame window")
    fwd = forward_flops(model, L, text_tokens)
    say(f"timing training steps of {cpu_batch} windows on the CPU")
    step = step_seconds(model, cpu_batch, L, text_tokens)
    prof = Profile(count_parameters(model), L, text_tokens, fwd, step, cpu_batch, config.optim.batch_size,
                   config.optim.steps, L)
    if dataset is not None:
        data = replace(config.data, rank=0, world_size=1)
        try:
            WindowDataset(dataset, data)
        except ValueError as exc:
            if "longer than every selected sequence" not in str(exc):
                raise
            longest = max(r.num_frames for r in WindowDataset(dataset, replace(data, length=2)).rows)
            data = replace(data, length=longest)
            prof.notes.append(f"note: the loader was measured at {longest} frames, the longest sequence of "
                              f"{dataset} (the configuration's window is {L})")
        prof.loader_window = data.length
        for w in workers:
            say(f"loader with {w} workers")
            prof.loader[w] = loader_rate(dataset, data, min(config.optim.batch_size, 64), w, loader_windows)
    return prof
