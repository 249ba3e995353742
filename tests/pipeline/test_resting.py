"""The resting-pose check (:func:`pipeline.metrics.implausible_rest`, :func:`pipeline.metrics.stable_poses`)
and its gate: an object resting unheld on the ground must stand in a pose it can be left in (centre
of mass over its support with a tipping margin to spare, not on a side it rolls off), and with
``quality.rest_pose: as_source`` in the source's pose or one alike, whatever axis its library calls
up; the pose change is measured either way (:func:`pipeline.metrics.rest_pose_changed`)."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from pipeline import metrics
from pipeline.metrics import implausible_rest, rest_pose_changed, stable_poses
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
    # the default rule, "stable": a chair on its side stands; the pose change is reported beside
    assert q["implausible_rest"] == 0.0 and q["rest_pose_changed"] == 1.0 and q["body_penetration"] == 0.0
    q = metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0, obj, np.tile(UP, (T, 1)), "as_source")
    assert q["implausible_rest"] == 1.0 and q["rest_pose_changed"] == 1.0
    q = metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0, obj)
    assert q["implausible_rest"] == 0.0 and q["rest_pose_changed"] is None  # no pose expected: none changed
    assert metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0)["implausible_rest"] is None
    with pytest.raises(ValueError, match="rest_pose"):
        metrics.motion_quality(dist, joints, obj.vertices, R, t, 30.0, obj, None, "upright")


def test_tipping_margins_and_turns_of_a_box():
    """Known answers: a box of extents (a, b, c) on a face normal to axis k bears atan(the smaller
    half-extent of the face / the half-extent along k) of tilt; its one alike pose, upside down,
    is 180 degrees away (a cube's, 90)."""
    ext = np.array([0.4, 0.3, 0.2])
    box = trimesh.creation.box(extents=ext)
    poses = stable_poses(box.vertices, box.faces)
    k = np.abs(poses.up).argmax(1)
    want = [np.degrees(np.arctan(np.delete(ext, i).min() / 2 / (ext[i] / 2))) for i in k]
    np.testing.assert_allclose(poses.tipping, want, atol=1e-9)
    np.testing.assert_allclose(poses.roll, 180.0, atol=1e-6)
    assert poses.standing().all()
    cube = trimesh.creation.box(extents=(0.3, 0.3, 0.3))
    cposes = stable_poses(cube.vertices, cube.faces)
    np.testing.assert_allclose(cposes.tipping, 45.0, atol=1e-9)
    np.testing.assert_allclose(cposes.roll, 90.0, atol=1e-6)
    assert cposes.standing().all()


def test_a_tall_box_on_its_end_is_plausible_unless_the_source_pose_is_asked_for():
    """A tall, thin box (0.3 wide, 0.08 deep, 0.5 tall) the source set down on its broad face
    stands on its small end: a stable pose (9.1 degrees of tilt to spare), accepted by the default
    rule; rejected by ``as_source``; the change reported either way."""
    box = trimesh.creation.box(extents=(0.3, 0.08, 0.5))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    broad = np.tile(UP, (T, 1))  # the source's pose through the correspondence: the 0.08 axis up
    end = resting(v, [0.0, 0.0, 1.0])
    assert implausible_rest(v, f, *end, FAR) == 0.0
    assert implausible_rest(v, f, *end, FAR, expected_up=broad) == 1.0
    assert rest_pose_changed(v, f, *end, FAR, broad) == 1.0
    flat = resting(v, UP)
    assert implausible_rest(v, f, *flat, FAR) == 0.0 and rest_pose_changed(v, f, *flat, FAR, broad) == 0.0
    assert implausible_rest(v, f, *flat, FAR, expected_up=broad) == 0.0
    # a thinner one (0.03 deep: 3.4 degrees to spare) is below the default margin of 5 degrees
    thin = trimesh.creation.box(extents=(0.3, 0.03, 0.5))
    tv, tf = np.asarray(thin.vertices), np.asarray(thin.faces)
    assert implausible_rest(tv, tf, *resting(tv, [0.0, 0.0, 1.0]), FAR) == 1.0
    assert implausible_rest(tv, tf, *resting(tv, [0.0, 0.0, 1.0]), FAR, min_tipping=3.0) == 0.0
    assert rest_pose_changed(v, f, *resting(v, UP, lift=0.1), FAR, broad) is None  # never at rest


def test_a_box_on_a_long_edge_is_implausible_either_way():
    box = trimesh.creation.box(extents=(0.4, 0.3, 0.2))
    v, f = np.asarray(box.vertices), np.asarray(box.faces)
    up = np.array([0.0, 0.3, 0.2]) / np.linalg.norm([0.0, 0.3, 0.2])  # the long (x) edge down, balanced on it
    edge = resting(v, up)
    assert implausible_rest(v, f, *edge, FAR) == 1.0
    assert implausible_rest(v, f, *edge, FAR, expected_up=np.tile(UP, (T, 1))) == 1.0


def test_a_cylinder_on_its_side_rolls_an_octagonal_prism_does_not():
    """A 24-sided cylinder lying on its side has 7.5 degrees of tilt to spare on one facet, but the
    next facet, a pose alike, is only 15 degrees away: a curved side, it rolls on (rejected).
    Standing on its base it is plausible; so is an 8-sided prism on its side (45 degrees between
    facets)."""
    cyl = trimesh.creation.cylinder(radius=0.1, height=0.3, sections=24)  # axis z
    v, f = np.asarray(cyl.vertices), np.asarray(cyl.faces)
    poses = stable_poses(v, f)
    side = np.abs(poses.up[:, 2]) < 1e-6
    np.testing.assert_allclose(poses.tipping[side], 7.5, atol=1e-6)
    np.testing.assert_allclose(poses.roll[side], 15.0, atol=1e-6)
    facet = poses.up[side][0]
    assert implausible_rest(v, f, *resting(v, facet), FAR) == 1.0
    assert implausible_rest(v, f, *resting(v, [0.0, 0.0, 1.0]), FAR) == 0.0
    prism = trimesh.creation.cylinder(radius=0.1, height=0.3, sections=8)
    pv, pf = np.asarray(prism.vertices), np.asarray(prism.faces)
    pposes = stable_poses(pv, pf)
    pside = pposes.up[np.abs(pposes.up[:, 2]) < 1e-6][0]
    assert implausible_rest(pv, pf, *resting(pv, pside), FAR) == 0.0


def test_a_chair_on_its_back_is_plausible_by_default(chair):
    """Decided: a chair left on its back is physically plausible HOI data (chairs are knocked over
    and tipped back); the default rule keeps it, the report shows the pose change, and
    ``quality.rest_pose: as_source`` rejects it."""
    v, f = chair
    back = resting(v, [0.0, 0.0, 1.0])
    upright = np.tile(UP, (T, 1))
    assert implausible_rest(v, f, *back, FAR) == 0.0
    assert rest_pose_changed(v, f, *back, FAR, upright) == 1.0
    assert implausible_rest(v, f, *back, FAR, expected_up=upright) == 1.0


def test_the_rest_pose_rule_is_a_recipe_option():
    assert QualitySpec().rest_pose == "stable" and QualitySpec().min_tipping_angle == 5.0
    spec = QualitySpec.from_dict("quality", {"rest_pose": "as_source", "min_tipping_angle": 8})
    assert spec.rest_pose == "as_source" and spec.min_tipping_angle == 8.0
    from schemas.errors import RecipeError

    with pytest.raises(RecipeError, match="quality.rest_pose"):
        QualitySpec.from_dict("quality", {"rest_pose": "upright"})
    with pytest.raises(RecipeError, match="quality.min_tipping_angle"):
        QualitySpec.from_dict("quality", {"min_tipping_angle": 60})
