"""Training LIGHT's diffusion-forcing transformer on a built dataset.

One step (FACTS §5, paper "Methodology" and appendix A.1): a batch of windows; for every sample one
noise level per modality (body, hand, object; or human, object with merged tokens), drawn uniformly
from 1..K and shared by all frames of the window, padded frames at K; the text dropped (all text
tokens masked: the model then sees only its always-present null token and the geometry) with
probability ``loss.text_dropout`` for classifier-free guidance; the network predicts x0 and the loss
is

- ``weighting = "paper"``: L_DF (masked MSE over all 195 features) + λ_fs L_fs + λ_v L_v +
  λ_cont L_cont (paper appendix A.1: λ 1, 0.02, 0.1);
- ``weighting = "public"``: the public code's per-modality form, (1·L_body + 1·L_hand + 0.6·L_object
  + 0.3·L_cont + 0.8·L_fs / 2) / 1.6, L_m the masked MSE over modality m's features.

The regularisers are the paper's formulas in metres on the denormalised frames; a frame difference
counts only where both frames are real. The paper writes them as sums over frames and joints; with
``reduction = "mean"`` (default) each is divided by its number of terms over the batch, so that the
weights do not grow with the window length and the terms stay on the scale of L_DF (summed, they
start about 10^4 times larger than L_DF on the demo data and swamp it); ``"sum"`` is the literal
formula, per sample, averaged over the batch. L_fs: ground-truth foot contacts (joints 7, 10, 8, 11) times the squared difference of
predicted and true foot velocities. L_v: the same for all 52 joints, the object translation and the
6D rotation (λ_pv = λ_otv = λ_orv = 1). L_cont: for the joints in ground-truth contact, the squared
distance from the predicted joint to the object's surface points placed by the true object pose.

AdamW; linear warm-up from ``warmup_start``·lr, then cosine decay to ``min_lr`` at ``decay_steps``
(independent of where a run stops, so stopping and resuming changes nothing); gradient clipping;
an EMA of the weights; bf16 autocast on a GPU. Randomness of a step (noise levels, noise, text
dropout, dropout) is drawn from (seed, step, rank), and the data order from (data seed, epoch), so a
resumed run is the uninterrupted run, bit for bit, on the same machine. Several processes through
``torchrun`` (DDP: gloo on CPU, nccl on GPU) each read their own part of the shards; the checkpoint
holds every rank's sampler state. SIGTERM (a scheduler's notice) or SIGINT (Ctrl-C) while training:
the step in progress finishes, every rank stops at the same step, a checkpoint is written, and the
run returns with ``TrainResult.signal`` set (copies of the notice change nothing; a second SIGINT
more than ``_StopSignals.GRACE_S`` later stops at once).

A run folder holds ``config.yaml``, ``metrics.jsonl`` (one JSON object per logged step and per
validation; the same scalars in ``tensorboard/`` when tensorboard is installed) and ``checkpoint.pt`` (weights, EMA, optimiser, LR schedule, sampler states, config,
the dataset's lock sha256 and normalisation, the text encoder, the code version), rewritten
atomically.

Shapes: N batch, L window frames, M tokens per frame, 195 frame width, P object points.
"""

from __future__ import annotations

import json
import os
import signal
import sys
import threading
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from light_model.checkpoint import CHECKPOINT, newest_checkpoint, write_checkpoint
from light_model.config import OptimConfig, TrainConfig, config_differences, config_from_dict, train_config, with_overrides
from light_model.data import NoRowsError, ResumableBatchSampler, ResumableSampler, WindowDataset
from light_model.device import pick_device
from light_model.frame import FRAME, MODALITIES, feature_levels
from light_model.loss import denoising_weight, losses
from light_model.model import DiffusionForcingTransformer, count_parameters
from light_model.schedule import NoiseSchedule, seeded_generator
from light_model.text import TextEncoder
from pipeline.lr_schedule import warmup_cosine
from pipeline.shards.files import write_file


# ---------------------------------------------------------------------------------------- steps


