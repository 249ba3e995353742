"""Evaluation metrics against slow reference implementations and known answers: physical metrics
(known penetration depth, a sliding foot's skating ratio, padding changes nothing, contact matching),
distribution metrics (FID, R-precision, MM-Dist, diversity, multimodality) and the evaluator's
motion features (invariant to where the scene stands and faces)."""

import numpy as np
import pytest
import trimesh

from light_model.evaluate import distribution as D
from light_model.evaluate.features import FEATURES, motion_features
from light_model.evaluate.physical import PhysicalConfig, contact_matching, sequence_physical
from pipeline import metrics
from pipeline.contacts import MeshQuery
from pipeline.rotation import rotation_about_y
from pipeline.skeleton import BONES, HAND_JOINTS


@pytest.fixture(scope="module")
def cube():
    m = trimesh.creation.box(extents=(1.0, 1.0, 1.0))
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int32), MeshQuery(m.vertices, m.faces)


def _still(T, where=(0.0, 0.0, 0.0)):
    return np.tile(np.asarray(where, float), (T, 52, 1))


def _pose(T, t=(0.0, 0.5, 0.0)):
    return np.tile(np.eye(3), (T, 1, 1)), np.tile(np.asarray(t, float), (T, 1))


# ----------------------------------------------------------------------------- physical


def test_a_body_inside_the_object_gives_its_known_depth(cube):
    v, f, q = cube
    T = 10
    J = _still(T, (0.1, 0.5, 0.0))  # 0.4 m inside the cube's +x face (the cube spans -0.5..0.5)
    R, t = _pose(T)
    m, dist = sequence_physical(J, R, t, q, v, 30.0, PhysicalConfig(penetration="public"))
    assert m["penetration"] == pytest.approx(0.4, abs=1e-4)
    assert dist == pytest.approx(np.full((T, 52), -0.4), abs=1e-4)
    assert m["contact"] == 1.0  # every joint within 0.05 m (inside counts)
    out, _ = sequence_physical(_still(T, (3.0, 0.5, 0.0)), R, t, q, v, 30.0, PhysicalConfig(penetration="public"))
    assert out["penetration"] == 0.0 and out["contact"] == 0.0


def test_a_sliding_foot_gives_its_known_skating_ratio(cube):
    v, f, q = cube
    T = 21
    J = _still(T, (0.0, 0.02, 0.0))  # every joint (both feet) on the ground
    x = np.concatenate([np.arange(11) * 0.03, np.full(10, 0.3)])  # 10 steps of 3 cm, then 10 still
    J[:, :, 0] = x[:, None]
    R, t = _pose(T, (5.0, 0.5, 0.0))
    paper, _ = sequence_physical(J, R, t, q, v, 30.0, PhysicalConfig(skating="paper"))
    public, _ = sequence_physical(J, R, t, q, v, 30.0, PhysicalConfig(skating="public"))
    assert paper["fsr"] == pytest.approx(10 / 20)  # 0.03 m/frame > 0.025
    assert public["fsr"] == pytest.approx(10 / 20)  # 0.9 m/s > 0.5 m/s, both feet down
    J[:, :, 1] = 0.2  # lifted feet never skate
    assert sequence_physical(J, R, t, q, v, 30.0, PhysicalConfig(skating="public"))[0]["fsr"] == 0.0
    J[:, :, 1] = 0.02
    J[:, :, 0] = x[:, None] * 0.5  # 1.5 cm / frame: under both thresholds
    assert sequence_physical(J, R, t, q, v, 30.0)[0]["fsr"] == 0.0


def test_jitter_and_bone_spread_have_their_known_values(cube):
    v, f, q = cube
    T, a = 30, 0.002  # every joint's x accelerates by 2 mm per frame²: y and z never move
    rng = np.random.default_rng(3)
    rest = rng.normal(0.0, 0.3, (52, 3)) + [5.0, 1.0, 0.0]
    J = np.repeat(rest[None], T, 0)
    J[:, :, 0] += 0.5 * a * np.arange(T)[:, None] ** 2
    R, t = _pose(T)
    m, _ = sequence_physical(J, R, t, q, v, 30.0)
    assert m["jitter"] == pytest.approx(1000 * a / 3)  # mm per frame², a mean over x, y, z
    assert m["speed"] == pytest.approx(30.0 * a * np.arange(T - 1).mean() + 30.0 * a / 2)  # |a t + a/2| per frame, x 30 fps
    assert m["bones"] == pytest.approx(0.0, abs=1e-9)  # translating the skeleton keeps its bones
    scale = 1.0 + 0.01 * rng.standard_normal(T)  # the skeleton scaled about its root each frame
    Js = rest[0] + (rest - rest[0])[None] * scale[:, None, None]
    lengths = np.linalg.norm(rest[BONES[:, 0]] - rest[BONES[:, 1]], axis=-1)
    m, _ = sequence_physical(Js, R, t, q, v, 30.0)
    assert m["bones"] == pytest.approx(1000 * lengths.mean() * scale.std(), rel=1e-9)


