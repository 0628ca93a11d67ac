"""Frame-to-frame RGB-D odometry (Open3D multi-scale) for the tracker's initial pose.

Open3D returns T_target_source (it maps points of the source camera into the target camera). We
pass the *current* frame as source and the *previous* frame as target, so the result is exactly
T_prev_cur and the current pose is T_w_prev @ T_prev_cur: no inverse is needed (the authors
flipped signs instead, which is an inverse only to first order).

Point-to-plane runs its own coarse-to-fine loop over Open3D's one-iteration kernel
(`compute_odometry_result_point_to_plane`), on the depth pyramid Open3D's multi-scale function
builds (`depth_pyramid`), for two reasons (benchmarks/bm_odometry.py):
- a scale stops when its update is below `min_step` (metres and radians). Open3D's own rule
  (relative change of fitness and RMSE below 1e-6) rarely fires at the finer scales, so those ran
  until their iteration caps;
- the previous frame's pyramid is reused: each frame is the source once and the target the next
  time, and Open3D's function rebuilds both every call.
With `min_step` 0, and for the other methods, it is Open3D's multi-scale function as it is.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np

from cokoslam.geometry.se3 import rotation_angle_deg
from cokoslam.threads import open3d

log = logging.getLogger(__name__)

_GAUSS_5 = (0.375, 0.25, 0.0625)  # the pyramid's 5-tap binomial weights, by distance


@dataclass(frozen=True)
class OdometryResult:
    T_prev_cur: np.ndarray  # [4, 4]
    fitness: float
    inlier_rmse: float
    ok: bool
    reason: str = ""
    iterations: tuple[int, ...] = ()  # per scale, coarse to fine (own point-to-plane loop only)


def pyr_down_depth(depth: np.ndarray, depth_diff: float) -> np.ndarray:
    """Half-size depth (NaN = invalid), as Open3D's PyrDownDepth: each output pixel is the
    5x5 binomial average around source pixel (2y, 2x) of the valid neighbours within `depth_diff`
    of that centre (so edges do not blur), invalid where the centre is."""
    rows, cols = depth.shape[0] // 2, depth.shape[1] // 2
    depth = depth.astype(np.float32, copy=False)
    padded = np.pad(depth, 2, constant_values=np.nan)
    centre = depth[0:2 * rows:2, 0:2 * cols:2]
    v_sum = np.zeros((rows, cols), np.float32)
    w_sum = np.zeros((rows, cols), np.float32)
    with np.errstate(invalid="ignore"):
        for dy in range(-2, 3):
            for dx in range(-2, 3):
                v = padded[2 + dy:2 + dy + 2 * rows:2, 2 + dx:2 + dx + 2 * cols:2]
                near = np.abs(v - centre) < depth_diff  # False for NaN neighbours and NaN centres
                w = np.float32(_GAUSS_5[abs(dx)] * _GAUSS_5[abs(dy)])
                v_sum += np.where(near, w * v, np.float32(0))
                w_sum += np.where(near, w, np.float32(0))
        return np.where(w_sum > 0, v_sum / np.where(w_sum > 0, w_sum, 1), np.float32(np.nan)).astype(np.float32)


@dataclass
class DepthPyramid:
    """One frame's point-to-plane inputs per scale, coarse to fine: vertex maps, normal maps (of
    the bilaterally filtered depth, as Open3D's multi-scale function makes the target's) and the
    scaled intrinsics, all Open3D tensors."""

    vertex: list
    normal: list
    intrinsics: list


def depth_pyramid(o3d, depth: np.ndarray, K: np.ndarray, levels: int, depth_max: float, depth_outlier_trunc: float) -> DepthPyramid:
    """Open3D's multi-scale point-to-plane pyramid of one frame: depth clipped to (0, depth_max)
    (NaN outside), halved `levels - 1` times with `pyr_down_depth` (neighbours within twice the
    association cut-off, as Open3D's function does), intrinsics divided by 2."""
    d = np.where((depth > 0) & (depth < depth_max), depth, np.nan).astype(np.float32)
    K_level = np.asarray(K, dtype=np.float64).copy()
    vertex, normal, intrinsics = [], [], []
    for level in range(levels):
        image = o3d.t.geometry.Image(np.ascontiguousarray(d))
        K_t = o3d.core.Tensor(K_level)
        vertex.append(image.create_vertex_map(K_t, np.nan).as_tensor())
        smooth = image.filter_bilateral(5, 5.0, 10.0).create_vertex_map(K_t, np.nan)
        normal.append(smooth.create_normal_map(np.nan).as_tensor())
        intrinsics.append(K_t)
        if level != levels - 1:
            d = pyr_down_depth(d, 2 * depth_outlier_trunc)
            K_level = K_level / 2
            K_level[2, 2] = 1.0
    return DepthPyramid(vertex[::-1], normal[::-1], intrinsics[::-1])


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
        min_step: float = 0.0,
    ) -> None:
        o3d = open3d()

        self._o3d = o3d
        odo = o3d.t.pipelines.odometry
        methods = {"point_to_plane": odo.Method.PointToPlane, "hybrid": odo.Method.Hybrid, "intensity": odo.Method.Intensity}
        if method not in methods:
            raise ValueError(f"odometry method must be one of {sorted(methods)}, got {method!r}")
        if min_step < 0:
            raise ValueError(f"odometry min_step must be >= 0, got {min_step}")
        self._method = methods[method]
        # The loss parameters Open3D's multi-scale function uses by default (0.07 m association
        # cut-off, 0.05 m Huber), read from Open3D so that both paths share them.
        self._loss = odo.OdometryLossParams()
        self._iterations = tuple(int(n) for n in iterations)
        self._criteria = [odo.OdometryConvergenceCriteria(n) for n in self._iterations]
        self._K_np = np.asarray(K, dtype=np.float64)
        self._K = o3d.core.Tensor(self._K_np)
        self._depth_max = float(depth_max)
        self._max_translation = max_translation
        self._max_rotation_deg = max_rotation_deg
        self._min_fitness = min_fitness
        # Own point-to-plane loop: stop rule and pyramid reuse (module docstring); the other methods
        # always run Open3D's function, whatever min_step says.
        self._min_step = float(min_step) if method == "point_to_plane" else 0.0
        self._last: tuple[np.ndarray, DepthPyramid] | None = None  # the last current frame's depth (a copy) and pyramid

    def _rgbd(self, rgb: np.ndarray, depth: np.ndarray):
        o3d = self._o3d
        color = o3d.t.geometry.Image(np.ascontiguousarray(rgb, dtype=np.float32) / 255.0)
        return o3d.t.geometry.RGBDImage(color, o3d.t.geometry.Image(np.ascontiguousarray(depth, dtype=np.float32)))

    def _pyramid(self, depth: np.ndarray) -> DepthPyramid:
        # Reused when the depth equals the last current frame's, compared by value (a copy is kept),
        # so a caller that refills one buffer in place never gets a stale pyramid.
        if self._last is not None and np.array_equal(self._last[0], depth):
            return self._last[1]
        return depth_pyramid(self._o3d, depth, self._K_np, len(self._iterations), self._depth_max, self._loss.depth_outlier_trunc)

    def _point_to_plane(self, prev_depth: np.ndarray, cur_depth: np.ndarray, guess: np.ndarray):
        """(T_prev_cur, fitness, inlier RMSE, iterations per scale) of the own coarse-to-fine loop."""
        o3d = self._o3d
        target, source = self._pyramid(prev_depth), self._pyramid(cur_depth)
        self._last = (np.array(cur_depth, copy=True), source)
        T = o3d.core.Tensor(guess)
        fitness, rmse, used = 0.0, float("inf"), []
        for level, cap in enumerate(self._iterations):
            n = 0
            while n < cap:
                res = o3d.t.pipelines.odometry.compute_odometry_result_point_to_plane(
                    source.vertex[level], target.vertex[level], target.normal[level], source.intrinsics[level],
                    T, self._loss.depth_outlier_trunc, self._loss.depth_huber_delta)
                n += 1
                T = res.transformation.matmul(T)
                fitness, rmse = float(res.fitness), float(res.inlier_rmse)
                delta = res.transformation.numpy()
                if np.linalg.norm(delta[:3, 3]) < self._min_step and np.radians(rotation_angle_deg(delta[:3, :3])) < self._min_step:
                    break
            used.append(n)
        return T.numpy().astype(np.float64), fitness, rmse, tuple(used)

    def estimate(self, prev_rgb, prev_depth, cur_rgb, cur_depth, init: np.ndarray | None = None) -> OdometryResult:
        """T_prev_cur between two frames (rgb [H,W,3] uint8, depth [H,W] metres). Never raises on bad motion."""
        o3d = self._o3d
        guess = np.eye(4) if init is None else np.asarray(init, dtype=np.float64)
        used: tuple[int, ...] = ()
        try:
            if self._min_step > 0:
                T, fitness, rmse, used = self._point_to_plane(prev_depth, cur_depth, guess)
            else:
                res = o3d.t.pipelines.odometry.rgbd_odometry_multi_scale(
                    self._rgbd(cur_rgb, cur_depth),
                    self._rgbd(prev_rgb, prev_depth),
                    self._K,
                    o3d.core.Tensor(guess),
                    1.0,
                    self._depth_max,
                    self._criteria,
                    self._method,
                    self._loss,
                )
                T = res.transformation.numpy().astype(np.float64)
                fitness, rmse = float(res.fitness), float(res.inlier_rmse)
        except RuntimeError as exc:  # Open3D raises when too few correspondences are found
            return OdometryResult(np.eye(4), 0.0, float("inf"), False, f"open3d: {exc}")
        if not np.isfinite(T).all():
            return OdometryResult(np.eye(4), fitness, rmse, False, "non-finite transform", used)
        step, angle = float(np.linalg.norm(T[:3, 3])), rotation_angle_deg(T[:3, :3])
        if fitness < self._min_fitness:
            return OdometryResult(T, fitness, rmse, False, f"fitness {fitness:.3f} < {self._min_fitness}", used)
        if step > self._max_translation or angle > self._max_rotation_deg:
            return OdometryResult(T, fitness, rmse, False, f"implausible motion {step:.3f} m / {angle:.1f} deg", used)
        return OdometryResult(T, fitness, rmse, True, "", used)


def constant_velocity(T_w_prev2: np.ndarray, T_w_prev: np.ndarray) -> np.ndarray:
    """Constant-velocity prediction T_w_prev @ (T_w_prev2^-1 T_w_prev)."""
    from cokoslam.geometry.se3 import invert

    return T_w_prev @ (invert(T_w_prev2) @ T_w_prev)
