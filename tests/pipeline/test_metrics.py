"""The metrics against known answers and slow, obviously correct references."""

import numpy as np
import trimesh
import pytest

from pipeline import metrics
from pipeline.body import CAPSULE_JOINTS, body_signed_distance, capsule_radii
from pipeline.skeleton import LEFT_HAND, RIGHT_HAND


def test_penetration_joints_known_answer():
    d = np.array([[0.1, -0.02], [-0.04, 0.0], [0.3, 0.2]])
    assert metrics.penetration_joints(d) == pytest.approx(0.06 / 6)
    assert metrics.penetration_joints(d, drop_last=1) == pytest.approx(0.06 / 4)
    with pytest.raises(ValueError, match="distances"):
        metrics.penetration_joints(np.zeros(3))


@pytest.fixture(scope="module")
def skeleton():
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    return synthetic_sequence(0, synthetic_objects(1, categories=("box",)), seed=0).joints[:6]


def test_penetration_body_equals_brute_force(skeleton):
    J = skeleton
    rng = np.random.default_rng(0)
    T = len(J)
    verts = rng.normal(scale=0.15, size=(300, 3))
    R = np.stack([np.eye(3)] * T)
    t = J[:, 0] + rng.normal(scale=0.05, size=(T, 3))  # the "object" sits in the pelvis region
    world = verts[None] + t[:, None]
    slow = np.maximum(-body_signed_distance(world, J), 0).sum() / T
    assert slow > 0.1  # the test means something: many vertices are inside
    assert metrics.penetration_body(verts, R, t, J) == pytest.approx(slow, rel=1e-9)


def test_penetration_body_known_answer(skeleton):
    J = skeleton[:2]
    r = capsule_radii(J)
    k = [i for i, (a, b) in enumerate(CAPSULE_JOINTS) if (a, b) == (18, 20)][0]  # left forearm
    a, b = J[0, 18], J[0, 20]
    axis = (b - a) / np.linalg.norm(b - a)
    side = np.cross(axis, [0.0, 1.0, 0.0])
    side /= np.linalg.norm(side)
    # one vertex 1 cm inside the forearm's surface in frame 0, 10 m away in frame 1
    v = (a + b) / 2 + side * (r[k] - 0.01)
    R = np.stack([np.eye(3)] * 2)
    t = np.stack([v, v + 10.0])
    assert metrics.penetration_body(np.zeros((1, 3)), R, t, J) == pytest.approx(0.01 / 2, abs=1e-9)


def test_hand_contact_prf_known_answers():
    T = 4
    src = np.full((T, 52), 0.5)
    res = np.full((T, 52), 0.5)
    assert metrics.hand_contact_prf(src, res) == (1.0, 1.0, 1.0)  # no contact in both
    src[:2, LEFT_HAND[0]] = 0.01  # left hand touches in frames 0, 1
    res[1:3, LEFT_HAND[3]] = 0.02  # the result touches in frames 1, 2
    res[0, RIGHT_HAND[5]] = 0.0  # and the right hand in frame 0
    p, r, f = metrics.hand_contact_prf(src, res)
    # per hand: TP = (1, left), FP = (2, left), (0, right); FN = (0, left)
    assert (p, r) == pytest.approx((1 / 3, 1 / 2))
    assert f == pytest.approx(2 * (1 / 3) * (1 / 2) / (1 / 3 + 1 / 2))
    # public-code variant: min over the 30 finger joints per frame
    p, r, f = metrics.hand_contact_prf(src, res, per_hand=False)
    assert (p, r) == pytest.approx((2 / 3, 1.0))


def test_precision_recall_f1_against_a_loop():
    rng = np.random.default_rng(3)
    a, b = rng.random((50, 2)) < 0.4, rng.random((50, 2)) < 0.5
    tp = sum(x and y for x, y in zip(a.ravel(), b.ravel(), strict=True))
    fp = sum((not x) and y for x, y in zip(a.ravel(), b.ravel(), strict=True))
    fn = sum(x and (not y) for x, y in zip(a.ravel(), b.ravel(), strict=True))
    p, r, f = metrics.precision_recall_f1(a, b)
    assert (p, r) == pytest.approx((tp / (tp + fp), tp / (tp + fn)))
    assert f == pytest.approx(2 * tp / (2 * tp + fp + fn))
    with pytest.raises(ValueError, match="predicted"):
        metrics.precision_recall_f1(a, b[:3])


def test_contact_distance_error_floating_foot_skating_and_contact_ratio():
    src = np.array([[0.01, 0.2], [0.02, 0.3]])
    res = np.array([[0.03, 0.0], [0.02, 0.3]])
    mask = src < 0.03
    assert metrics.contact_distance_error(src, res, mask) == pytest.approx(0.01)
    assert metrics.contact_distance_error(src, res, np.zeros_like(mask)) == 0.0
    # a source joint inside its object counts as touching the surface: the result lifting it onto
    # the target's surface has no error, the result copying the depth has the depth
    sunk = np.array([[-0.006, 0.004]])
    touching = np.ones((1, 2), bool)
    assert metrics.contact_distance_error(sunk, np.array([[0.0, 0.004]]), touching) == pytest.approx(0.0)
    assert metrics.contact_distance_error(sunk, sunk, touching) == pytest.approx(0.003)  # (6 + 0) / 2 mm
    assert metrics.contact_distance_error(sunk, np.array([[0.002, 0.001]]), touching) == pytest.approx(0.0025)
    assert metrics.contact_ratio(res) == pytest.approx(0.75)
    low = np.array([0.0, 0.5, 0.5, 0.0])
    hands = np.array([[0.5], [0.01], [0.5], [0.5]])  # held in frame 1 only
    assert metrics.floating(low, hands) == pytest.approx(0.25)
    # foot skating: feet on the ground, one foot sliding 0.05 m per frame in the second half
    T = 6
    J = np.zeros((T, 52, 3))
    J[:, [7, 10, 8, 11], 1] = 0.02
    J[3:, 10, 0] = np.arange(3) * 0.05
    # frames 1..5 x 4 feet = 20 grounded samples; the sliding foot moves in frames 4, 5
    assert metrics.foot_skating(J) == pytest.approx(2 / 20)