def lr_factor(step: int, o: OptimConfig) -> float:
    """The learning rate of optimiser step ``step`` (0-based) as a fraction of ``o.lr``: the
    warm-up from ``warmup_start`` and the cosine to ``min_lr`` of :func:`pipeline.lr_schedule.warmup_cosine`."""
    return warmup_cosine(step, o.warmup_steps, o.decay_steps, o.warmup_start, o.min_lr / o.lr)


def noisy_input(x0: torch.Tensor, mask: torch.Tensor, schedule: NoiseSchedule, tokens: int,
                slices: tuple[tuple[int, int], ...], gen: torch.Generator, low: int = 1) -> tuple[torch.Tensor, torch.Tensor]:
    """One level per modality per sample from ``low``..K (constant over time), padded frames at K.
    x0 (N, L, 195), mask (N, L). Returns (x_t (N, L, 195), levels (N, L, M))."""
    N, L, _ = x0.shape
    K = schedule.levels
    lv = torch.randint(low, K + 1, (N, 1, tokens), generator=gen).expand(N, L, tokens)
    lv = torch.where(mask[..., None].cpu(), lv, torch.full_like(lv, K)).to(x0.device)
    noise = torch.randn(x0.shape, generator=gen).to(x0.device)
    return schedule.add_noise(x0, noise, feature_levels(lv, slices)), lv


# ---------------------------------------------------------------------------------------- trainer


@dataclass
class TrainResult:
    run_dir: Path
    step: int
    seconds: float
    last: dict  # the last logged training metrics
    validation: dict | None  # the last validation
    signal: int | None = None  # the signal (SIGTERM, SIGINT) that stopped the run early, checkpoint written


