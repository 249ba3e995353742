"""Up axes as data: "y", "z" or "auto" (found from the motion) for every sequence reader."""

import numpy as np
import pytest
import trimesh
from made_up_smplh import walk

from pipeline.rotation import Z_UP_TO_Y_UP, matrix_to_axis_angle, rotation_about_axis, rotation_about_y
from pipeline.skeleton import JOINT_INDEX
from pipeline.sources.interact import read_interact_sequence
from pipeline.sources.joints_npz import read_joints_npz
from pipeline.sources.omomo import read_omomo_record
from pipeline.sources.record import RawSequence, canonicalise, detect_up_axis

# y-up and z-up copies of one motion: the z-up copy is the y-up one rotated by Z_UP_TO_Y_UP's inverse.
Y_TO_Z = Z_UP_TO_Y_UP.T


def posed_sequence(T=40, lean=15.0):
    """(joints (T, 52, 3), obj_R (T, 3, 3), obj_t (T, 3)) of a walking figure carrying a tilted box, y up."""
    J = walk(T, lean_degrees=lean)
    R = rotation_about_y(np.linspace(0, 1.0, T)) @ rotation_about_axis(np.array([1.0, 0, 0]), np.array(0.4))
    t = J[:, JOINT_INDEX["left_wrist"]] * 0.5 + J[:, JOINT_INDEX["right_wrist"]] * 0.5 + [0, 0, 0.2]
    return J, R, t


def box_mesh(root):
    (root / "meshes" / "box").mkdir(parents=True, exist_ok=True)
    trimesh.creation.box(extents=[0.3, 0.3, 0.3]).export(root / "meshes" / "box" / "b.obj")
    return "meshes/box/b.obj"


def test_auto_up_axis_gives_one_canonical_sequence_from_y_and_z_up_copies(tmp_path):
    mesh = box_mesh(tmp_path)
    J, R, t = posed_sequence()
    np.savez(tmp_path / "y.npz", joints=J, obj_rot=R, obj_trans=t, fps=30, up_axis="y", object=mesh)
    np.savez(tmp_path / "z.npz", joints=J @ Y_TO_Z.T, obj_rot=Y_TO_Z @ R, obj_trans=t @ Y_TO_Z.T, fps=30,
             up_axis="z", object=mesh)
    assert detect_up_axis(J) == "y" and detect_up_axis(J @ Y_TO_Z.T) == "z"
    for name in ("y.npz", "z.npz"):
        for up in ("auto", None):  # the recipe's setting, or the file's own entry
            s = read_joints_npz(tmp_path / name, up_axis=up)
            assert np.allclose(s.joints, J) and np.allclose(s.obj_R, R) and np.allclose(s.obj_t, t), (name, up)
    # "auto" as the file's own entry; and a recipe setting overrides the file's (a wrong one here)
    np.savez(tmp_path / "a.npz", joints=J @ Y_TO_Z.T, obj_rot=Y_TO_Z @ R, obj_trans=t @ Y_TO_Z.T, fps=30,
             up_axis="auto", object=mesh)
    assert np.allclose(read_joints_npz(tmp_path / "a.npz").joints, J)
    kept = read_joints_npz(tmp_path / "z.npz", up_axis="y")
    assert np.allclose(kept.joints, J @ Y_TO_Z.T)
    # with the recipe's setting, the file need not say
    np.savez(tmp_path / "n.npz", joints=J, obj_rot=R, obj_trans=t, fps=30, object=mesh)
    assert np.allclose(read_joints_npz(tmp_path / "n.npz", up_axis="auto").joints, J)
    with pytest.raises(ValueError, match="n.npz: missing key 'up_axis'"):
        read_joints_npz(tmp_path / "n.npz")
    # the same through canonicalise, at another frame rate
    raw = RawSequence("x", "d", J @ Y_TO_Z.T, Y_TO_Z @ R, t @ Y_TO_Z.T, fps=60.0, object_name="o")
    out = canonicalise(raw, "auto")
    assert np.allclose(out.joints, J[::2]) and np.allclose(out.obj_R, R[::2], atol=1e-9)


@pytest.mark.parametrize("how, turn", [
    ("lying on its side", rotation_about_axis(np.array([0.0, 0, 1]), np.array(np.pi / 2))),
    ("upside down", rotation_about_axis(np.array([1.0, 0, 0]), np.array(np.pi))),
    ("lying face down, z-up data", Y_TO_Z @ rotation_about_axis(np.array([1.0, 0, 0]), np.array(np.pi / 2))),
    ("leaning 55 degrees sideways", rotation_about_axis(np.array([0.0, 0, 1]), np.radians(55.0))),
    ("halfway between y and z", rotation_about_axis(np.array([1.0, 0, 0]), np.radians(45.0))),
])
def test_auto_up_axis_refuses_a_body_with_no_clear_up(tmp_path, how, turn):
    mesh = box_mesh(tmp_path)
    J, R, t = posed_sequence(lean=0.0)
    np.savez(tmp_path / "odd.npz", joints=J @ turn.T, obj_rot=turn @ R, obj_trans=t @ turn.T, fps=30,
             up_axis="auto", object=mesh)
    with pytest.raises(ValueError, match=r"odd.npz: up_axis: auto found no clear up axis.*give sources\[i\].up_axis"):
        read_joints_npz(tmp_path / "odd.npz")
    assert read_joints_npz(tmp_path / "odd.npz", up_axis="y").joints.shape == (40, 52, 3)  # a given axis is taken


