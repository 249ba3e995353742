"""The resting-pose check (:func:`pipeline.metrics.implausible_rest`, :func:`pipeline.metrics.stable_poses`)
and its gate: an object resting unheld on the ground must stand in one of its stable poses (and,
where the source says which, in that one or one alike), whatever axis its library calls up."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline import metrics
from pipeline.metrics import implausible_rest, stable_poses
from pipeline.retarget.gate import gate_reasons
from pipeline.synthetic.shapes import generate_instance
from schemas.recipe import QualitySpec

T = 8
UP = np.array([0.0, 1.0, 0.0])
FAR = np.full((T, 32), 1.0)  # hand-joint distances: nobody holds the object
Y_UP_TO_Z_UP = Rotation.from_euler("x", 90, degrees=True).as_matrix()  # mesh +y -> +z


@pytest.fixture(scope="module")
def chair() -> tuple[np.ndarray, np.ndarray]:
    """A procedural chair (watertight), y up, its backrest towards -z."""
    inst, _ = generate_instance("chair", 0, 0)
    return np.asarray(inst.vertices), np.asarray(inst.faces)


def resting(vertices, up, yaw=None, lift=0.0) -> tuple[np.ndarray, np.ndarray]:
    """T frames of the object standing with its object-frame direction ``up`` (3,) pointing up,
    turned about the vertical by ``yaw`` (T,) radians, its lowest point ``lift`` above the ground
    (a number or (T,)). Returns obj_R (T, 3, 3), obj_t (T, 3)."""
    align, _ = Rotation.align_vectors([UP], [np.asarray(up, dtype=np.float64)])  # up -> world +y
    yaw = np.linspace(0.0, 2.5, T) if yaw is None else yaw
    R = (Rotation.from_euler("y", np.asarray(yaw)[:, None]) * align).as_matrix()
    low = np.einsum("tj,vj->tv", R[:, 1], vertices).min(1)
    t = np.stack([np.linspace(0.0, 1.0, T), np.broadcast_to(lift, (T,)) - low, np.linspace(0.5, -0.5, T)], 1)
    return R, t


def tilted(R, degrees, axis="z") -> np.ndarray:
    """The rotations R (T, 3, 3) tipped by ``degrees`` about a world horizontal axis."""
    return Rotation.from_euler(axis, degrees, degrees=True).as_matrix() @ R


def grounded(vertices, R) -> np.ndarray:
    """Translations (T, 3) that put the lowest point on the ground under rotations R."""
    return np.stack([np.zeros(len(R)), -np.einsum("tj,vj->tv", R[:, 1], vertices).min(1), np.zeros(len(R))], 1)


def test_the_stable_poses_of_a_box_and_their_symmetries():
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2))
    poses = stable_poses(box.vertices, box.faces)
    assert len(poses.up) == 6 and poses.size == pytest.approx(np.linalg.norm([0.4, 0.3, 0.2]))
    # one pose per face: up along +-x, +-y, +-z, the centre of mass half the other extent high
    axes = np.round(poses.up).astype(int)
    assert sorted(map(tuple, axes)) == sorted(map(tuple, np.concatenate([np.eye(3), -np.eye(3)]).astype(int)))
    half = np.abs(axes) @ np.array([0.2, 0.15, 0.1])
    np.testing.assert_allclose(poses.com_height, half, atol=1e-9)
    footprint = {0: 0.3 * 0.2, 1: 0.4 * 0.2, 2: 0.4 * 0.3}
    np.testing.assert_allclose(poses.support_area, [footprint[int(np.argmax(np.abs(a)))] for a in axes], rtol=1e-9)
    idx, angle = poses.nearest(np.array([[0.0, 2.0, 0.0], [0.0, np.cos(0.3), np.sin(0.3)]]))
    assert tuple(axes[idx[0]]) == (0, 1, 0) and angle[0] == pytest.approx(0.0, abs=1e-6)
    assert tuple(axes[idx[1]]) == (0, 1, 0) and angle[1] == pytest.approx(np.degrees(0.3))
    up_y, down_y, up_z = (int(np.flatnonzero((axes == a).all(1))[0]) for a in ([0, 1, 0], [0, -1, 0], [0, 0, 1]))
    alike = poses.equivalent(np.array([up_y, up_y, up_y]), np.array([up_y, down_y, up_z]))
    assert alike.tolist() == [True, True, False]
    assert stable_poses(box.vertices, box.faces) is poses  # cached per mesh


def test_a_prism_does_not_rest_on_the_side_its_centre_of_mass_overhangs():
    """A prism over the obtuse triangle A (0, 0), B (1, 0), C (3, 0.5), 0.2 deep: the centroid's x
    (4/3) lies beyond side AB, so the prism topples off AB; it rests on AC, BC and its two ends."""
    tri = np.array([[0.0, 0.0], [1.0, 0.0], [3.0, 0.5]])
    prism = trimesh.convex.convex_hull(np.concatenate([np.c_[tri, np.zeros(3)], np.c_[tri, np.full(3, 0.2)]]))
    v, f = np.asarray(prism.vertices), np.asarray(prism.faces)
    np.testing.assert_allclose(metrics.solid_centroid(v, f), [4 / 3, 1 / 6, 0.1], atol=1e-12)
    poses = stable_poses(v, f)

    def resting_on(a, b):  # up: the unit normal of side ab, pointing into the triangle
        d = tri[b] - tri[a]
        n = np.array([-d[1], d[0], 0.0]) / np.linalg.norm(d)
        return n if n[:2] @ (tri.mean(0) - tri[a]) > 0 else -n

    want = [resting_on(0, 2), resting_on(1, 2), [0.0, 0.0, 1.0], [0.0, 0.0, -1.0]]
    cos = poses.up @ np.asarray(want).T
    assert len(poses.up) == 4 and np.allclose(np.sort(cos.max(0)), 1.0), poses.up
    assert (poses.up @ resting_on(0, 1)).max() < 0.99  # not on AB
    ends = np.abs(poses.up[:, 2]) > 0.99
    np.testing.assert_allclose(poses.com_height[ends], 0.1, atol=1e-12)
    np.testing.assert_allclose(poses.support_area[ends], 0.25, atol=1e-12)  # the triangle's area
    ac = int(np.argmax(poses.up @ resting_on(0, 2)))
    c = tri.mean(0)  # the centroid's distance to the line through A (the origin) and C
    np.testing.assert_allclose(poses.com_height[ac], abs(tri[2, 0] * c[1] - tri[2, 1] * c[0]) / np.linalg.norm(tri[2]))
    np.testing.assert_allclose(poses.support_area[ac], np.linalg.norm(tri[2]) * 0.2)


def _trimesh_stable_poses(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The slow reference: trimesh's quasi-static toppling graph (``compute_stable_poses``, the
    centre of mass not sampled), each pose's up direction (S, 3), centre-of-mass height (S,) and
    support area (S,) measured on the placed mesh."""
    from scipy.spatial import ConvexHull

    mesh = trimesh.Trimesh(v, f, process=False)
    transforms, _ = trimesh.poses.compute_stable_poses(mesh, n_samples=1)
    size = float(np.linalg.norm(np.ptp(v, 0)))
    ups, heights, areas = [], [], []
    for T4 in transforms:
        ups.append(T4[2, :3])  # the object-frame direction trimesh turns onto +z
        placed = v @ T4[:3, :3].T + T4[:3, 3]
        heights.append(float((T4[:3, :3] @ mesh.center_mass + T4[:3, 3])[2] - placed[:, 2].min()))
        foot = placed[placed[:, 2] < placed[:, 2].min() + 1e-3 * size][:, :2]
        areas.append(float(ConvexHull(foot).volume) if len(foot) >= 3 else 0.0)
    return np.asarray(ups), np.asarray(heights), np.asarray(areas)


