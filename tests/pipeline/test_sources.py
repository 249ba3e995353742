"""Each reader on small files written here, in each format."""

import pickle

import numpy as np
import pytest
import trimesh

from pipeline.rotation import Z_UP_TO_Y_UP, matrix_to_quat, rotation_about_y
from pipeline.sources.interact import read_interact_sequence, sequence_dirs
from pipeline.sources.joints_npz import read_joints_npz
from pipeline.sources.meshes import MeshError, clean_mesh, list_mesh_folder, read_mesh
from pipeline.sources.omomo import load_records, read_omomo_record
from pipeline.sources.record import RawSequence, resample
from pipeline.sources.smplh import SmplhUnavailable


def motion(T, fps=30.0):
    """A sequence whose joints move linearly: easy to check resampling against."""
    t = np.arange(T)[:, None, None] / fps
    base = np.random.default_rng(0).normal(size=(1, 52, 3)) * 0.2 + [0, 1, 0]
    joints = base + t * np.array([0.5, 0.0, 0.2])
    R = rotation_about_y(np.linspace(0, 1.0, T))
    trans = np.stack([np.linspace(0, 1, T), np.full(T, 0.1), np.zeros(T)], 1)
    return joints, R, trans


def test_resample_linear_motion_is_exact():
    joints, R, trans = motion(61, fps=60.0)
    raw = RawSequence("x", "d", joints, R, trans, fps=60.0, object_name="o")
    out = resample(raw, 30.0)
    assert out.fps == 30.0 and len(out.joints) == 31
    assert np.allclose(out.joints, joints[::2]) and np.allclose(out.obj_R, R[::2], atol=1e-9)
    raw25 = RawSequence("x", "d", *motion(26, fps=25.0), fps=25.0, object_name="o")
    out25 = resample(raw25, 30.0)
    assert len(out25.joints) == 31  # 1 s
    j, _, _ = motion(31, fps=30.0)
    assert np.allclose(out25.joints, j, atol=1e-9)


def write_npz(path, mesh_rel, up="y", fps=30.0, T=40, **extra):
    joints, R, trans = motion(T, fps)
    data = dict(joints=joints, obj_rot=R, obj_trans=trans, fps=fps, up_axis=up, object=mesh_rel,
                texts=np.array(["a person does something"]))
    data.update(extra)
    np.savez(path, **data)
    return joints, R, trans


def test_joints_npz_reader_converts_z_up_and_rate(tmp_path):
    (tmp_path / "meshes" / "box").mkdir(parents=True)
    trimesh.creation.box(extents=[0.3, 0.3, 0.3]).export(tmp_path / "meshes" / "box" / "b.obj")
    joints, R, trans = write_npz(tmp_path / "s.npz", "meshes/box/b.obj", up="z", fps=60.0, T=61)
    s = read_joints_npz(tmp_path / "s.npz")
    assert s.fps == 30.0 and len(s.joints) == 31
    assert np.allclose(s.joints, joints[::2] @ Z_UP_TO_Y_UP.T)
    assert np.allclose(s.obj_R, Z_UP_TO_Y_UP @ R[::2], atol=1e-9)
    assert s.mesh.category == "box" and s.mesh.path.endswith("b.obj") and s.texts == ("a person does something",)
    # quaternions instead of matrices
    j2, R2, t2 = motion(40)
    np.savez(tmp_path / "q.npz", joints=j2, obj_quat=matrix_to_quat(R2), obj_trans=t2, fps=30, up_axis="y",
             object="meshes/box/b.obj", object_category="crate")
    q = read_joints_npz(tmp_path / "q.npz")
    assert np.allclose(q.obj_R, R2, atol=1e-9) and q.mesh.category == "crate"


@pytest.mark.parametrize("change, message", [
    (dict(joints=np.zeros((40, 24, 3))), r"joints: expected shape \(T, 52, 3\)"),
    (dict(up_axis="x"), "up_axis"),
    (dict(obj_trans=np.full((40, 3), np.nan)), "obj_trans: NaN or inf in 40 of 40 frames"),
    (dict(obj_rot=np.ones((40, 3, 3))), "obj_rot: not rotation matrices"),
])
def test_joints_npz_bad_files_name_the_field(tmp_path, change, message):
    write_npz(tmp_path / "bad.npz", "m.obj", **change)
    with pytest.raises(ValueError, match=message):
        read_joints_npz(tmp_path / "bad.npz")


