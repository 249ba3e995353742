"""The noise schedule against its closed forms: cosine alpha_bar, the forward process, DDIM and
DDPM steps (an oracle denoiser must walk back to the data), per-element levels, bad input."""

import math

import numpy as np
import pytest
import torch

from light_model.schedule import NoiseSchedule, ScheduleConfig, cosine_betas

S = NoiseSchedule()


def _f(t, K=500, s=0.008):
    return math.cos((t / K + s) / (1 + s) * math.pi / 2) ** 2


def test_cosine_alpha_bar_is_the_closed_form():
    K = S.levels
    want = np.array([_f(k) / _f(0) for k in range(K + 1)])
    assert S.alpha_bar.shape == (K + 1,) and S.alpha_bar[0] == 1.0
    # every level but the last, whose beta (1 by the formula) is clipped to max_beta
    np.testing.assert_allclose(S.alpha_bar[:K], want[:K], rtol=1e-10)
    assert S.betas[-1] == pytest.approx(0.999) and np.all(np.diff(S.alpha_bar) < 0)
    assert np.all(cosine_betas(10) > 0)


def test_add_noise_has_the_forward_moments_and_inverts():
    g = torch.Generator().manual_seed(0)
    x0 = torch.full((20000, 2), 0.7, dtype=torch.float64)
    noise = torch.randn(x0.shape, generator=g, dtype=torch.float64)
    for k in (0, 1, 250, 500):
        lv = torch.full((20000, 1), k)
        x = S.add_noise(x0, noise, lv)
        a = S.alpha_bar[k]
        assert float(x.mean()) == pytest.approx(math.sqrt(a) * 0.7, abs=0.02)
        assert float(x.var()) == pytest.approx(1 - a, abs=0.02)
        if k > 0:
            torch.testing.assert_close(S.noise_of(x, x0, lv), noise)
    torch.testing.assert_close(S.add_noise(x0, noise, torch.zeros(1, 1, dtype=torch.long)), x0)


def test_ddim_with_an_oracle_walks_back_to_the_data():
    g = torch.Generator().manual_seed(1)
    x0 = torch.randn(4, 7, generator=g, dtype=torch.float64)
    eps = torch.randn(4, 7, generator=g, dtype=torch.float64)
    x = S.add_noise(x0, eps, torch.tensor(500))
    path = S.step_levels(25)
    for t, s in zip(path[:-1], path[1:], strict=True):
        out = S.ddim_step(x, x0, torch.tensor(t), torch.tensor(s))
        # eta = 0 keeps the noise direction: the state is exactly the forward process at level s
        torch.testing.assert_close(out.prev_sample, S.add_noise(x0, eps, torch.tensor(s)))
        torch.testing.assert_close(out.pred_noise, eps)
        x = out.prev_sample
    torch.testing.assert_close(x, x0)


def test_ddpm_step_is_the_posterior_and_equals_ddim_with_eta_one():
    g = torch.Generator().manual_seed(2)
    x0 = torch.randn(3, 5, generator=g, dtype=torch.float64)
    xt = torch.randn(3, 5, generator=g, dtype=torch.float64)
    z = torch.randn(3, 5, generator=g, dtype=torch.float64)
    for t, s in ((300, 299), (300, 120), (1, 0), (500, 0)):
        a = S.ddpm_step(xt, x0, torch.tensor(t), torch.tensor(s), z).prev_sample
        b = S.ddim_step(xt, x0, torch.tensor(t), torch.tensor(s), eta=1.0, noise=z).prev_sample
        torch.testing.assert_close(a, b)
    # one step down: the variance is DDPM's beta-tilde
    t = 300
    at, ap, beta = S.alpha_bar[t], S.alpha_bar[t - 1], S.betas[t - 1]
    zero = S.ddpm_step(xt, x0, torch.tensor(t), torch.tensor(t - 1), torch.zeros_like(z)).prev_sample
    one = S.ddpm_step(xt, x0, torch.tensor(t), torch.tensor(t - 1), torch.ones_like(z)).prev_sample
    torch.testing.assert_close(one - zero, torch.full_like(z, math.sqrt((1 - ap) / (1 - at) * beta)))
    want_mean = math.sqrt(ap) * beta / (1 - at) * x0 + math.sqrt(1 - beta) * (1 - ap) / (1 - at) * xt
    torch.testing.assert_close(zero, want_mean)


def test_levels_per_element_step_each_element_on_its_own():
    g = torch.Generator().manual_seed(3)
    x0 = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    xt = torch.randn(2, 6, 3, generator=g, dtype=torch.float64)
    levels = torch.tensor([[400, 0, 250], [10, 500, 1]])[:, None, :]  # (N, 1, modalities)
    prev = (levels - 7).clamp_min(0)
    out = S.ddim_step(xt, x0, levels, prev).prev_sample
    for n in range(2):
        for m in range(3):
            one = S.ddim_step(xt[n, :, m], x0[n, :, m], levels[n, 0, m], prev[n, 0, m]).prev_sample
            torch.testing.assert_close(out[n, :, m], one)
    torch.testing.assert_close(out[0, :, 1], x0[0, :, 1])  # a clean element stays clean


def test_step_levels():
    assert S.step_levels(5) == [500, 400, 300, 200, 100, 0]
    full = S.step_levels()
    assert len(full) == 501 and full[0] == 500 and full[-1] == 0 and np.all(np.diff(full) == -1)
    assert len(set(S.step_levels(499))) == 500


@pytest.mark.parametrize("call,match", [
    (lambda: S.add_noise(torch.zeros(2, 3), torch.zeros(2, 3), torch.tensor(501)), r"levels: must lie in \[0, 500\]"),
    (lambda: S.add_noise(torch.zeros(2, 3), torch.zeros(2, 3), torch.tensor(1.0)), "integer tensor"),
    (lambda: S.add_noise(torch.zeros(2, 3), torch.zeros(3, 2), torch.tensor(1)), r"noise: expected shape \(2, 3\)"),
    (lambda: S.ddim_step(torch.zeros(2), torch.zeros(2), torch.tensor(3), torch.tensor(4)), "prev_levels"),
    (lambda: S.ddim_step(torch.zeros(2), torch.zeros(2), torch.tensor(3), torch.tensor(1), eta=0.5), "noise: needed"),
    (lambda: S.step_levels(0), "steps"),
    (lambda: ScheduleConfig(levels=0), "schedule.levels"),
    (lambda: ScheduleConfig(kind="linear"), "schedule.kind"),
])
def test_bad_input_is_named(call, match):
    with pytest.raises(ValueError, match=match):
        call()


def test_seeded_generator_keeps_the_streams_runs_were_made_with():
    """The trainer's per-step stream and the sampler's per-sample noise come from one helper; its
    streams are the ones both made before it existed (a resumed older run draws the same noise)."""
    import numpy as np
    import torch

    from light_model.schedule import seeded_generator

    def before(*keys):  # the inline formula the trainer and the sampler each had
        state = int(np.random.SeedSequence(list(keys)).generate_state(1, np.uint64)[0]) & ((1 << 63) - 1)
        return torch.Generator().manual_seed(state)

    for keys in [(0, 0, 0), (1234, 77, 1), (5, 3), (2**40, 9)]:
        assert torch.equal(torch.randn(8, generator=seeded_generator(*keys)), torch.randn(8, generator=before(*keys)))
    assert not torch.equal(torch.randn(8, generator=seeded_generator(0, 1)), torch.randn(8, generator=seeded_generator(1, 0)))
