"""Real captured-data layouts end to end: an InterAct folder and an OMOMO pickle, written here with
small made-up contents, through :func:`pipeline.ingest.ingest` and read back from the dataset.
Joints and the object's pose must come out in the canonical y-up world: the object's world vertices
R v + t from the shards match the fixture's world vertices (converted to y-up)."""

import pickle

import numpy as np
import trimesh
from made_up_smplh import NUM_BETAS, descendants, walk, write_smplh_model
from scipy.spatial.transform import Rotation

from pipeline.ingest import ingest
from pipeline.records import objects_from_table, sequence_arrays
from pipeline.rotation import Z_UP_TO_Y_UP
from pipeline.shards.dataset import Dataset
from pipeline.skeleton import JOINT_INDEX
from pipeline.synthetic.shapes import CATEGORIES
from schemas.recipe import Recipe

import smplx  # noqa: E402,F401  one sequence of each source has its joints from SMPL-H (a dev dependency)

Y_TO_Z = Z_UP_TO_Y_UP.T
T = 36


def asymmetric_box() -> trimesh.Trimesh:
    """A box off its mesh origin: no rotation but the identity maps its vertex set onto itself."""
    return trimesh.creation.box(extents=[0.4, 0.3, 0.2]).apply_translation([0.05, 0.02, -0.03])


def recipe(tmp_path, source: dict) -> Recipe:
    raw = {"name": "real", "output": "out", "sources": [source], "split": {"by": "sequence", "test_fraction": 0.0},
           "shards": {"target_bytes": 1 << 20, "row_group_rows": 4}}
    return Recipe.from_dict(raw, tmp_path, CATEGORIES)


def read_back(location) -> tuple[dict, dict]:
    """Rows by their first caption (joints (T, 52, 3), obj_R, obj_t, object_id) and objects by id."""
    ds = Dataset.open(location)
    table = ds.read("sequences")
    rows = sequence_arrays(table)
    for row, texts, oid in zip(rows, table.column("texts").to_pylist(), table.column("object_id").to_pylist(), strict=True):
        row["text"], row["object_id"] = texts[0], oid
    return {r["text"]: r for r in rows}, {o.object_id: o for o in objects_from_table(ds.read("objects"))}


def assert_same_points(a: np.ndarray, b: np.ndarray, atol: float = 1e-4):
    """(T, P, 3) and (T, Q, 3): the same point set in every frame (order free)."""
    d = np.linalg.norm(a[:, :, None] - b[:, None], axis=-1)
    assert d.min(2).max() < atol and d.min(1).max() < atol, (d.min(2).max(), d.min(1).max())


def world(vertices, R, t) -> np.ndarray:
    """(V, 3) mesh-frame vertices, R (T, 3, 3), t (T, 3) -> (T, V, 3) world = R v + t."""
    return np.einsum("tij,vj->tvi", R, vertices) + t[:, None]


def carried_box_pose(J, spin=1.2):
    """Object rotation (T, 3, 3) as axis-angle (T, 3) and translation (T, 3) in front of the hands (y up)."""
    T_ = len(J)
    rotvec = np.stack([np.linspace(0.2, 0.5, T_), np.linspace(0, spin, T_), np.full(T_, -0.3)], 1)
    t = 0.5 * (J[:, JOINT_INDEX["left_wrist"]] + J[:, JOINT_INDEX["right_wrist"]]) + [0, -0.1, 0.35]
    return rotvec, t


def smplh_pose(T_, yaw0=0.0):
    """poses (T, 156) with a yaw turning global orient and a bent left elbow; trans (T, 3); y up."""
    poses = np.zeros((T_, 156))
    poses[:, 1] = np.linspace(yaw0, yaw0 + 0.8, T_)
    poses[:, 3 * JOINT_INDEX["left_elbow"] + 2] = 0.6
    trans = np.stack([np.linspace(0, 0.3, T_), np.zeros(T_), np.linspace(0, 1.0, T_)], 1)
    return poses, trans


