"""Rigid-transform helpers in numpy (4x4 homogeneous matrices, camera-to-world unless named otherwise)."""

from __future__ import annotations

import numpy as np


def invert(T: np.ndarray) -> np.ndarray:
    """Exact inverse of a rigid transform [..., 4, 4] (R^T, -R^T t), not a numerical matrix inverse."""
    R = T[..., :3, :3]
    t = T[..., :3, 3:]
    out = np.zeros_like(T)
    Rt = np.swapaxes(R, -1, -2)
    out[..., :3, :3] = Rt
    out[..., :3, 3:] = -Rt @ t
    out[..., 3, 3] = 1.0
    return out


def transform_points(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Points [..., 3] mapped by the rigid transform T [4, 4]: R p + t."""
    return points @ T[:3, :3].T + T[:3, 3]


def rigidity_error(T: np.ndarray) -> float:
    """How far a 4x4 matrix is from a rigid transform: max of |R^T R - I|, |det R - 1|, |last row - e4|."""
    R = T[:3, :3]
    return float(
        max(
            np.abs(R.T @ R - np.eye(3)).max(),
            abs(np.linalg.det(R) - 1.0),
            np.abs(T[3] - np.array([0.0, 0.0, 0.0, 1.0])).max(),
        )
    )


def is_rigid(T: np.ndarray, tol: float = 1e-4) -> bool:
    return T.shape == (4, 4) and bool(np.isfinite(T).all()) and rigidity_error(T) <= tol


def make_pose(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def look_at(eye: np.ndarray, target: np.ndarray, up: np.ndarray = np.array([0.0, 0.0, 1.0])) -> np.ndarray:
    """Camera-to-world pose of an OpenCV camera (x right, y down, z forward) at `eye` looking at `target`."""
    z = np.asarray(target, float) - np.asarray(eye, float)
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking along `up`: pick any perpendicular
        x = np.cross(z, np.array([1.0, 0.0, 0.0]))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_pose(np.stack([x, y, z], axis=1), np.asarray(eye, float))


def quat_wxyz_to_rotmat(q: np.ndarray) -> np.ndarray:
    """[..., 4] wxyz (normalised here; a zero quaternion raises ValueError) -> [..., 3, 3] (scipy)."""
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat(np.asarray(q, float), scalar_first=True).as_matrix()


def rotmat_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """[..., 3, 3] -> [..., 4] wxyz with w >= 0 (scipy). The differentiable torch twin is
    `cokoslam.geometry.torch_ops.rotmat_to_quat`."""
    from scipy.spatial.transform import Rotation

    q = Rotation.from_matrix(np.asarray(R, float)).as_quat(scalar_first=True)
    return np.where(q[..., :1] >= 0, q, -q)


def rotation_angle_deg(R: np.ndarray) -> float:
    """Angle of a rotation matrix in degrees."""
    c = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(c)))