def test_stable_poses_equal_trimesh_toppling_graph(chair):
    """The direct test (hull faces the centre of mass projects onto) against trimesh's toppling
    graph, on the chair, a tilted ring, a cylinder and random hulls: the same poses, one to one."""
    rng = np.random.default_rng(0)
    ring = trimesh.creation.annulus(0.03, 0.05, 0.1, sections=20)
    ring.apply_transform(trimesh.transformations.rotation_matrix(0.3, [1.0, 0.0, 0.0]))
    meshes = [ring, trimesh.creation.cylinder(0.1, 0.3, sections=24)]
    meshes += [trimesh.convex.convex_hull(rng.normal(size=(30, 3)) * [0.3, 0.2, 0.1]) for _ in range(3)]
    for v, f in [chair, *((m.vertices, m.faces) for m in meshes)]:
        v, f = np.asarray(v, dtype=np.float64), np.asarray(f)
        up, height, area = _trimesh_stable_poses(v, f)
        poses = stable_poses(v, f)
        assert len(poses.up) == len(up) > 0
        cos = poses.up @ up.T
        match = cos.argmax(1)
        assert sorted(match) == list(range(len(up))) and cos.max(1).min() > np.cos(np.radians(0.01))
        np.testing.assert_allclose(poses.com_height, height[match], atol=1e-9)
        np.testing.assert_allclose(poses.support_area, area[match], atol=1e-9)
        np.testing.assert_allclose(metrics.solid_centroid(v, f), trimesh.Trimesh(v, f).center_mass, atol=1e-12)


