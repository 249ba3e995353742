"""Where the source is set down, the target is set down on one of its own stable poses
(pipeline.retarget.placement.settle_on_stable_poses, the ``stable`` term), and an object at rest
that nothing touches does not move (the ``still`` term)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from pipeline import metrics
from pipeline.correspondence.dense import CorrespondenceResult
from pipeline.retarget import RetargetConfig, RetargetItem, correspondence_for, retarget
from pipeline.retarget.dataset import load_dataset
from pipeline.retarget.placement import settle_on_stable_poses, stable_rest_frames
from pipeline.rotation import (
    matrix_to_axis_angle,
    rotation_about_axis,
    rotation_about_y,
)

FAST = RetargetConfig(iterations=60)


@pytest.fixture(scope="module")
def data(tiny_dataset):
    return load_dataset(tiny_dataset)


def _box(data):
    _, objects = data
    return next(o for o in objects.values() if o.category == "box")


def _rest_lift_rest(obj, T: int = 60):
    """obj (a box, mesh y up) upright on the ground for 20 frames, lifted 0.3 m and turned 90
    degrees about the vertical while held for 20, set down upright for 20: R (T, 3, 3), t (T, 3)."""
    yaw = np.concatenate([np.zeros(20), np.linspace(0, np.pi / 2, 20), np.full(T - 40, np.pi / 2)])
    R = rotation_about_y(yaw)
    lift = np.concatenate([np.zeros(20), 0.3 * np.sin(np.linspace(0, np.pi, 20)), np.zeros(T - 40)])
    t = np.zeros((T, 3))
    t[:, 1] = -obj.vertices[:, 1].min() + lift
    return R, t


def _angle_to_standing(obj, R: np.ndarray) -> np.ndarray:
    """Degrees (T,) from each frame's up direction to the nearest pose obj can be left in."""
    poses = metrics.stable_poses(*obj.solid)
    standing = poses.up[poses.standing()]
    return np.degrees(np.arccos(np.clip(R[:, 1, :] @ standing.T, -1.0, 1.0))).min(1)


def test_a_tilted_placement_is_turned_onto_the_targets_stable_pose(data):
    box = _box(data)
    R_s, t_s = _rest_lift_rest(box)
    stable = stable_rest_frames(box, R_s, t_s)
    assert stable[:20].all() and stable[40:].all() and not stable[22:38].any()
    Q = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(25.0))  # a correspondence tilted 25 degrees
    R0 = R_s @ Q.T
    t0 = t_s.copy()
    assert _angle_to_standing(box, R0)[stable].min() > 20.0  # as Q alone places it
    R, t, up = settle_on_stable_poses(R0, t0, np.zeros(3), R_s, t_s, box, box)
    # the known answer: the turn undoes the tilt exactly in the frames set down
    np.testing.assert_allclose(R[:20], R_s[:20], atol=1e-9)
    np.testing.assert_allclose(R[40:], R_s[40:], atol=1e-9)
    assert _angle_to_standing(box, R)[stable].max() < 1e-6
    np.testing.assert_allclose(up[stable], R[stable, 1, :], atol=1e-9)  # the pose the `stable` term keeps
    assert np.isnan(up[~stable]).all()
    # the turn is the smallest one: about a horizontal axis, the heading kept
    aa = matrix_to_axis_angle(R @ np.swapaxes(R0, -1, -2))
    assert np.abs(aa[:, 1]).max() < 1e-9
    # about the pivot (the mesh origin): the pivot does not move; at rest, nothing moves
    np.testing.assert_allclose(t[stable], t0[stable], atol=1e-9)
    assert np.abs(np.diff(t[:20], axis=0)).max() < 1e-12 and np.abs(np.diff(R[:20], axis=0)).max() < 1e-12
    # while carried, the turn runs smoothly from one set-down to the next (here the same turn)
    step = np.degrees(np.linalg.norm(matrix_to_axis_angle(R[1:] @ np.swapaxes(R[:-1], -1, -2)), axis=-1))
    src_step = np.degrees(np.linalg.norm(matrix_to_axis_angle(R_s[1:] @ np.swapaxes(R_s[:-1], -1, -2)), axis=-1))
    assert step.max() < src_step.max() + 1.0


def test_a_source_tipped_on_an_edge_is_not_set_down_and_nothing_is_turned(data):
    box = _box(data)
    R_s, t_s = _rest_lift_rest(box)
    tip = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(30.0))
    R_s = np.repeat(tip[None], len(R_s), 0)  # leaning 30 degrees on an edge, its lowest point on the ground
    t_s[:, 1] = -(R_s[0, 1, :] @ box.vertices.T).min()
    assert not stable_rest_frames(box, R_s, t_s).any()
    Q = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(25.0))
    R0 = R_s @ Q.T
    R, t, up = settle_on_stable_poses(R0, t_s, np.zeros(3), R_s, t_s, box, box)
    np.testing.assert_array_equal(R, R0)
    np.testing.assert_array_equal(t, t_s)
    assert np.isnan(up).all()


def _tilted(obj, degrees: float) -> CorrespondenceResult:
    """The identity correspondence of obj onto itself with its rigid rotation tilted."""
    n = len(obj.surface_points)
    Q = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(degrees))
    return CorrespondenceResult(np.arange(n), obj.surface_points, obj.surface_normals, np.ones(n), Q)


