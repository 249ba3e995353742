"""The SMPL-H fit and the smplh export, on a made-up model file (made_up_smplh: invented arrays)."""

import numpy as np
import pytest
from made_up_smplh import write_smplh_model

from pipeline.export import ExportError, export_dataset
from pipeline.export.smplh import analytic_rotations, fit_smplh
from pipeline.sources.smplh import smplh_joints

import smplx  # noqa: E402,F401  a dev dependency: a broken install fails here, it does not skip


@pytest.fixture(scope="module")
def model_dir(tmp_path_factory):
    folder = tmp_path_factory.mktemp("smplh_model")
    write_smplh_model(folder, "neutral")
    return folder


def moving_body(T: int, seed: int = 0):
    """Known SMPL-H parameters: every joint swinging, the body turning a full circle and walking."""
    rng = np.random.default_rng(seed)
    t = np.arange(T)[:, None] / 30
    poses = rng.normal(scale=0.3, size=(1, 156)) + 0.3 * np.sin(np.pi * t * rng.normal(size=(1, 156)))
    poses[:, :3] = np.stack([0.1 * np.sin(t[:, 0]), 2 * np.pi * t[:, 0] / t[-1, 0], 0 * t[:, 0]], 1)
    trans = np.stack([0.5 * t[:, 0], 0.05 * np.sin(t[:, 0]), 0.3 * t[:, 0]], 1)
    return poses, trans, rng.normal(size=10)


def test_joints_of_known_parameters_are_fitted_back(model_dir):
    poses, trans, betas = moving_body(150)
    joints = smplh_joints(model_dir, poses, betas, trans)
    fit = fit_smplh(model_dir, joints, device="cpu", chunk=48)
    assert fit.poses.shape == (150, 156) and fit.trans.shape == (150, 3) and fit.gender == "neutral"
    assert fit.mean_error < 1e-3 and fit.max_error < 5e-3  # against 1 cm asked
    np.testing.assert_allclose(smplh_joints(model_dir, fit.poses, fit.betas, fit.trans), joints, atol=5e-3)
    np.testing.assert_allclose(fit.betas, betas, atol=0.05)


def test_the_closed_form_is_exact_for_a_body_of_known_shape(model_dir):
    import torch

    from pipeline.export.smplh import _Skeleton
    from pipeline.sources.smplh import smplh_model

    poses, trans, betas = moving_body(20, seed=3)
    joints = smplh_joints(model_dir, poses, betas, trans)
    sk = _Skeleton(smplh_model(model_dir)[0], "cpu")
    rest = sk.rest(torch.from_numpy(betas)).numpy()
    local, _ = analytic_rotations(rest, joints)
    from pipeline.rotation import matrix_to_axis_angle

    again = smplh_joints(model_dir, matrix_to_axis_angle(local).reshape(20, 156), betas, joints[:, 0] - rest[0])
    assert np.abs(again - joints).max() < 1e-5


def test_fitting_needs_joints_of_the_right_shape(model_dir):
    with pytest.raises(ValueError, match=r"joints: expected shape \(T, 52, 3\)"):
        fit_smplh(model_dir, np.zeros((4, 22, 3)))
    with pytest.raises(ValueError, match="joints: not finite"):
        fit_smplh(model_dir, np.full((4, 52, 3), np.nan))


