"""LIGHT's diffusion-forcing transformer: config in, tensors out (no data, no command line).

Per frame three tokens -- body (66 numbers), hand (120), object (9) -- each with its own input
projection and output head (FACTS §1, §5). Every token gets a modality encoding (a fixed sinusoid
row per modality) and the embedding of its own noise level (sinusoid -> Linear-SiLU-Linear), so
body, hand and object can sit at different levels (diffusion forcing). Self-attention runs over all
3T tokens with rotary positions in which a frame's three tokens share their time position; padded
frames are masked as keys. Every layer cross-attends to the text tokens. The object's geometry (BPS
through an MLP, FACTS §3) and the body shape (10 betas + gender one-hot) condition the model either
as two more tokens of the cross-attention memory (``conditioning = "cross_attention"``, the
paper's description, default) or through a zero-initialised adaptive layer norm before
self-attention, body shape for body and hand tokens, BPS for object tokens
(``"adaptive_norm"``, the public code). ``tokens = "merged_human"`` fuses body and hand into one
token per frame (the paper's token-separation ablation). The network's output is clean x0: with
``prediction = "x0"`` (the paper's) the heads give x0 itself; with ``"v"`` they give
v = sqrt(abar) eps - sqrt(1 - abar) x0 (Salimans & Ho 2022) and the forward returns
x0 = sqrt(abar) x_t - sqrt(1 - abar) v, a skip connection through which a nearly clean input reaches
the output unchanged (EDM's c_skip, Karras et al. 2022, for data of unit spread).

Shapes: N batch, T frames, M tokens per frame, S text tokens, D width, 195 frame width.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import torch
import torch.nn.functional as F
from torch import nn

from light_model.frame import FRAME, MERGED, SEPARATE, feature_levels
from light_model.schedule import NoiseSchedule, ScheduleConfig


@dataclass(frozen=True)
class ModelConfig:
    layers: int = 8  # transformer layers (FACTS §5)
    width: int = 512  # latent width D
    ff: int = 1024  # feed-forward width
    heads: int = 4
    dropout: float = 0.1
    text_dim: int = 384  # width of the frozen text encoder's token features (MiniLM 384, DistilBERT 768)
    bps_dim: int = 6145  # the object's geometry vector (pipeline.objects.bps_vector)
    bps_hidden: int = 512  # hidden width of its MLP (FACTS §3: 6145 -> 512 -> latent)
    shape_dim: int = 13  # 10 betas + gender one-hot (light_model.data.body_shape)
    levels: int = 500  # K of the noise schedule: levels run 0 (clean) .. K
    conditioning: str = "cross_attention"  # or "adaptive_norm" (the public code's)
    tokens: str = "separate"  # or "merged_human" (one human token per frame: the ablation)
    prediction: str = "x0"  # what the heads give: "x0" (the paper's) or "v" (x0 through a skip; see above)

    def __post_init__(self):
        for name in ("layers", "width", "ff", "heads", "text_dim", "bps_dim", "bps_hidden", "shape_dim", "levels"):
            v = getattr(self, name)
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"model.{name}: must be a positive integer, got {v!r}")
        if self.width % self.heads or (self.width // self.heads) % 2:
            raise ValueError(f"model.width: {self.width} must split into {self.heads} heads of even width")
        if not 0 <= self.dropout < 1:
            raise ValueError(f"model.dropout: must be in [0, 1), got {self.dropout!r}")
        if self.conditioning not in ("cross_attention", "adaptive_norm"):
            raise ValueError(f"model.conditioning: must be 'cross_attention' or 'adaptive_norm', got {self.conditioning!r}")
        if self.tokens not in ("separate", "merged_human"):
            raise ValueError(f"model.tokens: must be 'separate' or 'merged_human', got {self.tokens!r}")
        if self.prediction not in ("x0", "v"):
            raise ValueError(f"model.prediction: must be 'x0' or 'v', got {self.prediction!r}")

    @property
    def slices(self) -> tuple[tuple[int, int], ...]:
        """The frame columns of each token of a frame."""
        return SEPARATE if self.tokens == "separate" else MERGED

    def to_dict(self) -> dict:
        return asdict(self)


PRESETS = {
    "paper": ModelConfig(),
    "tiny": ModelConfig(layers=2, width=64, ff=128, heads=2, dropout=0.0, bps_hidden=64),
}


def preset(name: str, **overrides) -> ModelConfig:
    """The model preset ``name`` with ``overrides`` (ValueError naming an unknown field)."""
    from light_model.config import with_overrides  # config imports this module for its presets

    if name not in PRESETS:
        raise ValueError(f"preset: must be one of {sorted(PRESETS)}, got {name!r}")
    return with_overrides(PRESETS[name], overrides, "model")


def sinusoid(values: torch.Tensor, dim: int, base: float = 10000.0) -> torch.Tensor:
    """Sinusoidal embedding (..., dim) of ``values`` (...) (Vaswani et al. 2017, sec. 3.5)."""
    half = dim // 2
    freq = torch.exp(-math.log(base) * torch.arange(half, dtype=torch.float32, device=values.device) / half)
    ang = values.float()[..., None] * freq
    return torch.cat([ang.sin(), ang.cos()], -1)


def rotary(x: torch.Tensor, positions: torch.Tensor, base: float = 10000.0) -> torch.Tensor:
    """Rotary position embedding (Su et al. 2021) of x (N, H, L, hs) at positions (N, L): pairs of
    channels (2i, 2i + 1) turned by positions * base^(-2i / hs)."""
    hs = x.shape[-1]
    freq = torch.exp(-math.log(base) * torch.arange(0, hs, 2, dtype=torch.float32, device=x.device) / hs)
    ang = positions.float()[:, None, :, None] * freq  # (N, 1, L, hs / 2)
    cos, sin = ang.cos().to(x.dtype), ang.sin().to(x.dtype)
    x1, x2 = x[..., 0::2], x[..., 1::2]
    return torch.stack([x1 * cos - x2 * sin, x1 * sin + x2 * cos], -1).flatten(-2)


class Attention(nn.Module):
    def __init__(self, width: int, heads: int, dropout: float):
        super().__init__()
        self.heads, self.dropout = heads, dropout
        self.q, self.k, self.v, self.out = (nn.Linear(width, width) for _ in range(4))

    def forward(self, x: torch.Tensor, memory: torch.Tensor, key_mask: torch.Tensor,
                positions: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """x (N, L, D) attends to memory (N, S, D); key_mask (N, S) True where a key may be seen;
        ``positions`` (query (N, L), key (N, S)) applies rotary positions."""
        N, L, D = x.shape
        split = lambda t: t.reshape(N, t.shape[1], self.heads, D // self.heads).transpose(1, 2)  # noqa: E731
        q, k, v = split(self.q(x)), split(self.k(memory)), split(self.v(memory))  # (N, H, ., hs)
        if positions is not None:
            q, k = rotary(q, positions[0]), rotary(k, positions[1])
        y = F.scaled_dot_product_attention(q, k, v, attn_mask=key_mask[:, None, None, :],
                                           dropout_p=self.dropout if self.training else 0.0)
        return self.out(y.transpose(1, 2).reshape(N, L, D))


class Layer(nn.Module):
    """Pre-norm: self-attention (adaptive norm when conditioned so), cross-attention, feed-forward."""

    def __init__(self, c: ModelConfig):
        super().__init__()
        self.adaptive = c.conditioning == "adaptive_norm"
        self.norm1 = nn.LayerNorm(c.width, elementwise_affine=not self.adaptive)
        if self.adaptive:
            self.ada = nn.Linear(c.width, 2 * c.width)
            nn.init.zeros_(self.ada.weight)
            nn.init.zeros_(self.ada.bias)
        self.self_attn = Attention(c.width, c.heads, c.dropout)
        self.norm2 = nn.LayerNorm(c.width)
        self.cross_attn = Attention(c.width, c.heads, c.dropout)
        self.norm3 = nn.LayerNorm(c.width)
        self.ff = nn.Sequential(nn.Linear(c.width, c.ff), nn.GELU(), nn.Dropout(c.dropout), nn.Linear(c.ff, c.width))
        self.drop = nn.Dropout(c.dropout)

    def forward(self, h, cond, token_mask, positions, memory, memory_mask):
        a = self.norm1(h)
        if self.adaptive:
            scale, shift = self.ada(F.silu(cond)).chunk(2, -1)
            a = a * (1 + scale) + shift
        h = h + self.drop(self.self_attn(a, a, token_mask, (positions, positions)))
        h = h + self.drop(self.cross_attn(self.norm2(h), memory, memory_mask))
        return h + self.drop(self.ff(self.norm3(h)))


class DiffusionForcingTransformer(nn.Module):
    """G(x, levels, conditions) -> predicted clean x0 (see the module docstring)."""

    def __init__(self, config: ModelConfig = ModelConfig(), schedule: ScheduleConfig | None = None):
        """``schedule``: the noise schedule the model is trained with (default: the cosine one of
        ``config.levels`` levels); only ``prediction = "v"`` uses it."""
        super().__init__()
        self.config = c = config
        schedule = schedule or ScheduleConfig(levels=c.levels)
        if schedule.levels != c.levels:
            raise ValueError(f"model.levels ({c.levels}) must equal schedule.levels ({schedule.levels})")
        self.register_buffer("alpha_bar", torch.as_tensor(NoiseSchedule(schedule).alpha_bar, dtype=torch.float32),
                             persistent=False)
        D = c.width
        self.inputs = nn.ModuleList(nn.Linear(b - a, D) for a, b in c.slices)
        self.heads = nn.ModuleList(nn.Linear(D, b - a) for a, b in c.slices)
        self.register_buffer("modality", sinusoid(torch.arange(len(c.slices)) * 1000.0 + 1.0, D), persistent=False)
        self.level_mlp = nn.Sequential(nn.Linear(D, D), nn.SiLU(), nn.Linear(D, D))
        self.text_proj = nn.Linear(c.text_dim, D)
        self.bps_mlp = nn.Sequential(nn.Linear(c.bps_dim, c.bps_hidden), nn.SiLU(), nn.Linear(c.bps_hidden, D))
        self.shape_mlp = nn.Sequential(nn.Linear(c.shape_dim, D), nn.SiLU(), nn.Linear(D, D))
        self.null = nn.Parameter(torch.zeros(1, 1, D))  # always in the memory: text may be fully masked
        self.layers = nn.ModuleList(Layer(c) for _ in range(c.layers))
        self.norm = nn.LayerNorm(D)

    @property
    def tokens_per_frame(self) -> int:
        return len(self.config.slices)

    def forward(self, x: torch.Tensor, levels: torch.Tensor, frame_mask: torch.Tensor, text: torch.Tensor,
                text_mask: torch.Tensor, bps: torch.Tensor, body_shape: torch.Tensor,
                positions: torch.Tensor | None = None) -> torch.Tensor:
        """x (N, T, 195) noisy frames (normalised); levels (N, M) or (N, T, M) integer noise level of
        each token (M = tokens per frame); frame_mask (N, T) bool, real frames; text (N, S,
        text_dim) token features, text_mask (N, S) bool; bps (N, bps_dim); body_shape (N, 13);
        positions (N, T) frame positions (default 0 .. T - 1). Returns x0 (N, T, 195)."""
        N, T, M = self._check(x, levels, frame_mask, text, text_mask, bps, body_shape)
        c = self.config
        if levels.dim() == 2:
            levels = levels[:, None, :].expand(N, T, M)
        tok = torch.stack([proj(x[..., a:b]) for proj, (a, b) in zip(self.inputs, c.slices)], 2)  # (N, T, M, D)
        lvl = self.level_mlp(sinusoid(levels, c.width))  # (N, T, M, D)
        shape_e, bps_e = self.shape_mlp(body_shape), self.bps_mlp(bps)  # (N, D)
        h = (tok + self.modality + lvl).reshape(N, T * M, c.width)
        if c.conditioning == "adaptive_norm":
            per_token = torch.stack([shape_e] * (M - 1) + [bps_e], 1)  # human tokens: shape; object: BPS
            cond = (lvl + per_token[:, None]).reshape(N, T * M, c.width)
            extra = [self.null.expand(N, 1, -1)]
        else:
            cond = None
            extra = [self.null.expand(N, 1, -1), shape_e[:, None], bps_e[:, None]]
        memory = torch.cat([*extra, self.text_proj(text)], 1)
        memory_mask = torch.cat([torch.ones(N, len(extra), dtype=torch.bool, device=x.device), text_mask], 1)
        pos = token_positions(N, T, M, positions, x.device)
        token_mask = frame_mask[:, :, None].expand(N, T, M).reshape(N, T * M)
        for layer in self.layers:
            h = layer(h, cond, token_mask, pos, memory, memory_mask)
        h = self.norm(h).reshape(N, T, M, c.width)
        out = torch.cat([head(h[:, :, m]) for m, head in enumerate(self.heads)], -1)
        if c.prediction == "x0":
            return out
        ab = self.alpha_bar[feature_levels(levels, c.slices)]  # (N, T, 195)
        return ab.sqrt() * x - (1 - ab).sqrt() * out.float()

    def _check(self, x, levels, frame_mask, text, text_mask, bps, body_shape) -> tuple[int, int, int]:
        c, M = self.config, self.tokens_per_frame
        if x.dim() != 3 or x.shape[-1] != FRAME:
            raise ValueError(f"x: expected shape (N, T, {FRAME}), got {tuple(x.shape)}")
        N, T, _ = x.shape
        want = {"frame_mask": (frame_mask, (N, T)), "bps": (bps, (N, c.bps_dim)), "body_shape": (body_shape, (N, c.shape_dim))}
        for name, (t, shape) in want.items():
            if tuple(t.shape) != shape:
                raise ValueError(f"{name}: expected shape {shape}, got {tuple(t.shape)}")
        if tuple(levels.shape) not in ((N, M), (N, T, M)):
            raise ValueError(f"levels: expected shape ({N}, {M}) or ({N}, {T}, {M}), got {tuple(levels.shape)}")
        if text.dim() != 3 or text.shape[0] != N or text.shape[-1] != c.text_dim:
            raise ValueError(f"text: expected shape ({N}, S, {c.text_dim}), got {tuple(text.shape)}")
        if tuple(text_mask.shape) != tuple(text.shape[:2]):
            raise ValueError(f"text_mask: expected shape {tuple(text.shape[:2])}, got {tuple(text_mask.shape)}")
        if frame_mask.dtype != torch.bool or text_mask.dtype != torch.bool:
            raise ValueError("frame_mask, text_mask: expected bool tensors")
        if not bool(frame_mask.any(1).all()):
            raise ValueError("frame_mask: every sample needs at least one real frame")
        return N, T, M


def token_positions(N: int, T: int, M: int, positions: torch.Tensor | None = None,
                    device: torch.device | None = None) -> torch.Tensor:
    """Rotary positions (N, T * M) of the frame-major tokens: a frame's M tokens share its
    position (``positions`` (N, T), default 0 .. T - 1)."""
    pos = torch.arange(T, device=device)[None].expand(N, T) if positions is None else positions
    return pos[:, :, None].expand(N, T, M).reshape(N, T * M)


def count_parameters(model: nn.Module) -> int:
    return sum(p.numel() for p in model.parameters() if p.requires_grad)
