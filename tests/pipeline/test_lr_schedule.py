"""The one learning-rate schedule (pipeline/lr_schedule.py) against known answers."""

import math

import pytest

from pipeline.lr_schedule import warmup_cosine


def test_warm_up_then_half_cosine_to_the_floor():
    f = lambda s: warmup_cosine(s, 10, 110, start=0.05, floor=0.01)  # noqa: E731
    assert f(0) == pytest.approx(0.05) and f(5) == pytest.approx(0.525) and f(9) == pytest.approx(0.905)
    assert f(10) == pytest.approx(1.0)
    assert f(60) == pytest.approx(0.01 + 0.99 * 0.5)  # half way down the cosine
    assert f(35) == pytest.approx(0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi / 4)))
    assert f(110) == pytest.approx(0.01) and f(10_000) == pytest.approx(0.01)  # held after decay_steps
    values = [f(s) for s in range(10, 111)]
    assert all(a >= b for a, b in zip(values, values[1:], strict=False))  # never rises after the warm-up


def test_edges():
    assert warmup_cosine(0, 0, 100) == pytest.approx(1.0)  # no warm-up: the peak at step 0
    assert warmup_cosine(100, 0, 100) == pytest.approx(0.0)
    assert warmup_cosine(5, 5, 5, floor=0.2) == pytest.approx(1.0)  # decay ends with the warm-up: the peak
    assert warmup_cosine(6, 5, 5, floor=0.2) == pytest.approx(0.2)  # ... and the floor after it
    with pytest.raises(ValueError, match="warmup_steps"):
        warmup_cosine(0, -1, 10)
    with pytest.raises(ValueError, match="floor"):
        warmup_cosine(0, 1, 10, floor=1.5)
