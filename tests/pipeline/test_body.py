import numpy as np
import torch

from pipeline import body


def _brute_segment(p, a, b, n=20001):
    s = np.linspace(0, 1, n)[:, None]
    return np.linalg.norm(a + s * (b - a) - p, axis=1).min()


def test_segment_distance_matches_dense_sampling():
    rng = np.random.default_rng(0)
    for _ in range(30):
        p, a, b = rng.normal(size=(3, 3))
        assert abs(body.segment_distance(p, a, b) - _brute_segment(p, a, b)) < 1e-4
    # a degenerate segment is a point
    assert np.isclose(body.segment_distance(np.ones(3), np.zeros(3), np.zeros(3)), np.sqrt(3))


def test_torch_segment_distance_equals_numpy_and_has_gradients():
    rng = np.random.default_rng(1)
    p, a, b = (rng.normal(size=(50, 3)) for _ in range(3))
    pt = torch.tensor(p, requires_grad=True)
    d = body.segment_distance_torch(pt, torch.tensor(a), torch.tensor(b))
    assert np.allclose(d.detach().numpy(), body.segment_distance(p, a, b), atol=1e-9)
    d.sum().backward()
    assert torch.isfinite(pt.grad).all()


def test_body_signed_distance_known_points_and_slow_reference():
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    objs = synthetic_objects(1, categories=("box",))
    seq = synthetic_sequence(0, objs, seed=0)
    J = seq.joints[:3]
    r = body.capsule_radii(J)
    pelvis = J[:, 0:1]  # on the pelvis capsule's axis: inside by its radius
    d = body.body_signed_distance(pelvis, J)
    assert np.all(d < -0.05)
    far = J[:, 0:1] + np.array([0, 0, 5.0])
    assert np.all(body.body_signed_distance(far, J) > 4.0)
    pts = J[:, :1] + np.random.default_rng(2).normal(scale=0.4, size=(3, 40, 3))
    fast = body.body_signed_distance(pts, J, chunk=7)
    slow = np.array([[min(body.segment_distance(p, J[t, a], J[t, b]) - r[k]
                          for k, (a, b) in enumerate(body.CAPSULE_JOINTS)) for p in pts[t]] for t in range(3)])
    assert np.allclose(fast, slow, atol=1e-12)


def test_radii_scale_with_the_skeleton():
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    seq = synthetic_sequence(0, synthetic_objects(1, categories=("box",)), seed=0)
    J = seq.joints[:2]
    centre = J[:, :1]
    assert np.allclose(body.capsule_radii(centre + (J - centre) * 1.2), body.capsule_radii(J) * 1.2)
    assert len(body.CAPSULE_NAMES) == body.NUM_CAPSULES == len(body.CAPSULE_RADII)
    assert set(body.joint_capsules(20)) >= {body.CAPSULE_NAMES.index("left_forearm"),
                                            body.CAPSULE_NAMES.index("left_palm")}


def test_torch_capsule_depths_equal_the_metrics_k_d_tree_depths():
    """capsule_depths_torch (every capsule against every point) against pipeline.metrics'
    capsule_depths (k-d tree queries of segment pieces), all capsules and the body's alone, on a
    body walking through a cloud of points; radii_torch against capsule_radii."""
    from pipeline.metrics import capsule_depths
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    seq = synthetic_sequence(0, synthetic_objects(1, categories=("box",)), seed=0)
    J = seq.joints[:6].astype(np.float64)
    rng = np.random.default_rng(3)
    pts = J[0, 0] + rng.normal(scale=0.3, size=(200, 3))  # object frame = world (identity pose)
    R, t = np.repeat(np.eye(3)[None], len(J), 0), np.zeros((len(J), 3))
    radii = body.capsule_radii_torch(torch.tensor(J)[None], torch.ones(1, len(J)))[0]
    assert np.allclose(radii.numpy(), body.capsule_radii(J), atol=1e-12)
    for capsules in (None, body.BODY_CAPSULES):
        slow = capsule_depths(pts, R, t, J, capsules)
        fast = body.capsule_depths_torch(torch.tensor(pts)[None].expand(len(J), -1, -1), torch.tensor(J),
                                         radii[None], capsules)
        assert (slow > 0).sum() > 50  # the cloud is partly inside the body
        assert np.allclose(fast.numpy(), slow, atol=1e-9)
    # padded frames do not count in a sample's radii; a sample without real frames keeps the reference
    mask = torch.tensor([[1.0] * 3 + [0.0] * 3, [0.0] * 6])
    wild = torch.tensor(J).clone()
    wild[3:] *= 3.0
    r = body.capsule_radii_torch(torch.stack([wild, wild]), mask)
    assert np.allclose(r[0].numpy(), body.capsule_radii(J[:3]), atol=1e-12)
    assert np.allclose(r[1].numpy(), body.CAPSULE_RADII, atol=1e-12)