def test_padding_never_changes_a_metric(cube):
    v, f, q = cube
    rng = np.random.default_rng(0)
    T, pad = 12, 7
    J = _still(T, (0.3, 0.5, 0.0)) + rng.normal(0, 0.2, (T, 52, 3))
    R, t = _pose(T)
    ref, dref = sequence_physical(J, R, t, q, v, 30.0)
    Jp = np.concatenate([J, rng.normal(0, 1, (pad, 52, 3))])  # garbage in the padding
    Rp, tp = _pose(T + pad)
    mask = np.arange(T + pad) < T
    for cfg in (PhysicalConfig(), PhysicalConfig("public", "public")):
        a, da = sequence_physical(J, R, t, q, v, 30.0, cfg)
        b, db = sequence_physical(Jp, Rp, tp, q, v, 30.0, cfg, frame_mask=mask)
        assert a == b and np.array_equal(da, db)
    # the fixture penetrates and touches: the comparison means something
    assert a["penetration"] > 0 and 0 < a["contact"] < 1 and ref["fsr"] >= 0
    with pytest.raises(ValueError, match="frame_mask"):
        sequence_physical(Jp, Rp, tp, q, v, 30.0, frame_mask=~mask)


def _slow_prf(ref, pred):
    tp = fp = fn = 0
    for r, p in zip(ref.ravel(), pred.ravel(), strict=True):
        tp += r and p
        fp += (not r) and p
        fn += r and not p
    prec = tp / (tp + fp) if tp + fp else 1.0
    rec = tp / (tp + fn) if tp + fn else 1.0
    return prec, rec, (2 * prec * rec / (prec + rec) if prec + rec else 0.0)


def test_contact_matching_against_a_slow_count_and_itself():
    rng = np.random.default_rng(1)
    a = rng.uniform(-0.02, 0.2, (40, 52))
    b = rng.uniform(-0.02, 0.2, (40, 52))
    got = contact_matching(a, b)
    want = _slow_prf(a < 0.05, b < 0.05)
    assert (got["c_prec"], got["c_rec"], got["c_f1"]) == pytest.approx(want)
    hand_a = np.array([min(row[j] for j in HAND_JOINTS) < 0.05 for row in a])
    hand_b = np.array([min(row[j] for j in HAND_JOINTS) < 0.05 for row in b])
    assert (got["ch_prec"], got["ch_rec"], got["ch_f1"]) == pytest.approx(_slow_prf(hand_a, hand_b))
    assert all(v == 1.0 for v in contact_matching(a, a).values())
    # frames both have: a longer sample is compared over the reference's frames
    assert contact_matching(a[:30], b) == contact_matching(a[:30], b[:30])
    far = np.ones((10, 52))
    assert all(v == 1.0 for v in contact_matching(far, far).values())  # no contact in both scores 1


def test_a_shifted_object_lowers_contact_f1(cube):
    """A hand on the cube's +x face for 20 of 40 frames: the motion against itself scores C_F1 1;
    the same motion with the object shifted 10 cm away from the hand in the held frames (or in all
    frames) loses its hand contacts, and its contact F1 falls."""
    v, f, q = cube
    T = 40
    J = _still(T, (3.0, 0.5, 0.0))  # everything far from the cube ...
    J[10:30, list(HAND_JOINTS)] = (0.52, 0.5, 0.0)  # ... but the fingers, 2 cm off its +x face in frames 10-29
    R, t = _pose(T)
    _, dist = sequence_physical(J, R, t, q, v, 30.0, PhysicalConfig())
    assert contact_matching(dist, dist)["c_f1"] == 1.0 and contact_matching(dist, dist)["ch_f1"] == 1.0
    shifted = t.copy()
    shifted[20:30, 0] -= 0.10  # the object 10 cm away from the hand in the second half of the hold
    _, moved = sequence_physical(J, R, shifted, q, v, 30.0, PhysicalConfig())
    half = contact_matching(dist, moved)
    assert half["c_rec"] == pytest.approx(0.5) and half["c_prec"] == pytest.approx(1.0)
    assert half["c_f1"] == pytest.approx(2 / 3) and half["ch_f1"] == pytest.approx(2 / 3)
    _, away = sequence_physical(J, R, t - [0.10, 0.0, 0.0], q, v, 30.0, PhysicalConfig())
    assert contact_matching(dist, away)["c_f1"] < half["c_f1"]