def test_an_exported_file_read_back_through_the_smplh_path(model_dir, tmp_path):
    """Rows whose joints are an SMPL-H body's made 0.5% larger (ingested from the npz interchange
    format): exported as smplh, read back through smplx, the same joints within 1 cm; the
    manifest's residuals are the ones measured here."""
    import json

    from conftest import write_box, write_recipe

    from pipeline.ingest import ingest
    from pipeline.records import records_from_table
    from pipeline.rotation import rotation_about_y
    from pipeline.shards.dataset import Dataset
    from pipeline.synthetic.shapes import CATEGORIES
    from schemas.recipe import Recipe

    write_box(tmp_path / "meshes" / "box" / "crate.obj", (0.4, 0.3, 0.3))
    (tmp_path / "seqs").mkdir()
    for k in range(2):
        poses, trans, betas = moving_body(60, seed=k)
        joints = smplh_joints(model_dir, poses, betas, trans + [0, 0.1, 0])
        joints = joints[:, :1] + 1.005 * (joints - joints[:, :1])  # 0.5% larger than the model's shapes reach
        joints[..., 1] -= joints[..., 1].min()  # standing on the ground
        np.savez(tmp_path / "seqs" / f"s{k}.npz", joints=joints, obj_rot=rotation_about_y(np.zeros(60)),
                 obj_trans=np.tile([0.8, 0.0, 0.8], (60, 1)), fps=30, up_axis="y",
                 object="../meshes/box/crate.obj", texts=np.array([f"a person walks round the crate {k}"]))
    recipe = write_recipe(tmp_path, objects=[{"kind": "mesh_folder", "path": "meshes"}],
                          sources=[{"kind": "joints_npz", "path": "seqs"}], split={"by": "sequence", "test_fraction": 0.0})
    ingest(Recipe.load(recipe, CATEGORIES).with_output(tmp_path / "ds"))
    m = export_dataset(str(tmp_path / "ds"), "smplh", tmp_path / "out", smplh_dir=model_dir)
    assert m["rows"]["exported"] == 2 and json.loads((tmp_path / "out" / "manifest.json").read_text()) == m
    for r in records_from_table(Dataset.open(str(tmp_path / "ds")).read("sequences")):
        f = np.load(tmp_path / "out" / "sequences" / f"{r.sequence_id}.npz")
        assert f["poses"].shape == (60, 156) and f["trans"].shape == (60, 3) and float(f["mocap_framerate"]) == 30
        back = smplh_joints(model_dir, f["poses"], f["betas"], f["trans"], str(f["gender"]))
        err = np.linalg.norm(back - r.joints, axis=-1)
        assert 0.0005 < err.mean() < 0.01  # some of the 0.5% stays, the body is found
        assert np.abs(f["betas"]).max() < 4  # the shapes the model cannot reach do not run away
        residual = m["fit_residuals"][r.sequence_id]
        assert residual == {"mean_mm": pytest.approx(err.mean() * 1e3, abs=1e-3),
                            "max_mm": pytest.approx(err.max() * 1e3, abs=1e-3), "fitted": True}
        np.testing.assert_allclose(f["obj_trans"], r.obj_t)


def test_the_smplh_format_needs_a_model(tiny_dataset, tmp_path):
    with pytest.raises(ExportError, match="--smplh-dir: the smplh format fits SMPL-H"):
        export_dataset(str(tiny_dataset), "smplh", tmp_path / "a")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ExportError, match="--smplh-dir: no SMPL-H model"):
        export_dataset(str(tiny_dataset), "smplh", tmp_path / "b", smplh_dir=tmp_path / "empty")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["empty"]


def test_animations_draw_the_body_instead_of_the_bones(model_dir, tiny_dataset, tmp_path):
    from PIL import Image

    from flows.cli import main
    from pipeline.render import BODY, LEFT
    from pipeline.shards.dataset import Dataset

    sid = Dataset.open(str(tiny_dataset)).read("sequences", columns=["sequence_id"]).column(0)[0].as_py()

    def share(img, colour):  # pixels of ``colour`` under flat shading
        r = np.asarray(img.convert("RGB"), float) / np.asarray(colour, float)
        return float(((r.max(-1) - r.min(-1) < 0.04) & (r.mean(-1) > 0.35) & (r.mean(-1) < 1.02)).mean())

    for name, extra in (("skeleton", []), ("body", ["--smplh-dir", str(model_dir)])):
        assert main(["view", str(tiny_dataset), sid, "--out", str(tmp_path / f"{name}.gif"), *extra]) == 0
    skeleton, body = Image.open(tmp_path / "skeleton.gif"), Image.open(tmp_path / "body.gif")
    assert share(body, BODY) > 0.002 and share(skeleton, BODY) < 0.0005
    assert share(skeleton, LEFT) > 0.002 and share(body, LEFT) < 0.0005


def test_a_shape_direction_that_barely_moves_a_joint_does_not_run_away():
    """Least-squares betas with a ridge: a coefficient whose direction moves joints by a micron
    cannot soak up a millimetre of noise with a huge value."""
    from pipeline.export.smplh import shape_from_rotations
    from pipeline.skeleton import PARENTS

    rng = np.random.default_rng(0)
    template = np.zeros((52, 3))
    for j in range(1, 52):
        template[j] = template[PARENTS[j]] + rng.normal(scale=0.1, size=3)
    dirs = rng.normal(scale=0.01, size=(52, 3, 3))
    dirs[..., 2] *= 1e-4  # a direction of a micron a joint
    true = np.array([1.0, -0.5, 0.0])
    G = np.tile(np.eye(3), (8, 52, 1, 1))
    rest = template + dirs @ true
    joints = np.broadcast_to(rest, (8, 52, 3)) + rng.normal(scale=0.001, size=(8, 52, 3))
    b = shape_from_rotations(template, dirs, G, joints)
    np.testing.assert_allclose(b[:2], true[:2], atol=0.1)
    assert abs(b[2]) < 1.0