def expected_smplh(arrays, poses, trans, betas):
    """Forward kinematics of the made-up model for :func:`smplh_pose`-like poses (a global orient
    and one elbow angle), written out here independently of smplx: (T, 52, 3)."""

    rest = arrays["J_regressor"] @ (arrays["v_template"] + arrays["shapedirs"] @ betas[:NUM_BETAS])
    e = JOINT_INDEX["left_elbow"]
    out = []
    for p, tr in zip(poses, trans, strict=True):
        local = rest.copy()
        Re = Rotation.from_rotvec(p[3 * e:3 * e + 3]).as_matrix()
        for k in descendants(e):
            local[k] = rest[e] + Re @ (rest[k] - rest[e])
        R0 = Rotation.from_rotvec(p[:3]).as_matrix()
        out.append((local - rest[0]) @ R0.T + rest[0] + tr)
    return np.array(out)


def write_interact(root, up="y", smplh_dir=None, model=None):
    """Two sequences in the InterAct layout (``sequences_canonical/`` y-up, or ``sequences/`` z-up):
    one with precomputed joints, one with SMPL-H parameters only. Returns {caption: (joints y-up
    (T, 52, 3), obj_R y-up (T, 3, 3), obj_t y-up (T, 3), mesh vertices (V, 3))}."""
    box = asymmetric_box()
    (root / "objects" / "box_01").mkdir(parents=True)
    box.export(root / "objects" / "box_01" / "box_01.obj")
    Q = np.eye(3) if up == "y" else Y_TO_Z  # y-up world -> the files' world
    base = root / ("sequences_canonical" if up == "y" else "sequences")
    J_a = walk(T, lean_degrees=10.0)
    poses, trans = smplh_pose(T)
    betas = np.linspace(-0.5, 0.5, NUM_BETAS)
    J_b = expected_smplh(model, poses, trans, betas)
    out = {}
    for name, J, text in (("sub1_box_001", J_a, "a person carries a box"), ("sub1_box_002", J_b, "someone turns with a box")):
        seq = base / name
        seq.mkdir(parents=True)
        rotvec, t = carried_box_pose(J, spin=1.2 if name.endswith("1") else -0.7)
        R = Rotation.from_rotvec(rotvec).as_matrix()
        # the files' world: everything rotated by Q (the SMPL-H root too: orient Q R0, and the
        # translation that keeps the pelvis at Q (J0 + trans))
        np.savez(seq / "object.npz", angles=Rotation.from_matrix(Q @ R).as_rotvec(), trans=t @ Q.T, name="box_01")
        if name.endswith("1"):
            np.savez(seq / "human.npz", betas=np.zeros(NUM_BETAS), gender="male")
            np.save(seq / "joints.npy", J @ Q.T)
        else:
            p = poses.copy()
            p[:, :3] = Rotation.from_matrix(Q @ Rotation.from_rotvec(poses[:, :3]).as_matrix()).as_rotvec()
            J0 = model["J_regressor"][0] @ (model["v_template"] + model["shapedirs"] @ betas)
            np.savez(seq / "human.npz", poses=p, betas=betas, trans=(J0 + trans) @ Q.T - J0, gender="male")
        (seq / "text.txt").write_text(text + "\n")
        out[text] = (J, R, t, box.vertices)
    return out


def test_interact_folder_end_to_end(tmp_path):
    models = tmp_path / "models"
    arrays = write_smplh_model(models, "male")
    want = write_interact(tmp_path / "y" / "InterAct", "y", model=arrays)
    write_interact(tmp_path / "z" / "InterAct", "z", model=arrays)
    built = {}
    for up in ("y", "z"):
        src = {"kind": "interact", "path": f"{up}/InterAct", "smplh_dir": "models"}
        if up == "z":
            src["up_axis"] = "auto"  # a z-up copy, its up axis found from the motion
        report = ingest(recipe(tmp_path, src).with_output(tmp_path / f"ds_{up}"))
        assert not report.rejected, report.rejected
        built[up] = read_back(report.location)
    for up, (rows, objects) in built.items():
        assert set(rows) == set(want), up
        for text, (J, R, t, verts) in want.items():
            row = rows[text]
            assert np.allclose(row["joints"], J, atol=2e-5), (up, text)
            assert np.allclose(row["obj_R"], R, atol=1e-5) and np.allclose(row["obj_t"], t, atol=1e-5), (up, text)
            obj = objects[row["object_id"]]
            assert obj.category == "box"
            assert_same_points(world(obj.vertices, row["obj_R"], row["obj_t"]), world(verts, R, t))
    # the z-up copy under auto is the y-up build's data
    for text in want:
        a, b = built["y"][0][text], built["z"][0][text]
        assert np.allclose(a["joints"], b["joints"], atol=2e-5) and np.allclose(a["obj_R"], b["obj_R"], atol=1e-5)