def test_a_chair_standing_upright_is_plausible(chair):
    v, f = chair
    R, t = resting(v, UP)
    assert implausible_rest(v, f, R, t, FAR) == 0.0
    assert implausible_rest(v, f, R, t, FAR, expected_up=np.tile(UP, (T, 1))) == 0.0


def test_a_z_up_library_needs_no_convention(chair):
    """The same chair stored z up, posed so it stands upright in the y-up world: the same answer."""
    v, f = chair
    vz = v @ Y_UP_TO_Z_UP.T
    R, t = resting(v, UP)
    Rz = R @ Y_UP_TO_Z_UP.T  # world = R v = Rz vz
    np.testing.assert_allclose(np.einsum("tij,vj->tvi", Rz, vz), np.einsum("tij,vj->tvi", R, v), atol=1e-9)
    assert implausible_rest(vz, f, Rz, t, FAR) == 0.0
    assert implausible_rest(vz, f, Rz, t, FAR, expected_up=np.tile([0.0, 0.0, 1.0], (T, 1))) == 0.0
    # and lying on its back is caught in either storage convention
    back_y, back_z = resting(v, [0.0, 0.0, 1.0]), resting(vz, Y_UP_TO_Z_UP @ [0.0, 0.0, 1.0])
    assert implausible_rest(v, f, *back_y, FAR, expected_up=np.tile(UP, (T, 1))) == 1.0
    assert implausible_rest(vz, f, *back_z, FAR, expected_up=np.tile([0.0, 0.0, 1.0], (T, 1))) == 1.0


def test_a_cube_turned_by_a_symmetry_rests_as_expected():
    cube = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    v, f = np.asarray(cube.vertices), np.asarray(cube.faces)
    R, t = resting(v, [0.0, 0.0, 1.0])  # turned 90 degrees about x: its +z up
    assert implausible_rest(v, f, R, t, FAR, expected_up=np.tile(UP, (T, 1))) == 0.0
    # a box that is not a cube: that turn is another pose, not one alike; upside down is alike
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    expected = np.tile(UP, (T, 1))
    assert implausible_rest(v, f, *resting(v, [0.0, 0.0, 1.0]), FAR, expected_up=expected) == 1.0
    assert implausible_rest(v, f, *resting(v, [0.0, -1.0, 0.0]), FAR, expected_up=expected) == 0.0
    assert implausible_rest(v, f, *resting(v, [0.0, 0.0, 1.0]), FAR) == 0.0  # a stable pose, none expected


def test_a_chair_on_its_back_or_side_when_the_source_stands_it_upright(chair):
    v, f = chair
    expected = np.tile(UP, (T, 1))
    for up in ([0.0, 0.0, 1.0], [1.0, 0.0, 0.0]):  # on its backrest; on its side
        R, t = resting(v, up)
        assert implausible_rest(v, f, R, t, FAR) == 0.0  # a stable pose of the chair's own
        assert implausible_rest(v, f, R, t, FAR, expected_up=expected) == 1.0
        # half the frames with no expected pose (NaN): only the stable-pose check there
        half = expected.copy()
        half[::2] = np.nan
        assert implausible_rest(v, f, R, t, FAR, expected_up=half) == 0.5


