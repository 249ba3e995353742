"""The sampler and LIGHT's guidance: the identities of Algorithm 1 (ω2 = 0 and δ = 0 give the text-CFG
sampler), the shortcuts giving the same output (truncated pass 1, bounded states, batched calls),
the evaluation counts, the tasks (controllable, inpainting, unconditional), the six partitions,
DDIM with eta 1 against DDPM on a Gaussian with a known denoiser, and bad input."""

from dataclasses import replace
from types import SimpleNamespace

import pytest
import torch

from light_model.guidance import GuidanceConfig, combine, guided_steps, pass1_depth, preset
from light_model.model import DiffusionForcingTransformer
from light_model.model import preset as model_preset
from light_model.sample import Condition, Sampler, SamplerConfig, known_tokens_for
from light_model.schedule import NoiseSchedule, ScheduleConfig

K = 40


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    m = DiffusionForcingTransformer(model_preset("tiny", width=32, ff=64, levels=K, text_dim=8)).eval()
    for p in m.parameters():  # a random network whose output depends on every input (no zero-init paths)
        p.data.normal_(0, 0.2)
    return m


@pytest.fixture(scope="module")
def schedule():
    return NoiseSchedule(ScheduleConfig(levels=K))


def _cond(N=3, T=10, text=True, seed=0) -> Condition:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(N, T, dtype=torch.bool)
    mask[-1, T - 3:] = False  # one shorter sample
    tm = torch.ones(N, 4, dtype=torch.bool) if text else torch.zeros(N, 4, dtype=torch.bool)
    return Condition(torch.randn(N, 4, 8, generator=g), tm, torch.randn(N, 6145, generator=g),
                     torch.randn(N, 13, generator=g), mask)


def _run(model, schedule, cond, seeds=0, **kw) -> "SampleOutput":  # noqa: F821
    g = kw.pop("guidance", {})
    cfg = SamplerConfig(guidance=GuidanceConfig(**{"delta": 12, **g}), **kw)
    return Sampler(model, schedule, cfg).sample(cond, seeds)


def test_zero_pace_weight_and_zero_delta_give_the_text_cfg_sampler(model, schedule):
    cond = _cond()
    cfg = _run(model, schedule, cond, guidance={"mode": "cfg"}).x0
    w0 = _run(model, schedule, cond, guidance={"pace_weight": 0.0}).x0
    d0 = _run(model, schedule, cond, guidance={"delta": 0}).x0
    light = _run(model, schedule, cond).x0
    torch.testing.assert_close(w0, cfg, atol=1e-5, rtol=1e-5)
    torch.testing.assert_close(d0, cfg, atol=1e-5, rtol=1e-5)
    assert (light - cfg).abs().max() > 5e-4  # the guidance does something otherwise (50x the tolerance)


def test_a_seed_fixes_each_sample_whatever_its_batch(model, schedule):
    cond = _cond()
    a, b = _run(model, schedule, cond, seeds=[5, 6, 7]).x0, _run(model, schedule, cond, seeds=[5, 6, 7]).x0
    assert torch.equal(a, b)
    other = _run(model, schedule, cond, seeds=[5, 9, 7]).x0
    assert torch.equal(other[0], a[0]) or torch.allclose(other[0], a[0], atol=1e-5)
    assert (other[1] - a[1]).abs().max() > 1e-2
    alone = Condition(*(t[1:2] for t in (cond.text, cond.text_mask, cond.bps, cond.body_shape, cond.frame_mask)))
    torch.testing.assert_close(_run(model, schedule, alone, seeds=[6]).x0[0], a[1], atol=1e-5, rtol=1e-5)
    assert not a[2, 7:].any()  # padded frames are zero


