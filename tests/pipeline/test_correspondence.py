import numpy as np
import pytest
import torch

from pipeline.correspondence import Checkpoint, TrainConfig, cloud_of, correspond, train_canonicaliser
from pipeline.correspondence.chamfer import chamfer
from pipeline.correspondence.clouds import random_rotations
from pipeline.correspondence.dense import affine_refine, partial_refine, rigid_refine, trimmed_chamfer
from pipeline.correspondence.evaluate import evaluate_category, ground_truth, pair_error
from pipeline.correspondence.frames import cube_rotations, pca_frame, rotation_angle, symmetry_group
from pipeline.correspondence.model import Canonicaliser, CanonicaliserConfig, canonical_rotation, subsample_index
from pipeline.synthetic.library import synthetic_objects

SMALL = TrainConfig(steps=4, points=64, threads=1, model=CanonicaliserConfig(width=32, head=32, points=128))


@pytest.fixture(scope="module")
def chairs():
    return [cloud_of(o.prepared) for o in synthetic_objects(5, 0, ("chair",))]


def test_chamfer_against_slow_reference():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 30, 3)), rng.normal(size=(2, 45, 3))
    b[1, :30] = a[1]  # every point of a[1] is a point of b[1]: its half of the distance is 0
    ta, tb = torch.from_numpy(a).requires_grad_(True), torch.from_numpy(b).requires_grad_(True)
    got = chamfer(ta, tb)
    got.sum().backward()
    got = got.detach()
    for n in range(2):
        d = ((a[n][:, None] - b[n][None]) ** 2).sum(-1)
        assert np.isclose(float(got[n]), d.min(1).mean() + d.min(0).mean())
        # the gradient: each point pulled towards its nearest point of the other cloud
        ia, ib = d.argmin(1), d.argmin(0)
        ga, gb = np.zeros_like(a[n]), np.zeros_like(b[n])
        np.add.at(ga, np.arange(30), 2 * (a[n] - b[n][ia]) / 30)
        np.add.at(gb, ia, -2 * (a[n] - b[n][ia]) / 30)
        np.add.at(gb, np.arange(45), 2 * (b[n] - a[n][ib]) / 45)
        np.add.at(ga, ib, -2 * (b[n] - a[n][ib]) / 45)
        assert np.allclose(ta.grad[n].numpy(), ga, atol=1e-9) and np.allclose(tb.grad[n].numpy(), gb, atol=1e-9)
    assert float(got[1]) >= 0 and np.isclose(float(got[1]), ((b[1][30:, None] - a[1][None]) ** 2).sum(-1).min(1).sum() / 45)


def test_pca_frame_is_equivariant_and_proper(chairs):
    p = chairs[0].points
    F = pca_frame(p)
    assert np.allclose(F @ F.T, np.eye(3)) and np.isclose(np.linalg.det(F), 1)
    for R in random_rotations(np.random.default_rng(1), 5):
        assert np.allclose(pca_frame(p @ R.T), F @ R.T, atol=1e-8)
    with pytest.raises(ValueError, match="degenerate"):
        pca_frame(np.outer(np.linspace(0, 1, 50), [1.0, 2.0, 3.0]))


def test_cube_rotations_and_symmetry_groups():
    cube = cube_rotations()
    assert cube.shape == (24, 3, 3) and np.allclose(np.linalg.det(cube), 1)
    assert len({tuple(m.ravel()) for m in cube}) == 24
    for cat in ("box", "chair", "table", "stool", "bottle", "mug"):
        g = symmetry_group(cat)
        assert np.allclose(g[0], np.eye(3)) and np.allclose(g @ g.transpose(0, 2, 1), np.eye(3))


def test_canonicaliser_is_rotation_equivariant(chairs):
    """Turning the input by R turns the prediction accordingly: C(R x) R = C(x)."""
    torch.manual_seed(0)
    model = Canonicaliser(CanonicaliserConfig(width=32, head=32)).eval()
    with torch.no_grad():  # a non-trivial network, not the identity it starts as
        for prm in model.parameters():
            prm.add_(0.3 * torch.randn_like(prm))
    c = chairs[1]
    C = canonical_rotation(model, c.points, c.normals)
    assert np.allclose(C @ C.T, np.eye(3), atol=1e-5)
    for R in random_rotations(np.random.default_rng(2), 4):
        r = c.rotated(R)
        assert rotation_angle(canonical_rotation(model, r.points, r.normals) @ R @ C.T) < 1e-3


