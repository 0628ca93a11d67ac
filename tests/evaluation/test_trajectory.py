import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.evaluation.trajectory import align_rigid, ate


def random_poses(n, seed=0):
    rng = np.random.default_rng(seed)
    T = np.repeat(np.eye(4)[None], n, 0)
    T[:, :3, :3] = Rotation.random(n, random_state=seed).as_matrix()
    T[:, :3, 3] = np.cumsum(rng.normal(scale=0.05, size=(n, 3)), 0)
    return T


def test_alignment_recovers_a_rigid_offset_exactly():
    gt = random_poses(50)
    G = np.eye(4)
    G[:3, :3] = Rotation.from_euler("zyx", [40, -20, 10], degrees=True).as_matrix()
    G[:3, 3] = [1.0, -2.0, 0.5]
    est = np.einsum("ij,njk->nik", G, gt)
    res = ate(est, gt)
    assert res.rmse_m < 1e-9
    assert np.allclose(res.alignment @ G, np.eye(4), atol=1e-9)
    assert ate(est, gt, align=False).rmse_m > 0.5


def test_ate_of_known_noise():
    gt = random_poses(2000, seed=1)
    est = gt.copy()
    rng = np.random.default_rng(2)
    est[:, :3, 3] += rng.normal(scale=0.01, size=(2000, 3))
    # Each axis has sigma 1 cm, so the RMSE of the 3-D error is about sqrt(3) cm.
    assert ate(est, gt).rmse_cm == pytest.approx(np.sqrt(3), rel=0.05)


def test_degenerate_inputs():
    with pytest.raises(ValueError):
        ate(np.zeros((0, 4, 4)), np.zeros((0, 4, 4)))
    with pytest.raises(ValueError):
        align_rigid(np.zeros((4, 3)), np.zeros((5, 3)))
    one = random_poses(1)
    assert ate(one, one).rmse_m == 0.0
    # No reflection: a mirrored point set gets a proper rotation (det +1).
    pts = np.random.default_rng(0).normal(size=(20, 3))
    T = align_rigid(pts, pts * np.array([1, 1, -1]))
    assert np.linalg.det(T[:3, :3]) == pytest.approx(1.0)