class _StopSignals:
    """While training: SIGTERM and SIGINT noted, not obeyed at once. Copies of the notice that
    follow it are noted too (torchrun passes a signal it gets on to its processes, which a
    scheduler may have signalled too); a SIGINT more than ``GRACE_S`` after
    the first notice stops at once (Ctrl-C twice). :meth:`flags` goes into the step's all-reduce,
    so that every rank learns of a notice at the same step. Installs nothing outside the main thread."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)
    GRACE_S = 2.0

    def __init__(self):
        self.received, self._at, self._before = 0, 0.0, {}

    def install(self) -> "_StopSignals":
        self.received = 0
        if threading.current_thread() is threading.main_thread():
            for s in self.SIGNALS:
                if signal.getsignal(s) is not signal.SIG_IGN:  # one ignored (a background job's SIGINT) stays so
                    self._before[s] = signal.signal(s, self._note)
        return self

    def _note(self, signum, frame) -> None:
        now = time.monotonic()
        if not self.received:
            self.received, self._at = signum, now
        elif signum == signal.SIGINT and now - self._at > self.GRACE_S:
            self.restore()
            raise KeyboardInterrupt

    def restore(self) -> None:
        """The handlers as they were before :meth:`install`."""
        for s, h in self._before.items():
            signal.signal(s, signal.SIG_DFL if h is None else h)
        self._before = {}

    def flags(self) -> list[float]:
        """(2,): whether this process was sent SIGTERM, SIGINT."""
        return [float(self.received == signal.SIGTERM), float(self.received == signal.SIGINT)]


def _worker_signals(worker_id: int) -> None:
    """A DataLoader worker leaves SIGTERM and SIGINT to the trainer, which stops its workers when it
    is done (a scheduler's notice reaches every process, a terminal's Ctrl-C the process group, and
    torchrun passes a signal on to each rank's whole process group: one worker killed by it would
    fail the trainer's next step or its save)."""
    for s in _StopSignals.SIGNALS:
        signal.signal(s, signal.SIG_IGN)


def uses_bf16(precision: str, device_type: str) -> bool:
    """Whether the forward passes run under bf16 autocast: ``optim.precision`` "bf16", or "auto"
    on a GPU."""
    return precision == "bf16" or (precision == "auto" and device_type == "cuda")


class _Distributed:
    """This process's place in a torchrun launch (a world of one without it): its device (the
    local rank's GPU when torch sees one and ``run.device`` allows it), the process-group backend
    (nccl between GPUs, gloo on CPUs), and how batches travel to the device (pinned host memory
    and non-blocking copies on a GPU)."""

    def __init__(self, device_pref: str):
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        local = int(os.environ.get("LOCAL_RANK", "0"))
        self.device = pick_device(device_pref, "run.device", local)
        cuda = self.device.type == "cuda"
        self.backend = "nccl" if cuda else "gloo"
        self.pin_memory = self.non_blocking = cuda
        self.owned = False
        if self.world > 1 and not torch.distributed.is_initialized():
            if cuda:
                torch.cuda.set_device(self.device)  # nccl's collectives run on the current device
            torch.distributed.init_process_group(self.backend)
            self.owned = True

    def place(self, t: torch.Tensor) -> torch.Tensor:
        """``t`` on this process's device (a non-blocking copy from pinned memory on a GPU)."""
        return t.to(self.device, non_blocking=self.non_blocking)

    def gather(self, obj) -> list:
        if self.world == 1:
            return [obj]
        out = [None] * self.world
        torch.distributed.all_gather_object(out, obj)
        return out

    def close(self) -> None:
        if self.owned:
            # every rank reaches the end before any tears its connections down: a rank whose peer
            # closed first can abort in gloo's teardown ("terminate called without an active exception")
            torch.distributed.barrier()
            torch.distributed.destroy_process_group()


class Trainer:
    """Build with :meth:`create` (a new run) or :meth:`resume`; then :meth:`run`."""

    def __init__(self, dataset: str | os.PathLike, run_dir: str | os.PathLike, config: TrainConfig,
                 checkpoint: dict | None, say: Callable[[str], None], progress: bool):
        self.config, self.say, self.progress = config, say, progress
        self.run_dir = Path(run_dir)
        self.dist = _Distributed(config.run.device)
        d = self.dist
        self.train_data = WindowDataset(dataset, replace(config.data, rank=d.rank, world_size=d.world))
        self.dataset_location = str(dataset)
        if checkpoint is not None and checkpoint["dataset"]["lock_sha256"] != self.train_data.lock_sha256:
            raise ValueError(f"--resume: the dataset changed since this run began (lock sha256 "
                             f"{checkpoint['dataset']['lock_sha256'][:12]} in the checkpoint, "
                             f"{self.train_data.lock_sha256[:12]} now)")
        self.batches = ResumableBatchSampler(ResumableSampler(self.train_data), config.optim.batch_size)
        if self.batches.batches_per_epoch() == 0:
            raise self._short_epoch(0)
        self.val_data = self._val_data(dataset)
        self.text = TextEncoder(config.text.encoder, config.text.max_tokens)
        caps = self.train_data.captions() + (self.val_data.captions() if self.val_data is not None else [])
        # every caption once, in a fixed order (resume gives the same bits), or read from the text cache
        self.say(f"text features: {self.text.encode_all(caps)}")
        if config.model.text_dim != self.text.dim:
            config = replace(config, model=replace(config.model, text_dim=self.text.dim))
            self.config = config
        if config.model.levels != config.schedule.levels:
            raise ValueError(f"model.levels ({config.model.levels}) must equal schedule.levels ({config.schedule.levels})")
        self.schedule = NoiseSchedule(config.schedule)
        self.normaliser = self.train_data.normaliser
        self.offset_spread = None  # (51, 3) metres, for loss.offsets
        if config.loss.offsets > 0:
            self.offset_spread = torch.as_tensor(self.train_data.bone_vector_spread(), device=d.device)
        torch.manual_seed(config.seed)
        self.model = DiffusionForcingTransformer(config.model, config.schedule).to(d.device)
        self.ema = DiffusionForcingTransformer(config.model, config.schedule).to(d.device).eval()
        self.ema.load_state_dict(self.model.state_dict())
        for p in self.ema.parameters():
            p.requires_grad_(False)
        o = config.optim
        self.optimiser = torch.optim.AdamW(self.model.parameters(), lr=o.lr, weight_decay=o.weight_decay)
        self.lr_schedule = torch.optim.lr_scheduler.LambdaLR(self.optimiser, lambda s: lr_factor(s, o))
        self.step = 0
        self._nonfinite = 0  # steps in a row whose gradient was not finite
        self._signals = _StopSignals()  # installed while run() trains
        self.stop_signal = 0  # a stop signal that the last step found sent (to any rank)
        self._saved_step: int | None = None  # the step of a good checkpoint.pt (None: none, or a damaged one)
        if checkpoint is not None:
            self._load(checkpoint)
        self.net = self.model
        if d.world > 1:
            self.net = torch.nn.parallel.DistributedDataParallel(
                self.model, device_ids=[d.device.index] if d.device.type == "cuda" else None)
        self.autocast = uses_bf16(o.precision, d.device.type)
        self._val_batches = None
        self._board = None  # TensorBoard writer (rank 0, when tensorboard is installed), opened by run()

    # --------------------------------------------------------------------------- construction

    @staticmethod
    def create(dataset, run_dir, config: TrainConfig, say: Callable[[str], None] = lambda message: None,
               progress=False) -> "Trainer":
        run_dir = Path(run_dir)
        if (run_dir / CHECKPOINT).exists():
            raise ValueError(f"--out: {run_dir} already holds a run (give --resume to continue it, or another folder)")
        t = Trainer(dataset, run_dir, config, None, say, progress)
        if t.dist.rank == 0:  # written only once everything above was accepted
            run_dir.mkdir(parents=True, exist_ok=True)
            _write_text(run_dir / "config.yaml", _yaml(t.config.to_dict()))
            _write_text(run_dir / "metrics.jsonl", "")
        return t

    @staticmethod
    def resume(dataset, run_dir, config: TrainConfig | None = None, steps: int | None = None,
               say: Callable[[str], None] = lambda message: None, progress=False,
               run: dict | None = None) -> "Trainer":
        """Continue the run in ``run_dir``; ``config`` (when given) must decide the weights as the
        checkpoint's does (only ``optim.steps`` and the run section may differ); ``run``: overrides
        of the run section (workers, intervals)."""
        path, ckpt = newest_checkpoint(run_dir, say)
        saved = config_from_dict(ckpt["config"])
        if config is not None:
            cmp = replace(config, model=replace(config.model, text_dim=saved.model.text_dim))
            diff = config_differences(saved.weights_dict(), cmp.weights_dict())
            if diff:
                raise ValueError(f"--resume: the checkpoint was trained with another configuration ({'; '.join(diff[:4])}"
                                 f"{'; ...' if len(diff) > 4 else ''})")
            saved = replace(cmp, run=config.run)
        saved = _with(saved, steps, run)
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if len(ckpt["samplers"]) != world:
            raise ValueError(f"--resume: the run was trained with {len(ckpt['samplers'])} processes, this launch has {world}")
        t = Trainer(dataset, run_dir, saved, ckpt, say, progress)
        t._saved_step = t.step if path.name == CHECKPOINT else None  # a damaged newest copy is not kept
        if t.dist.rank == 0:
            _truncate_log(Path(run_dir) / "metrics.jsonl", t.step)
        return t

    def _val_data(self, dataset) -> WindowDataset | None:
        split = self.config.run.val_split
        if split == "none" or self.dist.rank != 0:
            return None
        cfg = replace(self.config.data, kinds="source", augmented_share=None, rank=0, world_size=1)
        for name in (("val", "test") if split == "auto" else (split,)):
            try:
                return WindowDataset(dataset, replace(cfg, split=name), self.train_data.normaliser, shorter=True)
            except NoRowsError as exc:
                if split != "auto":
                    raise ValueError(f"run.val_split: {exc}") from None
        self.say("validation: off (the dataset has no val or test rows)")
        return None

    def _short_epoch(self, epoch: int) -> ValueError:
        d = self.dist
        return ValueError(f"optim.batch_size: {self.config.optim.batch_size} is more than the {len(self.train_data)} "
                          f"windows of epoch {epoch}" + (f" of rank {d.rank} of {d.world}" if d.world > 1 else ""))

    def _load(self, ckpt: dict) -> None:
        self.model.load_state_dict(ckpt["model"])
        self.ema.load_state_dict(ckpt["ema"])
        self.optimiser.load_state_dict(ckpt["optimiser"])
        self.lr_schedule.load_state_dict(ckpt["lr_schedule"])
        self.batches.load_state_dict(ckpt["samplers"][self.dist.rank])
        self.step = int(ckpt["step"])
        s = self.batches.sampler
        s.dataset.set_epoch(s.epoch)
        if s.position > 0 and s.position + self.batches.batch_size > len(s.dataset):  # never in this code's checkpoints
            raise ValueError(f"--resume: rank {self.dist.rank}'s place in the data (window {s.position} of epoch "
                             f"{s.epoch}) leaves no full batch of the {len(s.dataset)} windows that epoch has now: "
                             f"the checkpoint was written by code that shared the row groups between processes "
                             f"otherwise; resume it with that code (version {ckpt.get('code_version')})")

    # --------------------------------------------------------------------------- one step

    def _inputs(self, batch: dict) -> dict:
        put = self.dist.place
        text, text_mask = self.text.encode(list(batch["caption"]))  # cached: computed at the start
        keys = ("x", "mask", "contacts", "foot_contacts", "bps", "body_shape", "object_points")
        out = {k: put(batch[k]) for k in keys}
        out.update(text=put(text), text_mask=put(text_mask))
        return out

    def train_step(self, batch: dict) -> dict[str, float]:
        c, m = self.config, self.model
        gen = seeded_generator(c.seed, self.step, self.dist.rank)  # one training step of one rank
        torch.manual_seed(int(torch.randint(0, 2**62, (1,), generator=gen)))  # dropout
        b = self._inputs(batch)
        x_t, levels = noisy_input(b["x"], b["mask"], self.schedule, m.tokens_per_frame, m.config.slices, gen)
        drop = (torch.rand(len(x_t), generator=gen) < c.loss.text_dropout).to(x_t.device)
        text_mask = b["text_mask"] & ~drop[:, None]
        text = b["text"] * text_mask[..., None]
        self.net.train()
        with torch.autocast(self.dist.device.type, dtype=torch.bfloat16, enabled=self.autocast):
            pred = self.net(x_t, levels, b["mask"], text, text_mask, b["bps"], b["body_shape"])
        weight = denoising_weight(m.config.prediction, self.schedule, levels, m.config.slices, b["x"], c.loss.weight_cap)
        parts = losses(pred.float(), b["x"], b, self.normaliser, c.loss, weight, self.offset_spread)
        self.optimiser.zero_grad(set_to_none=True)
        parts["loss"].backward()
        grad_norm = torch.nn.utils.clip_grad_norm_(m.parameters(), c.optim.grad_clip)
        # the step's one wait for the device: its numbers in one copy; with several processes first
        # summed over them, with whether any was sent a stop signal (so every rank stops at one step)
        names = [*parts, "grad_norm"]
        numbers = torch.stack([*(v.detach().float() for v in parts.values()), grad_norm.float()])
        world = self.dist.world
        if world > 1:
            numbers = torch.cat([numbers, torch.tensor(self._signals.flags(), device=numbers.device)])
            torch.distributed.all_reduce(numbers)
        values = numbers.tolist()
        out = {k: v / world for k, v in zip(names, values, strict=False)}  # the mean over the processes
        term, interrupt = values[len(names):] if world > 1 else self._signals.flags()
        self.stop_signal = signal.SIGTERM if term else signal.SIGINT if interrupt else 0
        finite = np.isfinite(out["grad_norm"])  # the same on every rank: the gradients are all-reduced
        if finite:
            self.optimiser.step()
            self._update_ema()
            self._nonfinite = 0
        else:  # a non-finite gradient would make every weight NaN: the step changes none (the batch is used)
            self._nonfinite += 1
            if self._nonfinite >= c.optim.nonfinite_patience:
                raise ValueError(
                    f"training: the gradient was not finite for {self._nonfinite} steps in a row (steps "
                    f"{self.step + 2 - self._nonfinite}-{self.step + 1}, loss {out['loss']}); no weight was changed by "
                    f"them and the last checkpoint is kept; lower optim.lr or set optim.precision: fp32 "
                    f"(optim.nonfinite_patience: {c.optim.nonfinite_patience})")
        out["skipped"] = float(not finite)
        self.lr_schedule.step()
        self.step += 1
        return out

    @torch.no_grad()
    def _update_ema(self) -> None:
        decay = min(self.config.optim.ema_decay, (1 + self.step) / (10 + self.step))
        for e, p in zip(self.ema.parameters(), self.model.parameters(), strict=True):
            e.lerp_(p.detach(), 1 - decay)

    # --------------------------------------------------------------------------- validation

    def _validation_batches(self) -> list[dict]:
        if self._val_batches is None:
            ds = self.val_data
            ds.set_epoch(0)
            n = min(self.config.run.val_windows, len(ds))
            B = self.config.optim.batch_size
            coll = torch.utils.data.default_collate
            self._val_batches = [coll([ds[i] for i in range(s, min(s + B, n))]) for s in range(0, n, B)]
        return self._val_batches

    @torch.no_grad()
    def validate(self, model: torch.nn.Module | None = None) -> dict[str, float] | None:
        """Masked x0 errors of ``model`` (default: the training weights) per modality on the fixed
        validation windows, every modality at each of ``run.val_levels``, fixed noise, text given.
        Returns {body, hand, object, x0} averaged over the levels and ``x0@level`` per level."""
        if self.val_data is None:
            return None
        model = model or self.model
        was = model.training
        model.eval()
        sums: dict[str, float] = {}
        counts: dict[str, float] = {}
        cols = {**MODALITIES, "x0": slice(0, FRAME)}
        for bi, batch in enumerate(self._validation_batches()):
            b = self._inputs(batch)
            maskf = b["mask"].float()
            for level in self.config.run.val_levels:
                gen = torch.Generator().manual_seed(1_000_003 * bi + level)
                noise = torch.randn(b["x"].shape, generator=gen).to(b["x"].device)
                lv = torch.full((len(b["x"]), model.tokens_per_frame), level, device=b["x"].device)
                lv_t = torch.where(b["mask"][..., None], lv[:, None], self.schedule.levels)
                x_t = self.schedule.add_noise(b["x"], noise, feature_levels(lv_t, model.config.slices))
                with torch.autocast(self.dist.device.type, dtype=torch.bfloat16, enabled=self.autocast):
                    pred = model(x_t, lv_t, b["mask"], b["text"], b["text_mask"], b["bps"], b["body_shape"]).float()
                for name, sl in cols.items():
                    err = float(((pred[..., sl] - b["x"][..., sl]).pow(2).sum(-1) * maskf).sum())
                    n = float(maskf.sum()) * len(range(FRAME)[sl])
                    for key in (name, f"{name}@{level}"):
                        sums[key] = sums.get(key, 0.0) + err
                        counts[key] = counts.get(key, 0.0) + n
        model.train(was)
        return {k: sums[k] / counts[k] for k in sums if k in cols or k.startswith("x0@")}

    # --------------------------------------------------------------------------- the loop

    def _loader(self):
        """One DataLoader for a whole run: iterated once an epoch, its workers (``run.workers``)
        started once and kept, with their open shards and decoded row groups (the indices carry
        their epoch, so a kept worker reads each epoch's plan)."""
        workers = self.config.run.workers
        return torch.utils.data.DataLoader(self.train_data, batch_sampler=self.batches, num_workers=workers,
                                           pin_memory=self.dist.pin_memory, persistent_workers=workers > 0,
                                           worker_init_fn=_worker_signals if workers > 0 else None)

    def run(self, on_batch: Callable[[int, dict], None] | None = None) -> TrainResult:
        """Train from the current step to ``optim.steps``; ``on_batch(step, batch)`` sees every
        batch before it is trained on (tests, diagnostics)."""
        c, d = self.config, self.dist
        start, t0 = self.step, time.perf_counter()
        if d.rank == 0:
            self.say(f"train {c.preset}: {count_parameters(self.model) / 1e6:.2f} M parameters, "
                     f"{len(self.train_data)} windows per epoch of {c.data.length} frames"
                     f"{f' on each of {d.world} processes' if d.world > 1 else ''}, batch {c.optim.batch_size}, "
                     f"steps {self.step} -> {c.optim.steps}, device {d.device}")
        last_val = None
        self._t0 = t0
        if d.rank == 0 and self._board is None:
            self._board = tensorboard_writer(self.run_dir)
        if self.step == 0 and d.rank == 0:
            last_val = self._log_validation()
        bar = _progress(self.step, c.optim.steps) if (self.progress and d.rank == 0) else None
        window: list[dict] = []
        tick, windows = time.perf_counter(), 0
        last: dict = {}
        loader, stopped = self._loader(), 0
        self._signals.install()
        try:
            while self.step < c.optim.steps and not stopped:
                epoch, trained = self.batches.sampler.epoch, self.step
                for batch in loader:
                    if on_batch is not None:
                        on_batch(self.step, batch)
                    metrics = self.train_step(batch)
                    self.batches.advance()
                    window.append(metrics)
                    windows += len(batch["x"]) * d.world
                    if bar is not None:
                        bar.update(1)
                        bar.set_postfix(loss=f"{metrics['loss']:.4f}")
                    if self.step % c.run.log_every == 0 or self.step == c.optim.steps:
                        rate = windows / max(time.perf_counter() - tick, 1e-9)
                        last = {k: float(np.mean([w[k] for w in window])) for k in window[0]}
                        last["skipped"] = sum(w["skipped"] for w in window)  # steps of the window that changed nothing
                        last.update(lr=self.lr_schedule.get_last_lr()[0], windows_per_s=rate,
                                    epoch=self.batches.sampler.epoch)
                        if d.rank == 0:
                            self._log({"step": self.step, "kind": "train", **last, "seconds": time.perf_counter() - t0})
                            if bar is not None:
                                bar.set_postfix(loss=f"{last['loss']:.4f}", win_s=f"{rate:.0f}")
                        window, tick, windows = [], time.perf_counter(), 0
                    if d.rank == 0 and (self.step % c.run.val_every == 0 or self.step == c.optim.steps):
                        last_val = self._log_validation()
                    saved = self.step % c.run.ckpt_every == 0 or self.step == c.optim.steps
                    if saved:
                        self.save()
                    if self.step >= c.optim.steps:
                        break
                    stopped = self.stop_signal
                    if stopped:  # every rank at this step: written, so --resume goes on from here
                        if not saved:
                            self.save()
                        if d.rank == 0:
                            self.say(f"stopped by {signal.Signals(stopped).name} after step {self.step}: checkpoint "
                                     f"written, --resume continues from it")
                        break
                if self.step == trained and not stopped:  # not one full batch in this epoch: it would come round for ever
                    raise self._short_epoch(epoch)
        finally:
            self._signals.restore()
            del loader  # its workers stop with it, also when a step raises
        if bar is not None:
            bar.close()
        if self._board is not None:
            self._board.flush()
        seconds = time.perf_counter() - t0
        if d.rank == 0:
            self.say(f"trained {self.step - start} steps in {seconds:.1f} s; last loss {last.get('loss', float('nan')):.4f}"
                     + (f", validation x0 {last_val['x0']:.4f} (EMA {last_val['ema_x0']:.4f})" if last_val else "")
                     + f"; checkpoint {self.run_dir / CHECKPOINT}")
        return TrainResult(self.run_dir, self.step, seconds, last, last_val, stopped or None)

    def _log_validation(self) -> dict | None:
        v = self.validate()
        if v is None:
            return None
        ema = self.validate(self.ema)
        v.update({f"ema_{k}": x for k, x in ema.items() if "@" not in k})
        self._log({"step": self.step, "kind": "validation", **v, "seconds": time.perf_counter() - self._t0})
        return v

    def _log(self, record: dict) -> None:
        with open(self.run_dir / "metrics.jsonl", "a") as f:
            f.write(json.dumps(record) + "\n")
        if self._board is not None:
            for k, v in record.items():
                if k not in ("step", "kind", "seconds") and isinstance(v, (int, float)):
                    self._board.add_scalar(f"{record['kind']}/{k}", v, record["step"])
        if not self.progress:
            keys = [k for k in ("loss", "x0", "body", "hand", "object", "fs", "v", "cont", "windows_per_s", "ema_x0")
                    if k in record] + (["skipped"] if record.get("skipped") else [])
            self.say(f"step {record['step']:>7} {record['kind']:<10} " + " ".join(f"{k} {record[k]:.4g}" for k in keys))

    # --------------------------------------------------------------------------- checkpoints

    def save(self) -> None:
        """Write ``checkpoint.pt`` (rank 0, atomically, :func:`~light_model.checkpoint.write_checkpoint`);
        every rank gives its sampler state."""
        samplers = self.dist.gather(self.batches.state_dict())
        if self.dist.rank != 0:
            return
        from pipeline.version import code_version

        ckpt = {"step": self.step, "model": self.model.state_dict(),
                "ema": self.ema.state_dict(), "optimiser": self.optimiser.state_dict(),
                "lr_schedule": self.lr_schedule.state_dict(), "samplers": samplers,
                "config": self.config.to_dict(),
                "dataset": {"location": self.dataset_location, "lock_sha256": self.train_data.lock_sha256},
                "normaliser": {"mean": self.normaliser.mean.tolist(), "std": self.normaliser.std.tolist()},
                "text": {"encoder": self.config.text.encoder, "dim": self.text.dim},
                "code_version": code_version(), "torch": str(torch.__version__)}
        write_checkpoint(self.run_dir, ckpt, self.config.run.keep, self._saved_step)
        self._saved_step = self.step

    def close(self) -> None:
        if self._board is not None:
            self._board.close()
            self._board = None
        self.dist.close()


def _with(config: TrainConfig, steps: int | None, run: dict | None) -> TrainConfig:
    if steps is not None:
        config = replace(config, optim=replace(config.optim, steps=steps))
    if run:
        config = replace(config, run=with_overrides(config.run, run, "config.run"))
    return config


def train(dataset, run_dir, config: TrainConfig | None = None, *, resume: bool = False, steps: int | None = None,
          run: dict | None = None, say: Callable[[str], None] = lambda message: None, progress: bool = False,
          on_batch: Callable[[int, dict], None] | None = None) -> TrainResult:
    """Train (or with ``resume`` continue) the run in ``run_dir`` on the dataset at ``dataset``.
    ``steps`` overrides ``optim.steps``, ``run`` fields of the run section."""
    if resume:
        t = Trainer.resume(dataset, run_dir, config, steps, say, progress, run)
    else:
        t = Trainer.create(dataset, run_dir, _with(config or train_config(), steps, run), say, progress)
    try:
        return t.run(on_batch)
    finally:
        t.close()


# ---------------------------------------------------------------------------------------- files


def _yaml(d: dict) -> str:
    import yaml

    def plain(v):
        if isinstance(v, dict):
            return {k: plain(x) for k, x in v.items()}
        return list(v) if isinstance(v, tuple) else v

    return yaml.safe_dump(plain(d), sort_keys=False)


def _write_text(path: Path, text: str) -> None:
    write_file(path, text.encode())


def _truncate_log(path: Path, step: int) -> None:
    """Drop the records logged after ``step`` (a run killed after its last checkpoint), and a last
    line the kill cut short."""
    if not path.exists():
        return
    keep = []
    for ln in path.read_text().splitlines():
        try:
            if json.loads(ln)["step"] <= step:
                keep.append(ln)
        except (ValueError, KeyError, TypeError):
            continue  # a line cut short by the kill
    _write_text(path, "".join(ln + "\n" for ln in keep))


def validations(run_dir: str | os.PathLike, key: str = "ema_x0") -> list[tuple[int, float]]:
    """A run's logged validations, [(step, ``key``)] in step order (``ema_x0``: the masked x0 error
    of the EMA weights); empty when the run never validated. Lines a kill cut short are skipped."""
    path = Path(run_dir) / "metrics.jsonl"
    out = {}
    for ln in path.read_text().splitlines() if path.exists() else ():
        try:
            r = json.loads(ln)
            if r.get("kind") == "validation" and key in r:
                out[int(r["step"])] = float(r[key])  # a resumed run's repeat of a step: the last one logged
        except (ValueError, TypeError, AttributeError, KeyError):
            continue
    return sorted(out.items())


def tensorboard_writer(run_dir: Path):
    """A TensorBoard SummaryWriter on ``run_dir/tensorboard`` when the tensorboard package is
    installed, else None (the JSONL log is always written)."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(run_dir / "tensorboard"))


def _progress(start: int, total: int):
    from tqdm import tqdm

    return tqdm(total=total, initial=start, unit="step", file=sys.stderr, dynamic_ncols=True)