def test_a_chair_balanced_on_two_legs_is_implausible(chair):
    v, f = chair
    R, _ = resting(v, UP)
    for axis in ("x", "z"):  # tipped forwards / sideways by 30 degrees onto two legs
        Rt = tilted(R, 30.0, axis)
        assert implausible_rest(v, f, Rt, grounded(v, Rt), FAR) == 1.0
    Rt = tilted(R, 5.0)  # within REST_ANGLE of the upright pose: plausible
    assert implausible_rest(v, f, Rt, grounded(v, Rt), FAR) == 0.0
    assert implausible_rest(v, f, Rt, grounded(v, Rt), FAR, max_angle=2.0) == 1.0


def test_held_or_lifted_frames_do_not_count(chair):
    v, f = chair
    R, t = resting(v, UP)
    R[:6] = tilted(R[:6], 30.0)  # frames 0-5 tipped over ...
    t[:6] = grounded(v, R[:6])
    hands = FAR.copy()
    hands[:3, 7] = 0.02  # ... but held in frames 0-2
    t[3:6, 1] += metrics.FLOATING_HEIGHT + 0.01  # ... and lifted in frames 3-5
    assert implausible_rest(v, f, R, t, hands, settle=0) == 0.0  # only the upright frames 6, 7 count
    t[5, 1] -= 0.01 + 0.005  # frame 5 now 1.5 cm up: resting, tipped, unheld
    assert implausible_rest(v, f, R, t, hands, settle=0) == pytest.approx(1 / 3)
    # the frames just after a release are still settling: with 3 settling frames, 3-5 do not count
    assert implausible_rest(v, f, R, t, hands, settle=3) == 0.0
    # a motion that never rests unheld: nothing to judge
    held = np.full((T, 32), 1.0)
    held[:, 0] = metrics.HOLD_DISTANCE - 0.01
    assert implausible_rest(v, f, R, t, held) is None
    Rl, tl = resting(v, UP, lift=0.1)
    assert implausible_rest(v, f, Rl, tl, FAR) is None


def test_the_gate_rejects_an_implausible_rest(chair):
    v, f = chair
    R, t = resting(v, [0.0, 0.0, 1.0])
    rest = implausible_rest(v, f, R, t, FAR, expected_up=np.tile(UP, (T, 1)))
    good = {"penetration": 0.0, "floating": 0.0, "ch_f1": 1.0, "contact_distance_error": 0.0,
            "bone_length_error": 0.0, "foot_skating": 0.0}
    spec = QualitySpec()
    assert spec.max_implausible_rest == 0.1
    assert gate_reasons({**good, "implausible_rest": rest}, {}, spec) == ["implausible_rest 1 > 0.1"]
    assert gate_reasons({**good, "implausible_rest": 0.0}, {}, spec) == []
    assert gate_reasons({**good, "implausible_rest": None}, {}, spec) == []  # never rests unheld: not gated
    assert gate_reasons(good, {}, spec) == []
    lenient = QualitySpec.from_dict("quality", {"max_implausible_rest": 0.6})
    assert gate_reasons({**good, "implausible_rest": 0.5}, {}, lenient) == []
    assert gate_reasons({**good, "implausible_rest": 0.5}, {}, spec) == ["implausible_rest 0.5 > 0.1"]


def test_motion_quality_reports_the_resting_check(chair):
    from pipeline.objects import prepare_object

    v, f = chair
    obj = prepare_object(v, f, name="chair", category="chair", source="test", licence="test",
                         num_samples=256, sdf_resolution=8)
    R, t = resting(v, [1.0, 0.0, 0.0])  # on its side
    joints = np.random.default_rng(0).normal(scale=0.1, size=(1, 52, 3)) + [5.0, 1.0, 5.0]  # far away
    joints = np.repeat(joints, T, 0)
    dist = np.full((T, 52), 2.0)
    q = metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0, obj, np.tile(UP, (T, 1)))
    assert q["implausible_rest"] == 1.0 and q["body_penetration"] == 0.0
    assert metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0, obj)["implausible_rest"] == 0.0
    assert metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0)["implausible_rest"] is None