def test_truncated_pass_one_and_bounded_states_give_the_full_algorithm(model, schedule):
    cond = _cond()
    window = {"stop": 6, "every": 2, "delta": 12}
    full = _run(model, schedule, cond, guidance=window, truncate=False, keep_read_only=False)
    fast = _run(model, schedule, cond, guidance=window)
    assert torch.equal(full.x0, fast.x0)
    S = K
    guided = len(range(0, 7, 2))  # steps 0, 2, 4, 6
    assert full.evaluations == 2 * S + 2 * S + guided and full.states_kept == S + 1
    deepest = 6 + 12  # step 6 reads the state 12 levels cleaner
    assert fast.pass1_steps == deepest and fast.evaluations == 2 * deepest + 2 * S + guided
    assert fast.states_kept == guided


def test_one_batched_call_per_step_equals_separate_calls(model, schedule):
    cond = _cond()
    batched = _run(model, schedule, cond)
    separate = _run(model, schedule, cond, batched=False)
    torch.testing.assert_close(batched.x0, separate.x0, atol=1e-5, rtol=1e-5)
    assert batched.evaluations == separate.evaluations and separate.calls == separate.evaluations
    assert batched.calls == batched.pass1_steps + K  # one call per step of each pass


@pytest.mark.parametrize("m1", [("body",), ("hand",), ("object",), ("body", "hand"), ("body", "object"),
                                ("hand", "object")])
def test_each_partition_runs_and_guides_only_its_m2(model, schedule, m1):
    m2 = tuple(m for m in ("body", "hand", "object") if m not in m1)
    cond = _cond()
    out = _run(model, schedule, cond, guidance={"m1": m1, "m2": m2}).x0
    assert out.shape == (3, 10, 195) and torch.isfinite(out).all()
    # one guided step by hand: the pace term reaches the m2 columns only
    x = torch.randn(2, 5, 195)
    cols = torch.zeros(195, dtype=torch.bool)
    for m in m2:
        a, b = {"body": (0, 66), "hand": (66, 186), "object": (186, 195)}[m]
        cols[a:b] = True
    c, u, s = torch.randn_like(x), torch.randn_like(x), torch.randn_like(x)
    g = GuidanceConfig(m1=m1, m2=m2)
    got = combine(c, u, s, cols, g)
    torch.testing.assert_close(got[..., ~cols], (c + 0.5 * (c - u))[..., ~cols])
    torch.testing.assert_close(got[..., cols], (c + 0.5 * (c - u) + 3.0 * (s - c))[..., cols])
    public = combine(c, u, s, cols, replace(g, arithmetic="public"))
    torch.testing.assert_close(public[..., cols], (c + 2 * 0.5 * (c - u) + 3.0 * (s - c))[..., cols])


def test_controllable_and_inpainting_keep_what_is_given(model, schedule):
    cond = _cond()
    given = torch.randn(3, 10, 195)
    obj = known_tokens_for(model.config.slices, 10, 3, modalities=("object",))
    out = _run(model, schedule, replace(cond, known=obj, known_x=given)).x0
    real = cond.frame_mask
    assert torch.equal(out[..., 186:][real], given[..., 186:][real])
    free = _run(model, schedule, cond).x0
    assert (out[..., :186] - free[..., :186]).abs().max() > 1e-4  # the human follows the given object
    frames = torch.zeros(3, 10, dtype=torch.bool)
    frames[:, :2] = frames[:, -1] = True
    ends = known_tokens_for(model.config.slices, 10, 3, frames=frames)
    out = _run(model, schedule, replace(cond, known=ends, known_x=given)).x0
    keep = frames & real
    assert torch.equal(out[keep], given[keep]) and (out[~frames & real] - given[~frames & real]).abs().min() > 0
    # unconditional: no text tokens, no text guidance (one evaluation per uniform step)
    unc = _run(model, schedule, _cond(text=False), guidance={"mode": "cfg"})
    assert unc.evaluations == K and torch.isfinite(unc.x0).all()