def omomo_records(model):
    """Two z-up OMOMO records on one mesh: precomputed joints (obj_scale 1), and SMPL-H parameters
    with obj_scale 0.8. Returns (records, {caption: (joints y-up, world vertices y-up (T, V, 3),
    obj_rot z-up, obj_trans z-up, scale)})."""
    box = asymmetric_box()
    J_a = walk(T) @ Y_TO_Z.T  # a z-up walk
    poses, trans = smplh_pose(T)
    betas = np.r_[np.linspace(-0.5, 0.5, NUM_BETAS), np.zeros(6)]  # OMOMO's 16 betas, the last 6 zero
    J_y = expected_smplh(model, poses, trans, betas)
    J0 = model["J_regressor"][0] @ (model["v_template"] + model["shapedirs"] @ betas[:NUM_BETAS])
    root = Rotation.from_matrix(Y_TO_Z @ Rotation.from_rotvec(poses[:, :3]).as_matrix()).as_rotvec()
    trans_z = (J0 + trans) @ Y_TO_Z.T - J0
    recs, want = [], {}
    for name, J_y_up, scale, text in (("sub1_largebox_001", J_a @ Z_UP_TO_Y_UP.T, 1.0, "a person walks with a box"),
                                      ("sub2_largebox_002", J_y, 0.8, "someone turns holding a box")):
        rotvec, t_y = carried_box_pose(J_y_up)
        R_z = Y_TO_Z @ Rotation.from_rotvec(rotvec).as_matrix()
        t_z = t_y @ Y_TO_Z.T + [0.0, 0.0, 0.05]
        rec = {"seq_name": name, "betas": betas[None], "gender": "male", "trans": trans_z, "root_orient": root,
               "pose_body": poses[:, 3:66], "obj_trans": t_z[:, :, None], "obj_rot": R_z,
               "obj_scale": np.full(T, scale), "texts": [text]}
        if scale == 1.0:
            rec["joints"] = J_a
        world_z = world(scale * box.vertices, R_z, t_z)  # OMOMO: R (s v) + t
        recs.append(rec)
        want[text] = (J_y_up, world_z @ Z_UP_TO_Y_UP.T, R_z, t_z, scale)
    return recs, want


def test_omomo_pickle_end_to_end(tmp_path):
    models = tmp_path / "models"
    arrays = write_smplh_model(models, "male")
    (tmp_path / "meshes").mkdir()
    asymmetric_box().export(tmp_path / "meshes" / "largebox_cleaned_simplified.obj")
    recs, want = omomo_records(arrays)
    with open(tmp_path / "train.p", "wb") as fh:
        pickle.dump(dict(enumerate(recs)), fh)
    src = {"kind": "omomo", "path": "train.p", "mesh_dir": "meshes", "smplh_dir": "models"}
    report = ingest(recipe(tmp_path, src).with_output(tmp_path / "ds"))
    assert not report.rejected, report.rejected
    rows, objects = read_back(report.location)
    assert set(rows) == set(want) and len(objects) == 2  # one mesh at two scales: two objects
    for text, (J, world_y, R_z, t_z, scale) in want.items():
        row = rows[text]
        assert np.allclose(row["joints"], J, atol=2e-5), text
        assert np.allclose(row["obj_R"], Z_UP_TO_Y_UP @ R_z, atol=1e-5)
        assert np.allclose(row["obj_t"], t_z @ Z_UP_TO_Y_UP.T, atol=1e-5)
        obj = objects[row["object_id"]]
        assert obj.category == "largebox"
        assert np.allclose(np.ptp(obj.vertices, 0), scale * np.array([0.4, 0.3, 0.2]), atol=1e-5)  # mesh frame, scaled
        assert_same_points(world(obj.vertices, row["obj_R"], row["obj_t"]), world_y)
        assert J[:, JOINT_INDEX["head"], 1].min() > J[:, 0, 1].max()  # y up: the head above the pelvis

    # the same pickle with its up axis found from the motion; a record lying down is refused by name
    lying = dict(recs[0], seq_name="sub3_largebox_003", joints=recs[0]["joints"] @ Y_TO_Z.T, texts=["lying"])
    with open(tmp_path / "auto.p", "wb") as fh:
        pickle.dump({0: recs[0], 1: recs[1], 2: lying}, fh)
    src = dict(src, path="auto.p", up_axis="auto")
    report = ingest(recipe(tmp_path, src).with_output(tmp_path / "ds_auto"))
    assert [r.reason.split(":")[0] for r in report.rejected] == ["sub3_largebox_003"]
    assert "no clear up axis" in report.rejected[0].reason
    auto_rows, _ = read_back(report.location)
    assert set(auto_rows) == set(want)
    for text in want:
        assert np.allclose(auto_rows[text]["joints"], rows[text]["joints"])
        assert np.allclose(auto_rows[text]["obj_R"], rows[text]["obj_R"])


