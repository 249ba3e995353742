"""The text–motion evaluator (FACTS §2; TMR / TEMOS style, as the paper's appendix describes):
a motion encoder over the 549 features of :mod:`light_model.evaluate.features` and a text encoder
over the packaged sentence encoder's token features, each a transformer whose masked mean is
projected to a unit-length latent, trained jointly with a symmetric InfoNCE loss on cosine
similarities with a temperature. Captions whose sentence embeddings (mean-pooled token features)
are more similar than ``duplicate_threshold`` to the positive's are not counted as negatives
(they are masked out of both directions' softmax), so near-duplicate captions of different
sequences do not pull apart.

The checkpoint (one file) holds the config, the feature layout, the feature normalisation, the
weights, the training dataset's location and lock sha256, the code version and the final training
figures; :class:`Evaluator` loads it and embeds motions and texts.

Shapes: N batch, T frames, S text tokens, 549 motion features, 384 text features, L latent width.
"""

from __future__ import annotations

import hashlib
import math
import os
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn

from light_model.config import with_overrides
from light_model.evaluate.features import FEATURES, LAYOUT
from light_model.evaluate.motions import EvalMotion, open_dataset, read_motions
from pipeline.checkpoints import checkpoint_bytes, read_checkpoint
from pipeline.lr_schedule import warmup_cosine
from pipeline.shards.files import write_file

FORMAT = 2  # the checkpoint format (pipeline.checkpoints); 1: a torch dict with "format": "light-hoi-evaluator/1", still read
_LEGACY_FORMAT = "light-hoi-evaluator/1"


@dataclass(frozen=True)
class EvaluatorConfig:
    preset: str = "tiny"
    width: int = 128
    layers: int = 2
    heads: int = 4
    ff: int = 256
    latent: int = 64
    dropout: float = 0.1
    max_frames: int = 300  # motions are cut at their first max_frames frames
    patch: int = 4  # frames per motion token (concatenated, then projected; Guo et al. downsample by 4 too)
    text_encoder: str = "minilm"
    max_tokens: int = 64
    temperature: float = 0.1
    duplicate_threshold: float = 0.85
    steps: int = 1500
    batch_size: int = 32
    lr: float = 3e-4
    weight_decay: float = 0.01
    warmup_steps: int = 100
    seed: int = 0
    split: str = "train"  # the rows trained on ("all": every split)
    kinds: str = "source"  # "source" or "source+augmented"

    def __post_init__(self):
        for name in ("width", "layers", "heads", "ff", "latent", "max_frames", "patch", "steps", "batch_size"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"evaluator.{name}: must be a positive integer, got {v!r}")
        if self.width % self.heads:
            raise ValueError(f"evaluator.width: {self.width} is not a multiple of heads ({self.heads})")
        if self.batch_size < 2:
            raise ValueError(f"evaluator.batch_size: must be >= 2 (InfoNCE needs negatives), got {self.batch_size}")
        if not 0 < self.temperature:
            raise ValueError(f"evaluator.temperature: must be > 0, got {self.temperature!r}")
        if not 0 < self.duplicate_threshold <= 1:
            raise ValueError(f"evaluator.duplicate_threshold: must be in (0, 1], got {self.duplicate_threshold!r}")
        if self.kinds not in ("source", "source+augmented"):
            raise ValueError(f"evaluator.kinds: must be 'source' or 'source+augmented', got {self.kinds!r}")


EVALUATOR_PRESETS = {
    "tiny": EvaluatorConfig(),  # learns in a few minutes on 2 CPU cores
    # FACTS §2: latent 256, 4 layers (the public evaluator's size), for GPUs
    "paper": EvaluatorConfig(preset="paper", width=256, layers=4, heads=4, ff=1024, latent=256, steps=20000,
                             batch_size=64, lr=1e-4),
}


def evaluator_config(preset: str = "tiny", overrides: dict | None = None) -> EvaluatorConfig:
    """A preset with ``overrides`` (field: value). ValueError naming an unknown preset or field."""
    if preset not in EVALUATOR_PRESETS:
        raise ValueError(f"evaluator preset: must be one of {sorted(EVALUATOR_PRESETS)}, got {preset!r}")
    return with_overrides(EVALUATOR_PRESETS[preset], overrides, "evaluator config")