def test_identical_shapes_give_the_identity_map(chairs):
    c = chairs[2]
    model = Canonicaliser(CanonicaliserConfig(width=32, head=32)).eval()
    res = correspond(model, c.points, c.normals, c.points, c.normals)
    assert (res.target_index == np.arange(len(c.points))).mean() > 0.99
    assert res.confidence.mean() > 0.95
    # and turned: the same samples, up to sampling noise
    r = c.rotated(random_rotations(np.random.default_rng(3), 1)[0])
    res = correspond(model, c.points, c.normals, r.points, r.normals)
    assert np.linalg.norm(c.points[res.target_index] - c.points, axis=1).mean() < 0.01
    assert np.array_equal(ground_truth(c, c), np.arange(len(c.points)))


def test_bad_inputs_are_refused(chairs):
    with pytest.raises(ValueError, match="at least 2 instances"):
        train_canonicaliser(chairs[:1], SMALL)
    boxes = [cloud_of(o.prepared) for o in synthetic_objects(1, 0, ("box",))]
    with pytest.raises(ValueError, match="one category"):
        train_canonicaliser(chairs[:2] + boxes, SMALL)
    flat = chairs[0].__class__(**{**chairs[0].__dict__, "points": np.outer(np.linspace(0, 1, 64), [1, 1, 1.0]),
                                  "normals": np.tile([0, 0, 1.0], (64, 1))})
    with pytest.raises(ValueError, match="degenerate"):
        train_canonicaliser([chairs[0], flat], SMALL)
    bad = chairs[0].points.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="src_points: contains NaN"):
        correspond(None, bad, chairs[0].normals, chairs[1].points, chairs[1].normals)
    with pytest.raises(ValueError, match=r"expected shape \(P, 3\)"):
        correspond(None, bad[:, :2], chairs[0].normals, chairs[1].points, chairs[1].normals)


def test_training_is_deterministic_and_checkpoints_round_trip(chairs, tmp_path):
    a = train_canonicaliser(chairs[:3], SMALL)
    b = train_canonicaliser(chairs[:3], SMALL)
    for (k, va), vb in zip(a.model.state_dict().items(), b.model.state_dict().values(), strict=True):
        assert torch.equal(va, vb), k
    a.save(tmp_path / "c.pt")
    back = Checkpoint.load(tmp_path / "c.pt")
    assert back.category == "chair" and back.object_ids == [c.object_id for c in chairs[:3]]
    assert back.model_id == a.model_id and back.code_version == a.code_version and back.config == SMALL
    c = chairs[4]
    assert np.allclose(canonical_rotation(back.model, c.points, c.normals),
                       canonical_rotation(a.model, c.points, c.normals))
    with pytest.raises(ValueError, match="not found"):
        Checkpoint.load(tmp_path / "missing.pt")


def test_trained_model_beats_the_baselines_on_held_out_chairs(chairs):
    """The network alone (no refinement search, which finds a good map from any frame) puts a
    held-out chair in the category's frame; untrained (or up to ~70 steps here) it is 170-180
    degrees off and no better than the baselines."""
    ck = train_canonicaliser(chairs[:4], TrainConfig(steps=120, points=64, lr=4e-3, threads=1))
    rep = evaluate_category(ck.model, chairs[:4], chairs[4:], max_pairs=2)
    assert np.median(rep.canonical_angles_deg) < 10.0, rep.canonical_angles_deg
    baseline = min(rep.mean("nearest"), rep.mean("pca"))
    assert rep.mean("network_no_refine") < 0.1 and rep.mean("network_no_refine") * 3 < baseline
    assert rep.mean("network") < 0.05 and rep.mean("network") * 5 < baseline


def test_pair_error_is_the_best_over_symmetries():
    pts = np.random.default_rng(0).normal(size=(100, 3))
    turned = pts @ symmetry_group("box")[2].T
    assert pair_error(turned, pts, symmetry_group("box")) == pytest.approx(0.0, abs=1e-12)
    assert pair_error(turned, pts, symmetry_group("chair")) > 0.5


def _partial_chair(chairs):
    """A chair's cloud without its top 15% (most of the back): a shape with a part missing."""
    c = chairs[0].points
    return c, c[c[:, 1] < np.quantile(c[:, 1], 0.85)]


def test_trimmed_affine_fit_is_not_pulled_by_a_missing_part(chairs):
    full, part = _partial_chair(chairs)
    A, t = np.diag([1.1, 0.9, 1.05]), np.array([0.02, -0.01, 0.03])
    src = part @ A.T + t  # the part, stretched and moved: the fit should undo exactly that
    errors = {}
    for keep in (1.0, 0.8):
        A2, t2 = affine_refine(src, full, keep=keep)
        errors[keep] = np.linalg.norm(src @ A2.T + t2 - part, axis=1).mean()
    assert errors[0.8] < 0.012 and errors[0.8] < errors[1.0] / 3
    with pytest.raises(ValueError, match="keep"):
        affine_refine(src, full, keep=0.0)


