"""benchmarks/object_pose.py: the object's pose in the body's frame, the rotation angle and the
symmetric surface distance (ADD-S), against known answers and a brute-force nearest point."""

import sys

import numpy as np
import pytest

from conftest import ROOT
from pipeline.rotation import rotation_about_y
from pipeline.skeleton import JOINT_INDEX

sys.path.insert(0, str(ROOT / "benchmarks"))
from object_pose import body_frame_pose, rotation_angle, symmetric_surface_distance  # noqa: E402


def _body_facing_z(rng, frames=3):
    """(T, 52, 3) joints whose root is at the origin's column (x = z = 0) and whose left hip and
    shoulder lie on +x, so that the body faces +z."""
    J = rng.normal(scale=0.3, size=(frames, 52, 3))
    J[:, 0] = [0.0, 0.9, 0.0]
    for side, x in (("left", 0.1), ("right", -0.1)):
        J[:, JOINT_INDEX[f"{side}_hip"]] = [x, 0.85, 0.0]
        J[:, JOINT_INDEX[f"{side}_shoulder"]] = [1.5 * x, 1.4, 0.0]
    return J


def test_the_pose_is_measured_in_the_bodys_own_frame():
    rng = np.random.default_rng(0)
    J = _body_facing_z(rng)
    c, s_ = np.cos(0.4), np.sin(0.4)
    tilt = np.array([[1.0, 0.0, 0.0], [0.0, c, -s_], [0.0, s_, c]])  # about x: does not commute with a turn about y
    R_obj = np.repeat((rotation_about_y(0.3) @ tilt)[None], 3, 0)
    t_obj = np.tile([0.2, 0.4, 1.0], (3, 1))  # 1 m in front of the body, 0.2 m to its left
    R, t = body_frame_pose(J, R_obj, t_obj)
    np.testing.assert_allclose(t, [0.2, 0.4, 1.0], atol=1e-12)
    np.testing.assert_allclose(R, R_obj[0], atol=1e-12)
    # the whole scene turned 100 degrees and moved: the same pose in the body's frame
    turn, shift = rotation_about_y(np.radians(100.0)), np.array([2.0, 0.0, -3.0])
    R2, t2 = body_frame_pose(J @ turn.T + shift, turn @ R_obj, t_obj @ turn.T + shift)
    np.testing.assert_allclose(t2, t, atol=1e-9)
    np.testing.assert_allclose(R2, R, atol=1e-9)
    # another frame: that frame's body and object (the body stepped 1 m along +z, the object not)
    J[2] += [0.0, 0.0, 1.0]
    R3, t3 = body_frame_pose(J, R_obj, t_obj, frame=2)
    np.testing.assert_allclose(t3, [0.2, 0.4, 0.0], atol=1e-12)


def test_the_rotation_angle_is_the_turn_between_them():
    assert rotation_angle(np.eye(3), rotation_about_y(np.radians(30.0))) == pytest.approx(30.0)
    assert rotation_angle(rotation_about_y(np.radians(170.0)), rotation_about_y(np.radians(-170.0))) == pytest.approx(20.0)
    assert rotation_angle(np.eye(3), rotation_about_y(np.pi)) == pytest.approx(180.0)


def test_adds_is_the_mean_nearest_distance_and_blind_to_a_shapes_symmetry():
    rng = np.random.default_rng(1)
    box = rng.uniform(-1, 1, size=(400, 3)) * [0.3, 0.2, 0.1]
    box = np.concatenate([box, box * [-1, 1, -1]])  # symmetric under a half turn about y
    identity, half = (np.eye(3), np.zeros(3)), (rotation_about_y(np.pi), np.zeros(3))
    assert rotation_angle(identity[0], half[0]) == pytest.approx(180.0)
    assert symmetric_surface_distance(box, identity, box, half) == pytest.approx(0.0, abs=1e-12)
    chair = box + [0.0, 0.0, 0.5] * (box[:, [2]] > 0)  # its back on one side only: no half-turn symmetry
    assert symmetric_surface_distance(chair, identity, chair, half) > 0.1
    # against a brute-force nearest point, with another shape and a moved pose
    other = rng.normal(size=(300, 3)) * 0.2
    pose = (rotation_about_y(0.7), np.array([0.1, 0.0, -0.4]))
    a = box @ pose[0].T + pose[1]
    brute = np.sqrt(((a[:, None] - other[None]) ** 2).sum(-1)).min(1).mean()
    assert symmetric_surface_distance(box, pose, other, identity) == pytest.approx(brute, rel=1e-12)


def test_bad_shapes_name_the_field():
    J = _body_facing_z(np.random.default_rng(2))
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 52, 3\)"):
        body_frame_pose(J[:, :51], np.repeat(np.eye(3)[None], 3, 0), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="obj_R, obj_t"):
        body_frame_pose(J, np.repeat(np.eye(3)[None], 2, 0), np.zeros((3, 3)))
    with pytest.raises(ValueError, match="frame: 3 outside the 3 frames"):
        body_frame_pose(J, np.repeat(np.eye(3)[None], 3, 0), np.zeros((3, 3)), frame=3)


def test_compare_reads_a_samples_dataset_against_its_references(tiny_dataset, tmp_path, monkeypatch, capsys):
    """Samples written as `sample --test-set` writes them: one an exact copy of its reference, one
    its reference with the object turned a quarter about the vertical and moved 0.3 m sideways; the
    chance level between the two references; and the table of the command line."""
    import dataclasses
    import json
    import time

    import object_pose
    from light_model.generate import _write_samples
    from pipeline.records import objects_from_table, records_from_table
    from pipeline.shards.dataset import Dataset

    ds = Dataset.open(tiny_dataset)
    rows = records_from_table(ds.read("sequences"))
    a, b = [r for r in rows if r.object_category == rows[0].object_category][:2]
    turn, shift = rotation_about_y(np.pi / 2), np.array([0.3, 0.0, 0.0])

    def sample(r, R, t):
        gen = json.dumps({"reference": r.sequence_id, "repeat": 0})
        return dataclasses.replace(r, sequence_id=f"{r.sequence_id}-sample", obj_R=R, obj_t=t,
                                   provenance=dataclasses.replace(r.provenance, kind="generated", generation=gen))

    samples = [sample(a, a.obj_R, a.obj_t), sample(b, turn @ b.obj_R, b.obj_t + shift)]
    objects = {o.object_id: o for o in objects_from_table(ds.read("objects"))}
    used = sorted({a.object_id, b.object_id})
    _write_samples(str(tmp_path / "s"), samples, [objects[o] for o in used], [], "0" * 64, None, lambda m: None, 0,
                   time.perf_counter())
    by, chance = object_pose.compare([str(tmp_path / "s")], str(tiny_dataset))
    (same, moved), = by.values()
    np.testing.assert_allclose(same, [0.0, 0.0, 0.0], atol=1e-4)
    assert moved[0] == pytest.approx(90.0, abs=0.01) and moved[1] == pytest.approx(0.3, abs=1e-4) and moved[2] > 0.05
    (pair,) = chance.values()
    assert len(pair) == 2 and pair[0][1] > 0 and pair[0][1] == pytest.approx(pair[1][1], abs=1e-9)  # a-b, b-a
    monkeypatch.setattr(sys, "argv", ["object_pose.py", "--reference", str(tiny_dataset), "--samples", str(tmp_path / "s")])
    object_pose.main()
    table = capsys.readouterr().out.splitlines()
    assert table[0].startswith("| category | rows | rotation within 45 deg") and table[-1].startswith("| all | 2 | 0.50 |")
