"""LIGHT's pace-induced guidance (paper Algorithm 1, FACTS §6): settings, the guidance window, which
pass-1 states the staged pass reads, and the arithmetic that combines the network's predictions.
No model code and no sampling loop (``light_model.sample`` runs the passes).

Pass 1 (uniform) denoises every modality at the same level with text classifier-free guidance and
records its states. Pass 2 (staged) starts from the same noise; at a guided step at level k the
modalities m1 are also fed, in a second input x', their pass-1 state δ levels cleaner (at that
state's level), and

    x0 = G(x) + ω1 (G(x) - G(x, ∅)) + ω2 (G(x') - G(x))     on the m2 columns,
    x0 = G(x) + ω1 (G(x) - G(x, ∅))                          on the m1 columns,

with G(·) text-conditioned and G(·, ∅) text-dropped (``arithmetic = "public"``: the public code's
form, whose text term is applied twice on the m2 columns). With strided steps the pass-1 state read
is the one at the largest level of the step grid at or below k − δ.

The window (``begin``, ``stop``, ``every``) counts step indices m = 0 (noisiest) … S − 1, as the
public scripts do: step m is guided when begin ≤ m ≤ stop, m mod every = 0 and k − δ ≥ 0.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import torch

from light_model.config import with_overrides

MODALITY_NAMES = ("body", "hand", "object")
MODES = ("light", "cfg", "none")


@dataclass(frozen=True)
class GuidanceConfig:
    mode: str = "light"  # "light" (Algorithm 1), "cfg" (text guidance only), "none" (text-conditioned, no CFG)
    text_weight: float = 0.5  # ω1
    pace_weight: float = 3.0  # ω2
    delta: int = 250  # δ, in noise levels
    m1: tuple[str, ...] = ("body", "hand")  # fed their cleaner pass-1 state
    m2: tuple[str, ...] = ("object",)  # guided by the difference
    begin: int = 0  # first guided step index
    stop: int | None = None  # last guided step index (None: every step)
    every: int = 1  # guide every n-th step index
    arithmetic: str = "paper"  # or "public"

    def __post_init__(self):
        if self.mode not in MODES:
            raise ValueError(f"guidance.mode: must be one of {MODES}, got {self.mode!r}")
        m1, m2 = tuple(self.m1), tuple(self.m2)
        if (not m1 or not m2 or set(m1) & set(m2) or set(m1) | set(m2) != set(MODALITY_NAMES)
                or len(set(m1)) != len(m1) or len(set(m2)) != len(m2)):
            raise ValueError(f"guidance.m1, guidance.m2: must split {{body, hand, object}} into two non-empty "
                             f"disjoint parts, got m1={list(m1)}, m2={list(m2)}")
        if not isinstance(self.delta, int) or self.delta < 0:
            raise ValueError(f"guidance.delta: must be an integer >= 0, got {self.delta!r}")
        if not isinstance(self.every, int) or self.every < 1 or not isinstance(self.begin, int) or self.begin < 0:
            raise ValueError("guidance.every must be >= 1 and guidance.begin >= 0")
        if self.stop is not None and (not isinstance(self.stop, int) or self.stop < self.begin):
            raise ValueError(f"guidance.stop: must be an integer >= begin ({self.begin}) or None, got {self.stop!r}")
        if self.arithmetic not in ("paper", "public"):
            raise ValueError(f"guidance.arithmetic: must be 'paper' or 'public', got {self.arithmetic!r}")

    def to_dict(self) -> dict:
        d = asdict(self)
        d["m1"], d["m2"] = list(self.m1), list(self.m2)
        return d


PRESETS = {
    # the paper's defaults (m1 = {body, hand}, m2 = {object}, ω1 0.5, ω2 3, δ 250, every step)
    "paper": GuidanceConfig(),
    # the public evaluation scripts' per-dataset settings (FACTS §6): text weight 1.5 (ω1 = 0.5),
    # guidance on the step indices 0..30 of 500 (upstop 470), every `divider`-th
    "omomo": GuidanceConfig(delta=250, pace_weight=4.0, every=2, stop=30),
    "behave": GuidanceConfig(delta=200, pace_weight=5.0, every=1, stop=30),
    "interact": GuidanceConfig(delta=100, pace_weight=2.5, every=3, stop=30),
}


def preset(name: str, **overrides) -> GuidanceConfig:
    if name not in PRESETS:
        raise ValueError(f"guidance preset: must be one of {sorted(PRESETS)}, got {name!r}")
    return with_overrides(PRESETS[name], overrides, "guidance")


def check_delta(config: GuidanceConfig, levels: int) -> None:
    if config.mode == "light" and config.delta > levels:
        raise ValueError(f"guidance.delta: must be in [0, {levels}] (the schedule's levels), got {config.delta}")


def guided_steps(grid: list[int], config: GuidanceConfig) -> list[int | None]:
    """For each step i of ``grid`` (levels K = grid[0] > … > grid[-1] = 0; step i goes from
    grid[i] to grid[i + 1]): the grid index of the pass-1 state the staged pass reads there, or None
    where the step is not guided."""
    out: list[int | None] = []
    if config.mode != "light":
        return [None] * (len(grid) - 1)
    for i, k in enumerate(grid[:-1]):
        in_window = i >= config.begin and (config.stop is None or i <= config.stop) and i % config.every == 0
        target = k - config.delta
        if not in_window or target < 0:
            out.append(None)
            continue
        j = next(j for j in range(i, len(grid)) if grid[j] <= target)  # the first grid level at or below k - δ
        out.append(j)
    return out


def pass1_depth(reads: list[int | None]) -> int:
    """How many pass-1 steps the staged pass needs (the state at grid index j exists after j steps)."""
    return max((j for j in reads if j is not None), default=0)


def combine(cond: torch.Tensor, uncond: torch.Tensor | None, staged: torch.Tensor | None, m2_cols: torch.Tensor,
            config: GuidanceConfig) -> torch.Tensor:
    """The x0 estimate (N, T, 195) of one step from the text-conditioned prediction ``cond``, the
    text-dropped ``uncond`` (None: no text guidance) and the staged ``staged`` (None: not guided);
    ``m2_cols`` (195,) bool marks the m2 columns."""
    w1, w2 = config.text_weight, config.pace_weight
    if uncond is None:
        return cond if staged is None else cond + w2 * (staged - cond) * m2_cols
    text = cond - uncond
    out = cond + w1 * text
    if staged is not None:
        extra = w2 * (staged - cond)
        if config.arithmetic == "public":
            extra = extra + w1 * text  # the public code's second text term on m2
        out = out + extra * m2_cols
    return out
