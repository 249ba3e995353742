"""Sampling the diffusion-forcing model: the uniform pass, LIGHT's staged pass (Algorithm 1, the
arithmetic and windows in :mod:`light_model.guidance`), and the tasks that need no retraining.

Tasks are noise-level assignments on a :class:`Condition`: text-to-HOI (text given);
unconditional (no text tokens); controllable and inpainting (``known`` tokens — a whole modality,
or some frames — held clean: fed at level 0 with the given values, reset after every step, so they
come out equal to the input).

Beyond the paper, with the same output:

- pass 1 runs only as deep as the staged pass's guided steps read (``truncate``); with the public
  window (the 31 noisiest of 500 steps) most of pass 1 is never needed;
- the network evaluations of one step (text-conditioned, text-dropped, staged) go through the
  network as one batched call (``batched``);
- only the pass-1 states that pass 2 will still read are kept (``keep_read_only``), and each is
  dropped after its last read, so memory grows with the guidance window, not with K.

Randomness: each sample's initial noise and, with eta > 0 or DDPM, every step's noise come from
(its seed, step), so both passes see the same noise, a seed fixes a sample whatever else is in its
batch, and a sample can be re-made alone.

Shapes: N samples, T frames, M tokens per frame, S text tokens, 195 frame width.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass, field

import torch

from light_model.frame import FRAME, MODALITIES, feature_levels
from light_model.guidance import MODALITY_NAMES, GuidanceConfig, check_delta, combine, guided_steps, pass1_depth
from light_model.schedule import NoiseSchedule, seeded_generator



@dataclass(frozen=True)
class SamplerConfig:
    steps: int | None = None  # denoising steps (None: every level, K)
    method: str = "ddim"  # "ddim" (with eta) or "ddpm" (ancestral)
    eta: float = 0.0
    guidance: GuidanceConfig = field(default_factory=GuidanceConfig)
    truncate: bool = True  # pass 1 only as deep as pass 2 reads
    keep_read_only: bool = True  # keep only the pass-1 states pass 2 reads (else all, as the public code)
    batched: bool = True  # one network call per step

    def __post_init__(self):
        if self.method not in ("ddim", "ddpm"):
            raise ValueError(f"sampler.method: must be 'ddim' or 'ddpm', got {self.method!r}")
        if not 0 <= self.eta <= 1:
            raise ValueError(f"sampler.eta: must be in [0, 1], got {self.eta!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["guidance"] = self.guidance.to_dict()
        return d


@dataclass
class Condition:
    """What a batch is conditioned on. text (N, S, D) token features, text_mask (N, S) (all False:
    unconditional); bps (N, 6145); body_shape (N, 13); frame_mask (N, T) real frames; known (N, T,
    M) bool tokens held clean, with their normalised values in known_x (N, T, 195)."""

    text: torch.Tensor
    text_mask: torch.Tensor
    bps: torch.Tensor
    body_shape: torch.Tensor
    frame_mask: torch.Tensor
    known: torch.Tensor | None = None
    known_x: torch.Tensor | None = None

    @property
    def size(self) -> tuple[int, int]:
        return tuple(self.frame_mask.shape)

    def has_text(self) -> bool:
        return bool(self.text_mask.any())


@dataclass
class SampleOutput:
    x0: torch.Tensor  # (N, T, 195) normalised frames
    evaluations: int  # network evaluations per sample (a batched call of 3 inputs counts 3)
    calls: int  # network calls
    pass1_steps: int
    states_kept: int  # the most pass-1 states held at once


def token_columns(names: tuple[str, ...]) -> torch.Tensor:
    """(195,) bool: the frame columns of the modalities ``names``."""
    cols = torch.zeros(FRAME, dtype=torch.bool)
    for n in names:
        cols[MODALITIES[n]] = True
    return cols


def _token_mask(names: tuple[str, ...], slices: tuple[tuple[int, int], ...]) -> torch.Tensor:
    """(M,) bool: the tokens whose columns lie in the modalities ``names`` (with merged human
    tokens, the human token counts as body and hand together)."""
    cols = token_columns(names)
    return torch.tensor([bool(cols[a:b].all()) for a, b in slices])


def known_tokens_for(slices: tuple[tuple[int, int], ...], T: int, N: int, modalities: tuple[str, ...] = (),
                     frames: torch.Tensor | None = None) -> torch.Tensor:
    """(N, T, M) bool: the tokens of ``modalities`` in every frame, or every token of the frames
    marked in ``frames`` (N, T) — the controllable and the inpainting tasks."""
    M = len(slices)
    known = torch.zeros(N, T, M, dtype=torch.bool)
    if modalities:
        bad = [m for m in modalities if m not in MODALITY_NAMES]
        if bad:
            raise ValueError(f"known modalities: {bad} are not among {list(MODALITY_NAMES)}")
        tok = _token_mask(tuple(modalities), slices)
        if not tok.any():
            raise ValueError(f"known modalities {list(modalities)}: no token of this model holds only them "
                             "(with merged human tokens give body and hand together)")
        known |= tok[None, None, :]
    if frames is not None:
        known |= frames.bool()[:, :, None]
    return known


class Sampler:
    """Runs the passes of one configuration for a model and a schedule."""

    def __init__(self, model: torch.nn.Module, schedule: NoiseSchedule, config: SamplerConfig = SamplerConfig()):
        self.model, self.schedule, self.config = model, schedule, config
        check_delta(config.guidance, schedule.levels)
        if getattr(model.config, "levels", schedule.levels) != schedule.levels:
            raise ValueError(f"schedule: {schedule.levels} levels, the model was built for {model.config.levels}")
        self.slices = model.config.slices
        self.M = len(self.slices)
        self.grid = schedule.step_levels(config.steps)
        g = config.guidance
        self.m1_cols = token_columns(tuple(g.m1))
        self.m2_cols = token_columns(tuple(g.m2))
        self.m1_tokens = _token_mask(tuple(g.m1), self.slices)
        if g.mode == "light" and not self.m1_tokens.any():
            raise ValueError(f"guidance.m1 {list(g.m1)}: no token of this model holds only these modalities "
                             "(merged human tokens: put body and hand on the same side)")
        self.reads = guided_steps(self.grid, g)

    # --------------------------------------------------------------------------- pieces

    def _levels(self, cond: Condition, level: int, device) -> torch.Tensor:
        N, T = cond.size
        lv = torch.full((N, T, self.M), level, dtype=torch.long, device=device)
        lv = torch.where(cond.frame_mask[..., None], lv, torch.full_like(lv, self.schedule.levels))  # padding at K
        if cond.known is not None:
            lv = torch.where(cond.known, torch.zeros_like(lv), lv)
        return lv

    def _reset_known(self, x: torch.Tensor, cond: Condition) -> torch.Tensor:
        if cond.known is None:
            return x
        cols = feature_levels(cond.known, self.slices)  # (N, T, 195)
        return torch.where(cols, cond.known_x, x)

    def _evaluate(self, groups: list[tuple[torch.Tensor, torch.Tensor, bool]], cond: Condition,
                  counter: dict) -> list[torch.Tensor]:
        """Predictions x0 of each (x, levels, with_text) group, batched into one call when asked."""
        null_text = torch.zeros_like(cond.text)
        null_mask = torch.zeros_like(cond.text_mask)

        def parts(g):
            x, lv, with_text = g
            return (x, lv, cond.frame_mask, cond.text if with_text else null_text,
                    cond.text_mask if with_text else null_mask, cond.bps, cond.body_shape)

        counter["evaluations"] += len(groups)
        if self.config.batched and len(groups) > 1:
            cols = list(zip(*(parts(g) for g in groups)))
            counter["calls"] += 1
            out = self.model(*(torch.cat(c, 0) for c in cols))
            return list(out.chunk(len(groups), 0))
        counter["calls"] += len(groups)
        return [self.model(*parts(g)) for g in groups]

    def _step(self, x: torch.Tensor, x0: torch.Tensor, i: int, cond: Condition, seeds: list[int]) -> torch.Tensor:
        k, k_next = self.grid[i], self.grid[i + 1]
        lt = torch.tensor(k, device=x.device)
        ls = torch.tensor(k_next, device=x.device)
        noise = None
        if self.config.method == "ddpm" or self.config.eta > 0:
            noise = _noise(seeds, 1 + i, x.shape[1:]).to(x)
        if self.config.method == "ddpm":
            nxt = self.schedule.ddpm_step(x, x0, lt, ls, noise).prev_sample
        else:
            nxt = self.schedule.ddim_step(x, x0, lt, ls, self.config.eta, noise).prev_sample
        return self._reset_known(nxt, cond)

    # --------------------------------------------------------------------------- passes

    @torch.no_grad()
    def sample(self, cond: Condition, seeds: list[int] | int = 0) -> SampleOutput:
        """Samples (N, T, 195), normalised, for ``cond``. ``seeds``: one per sample (its noise
        comes from its own seed, whatever else is in the batch), or an int s for s, s + 1, ..."""
        N, T = cond.size
        seeds = list(range(seeds, seeds + N)) if isinstance(seeds, int) else [int(s) for s in seeds]
        if len(seeds) != N:
            raise ValueError(f"seeds: expected {N} (one per sample), got {len(seeds)}")
        dev = cond.bps.device
        g = self.config.guidance
        x_init = self._reset_known(_noise(seeds, 0, (T, FRAME)).to(dev), cond)
        text_cfg = g.mode in ("light", "cfg") and cond.has_text()
        counter = {"evaluations": 0, "calls": 0}
        S = len(self.grid) - 1
        reads = self.reads
        staged = g.mode == "light" and any(j is not None for j in reads)
        if not staged:  # one uniform pass: text CFG, or none
            x = self._uniform(x_init, cond, S, text_cfg, seeds, counter, keep=set(), states={})
            return SampleOutput(x * cond.frame_mask[..., None], counter["evaluations"], counter["calls"], 0, 0)
        depth = pass1_depth(reads) if self.config.truncate else S
        keep = {j for j in reads if j is not None} if self.config.keep_read_only else set(range(depth + 1))
        states: dict[int, torch.Tensor] = {}
        self._uniform(x_init, cond, depth, text_cfg, seeds, counter, keep, states)
        peak = len(states)
        last_read = {j: i for i, j in enumerate(reads) if j is not None}
        x = x_init
        for i in range(S):
            k, j = self.grid[i], reads[i]
            lv = self._levels(cond, k, dev)
            groups = [(x, lv, True)] + ([(x, lv, False)] if text_cfg else [])
            if j is not None:
                m1 = self.m1_cols.to(dev)
                x_staged = self._reset_known(torch.where(m1, states[j], x), cond)
                lv_staged = torch.where(self.m1_tokens.to(dev), torch.full_like(lv, self.grid[j]), lv)
                lv_staged = torch.where(cond.frame_mask[..., None], lv_staged, lv)
                if cond.known is not None:
                    lv_staged = torch.where(cond.known, torch.zeros_like(lv_staged), lv_staged)
                groups.append((x_staged, lv_staged, True))
            preds = self._evaluate(groups, cond, counter)
            pc = preds[0]
            pu = preds[1] if text_cfg else None
            ps = preds[-1] if j is not None else None
            x0 = combine(pc, pu, ps, self.m2_cols.to(dev), g)
            x = self._step(x, x0, i, cond, seeds)
            if j is not None and self.config.keep_read_only and last_read[j] == i:
                del states[j]  # no later step reads it
        return SampleOutput(x * cond.frame_mask[..., None], counter["evaluations"], counter["calls"], depth, peak)

    def _uniform(self, x: torch.Tensor, cond: Condition, steps: int, text_cfg: bool, seeds: list[int], counter: dict,
                 keep: set[int], states: dict[int, torch.Tensor]) -> torch.Tensor:
        """The uniform pass for ``steps`` steps from x (grid level K), text CFG when ``text_cfg``;
        the states at the grid indices in ``keep`` go into ``states``."""
        g = self.config.guidance
        dev = x.device
        if 0 in keep:
            states[0] = x
        for i in range(steps):
            lv = self._levels(cond, self.grid[i], dev)
            groups = [(x, lv, True)] + ([(x, lv, False)] if text_cfg else [])
            preds = self._evaluate(groups, cond, counter)
            x0 = combine(preds[0], preds[1] if text_cfg else None, None, self.m2_cols.to(dev), g)
            x = self._step(x, x0, i, cond, seeds)
            if i + 1 in keep:
                states[i + 1] = x
        return x


def _noise(seeds: list[int], stream: int, shape: tuple[int, ...]) -> torch.Tensor:
    """(N, *shape) standard normal noise, sample n's from (seeds[n], stream)."""
    out = []
    for s in seeds:
        out.append(torch.randn(shape, generator=seeded_generator(s, stream)))
    return torch.stack(out)