def test_auto_up_axis_takes_a_leaning_body_and_refuses_a_tumbling_one():
    assert detect_up_axis(walk(30, lean_degrees=35.0)) == "y"
    J = walk(60)
    spin = rotation_about_axis(np.array([1.0, 0, 0]), np.linspace(0, 2 * np.pi, 60))  # a full somersault
    with pytest.raises(ValueError, match="consistency"):
        detect_up_axis(np.einsum("tij,tkj->tki", spin, J))
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 52, 3\)"):
        detect_up_axis(np.zeros((5, 22, 3)))
    with pytest.raises(ValueError, match="up_axis: must be one of"):
        canonicalise(RawSequence("x", "d", J, np.repeat(np.eye(3)[None], 60, 0), np.zeros((60, 3)), object_name="o"), "x")


def write_interact_seq(root, name, J, R, t, folder="sequences_canonical"):
    seq = root / folder / name
    seq.mkdir(parents=True)
    if not (root / "objects" / "box_01").is_dir():
        (root / "objects" / "box_01").mkdir(parents=True)
        trimesh.creation.box(extents=[0.3, 0.2, 0.3]).export(root / "objects" / "box_01" / "box_01.obj")
    T = len(J)
    np.savez(seq / "human.npz", poses=np.zeros((T, 156)), betas=np.zeros(10), trans=np.zeros((T, 3)), gender="male")
    np.savez(seq / "object.npz", angles=matrix_to_axis_angle(R), trans=t, name="box_01")
    np.save(seq / "joints.npy", J)
    return seq


def test_interact_and_omomo_readers_take_the_up_axis(tmp_path):
    J, R, t = posed_sequence()
    Jz, Rz, tz = J @ Y_TO_Z.T, Y_TO_Z @ R, t @ Y_TO_Z.T
    yup = write_interact_seq(tmp_path / "y", "sub1_box_001", J, R, t)
    zup = write_interact_seq(tmp_path / "z", "sub1_box_001", Jz, Rz, tz, folder="sequences")
    for seq, up in ((yup, "y"), (yup, "auto"), (zup, "z"), (zup, "auto")):
        s = read_interact_sequence(seq, up_axis=up)
        assert np.allclose(s.joints, J) and np.allclose(s.obj_R, R, atol=1e-9) and np.allclose(s.obj_t, t), (seq, up)
    assert np.allclose(read_interact_sequence(zup).joints, Jz)  # the default is y: taken as it is
    upside_down = write_interact_seq(tmp_path / "y", "sub1_box_002", J @ Y_TO_Z.T @ Y_TO_Z.T, R, t)
    with pytest.raises(ValueError, match="sub1_box_002: up_axis: auto found no clear up axis"):
        read_interact_sequence(upside_down, up_axis="auto")
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=[0.3, 0.3, 0.3]).export(tmp_path / "meshes" / "largebox_cleaned_simplified.obj")
    rec = {"seq_name": "sub2_largebox_004", "trans": np.zeros((40, 3)), "obj_trans": tz[:, :, None], "obj_rot": Rz,
           "joints": Jz}
    for up in ("z", "auto"):
        s = read_omomo_record(rec, tmp_path / "meshes", up_axis=up)
        assert np.allclose(s.joints, J) and np.allclose(s.obj_R, R, atol=1e-9) and np.allclose(s.obj_t, t)
    with pytest.raises(ValueError, match="sub2_largebox_004: up_axis: auto found no clear up axis"):
        read_omomo_record(dict(rec, joints=J @ Y_TO_Z.T @ Y_TO_Z.T), tmp_path / "meshes", up_axis="auto")


def test_omomo_obj_scale_must_be_one_number(tmp_path):
    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=[0.3, 0.3, 0.3]).export(tmp_path / "meshes" / "largebox.obj")
    J, R, t = posed_sequence()
    rec = {"seq_name": "sub2_largebox_004", "trans": np.zeros((40, 3)), "obj_trans": (t @ Y_TO_Z.T)[:, :, None],
           "obj_rot": Y_TO_Z @ R, "joints": J @ Y_TO_Z.T, "obj_scale": np.linspace(0.8, 1.2, 40)}
    with pytest.raises(ValueError, match="sub2_largebox_004: obj_scale: varies over the sequence"):
        read_omomo_record(rec, tmp_path / "meshes")
    with pytest.raises(ValueError, match="obj_scale: must be positive"):
        read_omomo_record(dict(rec, obj_scale=np.zeros(40)), tmp_path / "meshes")
    assert read_omomo_record(dict(rec, obj_scale=np.full(40, 0.8)), tmp_path / "meshes").mesh.scale == pytest.approx(0.8)