def test_joints_npz_missing_key(tmp_path):
    np.savez(tmp_path / "m.npz", joints=np.zeros((5, 52, 3)))
    with pytest.raises(ValueError, match="missing key 'obj_trans'"):
        read_joints_npz(tmp_path / "m.npz")


def make_interact(root, with_joints=True):
    seq = root / "sequences_canonical" / "sub1_box_001"
    seq.mkdir(parents=True)
    (root / "objects" / "box_01").mkdir(parents=True)
    trimesh.creation.box(extents=[0.3, 0.2, 0.3]).export(root / "objects" / "box_01" / "box_01.obj")
    joints, R, trans = motion(45)
    np.savez(seq / "human.npz", poses=np.zeros((45, 156)), betas=np.zeros(16), trans=np.zeros((45, 3)), gender="male")
    from pipeline.rotation import matrix_to_axis_angle

    np.savez(seq / "object.npz", angles=matrix_to_axis_angle(R), trans=trans, name="box_01")
    (seq / "text.txt").write_text("a person lifts a box\nsomeone raises the box\n")
    if with_joints:
        np.save(seq / "joints.npy", joints)
    return seq, joints, R


def test_interact_reader_with_precomputed_joints(tmp_path):
    seq, joints, R = make_interact(tmp_path)
    assert sequence_dirs(tmp_path) == [seq]
    s = read_interact_sequence(seq)
    assert np.allclose(s.joints, joints) and np.allclose(s.obj_R, R, atol=1e-9)
    assert s.texts == ("a person lifts a box", "someone raises the box")
    assert s.mesh.category == "box" and s.gender == "male" and len(s.betas) == 16


def test_interact_without_joints_or_smplh_says_what_is_missing(tmp_path):
    seq, _, _ = make_interact(tmp_path, with_joints=False)
    with pytest.raises(SmplhUnavailable, match="no precomputed joints.*smplh_dir"):
        read_interact_sequence(seq)
    with pytest.raises(SmplhUnavailable, match="smplx|not found"):
        read_interact_sequence(seq, smplh_dir=tmp_path / "no_models")


def test_omomo_pickle_reader(tmp_path):
    (tmp_path / "meshes").mkdir()
    trimesh.creation.cylinder(radius=0.2, height=0.5).export(tmp_path / "meshes" / "largebox_cleaned_simplified.obj")
    joints, R, trans = motion(35)
    rec = {"seq_name": "sub2_largebox_004", "betas": np.zeros((1, 16)), "gender": "female",
           "trans": np.zeros((35, 3)), "root_orient": np.zeros((35, 3)), "pose_body": np.zeros((35, 63)),
           "obj_trans": trans[:, :, None], "obj_rot": R, "obj_scale": np.full(35, 0.9), "joints": joints}
    with open(tmp_path / "train.p", "wb") as fh:
        pickle.dump({0: rec}, fh)
    recs = load_records(tmp_path / "train.p")
    s = read_omomo_record(recs[0], tmp_path / "meshes")
    assert np.allclose(s.joints, joints @ Z_UP_TO_Y_UP.T)  # z-up on disk
    assert s.mesh.scale == pytest.approx(0.9) and s.mesh.category == "largebox"
    del rec["joints"]
    with pytest.raises(SmplhUnavailable, match="no 'joints'"):
        read_omomo_record(rec, tmp_path / "meshes")


def test_mesh_folder_categories_and_formats(tmp_path):
    for cat, ext in (("box", "obj"), ("box", "ply"), ("bottle", "stl"), ("bottle", "off"), ("mug", "glb")):
        (tmp_path / cat).mkdir(exist_ok=True)
        trimesh.creation.icosphere(subdivisions=2, radius=0.1).export(tmp_path / cat / f"m_{ext}.{ext}")
    entries = list_mesh_folder(tmp_path)
    assert sorted((e.category, e.path.suffix) for e in entries) == sorted(
        [("box", ".obj"), ("box", ".ply"), ("bottle", ".stl"), ("bottle", ".off"), ("mug", ".glb")])
    for e in entries:
        m = read_mesh(e.path)
        assert len(m.faces) == 320
    (tmp_path / "map.json").write_text('{"m_obj": "crate"}')
    cats = {e.name: e.category for e in list_mesh_folder(tmp_path, tmp_path / "map.json")}
    assert cats["m_obj"] == "crate" and cats["m_ply"] == "box"


