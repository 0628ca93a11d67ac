"""Frame-to-frame RGB-D odometry (Open3D multi-scale) for the tracker's initial pose.

Open3D returns T_target_source (it maps points of the source camera into the target camera). We
pass the *current* frame as source and the *previous* frame as target, so the result is exactly
T_prev_cur and the current pose is T_w_prev @ T_prev_cur: no inverse is needed (the authors
flipped signs instead, which is an inverse only to first order).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cokoslam.geometry.se3 import rotation_angle_deg
from cokoslam.threads import open3d

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class OdometryResult:
    T_prev_cur: np.ndarray  # [4, 4]
    fitness: float
    inlier_rmse: float
    ok: bool
    reason: str = ""


class RGBDOdometry:
    """Open3D tensor-API multi-scale RGB-D odometry between consecutive frames."""

    def __init__(
        self,
        K: np.ndarray,  # [3, 3]
        method: str = "point_to_plane",
        iterations: tuple[int, ...] = (500, 500, 500),
        depth_max: float = 10.0,
        max_translation: float = 0.2,
        max_rotation_deg: float = 20.0,
        min_fitness: float = 0.1,
    ) -> None:
        o3d = open3d()

        self._o3d = o3d
        odo = o3d.t.pipelines.odometry
        methods = {"point_to_plane": odo.Method.PointToPlane, "hybrid": odo.Method.Hybrid, "intensity": odo.Method.Intensity}
        if method not in methods:
            raise ValueError(f"odometry method must be one of {sorted(methods)}, got {method!r}")
        self._method = methods[method]
        self._criteria = [odo.OdometryConvergenceCriteria(int(n)) for n in iterations]
        self._K = o3d.core.Tensor(np.asarray(K, dtype=np.float64))
        self._depth_max = float(depth_max)
        self._max_translation = max_translation
        self._max_rotation_deg = max_rotation_deg
        self._min_fitness = min_fitness

    def _rgbd(self, rgb: np.ndarray, depth: np.ndarray):
        o3d = self._o3d
        color = o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
        return o3d.t.geometry.RGBDImage(color, o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)))

    def estimate(self, prev_rgb, prev_depth, cur_rgb, cur_depth, init: np.ndarray | None = None) -> OdometryResult:
        """T_prev_cur between two frames (rgb [H,W,3] uint8, depth [H,W] metres). Never raises on bad motion."""
        o3d = self._o3d
        guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
        try:
            res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                self._rgbd(cur_rgb, cur_depth),
                self._rgbd(prev_rgb, prev_depth),
                self._K,
                o3d.core.Tensor(guess),
                1.0,
                self._depth_max,
                self._criteria,
                self._method,
            )
        except RuntimeError as exc:  # Open3D raises when too few correspondences are found
            return OdometryResult(np.eye(4), 0.0, float("inf"), False, f"open3d: {exc}")
        T = res.transformation.numpy().astype(np.float64)
        fitness, rmse = float(res.fitness), float(res.inlier_rmse)
        if not np.isfinite(T).all():
            return OdometryResult(np.eye(4), fitness, rmse, False, "non-finite transform")
        step, angle = float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])
        if fitness < self._min_fitness:
            return OdometryResult(T, fitness, rmse, False, f"fitness {fitness:.3f} < {self._min_fitness}")
        if step > self._max_translation or angle > self._max_rotation_deg:
            return OdometryResult(T, fitness, rmse, False, f"implausible motion {step:.3f} m / {angle:.1f} deg")
        return OdometryResult(T, fitness, rmse, True)


def constant_velocity(T_w_prev2: np.ndarray, T_w_prev: np.ndarray) -> np.ndarray:
    """Constant-velocity prediction T_w_prev @ (T_w_prev2^-1 T_w_prev)."""
    from cokoslam.geometry.se3 import invert

    return T_w_prev @ (invert(T_w_prev2) @ T_w_prev)
