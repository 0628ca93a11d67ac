"""Consistency checks of RGB-D data against its poses (used by tests and `coko dataset` tooling).

Independent of `cokoslam.geometry.projection` on purpose: this is the check that dataset loading
(pose direction, intrinsics, depth scale) is right, so it must not share code with what it checks.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics


@dataclass(frozen=True)
class DepthAgreement:
    fraction_within: float  # share of co-visible pixels whose depths agree within the tolerance
    covisible: int  # pixels of frame i whose point lands on a valid depth pixel of frame j
    median_error_m: float


def depth_agreement(
    depth_i: np.ndarray,  # [H, W] float metres, 0 = invalid
    depth_j: np.ndarray,  # [H, W]
    intrinsics: Intrinsics,
    pose_i: np.ndarray,  # [4, 4] camera-to-world
    pose_j: np.ndarray,  # [4, 4] camera-to-world (same world as pose_i)
    tolerance_m: float = 0.01,
) -> DepthAgreement:
    """Back-project frame i's valid depth, move it into camera j, project to the nearest pixel and
    compare the predicted depth with frame j's measured depth there."""
    fx, fy, cx, cy = intrinsics.fx, intrinsics.fy, intrinsics.cx, intrinsics.cy
    v, u = np.nonzero(depth_i > 0)
    z = depth_i[v, u].astype(np.float64)
    points_i = np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], axis=1)  # [N, 3]
    T_j_i = invert(pose_j) @ pose_i
    points_j = points_i @ T_j_i[:3, :3].T + T_j_i[:3, 3]  # [N, 3]
    in_front = points_j[:, 2] > 1e-6
    points_j = points_j[in_front]
    uj = np.rint(fx * points_j[:, 0] / points_j[:, 2] + cx).astype(np.int64)
    vj = np.rint(fy * points_j[:, 1] / points_j[:, 2] + cy).astype(np.int64)
    height, width = depth_j.shape
    inside = (uj >= 0) & (uj < width) & (vj >= 0) & (vj < height)
    measured = depth_j[vj[inside], uj[inside]]
    predicted = points_j[inside, 2]
    valid = measured > 0
    error = np.abs(predicted[valid] - measured[valid])
    if error.size == 0:
        return DepthAgreement(0.0, 0, float("nan"))
    return DepthAgreement(float((error <= tolerance_m).mean()), int(error.size), float(np.median(error)))