def test_smplh_parameters_of_a_source_are_kept_and_exported_without_a_refit(tmp_path):
    """A y-up, 30 fps InterAct sequence with SMPL-H parameters keeps them (body_poses, body_trans),
    and so does one whose precomputed joints are those parameters' body; one whose joints are
    another motion's, and the z-up copy (turned on ingest), carry none. The smplh export writes
    the kept parameters as they are (measured, not refitted) and fits the others."""
    from pipeline.export import export_dataset
    from pipeline.records import records_from_table

    models = tmp_path / "models"
    arrays = write_smplh_model(models, "male")
    want = write_interact(tmp_path / "y" / "InterAct", "y", model=arrays)
    write_interact(tmp_path / "z" / "InterAct", "z", model=arrays)
    # precomputed joints beside parameters: kept when they are the parameters' body (checked with
    # the model), not when they are another motion's
    base = tmp_path / "y" / "InterAct" / "sequences_canonical"
    human = dict(np.load(base / "sub1_box_002" / "human.npz"))
    np.savez(base / "sub1_box_001" / "human.npz", **human)  # beside joints.npy of the other motion
    import shutil

    shutil.copytree(base / "sub1_box_002", base / "sub1_box_003")
    np.save(base / "sub1_box_003" / "joints.npy", want["someone turns with a box"][0])
    (base / "sub1_box_003" / "text.txt").write_text("someone turns with a box, joints given\n")
    rows = {}
    for up in ("y", "z"):
        src = {"kind": "interact", "path": f"{up}/InterAct", "smplh_dir": "models", "up_axis": up}
        report = ingest(recipe(tmp_path, src).with_output(tmp_path / f"ds_{up}"))
        rows[up] = {r.texts[0]: r for r in records_from_table(Dataset.open(report.location).read("sequences"))}
    poses, trans = smplh_pose(T)
    kept = rows["y"]["someone turns with a box"]
    np.testing.assert_allclose(kept.body_poses, poses, atol=1e-6)
    np.testing.assert_allclose(kept.body_trans, trans, atol=1e-6)
    assert rows["y"]["a person carries a box"].body_poses is None  # its joints are not these parameters'
    np.testing.assert_allclose(rows["y"]["someone turns with a box, joints given"].body_poses, poses, atol=1e-6)
    assert all(r.body_poses is None and r.body_trans is None for r in rows["z"].values())
    m = export_dataset(str(tmp_path / "ds_y"), "smplh", tmp_path / "out", smplh_dir=models)
    by_id = m["fit_residuals"]
    assert by_id[kept.sequence_id]["fitted"] is False and by_id[kept.sequence_id]["max_mm"] < 0.05
    assert by_id[rows["y"]["a person carries a box"].sequence_id]["fitted"] is True
    f = np.load(tmp_path / "out" / "sequences" / f"{kept.sequence_id}.npz")
    np.testing.assert_allclose(f["poses"], poses, atol=1e-6)