def test_evaluation_counts_of_the_paper_and_the_public_window():
    sched = NoiseSchedule(ScheduleConfig(levels=500))
    grid = sched.step_levels(None)
    S = 500
    paper = guided_steps(grid, preset("paper"))
    assert sum(j is not None for j in paper) == 251 and pass1_depth(paper) == 500  # k - 250 >= 0 for k = 500..250
    inter = guided_steps(grid, preset("interact"))
    assert [i for i, j in enumerate(inter) if j is not None] == list(range(0, 31, 3))
    assert pass1_depth(inter) == 130  # step 30 (level 470) reads level 370 = grid index 130
    assert (2 * pass1_depth(inter) + 2 * S + 11) / (2 * S) == pytest.approx(1.271)
    # strided grid: the read state is the first grid level at or below k - delta
    g10 = sched.step_levels(10)  # 500, 450, ..., 0
    reads = guided_steps(g10, GuidanceConfig(delta=120))
    assert reads[0] == 3 and g10[3] == 350 and reads[3] == 6 and reads[8] is None
    # the same counts from real runs of the sampler (a cheap exact denoiser in place of the network)
    den = _Gaussian(sched, 0.0, 1.0)
    cond = Condition(torch.zeros(1, 1, 8), torch.ones(1, 1, dtype=torch.bool), torch.zeros(1, 6145),
                     torch.zeros(1, 13), torch.ones(1, 2, dtype=torch.bool))
    run = Sampler(den, sched, SamplerConfig(guidance=preset("interact"))).sample(cond, [0])
    assert run.pass1_steps == 130 and run.evaluations == 2 * 130 + 2 * S + 11 and run.calls == 130 + S
    run = Sampler(den, sched, SamplerConfig(guidance=preset("paper"))).sample(cond, [0])
    assert run.pass1_steps == 500 and run.evaluations == 2 * 500 + 2 * S + 251


class _Gaussian(torch.nn.Module):
    """The exact denoiser E[x0 | x_k] for data x0 ~ N(mu, s^2) per column."""

    def __init__(self, schedule, mu, s):
        super().__init__()
        self.config = SimpleNamespace(slices=((0, 66), (66, 186), (186, 195)))
        self.ab, self.mu, self.s2 = torch.as_tensor(schedule.alpha_bar, dtype=torch.float64), mu, s * s

    def forward(self, x, levels, *rest):
        widths = torch.tensor([66, 120, 9])
        a = self.ab[torch.repeat_interleave(levels, widths, dim=-1)].to(x.dtype)
        return (a.sqrt() * self.s2 * x + (1 - a) * self.mu) / (a * self.s2 + 1 - a)


def test_ddim_with_eta_one_over_all_levels_matches_ddpm_in_distribution():
    sched = NoiseSchedule(ScheduleConfig(levels=500))  # all 500 levels (fewer shrink the variance)
    mu, s = 0.7, 0.4
    den = _Gaussian(sched, mu, s)
    N, T = 20, 5  # 20 samples of 5 frames: 19,500 values, each sample's noise drawn apart
    cond = Condition(torch.zeros(N, 1, 8), torch.zeros(N, 1, dtype=torch.bool), torch.zeros(N, 6145),
                     torch.zeros(N, 13), torch.ones(N, T, dtype=torch.bool))
    outs = {}
    # each method with seeds of its own: with shared noise DDIM(eta 1) and DDPM would agree sample by
    # sample even where their distributions differ
    for k, (name, kw) in enumerate({"ddim1": dict(method="ddim", eta=1.0), "ddpm": dict(method="ddpm"),
                                    "ddim0": dict(method="ddim", eta=0.0)}.items()):
        cfg = SamplerConfig(guidance=GuidanceConfig(mode="none"), **kw)
        outs[name] = Sampler(den, sched, cfg).sample(cond, [k * 10_000 + i for i in range(N)]).x0.double().flatten()
    # each against the known answer (500 discrete steps leave both about 1% narrow: 0.396 for 0.4),
    # then against each other: with independent noise the difference of the two means has a
    # standard error of s * sqrt(2 / 19,500) = 0.004, of the two stds 0.72% (rel); about 3.5 of them
    for name, x in outs.items():
        assert float(x.mean()) == pytest.approx(mu, abs=0.01), name
        assert float(x.std()) == pytest.approx(s, rel=0.03), name
    assert float(outs["ddim1"].std()) == pytest.approx(float(outs["ddpm"].std()), rel=0.025)
    assert float(outs["ddim1"].mean()) == pytest.approx(float(outs["ddpm"].mean()), abs=0.014)
    assert not torch.allclose(outs["ddim1"], outs["ddim0"])  # eta changes the path


