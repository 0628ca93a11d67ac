import numpy as np
import torch
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import quat_wxyz_to_rotmat
from cokoslam.geometry.torch_ops import pose_from_quat_trans, quat_multiply, quat_to_rotmat, transform_gaussians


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
