"""The transformer's contracts: shapes, padded frames and masked text invisible, rotary positions
relative, every token's own noise level used, both conditioning forms, the merged-token ablation,
and bad input named."""

import pytest
import torch

from light_model.model import (PRESETS, DiffusionForcingTransformer, ModelConfig, count_parameters, preset,
                               rotary, token_positions)

TINY = preset("tiny", text_dim=16, bps_dim=32)


def _inputs(N=2, T=7, S=5, M=3, seed=0, c=TINY):
    g = torch.Generator().manual_seed(seed)
    return dict(x=torch.randn(N, T, 195, generator=g), levels=torch.randint(0, 501, (N, M), generator=g),
                frame_mask=torch.ones(N, T, dtype=torch.bool), text=torch.randn(N, S, c.text_dim, generator=g),
                text_mask=torch.ones(N, S, dtype=torch.bool), bps=torch.randn(N, c.bps_dim, generator=g),
                body_shape=torch.randn(N, 13, generator=g))


def _model(c=TINY, seed=0):
    torch.manual_seed(seed)
    m = DiffusionForcingTransformer(c).eval()
    if c.conditioning == "adaptive_norm":  # zero-initialised: give it something to do
        with torch.no_grad():
            for layer in m.layers:
                layer.ada.weight.normal_(0, 0.05)
    return m


@pytest.mark.parametrize("conditioning", ["cross_attention", "adaptive_norm"])
@pytest.mark.parametrize("tokens", ["separate", "merged_human"])
def test_shapes_and_padding_invisible(conditioning, tokens):
    c = preset("tiny", text_dim=16, bps_dim=32, conditioning=conditioning, tokens=tokens)
    M = 3 if tokens == "separate" else 2
    m, inp = _model(c), _inputs(M=M, c=c)
    out = m(**inp)
    assert out.shape == (2, 7, 195) and torch.isfinite(out).all()
    # padded frames: whatever they hold, the real frames' outputs do not change
    inp["frame_mask"][0, 5:] = False
    a = m(**inp)
    inp["x"][0, 5:] = torch.randn(2, 195) * 10
    inp["levels"] = inp["levels"][:, None, :].expand(2, 7, M).clone()
    inp["levels"][0, 5:] = 500
    b = m(**inp)
    torch.testing.assert_close(a[0, :5], b[0, :5])
    # masked text tokens are invisible too
    inp["text_mask"][1, 3:] = False
    c1 = m(**inp)
    inp["text"][1, 3:] = 99.0
    torch.testing.assert_close(m(**inp), c1)


def test_rotary_positions_are_relative():
    m, inp = _model(), _inputs()
    a = m(**inp)
    b = m(**inp, positions=torch.arange(7)[None].expand(2, 7) + 13)
    torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    # and do carry order: reversing the frames does not just reverse the output
    rev = {**inp, "x": inp["x"].flip(1)}
    assert not torch.allclose(m(**rev).flip(1), a, atol=1e-3)
    q = torch.randn(1, 1, 4, 8)
    rot = rotary(q, torch.tensor([[0, 1, 2, 3]]))
    torch.testing.assert_close(rot[..., 0, :], q[..., 0, :])  # position 0 is not turned
    torch.testing.assert_close(rot.norm(dim=-1), q.norm(dim=-1))  # turning keeps lengths


def test_a_frames_tokens_share_their_position():
    assert token_positions(1, 3, 3).tolist() == [[0, 0, 0, 1, 1, 1, 2, 2, 2]]
    assert token_positions(2, 2, 2, torch.tensor([[5, 6], [0, 9]])).tolist() == [[5, 5, 6, 6], [0, 0, 9, 9]]


def test_each_token_uses_its_own_noise_level():
    m, inp = _model(), _inputs()
    base = m(**inp)
    changed = dict(inp, levels=inp["levels"].clone())
    changed["levels"][:, 2] = (changed["levels"][:, 2] + 250) % 501  # the object's level only
    out = m(**changed)
    assert not torch.allclose(out, base)
    per_frame = dict(inp, levels=inp["levels"][:, None, :].expand(2, 7, 3))
    torch.testing.assert_close(m(**per_frame), base)  # (N, M) means the same level in every frame


def test_conditions_are_used():
    m, inp = _model(), _inputs()
    base = m(**inp)
    for name in ("bps", "body_shape", "text"):
        other = dict(inp, **{name: inp[name] + 1.0})
        assert not torch.allclose(m(**other), base), name
    # a fully dropped text (every token masked) still gives finite outputs
    dropped = dict(inp, text_mask=torch.zeros(2, 5, dtype=torch.bool))
    assert torch.isfinite(m(**dropped)).all()