@pytest.mark.slow
def test_partial_refine_finds_any_turn_of_a_partial_shape(chairs):
    full, part = _partial_chair(chairs)
    # fitted on 1024 samples of each cloud, as correspond() does; judged on every point of the part
    fit = full[subsample_index(len(full), 1024)]
    misses = 0
    for R in random_rotations(np.random.default_rng(0), 4):
        src = (part @ np.diag([1.1, 0.9, 1.05]).T) @ R.T
        sub = src[subsample_index(len(src), 1024)]
        Rp, tp, A, ta = partial_refine(sub, fit)
        assert np.linalg.norm((src @ Rp.T + tp) @ A.T + ta - part, axis=1).mean() < 0.01
        # the plain route (best cube rotation by chamfer, then ICP) misses most of these turns
        Rr, tr = rigid_refine(sub, fit)
        A, ta = affine_refine(sub @ Rr.T + tr, fit)
        misses += np.linalg.norm((src @ Rr.T + tr) @ A.T + ta - part, axis=1).mean() > 0.01
    assert misses >= 2


def test_trimmed_chamfer_against_a_slow_reference():
    rng = np.random.default_rng(3)
    a, b = rng.normal(size=(40, 3)), rng.normal(size=(30, 3))
    d = np.linalg.norm(a[:, None] - b[None], axis=-1)
    da, db = np.sort(d.min(1)), np.sort(d.min(0))
    want = np.mean(da[:20] ** 2) + np.mean(db[:15] ** 2)
    assert np.isclose(trimmed_chamfer(a, b, 0.5), want)
    assert np.isclose(trimmed_chamfer(a, b, 1.0), np.mean(da ** 2) + np.mean(db ** 2))


def test_yaw_kabsch_recovers_a_turn_about_the_vertical():
    from pipeline.correspondence.dense import yaw_kabsch
    from pipeline.rotation import rotation_about_y

    rng = np.random.default_rng(5)
    a = rng.normal(size=(50, 3))
    for yaw in (0.0, 0.7, -2.5, np.pi):
        R0, t0 = rotation_about_y(np.array(yaw)), np.array([0.3, -0.2, 1.0])
        R, t = yaw_kabsch(a, a @ R0.T + t0)
        np.testing.assert_allclose(R, R0, atol=1e-9)
        np.testing.assert_allclose(t, t0, atol=1e-9)
    # with noise: the best turn about +y, whatever the noise's tilt (the slow reference: a fine sweep)
    b = a @ rotation_about_y(np.array(1.0)).T + rng.normal(scale=0.05, size=a.shape)
    R, t = yaw_kabsch(a, b)
    np.testing.assert_array_equal(R[1], [0.0, 1.0, 0.0])
    sweep = np.linspace(-np.pi, np.pi, 20001)
    cost = [np.sum((a @ rotation_about_y(np.array(s)).T + (b.mean(0) - a.mean(0) @ rotation_about_y(np.array(s)).T)
                    - b) ** 2) for s in sweep]
    best = sweep[int(np.argmin(cost))]
    assert abs(np.arctan2(R[0, 2], R[0, 0]) - best) < 1e-3


def test_an_upright_fit_across_categories_maps_a_stools_seat_to_a_chairs_seat():
    """The fit of two categories held upright keeps +y exactly and sends most of the stool's seat
    top (upward-facing samples at its top) onto the chair's upward-facing surfaces (its seat); the
    free fit sent all of one stool's seat onto a chair's back (measured: 0 of its seat samples
    onto an upward-facing surface, against 0.74 upright)."""
    objs = synthetic_objects(3, 0, ("chair", "stool"))
    chairs = [o.prepared for o in objs if o.prepared.category == "chair"]
    stools = [o.prepared for o in objs if o.prepared.category == "stool"]
    free_on_seat = []
    for stool, chair in zip(stools, chairs, strict=True):
        s, c = cloud_of(stool), cloud_of(chair)
        top = (s.normals[:, 1] > 0.9) & (s.points[:, 1] > s.points[:, 1].max() - 0.05)
        assert top.sum() >= 20
        res = correspond(None, s.points, s.normals, c.points, c.normals, target_model=None, partial=True, upright=True)
        np.testing.assert_allclose(res.rotation[1], [0.0, 1.0, 0.0], atol=1e-12)
        np.testing.assert_allclose(res.rotation[:, 1], [0.0, 1.0, 0.0], atol=1e-12)
        assert (res.target_normals[top, 1] > 0.7).mean() >= 0.6
        free = correspond(None, s.points, s.normals, c.points, c.normals, target_model=None, partial=True)
        free_on_seat.append((free.target_normals[top, 1] > 0.7).mean())
    assert min(free_on_seat) < 0.3
