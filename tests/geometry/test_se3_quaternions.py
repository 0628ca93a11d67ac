"""The numpy quaternion helpers (wxyz in memory) against scipy (xyzw unless scalar_first)."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import quat_wxyz_to_rotmat, rotmat_to_quat_wxyz


def test_quat_wxyz_to_rotmat_matches_scipy_and_normalises():
    rots = Rotation.random(20, random_state=0)
    x, y, z, w = rots.as_quat().T  # scipy's default order is xyzw
    q = 2.5 * np.stack([w, x, y, z], -1)
    np.testing.assert_allclose(quat_wxyz_to_rotmat(q), rots.as_matrix(), atol=1e-12)
    assert quat_wxyz_to_rotmat(q.reshape(4, 5, 4)).shape == (4, 5, 3, 3)


def test_rotmat_to_quat_wxyz_round_trip_with_w_non_negative():
    R = Rotation.random(20, random_state=1).as_matrix()
    q = rotmat_to_quat_wxyz(R)
    assert q.shape == (20, 4) and (q[:, 0] >= 0).all()
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), 1.0, atol=1e-12)
    np.testing.assert_allclose(quat_wxyz_to_rotmat(q), R, atol=1e-12)
    assert rotmat_to_quat_wxyz(R[0]).shape == (4,)
    np.testing.assert_allclose(rotmat_to_quat_wxyz(np.eye(3)), [1.0, 0.0, 0.0, 0.0])


def test_zero_quaternion_is_refused():
    with pytest.raises(ValueError):
        quat_wxyz_to_rotmat(np.zeros(4))