def test_adaptive_norm_starts_as_plain_layer_norm():
    c = preset("tiny", text_dim=16, bps_dim=32, conditioning="adaptive_norm")
    torch.manual_seed(0)
    m = DiffusionForcingTransformer(c).eval()
    inp = _inputs()
    a = m(**inp)
    # the modulation is zero at initialisation: BPS and body shape, which reach the network only
    # through it in this mode, change nothing yet
    g = torch.Generator().manual_seed(5)
    other = dict(inp, bps=torch.randn(inp["bps"].shape, generator=g),
                 body_shape=torch.randn(inp["body_shape"].shape, generator=g))
    torch.testing.assert_close(m(**other), a, rtol=0, atol=0)
    with torch.no_grad():
        for layer in m.layers:
            layer.ada.weight.normal_(0, 0.1)
    b = m(**inp)
    assert not torch.allclose(b, a)
    assert not torch.allclose(m(**other), b)  # once trained, they condition it


def test_presets_and_sizes():
    assert PRESETS["paper"] == ModelConfig(layers=8, width=512, ff=1024, heads=4)
    n = count_parameters(DiffusionForcingTransformer(PRESETS["paper"]))
    assert 20e6 < n < 60e6  # 29.8 M here; the public code's about 45 M (its conditioning differs)
    assert count_parameters(DiffusionForcingTransformer(PRESETS["tiny"])) < 1e6


def test_a_tiny_model_fits_one_batch():
    m = _model()
    m.train()
    inp = _inputs(N=4, T=12)
    target = torch.randn(4, 12, 195)
    opt = torch.optim.AdamW(m.parameters(), lr=3e-3)
    first = None
    for _ in range(150):
        loss = torch.nn.functional.mse_loss(m(**inp), target)
        first = first if first is not None else loss.item()
        opt.zero_grad()
        loss.backward()
        opt.step()
    assert loss.item() < 0.2 * first


@pytest.mark.parametrize("name,value,match", [
    ("x", torch.zeros(2, 7, 194), r"x: expected shape \(N, T, 195\)"),
    ("levels", torch.zeros(2, 4, dtype=torch.long), r"levels: expected shape \(2, 3\) or \(2, 7, 3\)"),
    ("bps", torch.zeros(2, 31), r"bps: expected shape \(2, 32\)"),
    ("text", torch.zeros(2, 5, 15), r"text: expected shape \(2, S, 16\)"),
    ("frame_mask", torch.zeros(2, 7, dtype=torch.bool), "at least one real frame"),
])
def test_bad_input_is_named(name, value, match):
    inp = _inputs()
    inp[name] = value
    with pytest.raises(ValueError, match=match):
        _model()(**inp)


def test_bad_config_is_named():
    with pytest.raises(ValueError, match="model.width"):
        ModelConfig(width=30, heads=4)
    with pytest.raises(ValueError, match="model.conditioning"):
        ModelConfig(conditioning="film")
    with pytest.raises(ValueError, match="preset"):
        preset("huge")


def test_v_prediction_is_x0_through_a_skip():
    """prediction = "v": the forward returns sqrt(abar) x - sqrt(1 - abar) v of the heads' v, per
    token at its own level; a token at level 0 comes back exactly as given, whatever the heads say."""
    from light_model.schedule import NoiseSchedule

    c = preset("tiny", text_dim=16, bps_dim=32, prediction="v")
    m, inp = _model(c), _inputs()
    x0_model = DiffusionForcingTransformer(preset("tiny", text_dim=16, bps_dim=32)).eval()
    x0_model.load_state_dict(m.state_dict())  # the same weights: its output is the heads' raw v
    v = x0_model(**inp)
    ab = torch.as_tensor(NoiseSchedule().alpha_bar, dtype=torch.float32)
    lv = inp["levels"]
    per_feature = torch.cat([lv[:, i:i + 1].expand(2, w) for i, w in enumerate((66, 120, 9))], 1)[:, None]
    a = ab[per_feature]
    torch.testing.assert_close(m(**inp), a.sqrt() * inp["x"] - (1 - a).sqrt() * v)
    inp["levels"] = torch.zeros_like(lv)
    torch.testing.assert_close(m(**inp), inp["x"], rtol=0, atol=0)
    with pytest.raises(ValueError, match="model.prediction"):
        preset("tiny", prediction="eps")
    with pytest.raises(ValueError, match="schedule.levels"):
        from light_model.schedule import ScheduleConfig
        DiffusionForcingTransformer(preset("tiny", levels=100), ScheduleConfig(levels=500))
