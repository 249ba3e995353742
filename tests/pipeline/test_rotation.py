import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from pipeline import rotation as rot


@pytest.fixture
def rs():
    return Rotation.random(200, random_state=1)


def test_quaternion_and_axis_angle_match_scipy(rs):
    m = rs.as_matrix()
    assert np.allclose(rot.quat_to_matrix(rs.as_quat(scalar_first=True)), m, atol=1e-12)
    assert np.allclose(rot.axis_angle_to_matrix(rs.as_rotvec()), m, atol=1e-12)
    assert np.allclose(rot.matrix_to_axis_angle(m), rs.as_rotvec(), atol=1e-9)
    q = rs.as_quat(scalar_first=True)
    q *= np.sign(q[:, :1])
    assert np.allclose(rot.matrix_to_quat(m), q, atol=1e-12)


def test_rot6d_is_first_two_columns_and_round_trips(rs):
    m = rs.as_matrix()
    d6 = rot.matrix_to_rot6d(m)
    assert np.allclose(d6[:, :3], m[:, :, 0]) and np.allclose(d6[:, 3:], m[:, :, 1])
    assert np.allclose(rot.rot6d_to_matrix(d6), m, atol=1e-12)
    noisy = d6 + 0.01 * np.random.default_rng(0).normal(size=d6.shape)
    R = rot.rot6d_to_matrix(noisy)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1)


def test_small_angles_and_yaw():
    tiny = np.array([[1e-10, 0, 0], [0, 0, 0]])
    assert np.allclose(rot.axis_angle_to_matrix(tiny), np.eye(3), atol=1e-9)
    assert np.allclose(rot.rotation_about_y(np.pi / 2) @ [1, 0, 0], [0, 0, -1], atol=1e-12)
    assert np.allclose(rot.rotation_about_y(0.3), Rotation.from_euler("y", 0.3).as_matrix())
    assert np.allclose(rot.Z_UP_TO_Y_UP @ [0, 0, 1], [0, 1, 0])


def test_bad_shape_is_named():
    with pytest.raises(ValueError, match=r"rot6d: expected shape \(\.\.\., 6\)"):
        rot.rot6d_to_matrix(np.zeros((3, 5)))


def test_torch_conversions_match_numpy(rs):
    import torch

    m = rs.as_matrix()
    d6 = rot.matrix_to_rot6d(m) + np.random.default_rng(0).normal(scale=0.1, size=(len(m), 6))
    assert np.allclose(rot.rot6d_to_matrix_torch(torch.tensor(d6)).numpy(), rot.rot6d_to_matrix(d6), atol=1e-12)
    assert np.allclose(rot.matrix_to_rot6d_torch(torch.tensor(m)).numpy(), rot.matrix_to_rot6d(m))
    aa = rs.as_rotvec()
    assert np.allclose(rot.axis_angle_to_matrix_torch(torch.tensor(aa)).numpy(), m, atol=1e-12)
    tiny = np.array([[1e-9, -2e-9, 3e-10], [0.0, 0.0, 0.0]])
    assert np.allclose(rot.axis_angle_to_matrix_torch(torch.tensor(tiny)).numpy(), rot.axis_angle_to_matrix(tiny))
    x = torch.zeros(3, dtype=torch.float64, requires_grad=True)
    rot.axis_angle_to_matrix_torch(x).sum().backward()  # finite gradient through angle 0
    assert torch.isfinite(x.grad).all()