def test_bad_settings_are_named(model, schedule):
    with pytest.raises(ValueError, match="must split"):
        GuidanceConfig(m1=("body",), m2=("object",))
    with pytest.raises(ValueError, match="must split"):
        GuidanceConfig(m1=("body", "hand", "object"), m2=())
    with pytest.raises(ValueError, match=r"guidance.delta: must be in \[0, 40\]"):
        Sampler(model, schedule, SamplerConfig(guidance=GuidanceConfig(delta=41)))
    with pytest.raises(ValueError, match="guidance.delta"):
        GuidanceConfig(delta=-1)
    with pytest.raises(ValueError, match="seeds: expected 3"):
        Sampler(model, schedule, SamplerConfig(guidance=GuidanceConfig(delta=10))).sample(_cond(), [1, 2])
    with pytest.raises(ValueError, match="guidance preset"):
        preset("humanml")
    with pytest.raises(ValueError, match="known modalities"):
        known_tokens_for(model.config.slices, 4, 1, modalities=("face",))


def test_merged_human_tokens_take_body_and_hand_together(schedule):
    torch.manual_seed(1)
    merged = DiffusionForcingTransformer(model_preset("tiny", width=32, ff=64, levels=K, text_dim=8,
                                                      tokens="merged_human")).eval()
    out = _run(merged, schedule, _cond())
    assert out.x0.shape == (3, 10, 195) and torch.isfinite(out.x0).all()
    with pytest.raises(ValueError, match="no token of this model holds only"):
        Sampler(merged, schedule, SamplerConfig(guidance=GuidanceConfig(delta=12, m1=("body",), m2=("hand", "object"))))
    with pytest.raises(ValueError, match="schedule: 500 levels, the model was built for 40"):
        Sampler(merged, NoiseSchedule(), SamplerConfig(guidance=GuidanceConfig(mode="cfg")))


class _Recorder:
    """A stand-in network for K = 4 levels that records what it is given: x0 = tanh(0.8 x) plus
    terms of each token's level, of the body columns and all levels of the frame (the tokens
    see each other) and of the text, so every input shows in the output."""

    WIDTHS = torch.tensor([66, 120, 9])

    def __init__(self):
        self.config = SimpleNamespace(slices=((0, 66), (66, 186), (186, 195)), levels=4)
        self.calls = []

    def __call__(self, x, levels, frame_mask, text, text_mask, bps, body_shape):
        self.calls.append({"x": x.clone(), "levels": levels.clone(), "text": bool(text_mask.any())})
        per_col = torch.repeat_interleave(levels, self.WIDTHS, dim=-1).to(x.dtype)  # (N, T, 195)
        across = 0.2 * x[..., :66].mean(-1, keepdim=True) + 0.02 * levels.sum(-1, keepdim=True).to(x.dtype)
        return (torch.tanh(0.8 * x) + 0.05 * per_col + across  # tokens see each other, as attention lets them
                + 0.1 * text_mask.any(-1).to(x.dtype)[:, None, None])


def _k4(steps=None, **guidance):
    sched = NoiseSchedule(ScheduleConfig(levels=4))
    g = GuidanceConfig(**{"delta": 2, "text_weight": 0.5, "pace_weight": 3.0, **guidance})
    return sched, SamplerConfig(guidance=g, steps=steps, batched=False)