def test_public_skating_checks_its_input():
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 52, 3\)"):
        metrics.foot_skating_public(np.zeros((5, 22, 3)), 30.0)
    assert metrics.foot_skating_public(np.zeros((1, 52, 3)), 30.0) == 0.0


# ----------------------------------------------------------------------------- distribution


def _slow_fid(a, b):
    """The textbook formula, with a general matrix square root."""
    from scipy import linalg

    mu1, mu2 = a.mean(0), b.mean(0)
    s1, s2 = np.cov(a, rowvar=False), np.cov(b, rowvar=False)
    return ((mu1 - mu2) ** 2).sum() + np.trace(s1) + np.trace(s2) - 2 * np.trace(linalg.sqrtm(s1 @ s2).real)


def test_fid_known_answers_and_slow_reference():
    rng = np.random.default_rng(2)
    a = rng.normal(size=(400, 6))
    assert D.fid(a, a) == pytest.approx(0.0, abs=1e-6)
    assert D.fid(a, a + [3.0, 0, 0, 0, 0, 0]) == pytest.approx(9.0, rel=1e-6)  # same spread, moved 3
    b = rng.normal(size=(300, 6)) * [1, 2, 0.5, 1, 1, 3] + 0.3
    assert D.fid(a, b) == pytest.approx(_slow_fid(a, b), rel=1e-6)
    with pytest.raises(ValueError, match="fake: expected width 6"):
        D.fid(a, b[:, :4])
    # fewer motions than dimensions (singular covariances, as in small evaluations): still exact
    few = rng.normal(size=(10, 32))
    assert D.fid(few, few) == pytest.approx(0.0, abs=1e-8)
    assert np.isfinite(D.fid(few, rng.normal(size=(12, 32)) + 0.5))


def _slow_rprecision(motion, text, captions, batch, order):
    hits, n = np.zeros(3), 0
    for s in range(0, len(order) - batch + 1, batch):
        idx = list(order[s:s + batch])
        for i in idx:
            d = {j: float(np.linalg.norm(motion[i] - text[j])) for j in idx}
            ranked = sorted((j for j in idx if j == i or captions[j] != captions[i]), key=lambda j: d[j])
            pos = ranked.index(i)
            hits += [pos < 1, pos < 2, pos < 3]
            n += 1
    return hits / n


def test_r_precision_against_a_slow_reference():
    rng = np.random.default_rng(3)
    m = rng.normal(size=(70, 8))
    t = m + rng.normal(0, 1.0, size=m.shape)
    caps = [f"c{i % 50}" for i in range(70)]  # some captions shared by two motions
    got = D.r_precision(m, t, caps, 32, np.random.default_rng(9))
    want = _slow_rprecision(m, t, caps, 32, np.random.default_rng(9).permutation(70))
    assert got == pytest.approx(want)
    assert D.r_precision(m, m, caps, 32, np.random.default_rng(0)) == pytest.approx([1, 1, 1])
    chance = D.r_precision(m, rng.normal(size=m.shape), [str(i) for i in range(70)], 10, np.random.default_rng(0))
    assert chance[2] < 0.6
    with pytest.raises(ValueError, match="needs at least 256 motions, got 70"):
        D.r_precision(m, t, caps, 256, rng)


def test_mm_dist_diversity_multimodality_known_answers():
    rng = np.random.default_rng(4)
    m = np.array([[0.0, 0], [3, 4]])
    assert D.mm_dist(m, m + [0, 1]) == pytest.approx(1.0)
    assert D.diversity(m, rng, 300) == pytest.approx(5.0)  # every pair of distinct motions is the one pair
    e = np.array([[0.0, 0], [0, 0], [1, 0], [1, 0], [5, 5]])
    assert D.multimodality(e, ["a", "a", "b", "b", "c"], rng) == 0.0  # identical samples per prompt
    assert D.multimodality(np.array([[0.0, 0], [0, 2]]), ["a", "a"], rng) == pytest.approx(2.0)
    assert D.multimodality(e, ["a", "b", "c", "d", "e"], rng) is None
    x = rng.normal(size=(50, 4))
    i = rng.integers(0, 50, 20000)
    j = rng.integers(0, 50, 20000)
    keep = i != j
    slow = np.linalg.norm(x[i[keep]] - x[j[keep]], axis=1).mean()
    assert D.diversity(x, rng, 20000) == pytest.approx(slow, rel=0.03)