class _SequenceEncoder(nn.Module):
    """Linear in (over ``patch`` consecutive entries concatenated), sinusoidal positions, a
    pre-norm transformer encoder, masked mean, linear out, unit length. x (N, T, D_in), mask
    (N, T) True on real entries -> (N, L). A token is real when any of its entries is."""

    def __init__(self, d_in: int, c: EvaluatorConfig, patch: int = 1):
        super().__init__()
        self.patch = patch
        self.inp = nn.Linear(d_in * patch, c.width)
        layer = nn.TransformerEncoderLayer(c.width, c.heads, c.ff, c.dropout, activation="gelu", batch_first=True,
                                           norm_first=True)
        self.body = nn.TransformerEncoder(layer, c.layers, enable_nested_tensor=False)
        self.norm = nn.LayerNorm(c.width)
        self.out = nn.Linear(c.width, c.latent)
        self.width = c.width

    def positions(self, T: int, device) -> torch.Tensor:
        pos = torch.arange(T, device=device, dtype=torch.float32)[:, None]
        freq = torch.exp(torch.arange(0, self.width, 2, device=device, dtype=torch.float32) * (-math.log(10000.0) / self.width))
        pe = torch.zeros(T, self.width, device=device)
        pe[:, 0::2], pe[:, 1::2] = torch.sin(pos * freq), torch.cos(pos * freq)
        return pe

    def forward(self, x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        N, T, D = x.shape
        p = self.patch
        if p > 1:
            pad = (-T) % p
            if pad:
                x = nn.functional.pad(x, (0, 0, 0, pad))
                mask = nn.functional.pad(mask, (0, pad))
            x = (x * mask.unsqueeze(-1)).reshape(N, -1, p * D)  # padded entries are zero
            mask = mask.reshape(N, -1, p).any(-1)
        h = self.inp(x) + self.positions(x.shape[1], x.device)
        h = self.norm(self.body(h, src_key_padding_mask=~mask))
        m = mask.unsqueeze(-1).to(h.dtype)
        pooled = (h * m).sum(1) / m.sum(1).clamp_min(1.0)
        return nn.functional.normalize(self.out(pooled), dim=-1)


class TextMotionModel(nn.Module):
    """Both encoders. motion (N, T, 549) + mask (N, T); text (N, S, D_text) + mask (N, S)."""

    def __init__(self, config: EvaluatorConfig, text_dim: int):
        super().__init__()
        self.motion = _SequenceEncoder(FEATURES, config, config.patch)
        self.text = _SequenceEncoder(text_dim, config)


def infonce(motion: torch.Tensor, text: torch.Tensor, temperature: float, negatives: torch.Tensor | None = None) -> torch.Tensor:
    """Symmetric InfoNCE over cosine similarities of unit embeddings motion (N, L), text (N, L);
    ``negatives`` (N, N) bool: which off-diagonal pairs count as negatives (None: all)."""
    logits = motion @ text.T / temperature
    if negatives is not None:
        keep = negatives | torch.eye(len(logits), dtype=torch.bool, device=logits.device)
        logits = logits.masked_fill(~keep, float("-inf"))
    target = torch.arange(len(logits), device=logits.device)
    return (nn.functional.cross_entropy(logits, target) + nn.functional.cross_entropy(logits.T, target)) / 2


def pad_features(feats: list[np.ndarray], mean: np.ndarray, std: np.ndarray) -> tuple[torch.Tensor, torch.Tensor]:
    """Normalised, zero-padded (N, T_max, 549) features and their (N, T_max) mask."""
    T = max(len(f) for f in feats)
    x = np.zeros((len(feats), T, FEATURES), np.float32)
    mask = np.zeros((len(feats), T), bool)
    for i, f in enumerate(feats):
        x[i, : len(f)] = (f - mean) / std
        mask[i, : len(f)] = True
    return torch.from_numpy(x), torch.from_numpy(mask)


class Evaluator:
    """A trained evaluator (see :func:`load_evaluator`): embeds motions and captions."""

    def __init__(self, config: EvaluatorConfig, model: TextMotionModel, mean: np.ndarray, std: np.ndarray,
                 text_encoder, meta: dict):
        self.config, self.model, self.mean, self.std, self.text_encoder, self.meta = config, model.eval(), mean, std, text_encoder, meta

    @torch.no_grad()
    def embed_motions(self, feats: list[np.ndarray], batch: int = 64) -> np.ndarray:
        """(N, L) unit embeddings of motions given as (T_i, 549) features (cut at max_frames)."""
        out = []
        for s in range(0, len(feats), batch):
            part = [np.asarray(f[: self.config.max_frames], np.float32) for f in feats[s:s + batch]]
            for f in part:
                if f.ndim != 2 or f.shape[1] != FEATURES:
                    raise ValueError(f"motion features: expected shape (T, {FEATURES}), got {f.shape}")
            x, m = pad_features(part, self.mean, self.std)
            out.append(self.model.motion(x, m).numpy())
        return np.concatenate(out) if out else np.zeros((0, self.config.latent), np.float32)

    @torch.no_grad()
    def embed_texts(self, captions: list[str], batch: int = 64) -> np.ndarray:
        """(N, L) unit embeddings of captions."""
        out = []
        for s in range(0, len(captions), batch):
            t, m = self.text_encoder.encode(captions[s:s + batch])
            out.append(self.model.text(t, m).numpy())
        return np.concatenate(out) if out else np.zeros((0, self.config.latent), np.float32)


def sentence_similarity(text_encoder, captions: list[str]) -> np.ndarray:
    """(C, C) cosine similarity of the captions' sentence embeddings (mean-pooled token features)."""
    t, m = text_encoder.encode(captions)
    e = (t * m[..., None]).sum(1) / m.sum(1, keepdim=True).clamp_min(1)
    e = nn.functional.normalize(e, dim=-1)
    return (e @ e.T).numpy()


@dataclass
class EvaluatorTrainResult:
    path: Path
    steps: int
    seconds: float
    final_loss: float
    motions: int
    captions: int
    r_precision_train: list[float] | None  # top-1..3 at batch 32 on the training rows
    r_precision_test: list[float] | None  # on the dataset's test rows (source), when there are 32


def _rprec(ev: Evaluator, motions: list[EvalMotion], seed: int) -> list[float] | None:
    from light_model.evaluate.distribution import r_precision

    if len(motions) < 32:
        return None
    caps = [m.texts[0] if m.texts else "" for m in motions]
    return [float(v) for v in r_precision(ev.embed_motions([m.features for m in motions]), ev.embed_texts(caps), caps,
                                          32, np.random.default_rng(seed))]


def train_evaluator(dataset: str | os.PathLike, out: str | os.PathLike, config: EvaluatorConfig = EvaluatorConfig(),
                    say: Callable[[str], None] = lambda message: None,
                    progress: Callable[[int, int, float], None] | None = None) -> EvaluatorTrainResult:
    """Train on ``dataset``'s ``config.split`` rows of ``config.kinds`` and write the checkpoint
    file ``out`` (atomically). Each step: ``batch_size`` motions (an epoch-wise permutation), a
    random crop of at most ``max_frames`` frames, one of each motion's captions at random.
    ``progress(step, steps, loss)`` every 10 steps (else a ``say`` line every 100)."""
    from light_model.text import TextEncoder
    from pipeline.version import code_version

    t0 = time.perf_counter()
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out: {out} is a folder; give the checkpoint file to write")
    ds = open_dataset(dataset, "--dataset")
    kinds = ("source",) if config.kinds == "source" else ("source", "augmented")
    splits = None if config.split == "all" else (config.split,)
    train = [m for m in read_motions(dataset, splits=splits, kinds=kinds) if m.texts]
    if len(train) < config.batch_size:
        raise ValueError(f"--dataset {dataset}: {len(train)} captioned {config.kinds} rows in split "
                         f"{config.split!r}; the evaluator needs at least batch_size = {config.batch_size}")
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    enc = TextEncoder(config.text_encoder, config.max_tokens)
    allf = np.concatenate([m.features[: config.max_frames] for m in train])
    mean, std = allf.mean(0), np.maximum(allf.std(0), 1e-3)
    captions = sorted({c for m in train for c in m.texts})
    cap_index = {c: i for i, c in enumerate(captions)}
    say(f"text features: {enc.encode_all(captions)}")
    sim = sentence_similarity(enc, captions)
    say(f"evaluator: {len(train)} motions, {len(captions)} distinct captions, "
        f"{int(((sim > config.duplicate_threshold).sum() - len(captions)) / 2)} near-duplicate caption pairs masked")
    model = TextMotionModel(config, enc.dim)
    opt = torch.optim.AdamW(model.parameters(), lr=config.lr, weight_decay=config.weight_decay)
    sched = torch.optim.lr_scheduler.LambdaLR(  # from 1/warmup of the peak, down to 0 at the last step
        opt, lambda s: warmup_cosine(s, config.warmup_steps, config.steps, start=1.0 / max(1, config.warmup_steps)))
    order, pos, losses = rng.permutation(len(train)), 0, []
    model.train()
    for step in range(config.steps):
        if pos + config.batch_size > len(order):
            order, pos = rng.permutation(len(train)), 0
        idx = order[pos:pos + config.batch_size]
        pos += config.batch_size
        feats, caps = [], []
        for i in idx:
            f = train[i].features
            L = min(len(f), config.max_frames)
            s = int(rng.integers(0, len(f) - L + 1))
            feats.append(f[s:s + L])
            caps.append(train[i].texts[int(rng.integers(len(train[i].texts)))])
        x, m = pad_features(feats, mean, std)
        t, tm = enc.encode(caps)
        ci = np.array([cap_index[c] for c in caps])
        negatives = torch.from_numpy(sim[ci][:, ci] <= config.duplicate_threshold)
        loss = infonce(model.motion(x, m), model.text(t, tm), config.temperature, negatives)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 1.0)
        opt.step()
        sched.step()
        losses.append(float(loss.detach()))
        if progress is not None and ((step + 1) % 10 == 0 or step + 1 == config.steps):
            progress(step + 1, config.steps, float(np.mean(losses[-100:])))
        elif progress is None and ((step + 1) % 100 == 0 or step + 1 == config.steps):
            say(f"evaluator step {step + 1}/{config.steps}  loss {np.mean(losses[-100:]):.4f}")
    model.eval()
    meta = {"dataset": {"location": str(dataset), "lock_sha256": ds.lock_sha256}, "code_version": code_version()}
    ev = Evaluator(config, model, mean, std, enc, meta)
    test = [m for m in read_motions(dataset, splits=("test",), kinds=("source",)) if m.texts]
    rp_train, rp_test = _rprec(ev, train, config.seed), _rprec(ev, test, config.seed)
    result = EvaluatorTrainResult(out, config.steps, time.perf_counter() - t0, float(np.mean(losses[-100:])), len(train),
                                  len(captions), rp_train, rp_test)
    ckpt = {"config": asdict(config), "layout": LAYOUT, "text_dim": enc.dim,
            "feature_mean": mean.tolist(), "feature_std": std.tolist(), "state": model.state_dict(), **meta,
            "training": {"steps": config.steps, "seconds": result.seconds, "final_loss": result.final_loss,
                         "motions": len(train), "r_precision_train": rp_train, "r_precision_test": rp_test}}
    write_file(out, checkpoint_bytes("evaluator", FORMAT, ckpt))
    return result