def test_algorithm_one_written_out_for_four_levels_equals_the_sampler():
    """Paper Algorithm 1 by hand (K = 4, δ = 2, DDIM with eta 0, m1 body + hand, m2 object): pass 1
    is the text-CFG sampler keeping its states; pass 2 starts from the same noise, and at the steps
    from 4, 3 and 2 it also evaluates the staged input -- m1 columns from the pass-1 state 2 levels
    cleaner at that level, m2 columns from the current state at the current level -- and adds
    ω2 (staged - cond) to the m2 columns of the CFG estimate."""
    from light_model.schedule import seeded_generator

    sched, cfg = _k4()
    cond = _cond(N=2, T=6)
    rec = _Recorder()
    got = Sampler(rec, sched, cfg).sample(cond, [3, 4]).x0
    f = _Recorder()
    x_K = torch.stack([torch.randn((6, 195), generator=seeded_generator(s, 0)) for s in (3, 4)])
    mask = cond.frame_mask[..., None]

    def lv(body_hand, obj):
        out = torch.tensor([body_hand, body_hand, obj]).expand(2, 6, 3).clone()
        return torch.where(mask, out, torch.full_like(out, 4))  # padded frames sit at K

    def pred(x, levels, text):
        tm = cond.text_mask if text else torch.zeros_like(cond.text_mask)
        return f(x, levels, cond.frame_mask, cond.text, tm, cond.bps, cond.body_shape)

    def ddim(x, x0, k, s):
        return sched.ddim_step(x, x0, torch.tensor(k), torch.tensor(s), 0.0).prev_sample

    grid = [4, 3, 2, 1, 0]
    states, x = {0: x_K}, x_K
    for i in range(4):  # pass 1
        k = grid[i]
        c, u = pred(x, lv(k, k), True), pred(x, lv(k, k), False)
        x = ddim(x, c + 0.5 * (c - u), k, grid[i + 1])
        states[i + 1] = x
    m1 = torch.zeros(195, dtype=torch.bool)
    m1[:186] = True
    reads = {0: 2, 1: 3, 2: 4}  # the grid index of the level k - δ
    x = x_K
    for i in range(4):  # pass 2
        k = grid[i]
        c, u = pred(x, lv(k, k), True), pred(x, lv(k, k), False)
        x0 = c + 0.5 * (c - u)
        if i in reads:
            j = reads[i]
            staged = pred(torch.where(m1, states[j], x), lv(grid[j], k), True)
            x0 = torch.where(m1, x0, x0 + 3.0 * (staged - c))
        x = ddim(x, x0, k, grid[i + 1])
    torch.testing.assert_close(got, x * mask, atol=1e-6, rtol=1e-6)

    # what the network was given at the first guided step of pass 2: calls 8, 9, 10 (pass 1 made
    # 2 per step for its 4 steps), the staged input's m1 columns the pass-1 state at grid index 2
    first_c, first_u, staged = rec.calls[8], rec.calls[9], rec.calls[10]
    assert first_c["text"] and not first_u["text"] and staged["text"]
    pass1_state_2 = rec.calls[4]["x"]  # the input of pass 1's third step is its state at grid index 2
    torch.testing.assert_close(staged["x"][..., :186], pass1_state_2[..., :186])
    torch.testing.assert_close(staged["x"][..., 186:], first_c["x"][..., 186:])  # m2: the current state
    real = cond.frame_mask
    assert (staged["levels"][..., :2][real] == 2).all() and (staged["levels"][..., 2][real] == 4).all()
    assert (first_c["levels"][real] == 4).all()
    assert len(rec.calls) == 8 + 3 + 3 + 3 + 2  # pass 1, three guided steps, one unguided


def test_the_first_guided_step_changes_only_m2():
    """One step (K = 4 straight to 0, its x0 is the output): against the ω2 = 0 run the output
    differs in the m2 (object) columns only, and there by ω2 (staged - cond)."""
    cond = _cond(N=2, T=6)
    sched, cfg = _k4(steps=1)
    guided = Sampler(_Recorder(), sched, cfg).sample(cond, [3, 4]).x0
    sched, cfg0 = _k4(steps=1, pace_weight=0.0)
    plain = Sampler(_Recorder(), sched, cfg0).sample(cond, [3, 4]).x0
    torch.testing.assert_close(guided[..., :186], plain[..., :186], atol=0, rtol=0)
    real = cond.frame_mask
    assert (guided[..., 186:] - plain[..., 186:])[real].abs().min() > 1e-3