# ----------------------------------------------------------------------------- features


def _skeleton(T, rng):
    J = rng.normal(0, 0.05, (T, 52, 3)) + [0, 1.0, 0]
    for j, x, y in ((0, 0.0, 0.9), (1, 0.1, 0.9), (2, -0.1, 0.9), (16, 0.2, 1.4), (17, -0.2, 1.4)):
        J[:, j] = [x, y, 0.0]  # SMPL at rest faces +z with its left side at +x
    return J + np.linspace(0, 0.5, T)[:, None, None] * [0, 0, 1]


def test_features_do_not_depend_on_where_the_scene_stands_or_faces():
    from pipeline.objects import bps_basis
    from pipeline.rotation import rot6d_to_matrix

    rng = np.random.default_rng(5)
    T = 6
    J = _skeleton(T, rng)
    R = np.stack([rotation_about_y(np.array(0.1 * k)) for k in range(T)])
    t = np.tile([0.3, 0.4, 0.6], (T, 1)) + rng.normal(0, 0.01, (T, 3))
    pts = rng.uniform(-0.2, 0.2, (300, 3))
    f = motion_features(J, R, t, pts)
    assert f.shape == (T, FEATURES) and f.dtype == np.float32
    assert f[:, :156] == pytest.approx(J.reshape(T, 156), abs=1e-5)  # already canonical: unchanged
    turn = rotation_about_y(np.array(1.1))
    move = np.array([2.0, 0.0, -1.0])
    f2 = motion_features(J @ turn.T + move, np.einsum("ij,tjk->tik", turn, R), t @ turn.T + move, pts)
    assert f2 == pytest.approx(f, abs=2e-4)
    # each BPS delta ends on the nearest point of the posed object (brute force)
    for k in (0, T - 1):
        Rc, tc = rot6d_to_matrix(f[k, 156:162].astype(np.float64)), f[k, 162:165]
        posed = pts @ Rc.T + tc
        basis = Rc @ pts.mean(0) + tc + bps_basis()[:128]
        ends = basis + f[k, 165:].reshape(128, 3)
        nearest = posed[np.argmin(np.linalg.norm(basis[:, None] - posed[None], axis=-1), axis=1)]
        assert ends == pytest.approx(nearest, abs=1e-4)


def test_padding_in_a_batch_never_changes_an_embedding():
    import torch

    from light_model.evaluate.evaluator import Evaluator, EvaluatorConfig, TextMotionModel

    torch.manual_seed(0)
    cfg = EvaluatorConfig(width=32, ff=64, layers=2, heads=4, latent=16)
    ev = Evaluator(cfg, TextMotionModel(cfg, 384), np.zeros(FEATURES, np.float32), np.ones(FEATURES, np.float32),
                   None, {})
    rng = np.random.default_rng(6)
    a, b = rng.normal(size=(13, FEATURES)).astype(np.float32), rng.normal(size=(40, FEATURES)).astype(np.float32)
    alone = ev.embed_motions([a])
    batched = ev.embed_motions([a, b])
    assert batched[0] == pytest.approx(alone[0], abs=1e-5)
    assert np.linalg.norm(alone, axis=1) == pytest.approx(1.0)
    assert not np.allclose(batched[1], alone[0], atol=1e-3)
    with pytest.raises(ValueError, match=r"motion features: expected shape \(T, 549\)"):
        ev.embed_motions([a[:, :100]])


def test_infonce_masks_near_duplicate_negatives():
    import torch

    from light_model.evaluate.evaluator import infonce

    m = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0], [0.9, 0.1], [0.0, 1.0]]), dim=-1)
    t = m.clone()
    neg = torch.ones(3, 3, dtype=torch.bool)
    neg[0, 1] = neg[1, 0] = False  # 0 and 1 have near-duplicate captions: not each other's negatives
    masked, full = infonce(m, t, 0.1, neg), infonce(m, t, 0.1)
    assert masked < full
    # slow reference: the masked pair simply leaves the softmax
    logits = (m @ t.T / 0.1).tolist()
    def ce(rows):
        import math
        return sum(-row[i] + math.log(sum(math.exp(row[j]) for j in range(3) if j == i or neg[i, j])) for i, row in enumerate(rows)) / 3
    cols = [list(c) for c in zip(*logits, strict=True)]
    assert float(masked) == pytest.approx((ce(logits) + ce(cols)) / 2, rel=1e-3)  # float32
