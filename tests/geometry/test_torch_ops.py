import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import quat_wxyz_to_rotmat, rotmat_to_quat_wxyz
from cokoslam.geometry.torch_ops import pose_from_quat_trans, quat_multiply, quat_to_rotmat, rotmat_to_quat, transform_gaussians


def wxyz(r: Rotation) -> np.ndarray:
    x, y, z, w = r.as_quat()
    return np.array([w, x, y, z])


def test_quat_multiply_matches_rotation_composition():
    a, b = Rotation.random(random_state=1), Rotation.random(random_state=2)
    q = quat_multiply(torch.tensor(wxyz(a)), torch.tensor(wxyz(b))).numpy()
    assert np.allclose(quat_wxyz_to_rotmat(q), (a * b).as_matrix(), atol=1e-12)


def test_quat_to_rotmat_normalises_and_matches_numpy():
    q = torch.randn(10, 4, dtype=torch.float64) * 3
    assert np.allclose(quat_to_rotmat(q).numpy(), quat_wxyz_to_rotmat(q.numpy()), atol=1e-12)


def test_transform_gaussians_rotates_orientation_and_moves_centres():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("xyz", [30, 40, 50], degrees=True).as_matrix()
    T[:3, 3] = [1, 2, 3]
    means = torch.randn(5, 3, dtype=torch.float64)
    quats = torch.tensor(np.stack([wxyz(Rotation.random(random_state=i)) for i in range(5)]))
    m2, q2 = transform_gaussians(torch.tensor(T), means, quats)
    assert np.allclose(m2.numpy(), means.numpy() @ T[:3, :3].T + T[:3, 3])
    assert np.allclose(quat_to_rotmat(q2).numpy(), T[:3, :3] @ quat_to_rotmat(quats).numpy(), atol=1e-12)


def test_pose_from_quat_trans_is_differentiable():
    q = torch.tensor([1.0, 0.01, -0.02, 0.03], dtype=torch.float64, requires_grad=True)
    t = torch.tensor([0.1, 0.2, 0.3], dtype=torch.float64, requires_grad=True)
    T = pose_from_quat_trans(q, t)
    assert torch.allclose(T[3], torch.tensor([0, 0, 0, 1.0], dtype=torch.float64))
    T[:3].sum().backward()
    assert q.grad is not None and t.grad is not None


def test_quat_to_rotmat_of_zero_is_identity_with_zero_gradient():
    q = torch.zeros(2, 4, dtype=torch.float64, requires_grad=True)
    R = quat_to_rotmat(q)
    assert torch.equal(R, torch.eye(3, dtype=torch.float64).expand(2, 3, 3))
    R.sum().backward()
    assert torch.equal(q.grad, torch.zeros_like(q))


def test_rotmat_to_quat_matches_scipy_with_w_non_negative():
    rots = Rotation.random(64, random_state=3)
    q = rotmat_to_quat(torch.tensor(rots.as_matrix())).numpy()  # [64, 4] wxyz
    expected = rots.as_quat(scalar_first=True)
    expected = np.where(expected[:, :1] < 0, -expected, expected)
    np.testing.assert_allclose(q, expected, atol=1e-12)
    assert (q[:, 0] >= 0).all()
    np.testing.assert_allclose(q, rotmat_to_quat_wxyz(rots.as_matrix()), atol=1e-12)  # the numpy twin


def test_rotmat_to_quat_round_trip_and_batch_shapes():
    q = torch.tensor(Rotation.random(12, random_state=4).as_quat(scalar_first=True)).reshape(3, 4, 4)
    q = torch.where(q[..., :1] < 0, -q, q)
    back = rotmat_to_quat(quat_to_rotmat(q))
    assert back.shape == (3, 4, 4)
    assert torch.allclose(back, q, atol=1e-12)
    # each of Shepperd's four branches: identity (trace) and half-turns about x, y, z
    for axis in np.eye(3):
        R = Rotation.from_rotvec(np.pi * 0.999 * axis).as_matrix()
        assert torch.allclose(quat_to_rotmat(rotmat_to_quat(torch.tensor(R))), torch.tensor(R), atol=1e-12)


@pytest.mark.gradcheck
def test_gradcheck_quaternion_helpers_float64():
    q = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
    b = torch.randn(5, 4, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(quat_to_rotmat, (q,))
    assert torch.autograd.gradcheck(quat_multiply, (q, b))
    R = torch.tensor(Rotation.random(5, random_state=5).as_matrix(), requires_grad=True)
    assert torch.autograd.gradcheck(rotmat_to_quat, (R,))
