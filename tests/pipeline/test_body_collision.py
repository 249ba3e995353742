"""The resolution-independent body collision (:func:`pipeline.metrics.body_penetration`): against a
slow, obviously correct reference, independent of the mesh's resolution where the paper's vertex
sum is not, and a known answer (a slab cutting the head's sphere)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline import metrics
from pipeline.body import BODY_CAPSULES, CAPSULE_JOINTS, CAPSULE_NAMES, NUM_CAPSULES, body_signed_distance, \
    capsule_radii, segment_distance
from pipeline.objects import sample_surface
from pipeline.skeleton import JOINT_INDEX

HEAD = CAPSULE_NAMES.index("head")


@pytest.fixture(scope="module")
def skeleton() -> np.ndarray:
    """(4, 52, 3): a few frames of a procedural walk."""
    from pipeline.synthetic.library import synthetic_objects, synthetic_sequence

    return synthetic_sequence(0, synthetic_objects(1, categories=("box",)), seed=0).joints[:40:10]


def reference(points, area, R, t, J, capsules) -> tuple[float, float, np.ndarray]:
    """Every sample against every capsule of ``capsules``: (mean over frames of sum(depth) * area / N,
    the deepest depth, the (T, K) count of samples inside each capsule). The capsules left out get
    a radius of -inf (a distance of +inf) in the body's signed distance."""
    world = np.einsum("tij,pj->tpi", R, points) + t[:, None]
    radii = np.full(NUM_CAPSULES, -np.inf)
    radii[capsules] = capsule_radii(J)[capsules]
    depth = np.maximum(-body_signed_distance(world, J, radii), 0.0)
    a, b = J[:, CAPSULE_JOINTS[capsules, 0]], J[:, CAPSULE_JOINTS[capsules, 1]]  # (T, K, 3)
    inside = np.zeros((len(J), NUM_CAPSULES), dtype=int)
    inside[:, capsules] = (segment_distance(world[:, :, None], a[:, None], b[:, None]) < radii[capsules]).sum(1)
    return float(depth.sum(1).mean() * area / len(points)), float(depth.max()), inside


def box_in_the_belly(J, extents=(0.3, 0.25, 0.3), sunk=0.08, seed=0):
    """Poses (R (T, 3, 3), t (T, 3)) of a box whose centre is ``sunk`` metres less than half its depth
    in front of the belly (so its back lies that deep in the body), turned a little each frame."""
    T = len(J)
    rng = np.random.default_rng(seed)
    R = Rotation.from_rotvec(rng.normal(scale=0.2, size=(T, 3))).as_matrix()
    spine = J[:, JOINT_INDEX["spine1"]]
    hips = J[:, JOINT_INDEX["left_hip"]] - J[:, JOINT_INDEX["right_hip"]]
    forward = np.cross(hips, [0.0, 1.0, 0.0])
    forward /= np.linalg.norm(forward, axis=1, keepdims=True)
    t = spine + forward * (extents[2] / 2 - sunk + 0.12)  # the belly's capsule has a radius of about 0.12
    return R, t


def test_body_penetration_equals_the_brute_force(skeleton):
    J = skeleton
    box = trimesh.creation.box(extents=(0.3, 0.25, 0.3))
    pts, _, _ = sample_surface(box.vertices, box.faces, 3000, seed=0)
    R, t = box_in_the_belly(J)
    integral, deepest, inside = reference(pts, box.area, R, t, J, BODY_CAPSULES)
    assert (inside.sum(0) > 0).sum() >= 2 and deepest > 0.03  # several capsules, a deep overlap
    assert metrics.body_penetration(pts, box.area, R, t, J) == pytest.approx((integral, deepest), rel=1e-9)
    # the hands' capsules are left out unless asked for: a box in the left palm
    palm = 0.5 * (J[:, JOINT_INDEX["left_wrist"]] + J[:, JOINT_INDEX["left_middle1"]])
    small = trimesh.creation.box(extents=(0.06, 0.06, 0.06))
    p2, _, _ = sample_surface(small.vertices, small.faces, 2000, seed=1)
    R2, t2 = np.stack([np.eye(3)] * len(J)), palm
    body_only = metrics.body_penetration(p2, small.area, R2, t2, J)
    with_hands = metrics.body_penetration(p2, small.area, R2, t2, J, with_hands=True)
    everything = np.arange(NUM_CAPSULES)
    assert with_hands == pytest.approx(reference(p2, small.area, R2, t2, J, everything)[:2], rel=1e-9)
    assert body_only == pytest.approx(reference(p2, small.area, R2, t2, J, BODY_CAPSULES)[:2], rel=1e-9, abs=1e-15)
    assert with_hands[0] > body_only[0] + 1e-6 and with_hands[1] >= body_only[1]
    # far from the body: nothing; no frames or no points: zero
    far = metrics.body_penetration(pts, box.area, R, t + 10.0, J, with_hands=True)
    assert far == (0.0, 0.0)
    assert metrics.body_penetration(pts, box.area, R[:0], t[:0], J[:0]) == (0.0, 0.0)
    with pytest.raises(ValueError, match="points \\(N, 3\\)"):
        metrics.body_penetration(pts[:, :2], box.area, R, t, J)


