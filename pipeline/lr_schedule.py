"""The one learning-rate schedule of every optimisation here (the model's trainer, the evaluator,
the retargeting): a linear warm-up, then a cosine decay to a floor, as a factor of the peak rate.

Pure and stateless: the factor of a step depends on the step alone, so a run resumed from a
checkpoint follows the schedule of the uninterrupted run, and where a run stops does not change
it (``decay_steps`` says where the cosine ends, not where the run does).
"""

from __future__ import annotations

import math


def warmup_cosine(step: int, warmup_steps: int, decay_steps: int, start: float = 0.0, floor: float = 0.0) -> float:
    """The learning rate of optimiser step ``step`` (0-based) as a fraction of the peak.

    Steps 0 .. ``warmup_steps`` - 1 rise linearly from ``start`` (step 0) towards 1; from
    ``warmup_steps`` on, a half cosine falls from 1 to ``floor``, reached at ``decay_steps`` and
    held after it. ``warmup_steps`` = 0: no warm-up; ``decay_steps`` <= ``warmup_steps``: the
    floor right after the warm-up."""
    if warmup_steps < 0 or not 0.0 <= start <= 1.0 or not 0.0 <= floor <= 1.0:
        raise ValueError(f"warmup_cosine: need warmup_steps >= 0 and start, floor in [0, 1], got "
                         f"{warmup_steps}, {start}, {floor}")
    if step < warmup_steps:
        return start + (1.0 - start) * step / warmup_steps
    progress = min((step - warmup_steps) / max(decay_steps - warmup_steps, 1), 1.0)
    return floor + (1.0 - floor) * 0.5 * (1.0 + math.cos(math.pi * progress))
