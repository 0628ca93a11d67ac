"""Trajectory metrics (evo conventions): rigid alignment (Horn/Umeyama, no scale) and ATE RMSE."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cokoslam.geometry.se3 import transform_points


def align_rigid(est: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """The rigid transform T (4x4) minimising sum |T est_i - gt_i|^2 over positions [N, 3] (Umeyama, no scale)."""
    if est.shape != gt.shape or est.ndim != 2 or est.shape[1] != 3:
        raise ValueError(f"positions must both be [N, 3], got {est.shape} and {gt.shape}")
    if len(est) < 3:
        # Under-determined: align translation only (a single or two points fix no rotation).
        T = np.eye(4)
        T[:3, 3] = gt.mean(0) - est.mean(0)
        return T
    mu_e, mu_g = est.mean(0), gt.mean(0)
    cov = (gt - mu_g).T @ (est - mu_e) / len(est)
    U, _, Vt = np.linalg.svd(cov)
    S = np.eye(3)
    if np.linalg.det(U) * np.linalg.det(Vt) < 0:
        S[2, 2] = -1.0
    R = U @ S @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = mu_g - R @ mu_e
    return T


@dataclass(frozen=True)
class ATEResult:
    rmse_m: float
    mean_m: float
    max_m: float
    n: int
    alignment: np.ndarray  # [4, 4] applied to the estimate

    @property
    def rmse_cm(self) -> float:
        return 100.0 * self.rmse_m


def ate(est_poses: np.ndarray, gt_poses: np.ndarray, align: bool = True) -> ATEResult:
    """Absolute trajectory error of camera positions [N,4,4] (camera-to-world), after rigid alignment."""
    if est_poses.shape != gt_poses.shape or est_poses.ndim != 3 or est_poses.shape[1:] != (4, 4):
        raise ValueError(f"pose arrays must both be [N, 4, 4], got {est_poses.shape} and {gt_poses.shape}")
    if len(est_poses) == 0:
        raise ValueError("ATE of an empty trajectory")
    e, g = est_poses[:, :3, 3], gt_poses[:, :3, 3]
    T = align_rigid(e, g) if align else np.eye(4)
    err = np.linalg.norm(transform_points(e, T) - g, axis=1)
    return ATEResult(float(np.sqrt(np.mean(err**2))), float(err.mean()), float(err.max()), len(err), T)