def test_bad_meshes_are_repaired_or_refused_with_a_reason():
    box = trimesh.creation.box(extents=[0.3, 0.3, 0.3])
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.2)
    r = clean_mesh(ball.vertices, ball.faces[1:])  # one triangle missing: a small hole, safely closed
    assert "closed holes" in r.repairs and trimesh.Trimesh(r.vertices, r.faces).is_watertight
    degenerate = np.concatenate([box.faces, [[0, 0, 1]], box.faces[:1]])
    r = clean_mesh(box.vertices, degenerate)
    assert any("degenerate" in x for x in r.repairs)
    debris = trimesh.util.concatenate([box, trimesh.creation.icosphere(radius=0.005).apply_translation([1, 0, 0])])
    r = clean_mesh(debris.vertices, debris.faces)
    assert any("debris" in x for x in r.repairs)
    two = trimesh.util.concatenate([box, trimesh.creation.box(extents=[0.3, 0.3, 0.3]).apply_translation([0.2, 0, 0])])
    r = clean_mesh(two.vertices, two.faces)
    assert any("united 2" in x for x in r.repairs) and trimesh.Trimesh(r.vertices, r.faces).body_count == 1
    with pytest.raises(MeshError, match="empty"):
        clean_mesh(np.zeros((0, 3)), np.zeros((0, 3), int))
    with pytest.raises(MeshError, match="non-finite"):
        clean_mesh(np.full((8, 3), np.nan), box.faces)
    with pytest.raises(MeshError, match="implausible size"):
        clean_mesh(box.vertices * 1000, box.faces)  # millimetres read as metres
    assert clean_mesh(box.vertices * 1000, box.faces, scale=0.001).vertices.max() == pytest.approx(0.15)
    # two sides of a box: no exact repair closes it; it is kept as a closed wall around the sheets
    r = clean_mesh(box.vertices, box.faces[:4])
    assert r.solid is not None and any("open shell" in x for x in r.repairs)
    plate = trimesh.creation.box(extents=[0.3, 0.3, 0.001])  # closed, but no volume to speak of
    with pytest.raises(MeshError, match="no usable volume: a flat sheet"):
        clean_mesh(plate.vertices, plate.faces)


def test_library_up_axis_turns_meshes_y_up(tmp_path):
    from pipeline.rotation import Z_UP_TO_Y_UP
    from pipeline.sources.meshes import read_mesh, turn_y_up
    from pipeline.synthetic.shapes import generate_instance

    chair, _ = generate_instance("chair", 0, 0)
    y_up = clean_mesh(chair.vertices, chair.faces)
    path = tmp_path / "chair_zup.ply"  # the same chair as a z-up library stores it
    trimesh.Trimesh(chair.vertices @ Z_UP_TO_Y_UP, chair.faces).export(path)
    def rows(v):  # the vertex set, in a fixed order (a file may store vertices in another)
        v = np.round(np.asarray(v), 5)
        return v[np.lexsort(v.T)]

    m = read_mesh(path, up_axis="z")
    assert np.abs(rows(m.vertices) - rows(y_up.vertices)).max() < 1e-4 and "turned z-up to y-up" in m.repairs[-1]
    assert np.abs(rows(read_mesh(path).vertices) - rows(chair.vertices @ Z_UP_TO_Y_UP)).max() < 1e-4  # y: as stored
    # auto turns a mesh only when it rests stably with +z up and not with +y up
    from pipeline.metrics import REST_ANGLE, stable_poses

    for c in (generate_instance("chair", i, 0)[0] for i in range(3)):
        z_lib = clean_mesh(c.vertices @ Z_UP_TO_Y_UP, c.faces)
        _, angle = stable_poses(z_lib.vertices, z_lib.faces).nearest(np.eye(3)[[1, 2]])
        turned = turn_y_up(z_lib, "auto") is not z_lib
        assert turned == (angle[1] <= REST_ANGLE < angle[0])
    assert turn_y_up(y_up, "auto") is y_up  # a y-up chair stays
    with pytest.raises(ValueError, match="up_axis"):
        turn_y_up(y_up, "x")
