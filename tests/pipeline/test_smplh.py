"""SMPL-H joints through the real ``smplx`` package, on a model file made up here
(:mod:`made_up_smplh`: invented arrays, never real model data)."""

import numpy as np
import pytest
from made_up_smplh import NUM_BETAS, REST, descendants, write_smplh_model

from pipeline.rotation import axis_angle_to_matrix
from pipeline.skeleton import JOINT_INDEX, JOINT_NAMES
from pipeline.sources.smplh import SmplhUnavailable, smplh_joints, smplh_model_file

import smplx  # noqa: E402,F401  a dev dependency: a broken install fails here, it does not skip


@pytest.fixture(scope="module")
def model(tmp_path_factory):
    folder = tmp_path_factory.mktemp("smplh_models")
    return folder, write_smplh_model(folder, "neutral"), write_smplh_model(folder, "male", "pkl", seed=1)


def test_smplx_order_is_ours():
    from smplx.joint_names import SMPLH_JOINT_NAMES

    assert tuple(SMPLH_JOINT_NAMES[:52]) == JOINT_NAMES


def test_zero_pose_gives_the_regressed_template(model):
    folder, arrays, male = model
    T = 3
    betas = np.linspace(-1, 1, NUM_BETAS)
    trans = np.array([[0.0, 0, 0], [0.5, 0.1, -0.2], [1.0, 0.2, -0.4]])
    J = smplh_joints(folder, np.zeros((T, 156)), betas, trans, "neutral")
    assert J.shape == (T, 52, 3)
    shaped = arrays["v_template"] + arrays["shapedirs"] @ betas
    want = arrays["J_regressor"] @ shaped
    assert np.allclose(J, want[None] + trans[:, None], atol=1e-5)
    assert np.allclose(J[0], REST, atol=0.02)  # the made-up figure, in our joint order
    assert J[0, JOINT_INDEX["head"], 1] > J[0, JOINT_INDEX["pelvis"], 1] > J[0, JOINT_INDEX["left_ankle"], 1]
    # the other gender's file, in the pickle format smplx also reads
    Jm = smplh_joints(folder, np.zeros((1, 156)), np.zeros(NUM_BETAS), np.zeros((1, 3)), "male")
    assert np.allclose(Jm[0], male["J_regressor"] @ male["v_template"], atol=1e-5)
    # fewer betas than the model takes are zero-padded; more must be zero
    J4 = smplh_joints(folder, np.zeros((1, 156)), betas[:4], np.zeros((1, 3)))
    assert np.allclose(J4[0], arrays["J_regressor"] @ (arrays["v_template"] + arrays["shapedirs"][..., :4] @ betas[:4]),
                       atol=1e-5)
    assert np.allclose(smplh_joints(folder, np.zeros((1, 156)), np.r_[betas, np.zeros(6)], np.zeros((1, 3))),
                       J[:1], atol=1e-5)
    with pytest.raises(ValueError, match="betas: 16 shape coefficients"):
        smplh_joints(folder, np.zeros((1, 156)), np.ones(16), np.zeros((1, 3)))


@pytest.mark.parametrize("joint", ["left_elbow", "left_knee", "left_index1", "right_index1", "right_thumb2"])
def test_one_joint_rotation_moves_its_children_by_forward_kinematics(model, joint):
    folder, arrays, _ = model
    j = JOINT_INDEX[joint]
    aa = np.array([0.3, -0.8, 0.5])
    poses = np.zeros((1, 156))
    poses[0, 3 * j:3 * j + 3] = aa  # poses: global orient, 21 body joints, 15 left, 15 right
    rest = arrays["J_regressor"] @ arrays["v_template"]
    J = smplh_joints(folder, poses, np.zeros(NUM_BETAS), np.zeros((1, 3)))[0]
    R = axis_angle_to_matrix(aa)
    kids = descendants(j)
    assert kids  # every joint tested has children
    want = rest.copy()
    for k in kids:
        want[k] = rest[j] + R @ (rest[k] - rest[j])
    assert np.allclose(J, want, atol=1e-5)
    others = [k for k in range(52) if k not in kids]
    assert np.allclose(J[others], rest[others], atol=1e-6)


def test_global_orient_and_translation(model):
    folder, arrays, _ = model
    aa = np.array([np.pi / 2, 0, 0])  # y up -> z up, as OMOMO's root orientations are
    poses = np.zeros((2, 156))
    poses[:, :3] = aa
    trans = np.array([[0.0, 0, 0], [0.3, -0.2, 0.1]])
    J = smplh_joints(folder, poses, np.zeros(NUM_BETAS), trans)
    rest = arrays["J_regressor"] @ arrays["v_template"]
    R = axis_angle_to_matrix(aa)
    want = (rest - rest[0]) @ R.T + rest[0]
    assert np.allclose(J, want[None] + trans[:, None], atol=1e-5)
    assert J[0, JOINT_INDEX["head"], 2] > J[0, 0, 2] + 0.5  # now the head is up the z axis


def test_missing_models_say_what_is_missing(tmp_path, model):
    folder, _, _ = model
    with pytest.raises(SmplhUnavailable, match="not found"):
        smplh_joints(tmp_path / "nowhere", np.zeros((1, 156)), np.zeros(10), np.zeros((1, 3)))
    with pytest.raises(SmplhUnavailable, match=r"gender 'female'.*smplh/SMPLH_FEMALE\.pkl"):
        smplh_joints(folder, np.zeros((1, 156)), np.zeros(10), np.zeros((1, 3)), "female")
    with pytest.raises(ValueError, match=r"poses: expected shape \(T, 156\)"):
        smplh_joints(folder, np.zeros((1, 72)), np.zeros(10), np.zeros((1, 3)))
    assert smplh_model_file(folder / "smplh", "Male").name == "SMPLH_MALE.pkl"  # the smplh folder itself
    (tmp_path / "smplh").mkdir()
    (tmp_path / "smplh" / "SMPLH_NEUTRAL.npz").write_bytes(b"not a model")
    with pytest.raises(SmplhUnavailable, match="cannot load SMPL-H"):
        smplh_joints(tmp_path, np.zeros((1, 156)), np.zeros(10), np.zeros((1, 3)))