def test_body_penetration_does_not_depend_on_the_mesh_resolution(skeleton):
    J = skeleton
    coarse = trimesh.creation.box(extents=(0.3, 0.25, 0.3))
    fine = coarse.subdivide().subdivide().subdivide().subdivide()
    assert len(coarse.faces) == 12 and len(fine.faces) == 3072
    R, t = box_in_the_belly(J)
    measured = {}
    for name, mesh, seed in (("coarse", coarse, 0), ("fine", fine, 1)):
        pts, _, _ = sample_surface(mesh.vertices, mesh.faces, 12000, seed=seed)
        measured[name] = (metrics.body_penetration(pts, mesh.area, R, t, J)[0],
                          metrics.penetration_body(mesh.vertices, R, t, J))
    (c_body, c_vertex), (f_body, f_vertex) = measured["coarse"], measured["fine"]
    assert c_body > 1e-4  # about 100 cm^3 of overlap or more: a test that means something
    assert f_body == pytest.approx(c_body, rel=0.15)
    assert f_vertex > 20 * max(c_vertex, 1e-9)  # the paper's vertex sum grows with the vertex count


def test_body_penetration_known_answer_a_slab_cutting_the_head(skeleton):
    """A slab above a standing body whose lower face cuts the head's sphere (radius r, both ends
    of the capsule the head joint) at depth h: the plane lies d = r - h from the centre, and a
    plane point at distance rho from the foot of the centre is r - sqrt(d^2 + rho^2) inside the
    sphere, so the integral over the disc rho < a = sqrt(r^2 - d^2) is

        int_0^a (r - sqrt(d^2 + rho^2)) 2 pi rho drho = pi r a^2 - (2 pi / 3)(r^3 - d^3)
                                                      = (pi / 3)(r - d)^2 (r + 2 d) = pi h^2 (r - 2 h / 3),

    (the cap's volume pi h^2 (r - h / 3) is the integral of the depth along the vertical instead),
    and the deepest point is h deep, at the foot."""
    J = skeleton[:2]
    r = capsule_radii(J)[HEAD]
    h = 0.03
    d = r - h
    head = J[:, JOINT_INDEX["head"]]
    # the slab (0.3 x 0.06 x 0.3 m), every face gridded at 4 mm: every point stands for the same area
    size, thick, step = 0.3, 0.06, 0.004
    g = (np.arange(round(size / step)) + 0.5) * step - size / 2
    gt = (np.arange(round(thick / step)) + 0.5) * step - thick / 2
    a, b = np.meshgrid(g, g, indexing="ij")
    a, b = a.ravel(), b.ravel()
    s, c = np.meshgrid(g, gt, indexing="ij")
    s, c = s.ravel(), c.ravel()
    half, ht = size / 2, thick / 2
    faces = [np.stack([a, np.full_like(a, -ht), b], 1), np.stack([a, np.full_like(a, ht), b], 1)]
    faces += [np.stack([np.full_like(s, x), c, s], 1) for x in (-half, half)]
    faces += [np.stack([s, c, np.full_like(s, z)], 1) for z in (-half, half)]
    pts = np.concatenate(faces)
    area = 2 * size**2 + 4 * size * thick
    assert len(pts) * step**2 == pytest.approx(area)
    # posed: turned about the vertical (a horizontal slab still), its lower face d above the head
    R = Rotation.from_euler("y", [[25.0], [-40.0]], degrees=True).as_matrix()
    t = head + [0.0, d + ht, 0.0] + np.array([[0.01, 0.0, -0.02], [-0.03, 0.0, 0.01]])
    integral, deepest, inside = reference(pts, area, R, t, J, BODY_CAPSULES)
    assert set(np.flatnonzero(inside.sum(0))) == {HEAD}  # the head's sphere and nothing else reaches it
    expected = np.pi * h**2 * (r - 2 * h / 3)
    got = metrics.body_penetration(pts, area, R, t, J)
    assert got == pytest.approx((integral, deepest), rel=1e-9)
    assert got[0] == pytest.approx(expected, rel=0.02)
    assert abs(got[0] - np.pi * h**2 * (r - h / 3)) > 0.05 * expected  # not the cap's volume
    assert got[1] == pytest.approx(h, abs=1e-4)


def test_surface_samples_is_an_even_stride():
    pts = np.arange(4096 * 3, dtype=np.float32).reshape(-1, 3)
    np.testing.assert_array_equal(metrics.surface_samples(pts), pts[::4])
    assert len(metrics.surface_samples(pts)) == metrics.BODY_SAMPLES == 1024
    np.testing.assert_array_equal(metrics.surface_samples(pts[:1500]), pts[:1500:2])  # every ceil(1500/1024)-th
    np.testing.assert_array_equal(metrics.surface_samples(pts[:100]), pts[:100])
    assert len(metrics.surface_samples(pts, 1000)) <= 1000


def test_the_capsule_subset_leaves_out_the_hands():
    names = [CAPSULE_NAMES[k] for k in BODY_CAPSULES]
    assert "head" in names and "pelvis" in names and "left_forearm" in names
    assert not any("palm" in n or n[-1].isdigit() for n in names)
    assert len(BODY_CAPSULES) + 2 + 20 == NUM_CAPSULES  # 2 palms, 20 finger segments
    assert CAPSULE_JOINTS[HEAD, 0] == CAPSULE_JOINTS[HEAD, 1] == JOINT_INDEX["head"]