def load_evaluator(path: str | os.PathLike) -> Evaluator:
    """The evaluator in checkpoint file ``path``. ValueError when it is not one, or was trained on
    another feature layout than this code computes."""
    from light_model.text import TextEncoder

    p = Path(path)
    if not p.is_file():
        raise ValueError(f"--evaluator: no evaluator checkpoint at {p}")
    # weights only: a pickle that would run code is refused
    raw = p.read_bytes()  # read once: what is loaded is what is hashed
    data = read_checkpoint(raw, "evaluator", f"--evaluator {p}",
                           lambda raw: 1 if raw.get("format") == _LEGACY_FORMAT else None)
    if data.format not in (1, FORMAT):
        raise ValueError(f"--evaluator {p}: an evaluator checkpoint of format {data.format}; this code reads 1 and {FORMAT}")
    ckpt = data.payload
    if ckpt.get("layout") != LAYOUT:
        diff = sorted(k for k in set(LAYOUT) | set(ckpt.get("layout") or {})
                      if (ckpt.get("layout") or {}).get(k) != LAYOUT.get(k))
        raise ValueError(f"--evaluator {p}: trained on another feature layout (differs in {diff}); "
                         "retrain it with `light-hoi evaluator train`")
    config = EvaluatorConfig(**ckpt["config"])
    model = TextMotionModel(config, int(ckpt["text_dim"]))
    model.load_state_dict(ckpt["state"])
    enc = TextEncoder(config.text_encoder, config.max_tokens)
    if enc.dim != int(ckpt["text_dim"]):
        raise ValueError(f"--evaluator {p}: its text encoder gave width {ckpt['text_dim']}, "
                         f"{config.text_encoder!r} gives {enc.dim} here")
    meta = {"dataset": ckpt["dataset"], "code_version": ckpt["code_version"], "training": ckpt.get("training"),
            "sha256": hashlib.sha256(raw).hexdigest(), "path": str(p),
            "older": data.describe() if data.legacy else None}
    return Evaluator(config, model, np.asarray(ckpt["feature_mean"], np.float32),
                     np.asarray(ckpt["feature_std"], np.float32), enc, meta)