def test_a_pair_whose_correspondence_is_tilted_is_set_down_upright(data):
    """A correspondence whose rotation is 20 degrees off (as across categories) used to leave the
    target leaning where the source was set down (implausible_rest 1); the target now rests on
    a stable pose where the source does, and the optimisation keeps it there."""
    records, objects = data
    rec = next(r for r in records if r.object_category == "box" and r.split == "train"
               and stable_rest_frames(objects[r.object_id], r.obj_R, r.obj_t).sum() >= 20)
    src = objects[rec.object_id]
    res = retarget([RetargetItem(rec, src, src, _tilted(src, 20.0))], FAST)[0]
    m = res.record.quality.metrics
    stable = stable_rest_frames(src, rec.obj_R, rec.obj_t)
    assert _angle_to_standing(src, res.record.obj_R)[stable].max() < metrics.REST_ANGLE / 2
    assert m["implausible_rest"] == 0.0
    assert res.solution.losses["stable"] < 1e-3


def test_the_still_term_equals_its_reference_and_pins_an_untouched_object(data):
    """``still`` against numpy: the squared change of translation and of rotation (times the
    object's radius) between two running frames where the source rests untouched."""
    from pipeline.contacts import MeshQuery
    from pipeline.retarget.contacts import source_contacts
    from pipeline.retarget.optimise import _Batch, _Objective
    from pipeline.retarget.pairs import build_problem

    records, objects = data
    rec = next(r for r in records if r.object_category == "box")
    src = objects[rec.object_id]
    tgt = next(o for o in objects.values() if o.category == "box" and o.object_id != src.object_id)
    sq, tq = MeshQuery(*src.solid), MeshQuery(*tgt.solid)
    contacts = source_contacts(rec.joints, rec.obj_R, rec.obj_t, sq)
    corr = correspondence_for(None, None, src, tgt)
    problem, why = build_problem(RetargetItem(rec, src, tgt, corr), contacts, sq, tq, FAST)
    assert why is None
    untouched = problem.untouched
    assert untouched.sum() >= 10 and not untouched.all()
    assert not contacts.mask()[untouched].any()
    b = _Batch([problem], dtype=torch.float64)
    obj = _Objective(b, FAST)
    v = obj.adjuster.parameters(1, b.T)
    v["r6"], v["t"] = b.r6_0.clone(), b.t0.clone()
    assert float(obj.terms(v)["still"][0]) < 1e-8  # the placement is at rest there (to micrometres)
    rng = np.random.default_rng(0)
    T = rec.num_frames
    v["t"] = b.t0 + torch.as_tensor(rng.normal(scale=0.01, size=(1, b.T, 3)))
    v["r6"] = b.r6_0 + torch.as_tensor(rng.normal(scale=0.01, size=(1, b.T, 6)))
    got = float(obj.terms(v)["still"][0])
    R, t = (x.detach().numpy()[0, :T] for x in obj.pose(v)[:2])
    radius = np.linalg.norm(problem.object_points - (problem.object_points.min(0) + problem.object_points.max(0)) / 2,
                            axis=1).max()
    pair = untouched[1:] & untouched[:-1]
    moved = ((t[1:] - t[:-1]) ** 2).sum(-1) + ((R[1:] - R[:-1]) ** 2).sum((-1, -2)) * radius ** 2
    assert got == pytest.approx(moved[pair].sum() / T, rel=1e-6)
    assert got > 0
    # and the optimised target does not move while nothing touches it
    res = retarget([RetargetItem(rec, src, tgt, corr)], FAST)[0]
    idx = np.flatnonzero(pair)
    assert np.abs(res.record.obj_t[idx + 1] - res.record.obj_t[idx]).max() < 1e-3


def test_across_categories_an_upright_source_is_set_down_upright(data):
    """Which stable pose a target is set down in: within a category the one the correspondence's
    rotation carries the source's to; across categories, upright where the source stands upright
    (the rigid fit of a chair to a stool can be 80 degrees off and would turn the stool over)."""
    from pipeline.retarget.pairs import expected_rest_up
    from pipeline.retarget.placement import UP, rest_pose_choice, upright_pose

    records, objects = data
    stool = next(o for o in objects.values() if o.category == "stool")
    poses = metrics.stable_poses(*stool.solid)
    standing = poses.up[poses.standing()]
    k_up = upright_pose(standing)
    assert k_up is not None and standing[k_up] @ UP > np.cos(np.radians(metrics.REST_ANGLE))
    k_down = int(np.argmax(standing @ -UP))
    assert k_down != k_up  # a stool also stands on its seat
    carried = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(150.0)) @ UP  # Q turned it nearly over
    assert rest_pose_choice(UP, carried, standing, across_categories=False) == k_down
    assert rest_pose_choice(UP, carried, standing, across_categories=True) == k_up
    lying = rotation_about_axis(np.array([0.0, 0.0, 1.0]), np.radians(90.0)) @ UP  # a source on its side
    assert rest_pose_choice(lying, carried, standing, across_categories=True) == k_down
    # the gate's expected pose is the placement's
    rec = next(r for r in records if r.object_category == "chair"
               and stable_rest_frames(objects[r.object_id], r.obj_R, r.obj_t).any())
    chair = objects[rec.object_id]
    n = len(chair.surface_points)
    Q = rotation_about_axis(np.array([1.0, 0.0, 0.0]), np.radians(150.0))
    corr = CorrespondenceResult(np.arange(n) % len(stool.surface_points), chair.surface_points, chair.surface_normals,
                                np.ones(n), Q)
    want = expected_rest_up(RetargetItem(rec, chair, stool, corr))
    stable = stable_rest_frames(chair, rec.obj_R, rec.obj_t)
    np.testing.assert_allclose(want[stable], np.broadcast_to(standing[k_up], want[stable].shape))
    R, _, up = settle_on_stable_poses(rec.obj_R @ Q.T, rec.obj_t, np.zeros(3), rec.obj_R, rec.obj_t, chair, stool)
    np.testing.assert_allclose(up[stable], want[stable])
    assert (R[stable, 1, :] @ standing[k_up] > 1 - 1e-9).all()
