"""The noise schedule of the diffusion-forcing model: cosine betas, K levels, x0 prediction, and
the DDIM / DDPM steps between any two levels. No learned parameters (as in diffusers' schedulers);
the model, the sampling loop and the guidance live elsewhere.

Levels. A noise level is an integer k in {0, ..., K}: k = 0 is clean data (alpha_bar = 1), k = K
the noisiest (FACTS §5: K = 500). Level k >= 1 has alpha_bar_k = prod_{i <= k} (1 - beta_i) with
the cosine betas of Nichol & Dhariwal (2021, eq. 17): alpha_bar(t) = f(t) / f(0),
f(t) = cos^2(((t / K) + s) / (1 + s) * pi / 2), s = 0.008, betas clipped at ``max_beta``. Diffusion
forcing gives every element its own level (one per modality per sample in LIGHT), so every
function here takes a level tensor broadcastable to the data.

Shapes: levels are integer tensors broadcastable to the data x (..., D).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass
from typing import NamedTuple

import numpy as np
import torch


@dataclass(frozen=True)
class ScheduleConfig:
    levels: int = 500  # K: the noisiest level (FACTS §5)
    kind: str = "cosine"  # the only schedule LIGHT uses
    offset: float = 0.008  # s of the cosine schedule
    max_beta: float = 0.999  # betas are clipped here (the last cosine beta would be 1)

    def __post_init__(self):
        if not isinstance(self.levels, int) or isinstance(self.levels, bool) or self.levels < 1:
            raise ValueError(f"schedule.levels: must be a positive integer, got {self.levels!r}")
        if self.kind != "cosine":
            raise ValueError(f"schedule.kind: must be 'cosine', got {self.kind!r}")
        if not 0 < self.max_beta < 1:
            raise ValueError(f"schedule.max_beta: must be in (0, 1), got {self.max_beta!r}")
        if not 0 <= self.offset < 1:
            raise ValueError(f"schedule.offset: must be in [0, 1), got {self.offset!r}")


def cosine_betas(levels: int, offset: float = 0.008, max_beta: float = 0.999) -> np.ndarray:
    """betas (K,) float64 of the cosine schedule: beta_k = 1 - alpha_bar(k) / alpha_bar(k - 1)."""
    def f(t):
        return math.cos((t / levels + offset) / (1 + offset) * math.pi / 2) ** 2

    return np.array([min(1 - f(k) / f(k - 1), max_beta) for k in range(1, levels + 1)])


class StepOutput(NamedTuple):
    prev_sample: torch.Tensor  # x at the lower level
    pred_noise: torch.Tensor  # the noise implied by x_t and the predicted x0


class NoiseSchedule:
    """alpha_bar per level and the forward / reverse steps. ``alpha_bar`` has K + 1 entries, the
    first (level 0, clean) equal to 1."""

    def __init__(self, config: ScheduleConfig = ScheduleConfig()):
        self.config = config
        self.betas = cosine_betas(config.levels, config.offset, config.max_beta)  # (K,)
        self.alpha_bar = np.concatenate([[1.0], np.cumprod(1.0 - self.betas)])  # (K + 1,)
        self._table: dict[tuple[torch.dtype, torch.device], torch.Tensor] = {}

    @property
    def levels(self) -> int:
        return self.config.levels

    def to_dict(self) -> dict:
        return asdict(self.config)

    def alpha_bar_at(self, levels: torch.Tensor, like: torch.Tensor) -> torch.Tensor:
        """alpha_bar of integer ``levels`` (any shape) in the dtype and device of ``like``."""
        if levels.dtype.is_floating_point or levels.dtype == torch.bool:
            raise ValueError(f"levels: expected an integer tensor, got {levels.dtype}")
        if levels.numel() and (int(levels.min()) < 0 or int(levels.max()) > self.levels):
            raise ValueError(f"levels: must lie in [0, {self.levels}], got [{int(levels.min())}, {int(levels.max())}]")
        key = (like.dtype, like.device)
        if key not in self._table:
            self._table[key] = torch.as_tensor(self.alpha_bar, dtype=like.dtype, device=like.device)
        return self._table[key][levels.to(like.device)]

    def add_noise(self, x0: torch.Tensor, noise: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """Forward process q(x_k | x0): sqrt(abar_k) x0 + sqrt(1 - abar_k) noise (DDPM eq. 4).
        x0, noise (..., D); levels broadcastable to x0 (one level per modality: expand it first)."""
        if noise.shape != x0.shape:
            raise ValueError(f"noise: expected shape {tuple(x0.shape)}, got {tuple(noise.shape)}")
        a = self.alpha_bar_at(levels, x0)
        return a.sqrt() * x0 + (1 - a).sqrt() * noise

    def noise_of(self, x_t: torch.Tensor, x0: torch.Tensor, levels: torch.Tensor) -> torch.Tensor:
        """The noise that turns x0 into x_t at ``levels`` (zero where the level is 0)."""
        a = self.alpha_bar_at(levels, x_t)
        return torch.where(a < 1, (x_t - a.sqrt() * x0) / (1 - a).clamp_min(1e-20).sqrt(), torch.zeros_like(x_t))

    def ddim_step(self, x_t: torch.Tensor, x0_pred: torch.Tensor, levels: torch.Tensor, prev_levels: torch.Tensor,
                  eta: float = 0.0, noise: torch.Tensor | None = None) -> StepOutput:
        """One DDIM step from ``levels`` to ``prev_levels`` (element-wise, prev <= level) given the
        predicted clean x0 (Song et al. 2021, eq. 12):
        x_s = sqrt(abar_s) x0 + sqrt(1 - abar_s - sigma^2) eps + sigma z,
        sigma = eta sqrt((1 - abar_s) / (1 - abar_t)) sqrt(1 - abar_t / abar_s).
        Elements at level 0 stay x0; ``noise`` z is needed when eta > 0."""
        if (prev_levels > levels).any():
            raise ValueError("prev_levels: must not exceed levels")
        a_t, a_s = self.alpha_bar_at(levels, x_t), self.alpha_bar_at(prev_levels, x_t)
        eps = self.noise_of(x_t, x0_pred, levels)
        sigma = eta * ((1 - a_s) / (1 - a_t).clamp_min(1e-20)).sqrt() * (1 - a_t / a_s).clamp_min(0).sqrt()
        sigma = torch.where(a_t < 1, sigma, torch.zeros_like(sigma))
        out = a_s.sqrt() * x0_pred + (1 - a_s - sigma ** 2).clamp_min(0).sqrt() * eps
        if eta > 0:
            if noise is None:
                raise ValueError("noise: needed when eta > 0")
            out = out + sigma * noise
        return StepOutput(out, eps)

    def ddpm_step(self, x_t: torch.Tensor, x0_pred: torch.Tensor, levels: torch.Tensor, prev_levels: torch.Tensor,
                  noise: torch.Tensor) -> StepOutput:
        """One ancestral step: a sample of the posterior q(x_s | x_t, x0) (DDPM eq. 6-7, for any
        s <= t): mean sqrt(abar_s) (1 - a) / (1 - abar_t) x0 + sqrt(a) (1 - abar_s) / (1 - abar_t) x_t,
        variance (1 - abar_s) / (1 - abar_t) (1 - a), with a = abar_t / abar_s."""
        if (prev_levels > levels).any():
            raise ValueError("prev_levels: must not exceed levels")
        a_t, a_s = self.alpha_bar_at(levels, x_t), self.alpha_bar_at(prev_levels, x_t)
        a = a_t / a_s
        denom = (1 - a_t).clamp_min(1e-20)
        mean = a_s.sqrt() * (1 - a) / denom * x0_pred + a.sqrt() * (1 - a_s) / denom * x_t
        var = (1 - a_s) / denom * (1 - a)
        clean = a_t >= 1
        out = torch.where(clean, x0_pred, mean + var.clamp_min(0).sqrt() * noise)
        return StepOutput(out, self.noise_of(x_t, x0_pred, levels))

    def step_levels(self, steps: int | None = None) -> list[int]:
        """The levels a sampler visits, noisiest first, ending at 0: all K + 1 levels when ``steps``
        is None, else ``steps`` evenly strided jumps (K, ..., 0), each level once."""
        K = self.levels
        if steps is None:
            steps = K
        if not isinstance(steps, int) or isinstance(steps, bool) or not 1 <= steps <= K:
            raise ValueError(f"steps: must be an integer in [1, {K}], got {steps!r}")
        return [int(round(K * (steps - i) / steps)) for i in range(steps + 1)]


def seeded_generator(*keys: int) -> torch.Generator:
    """A CPU torch generator whose stream is fixed by the integers ``keys`` (a run's seed and a
    step and rank, a sample's seed and a stream): numpy's ``SeedSequence`` of them, so streams of
    nearby keys are independent. The one place a seed becomes a generator in the model code."""
    state = int(np.random.SeedSequence([int(k) for k in keys]).generate_state(1, np.uint64)[0])
    return torch.Generator().manual_seed(state & ((1 << 63) - 1))
