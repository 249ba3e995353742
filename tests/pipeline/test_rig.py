import numpy as np

from pipeline.synthetic import rig
from pipeline.skeleton import BONES, PARENTS, bone_lengths


def test_skeleton_tree():
    assert len(PARENTS) == 52 and PARENTS[0] == -1
    assert all(PARENTS[j] < j for j in range(1, 52))
    assert PARENTS[22] == 20 and PARENTS[37] == 21 and PARENTS[24] == 23
    assert len(BONES) == 51


def test_two_bone_ik_is_exact_and_clamps():
    rng = np.random.default_rng(0)
    root = rng.normal(size=(500, 3))
    target = root + rng.normal(size=(500, 3)) * 0.4
    pole = rng.normal(size=(500, 3))
    mid, end = rig.two_bone(root, target, 0.3, 0.25, pole)
    assert np.allclose(np.linalg.norm(mid - root, axis=1), 0.3)
    assert np.allclose(np.linalg.norm(end - mid, axis=1), 0.25)
    reach = np.linalg.norm(target - root, axis=1)
    ok = (reach < 0.549) & (reach > 0.051)
    assert np.allclose(end[ok], target[ok], atol=1e-9)
    far = reach > 0.56
    d_end = end[far] - root[far]
    d_tgt = target[far] - root[far]
    cos = np.sum(d_end * d_tgt, 1) / np.linalg.norm(d_end, axis=1) / np.linalg.norm(d_tgt, axis=1)
    assert np.allclose(cos, 1.0)  # unreachable: stretched towards the target


def test_hand_bones_keep_their_length_for_any_curl_and_frame():
    body = rig.make_body(1.7)
    rng = np.random.default_rng(1)
    N = 300
    wrist = rng.normal(size=(N, 3))
    frames = rig.frame_from(rng.normal(size=(N, 3)), rng.normal(size=(N, 3)))
    curls = rng.uniform(-1, 2, size=(N, rig.CURL_DIM))
    for side in (rig.LEFT, rig.RIGHT):
        h = rig.hand_joints(body, side, wrist, frames, curls)
        J = np.zeros((N, 52, 3))
        J[:, 20 + side] = wrist
        first = 22 if side == rig.LEFT else 37
        J[:, first:first + 15] = h
        bl = bone_lengths(J)
        cols = [k for k, (c, p) in enumerate(BONES) if first <= c < first + 15]
        assert np.abs(bl[:, cols] - bl[:1, cols]).max() < 1e-9


def test_wrap_curls_close_fingers_on_the_cylinder():
    body = rig.make_body(1.75)
    radius = 0.035
    curls, back = rig.wrap_curls(body, radius)
    # palm on the tangent plane at the origin, axis along +b through (0, rho, 0) in (f, n, b)
    frame = np.eye(3)[None]
    wrist = np.array([[-back, 0.0, 0.0]])
    h = rig.hand_joints(body, rig.RIGHT, wrist, frame, curls[None])[0]
    rho = radius + rig.SKIN
    for finger in range(4):
        for k in (1, 2):
            p = h[3 * finger + k]
            assert abs(np.hypot(p[0], p[1] - rho) - rho) < 2e-3


def test_hand_rotation_scalars_known_answer():
    body = rig.make_body(1.7)
    frame = np.eye(3)[None]
    for curl, expected in ((rig.flat_curls(), 0.0), (np.full(rig.CURL_DIM, 0.5), 0.5)):
        J = np.zeros((1, 52, 3))
        curl = curl.copy()
        curl[8] = 0.0  # thumb straight along f: its base bend from the wrist is then 0 too
        J[0, 37:52] = rig.hand_joints(body, rig.RIGHT, np.zeros((1, 3)), frame, curl[None])[0]
        s = rig.hand_rotation_scalars(J)[0, 15:]
        # second joints of the four fingers bend by curl theta2
        assert np.allclose(s[[1, 4, 7, 10]], expected, atol=1e-9)