def _rotation(rng) -> np.ndarray:
    q, r = np.linalg.qr(rng.normal(size=(3, 3)))
    q = q * np.sign(np.diag(r))
    return q if np.linalg.det(q) > 0 else -q


def test_penetration_body_with_rotations_equals_brute_force(skeleton):
    J = skeleton
    rng = np.random.default_rng(3)
    T = len(J)
    verts = rng.normal(scale=0.15, size=(300, 3))
    R = np.stack([_rotation(rng) for _ in range(T)])
    t = J[:, 9] + rng.normal(scale=0.05, size=(T, 3))  # around the chest
    world = np.einsum("tij,vj->tvi", R, verts) + t[:, None]
    slow = np.maximum(-body_signed_distance(world, J), 0).sum() / T
    assert slow > 0.1
    assert metrics.penetration_body(verts, R, t, J) == pytest.approx(slow, rel=1e-9)


def test_bone_length_error_known_answer(skeleton):
    J = np.repeat(skeleton[:1], 3, axis=0).copy()
    assert metrics.bone_length_error(J) == pytest.approx(0.0, abs=1e-12)
    head = J[1, 15] - J[1, 12]
    J[1, 15] += head / np.linalg.norm(head) * 0.02  # the neck-head bone 2 cm longer in frame 1 only
    assert metrics.bone_length_error(J) == pytest.approx(0.02 - 0.02 / 3, abs=1e-9)


def test_jitter_known_answer():
    k = np.arange(10, dtype=np.float64)
    J = np.zeros((10, 52, 3))
    J[..., 0] = 0.001 * k[:, None] ** 3  # third difference 0.006 m per frame^3 for every joint
    assert metrics.jitter(J, 30.0) == pytest.approx(0.006 * 30.0 ** 3)
    J[..., 0] = 0.5 * k[:, None] ** 2 + 2 * k[:, None]  # constant acceleration: no jerk
    assert metrics.jitter(J, 30.0) == pytest.approx(0.0, abs=1e-9)
    assert metrics.jitter(J[:3], 30.0) == 0.0


def test_lowest_point_known_answer():
    cube = np.array([[x, y, z] for x in (-0.5, 0.5) for y in (-0.5, 0.5) for z in (-0.5, 0.5)])
    c, s = np.cos(np.pi / 4), np.sin(np.pi / 4)
    R = np.stack([np.eye(3), [[c, -s, 0], [s, c, 0], [0, 0, 1]]])  # the second turned 45 degrees about z
    t = np.array([[0.0, 0.5, 0.0], [3.0, 1.0, -2.0]])
    np.testing.assert_allclose(metrics.lowest_point(cube, R, t), [0.0, 1.0 - np.sqrt(0.5)])


def test_hand_distances_are_the_wrists_then_the_fingers():
    d = np.tile(np.arange(52, dtype=float), (3, 1))
    np.testing.assert_array_equal(metrics.hand_distances(d)[0], [20, 21, *range(22, 52)])


def test_motion_quality_is_its_metrics():
    from pipeline.contacts import MeshQuery, joint_object_distances
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    objs = synthetic_objects(1, categories=("box",))
    s = synthetic_sequence(0, objs, seed=0)
    obj = next(o for o in objs if o.prepared.name == s.object_name).prepared
    d = joint_object_distances(MeshQuery(obj.vertices, obj.faces), s.joints, s.obj_R, s.obj_t)
    q = metrics.motion_quality(d, s.joints, obj.vertices, s.obj_R, s.obj_t, s.fps)
    assert q == {
        "penetration": metrics.penetration_joints(d),
        "penetration_body": metrics.penetration_body(obj.vertices, s.obj_R, s.obj_t, s.joints),
        "floating": metrics.floating(metrics.lowest_point(obj.vertices, s.obj_R, s.obj_t), metrics.hand_distances(d)),
        "bone_length_error": metrics.bone_length_error(s.joints),
        "jitter": metrics.jitter(s.joints, s.fps),
        "foot_skating": metrics.foot_skating(s.joints),
        "body_penetration": None, "body_penetration_max": None, "implausible_rest": None, "rest_pose_changed": None,
    }
    # with the object: the body collision and resting-pose measures too
    q = metrics.motion_quality(d, s.joints, obj.vertices, s.obj_R, s.obj_t, s.fps, obj)
    area = trimesh.Trimesh(obj.vertices, obj.faces).area
    body = metrics.body_penetration(metrics.surface_samples(obj.surface_points), area, s.obj_R, s.obj_t, s.joints)
    assert (q["body_penetration"], q["body_penetration_max"]) == pytest.approx(body)
    assert q["implausible_rest"] == 0.0  # the procedural box rests on a face whenever it is set down
    # a procedural sequence: joints out of the object, the object held whenever it is off the ground
    assert q["penetration"] < 1e-3 and q["floating"] == 0.0 and q["bone_length_error"] < 1e-3
