"""Pairwise submap registration without an initial pose (DESIGN §5, paper §3.3).

Coarse: voxel downsample, normals, FPFH, RANSAC on mutual feature matches with edge-length and
distance checkers. Fine: point-to-plane ICP on the (lightly downsampled) full clouds starting from
RANSAC. Accepted when the ICP fitness and inlier RMSE pass, and ICP stayed close to RANSAC
(a consistency check: a good coarse match needs only a small fine correction). The information
matrix comes from the ICP correspondences (Open3D), rescaled to an effective number of
independent points so that thousands of correlated correspondences do not claim millimetre
certainty.

Metric parameters are the reference (Replica) values times `scene_scale`.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np

from cokoslam.geometry.se3 import rotation_angle_deg

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RegistrationParams:
    voxel_size: float = 0.02
    normal_radius: float = 0.04
    fpfh_radius: float = 0.10
    ransac_distance: float = 0.03
    ransac_iterations: int = 100_000
    ransac_confidence: float = 0.999
    edge_length_ratio: float = 0.9
    icp_distance: float = 0.005
    icp_iterations: int = 500
    min_fitness: float = 0.35
    max_inlier_rmse: float = 0.01
    max_icp_correction_m: float = 0.10
    max_icp_correction_deg: float = 10.0
    information_points: int = 200
    seed: int = 0

    def scaled(self, s: float) -> "RegistrationParams":
        from dataclasses import replace

        return replace(
            self,
            voxel_size=self.voxel_size * s,
            normal_radius=self.normal_radius * s,
            fpfh_radius=self.fpfh_radius * s,
            ransac_distance=self.ransac_distance * s,
            icp_distance=self.icp_distance * s,
            max_inlier_rmse=self.max_inlier_rmse * s,
            max_icp_correction_m=self.max_icp_correction_m * s,
        )


@dataclass(frozen=True)
class RegistrationResult:
    T_target_source: np.ndarray  # [4, 4]: p_target = T p_source (anchor camera frames)
    fitness: float
    inlier_rmse: float
    ransac_fitness: float
    n_correspondences: int
    information: np.ndarray  # [6, 6], tangent order (rotation, translation) as GTSAM Pose3
    accepted: bool
    reason: str
    seconds: float


def _cloud(points: np.ndarray, colors: np.ndarray | None = None):
    import open3d as o3d

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
    return pc


def _features(pc, p: RegistrationParams):
    import open3d as o3d

    down = pc.voxel_down_sample(p.voxel_size)
    down.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius, max_nn=30))
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=p.fpfh_radius, max_nn=100))
    return down, fpfh


def register(source_points: np.ndarray, target_points: np.ndarray, p: RegistrationParams = RegistrationParams()) -> RegistrationResult:
    """Register two clouds [M, 3] (each in its own anchor camera frame) with no initial guess."""
    import open3d as o3d

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    fail = lambda reason, T=np.eye(4), rf=0.0: RegistrationResult(T, 0.0, float("inf"), rf, 0, np.zeros((6, 6)), False, reason, time.perf_counter() - t0)  # noqa: E731
    if len(source_points) < 100 or len(target_points) < 100:
        return fail(f"too few points ({len(source_points)}, {len(target_points)})")
    o3d.utility.random.seed(p.seed)
    src, tgt = _cloud(source_points), _cloud(target_points)
    src_down, src_fpfh = _features(src, p)
    tgt_down, tgt_fpfh = _features(tgt, p)
    if len(src_down.points) < 10 or len(tgt_down.points) < 10:
        return fail("too few points after downsampling")
    ransac = reg.registration_ransac_based_on_feature_matching(
        src_down, tgt_down, src_fpfh, tgt_fpfh, True, p.ransac_distance,
        reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length_ratio), reg.CorrespondenceCheckerBasedOnDistance(p.ransac_distance)],
        reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence),
    )
    T_coarse = np.asarray(ransac.transformation)
    if ransac.fitness <= 0:
        return fail("RANSAC found no consistent match")
    # Fine stage on clouds at half the coarse voxel: dense enough for ICP, far cheaper than raw.
    src_fine = src.voxel_down_sample(p.voxel_size / 2)
    tgt_fine = tgt.voxel_down_sample(p.voxel_size / 2)
    tgt_fine.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius, max_nn=30))
    icp = reg.registration_icp(src_fine, tgt_fine, p.icp_distance, T_coarse, reg.TransformationEstimationPointToPlane(),
                               reg.ICPConvergenceCriteria(1e-9, 1e-9, p.icp_iterations))
    T = np.asarray(icp.transformation).copy()
    n_corr = len(icp.correspondence_set)
    info = np.zeros((6, 6))
    if n_corr > 0:
        raw = reg.get_information_matrix_from_point_clouds(src_fine, tgt_fine, p.icp_distance, T)
        # Open3D sums J^T J over correspondences with unit noise; rescale to `information_points`
        # independent observations with noise sigma = icp_distance.
        info = np.asarray(raw) * (min(n_corr, p.information_points) / n_corr) / (p.icp_distance**2)
    dT = np.linalg.inv(T_coarse) @ T
    correction_m, correction_deg = float(np.linalg.norm(dT[:3, 3])), rotation_angle_deg(dT[:3, :3])
    reasons = []
    if icp.fitness < p.min_fitness:
        reasons.append(f"fitness {icp.fitness:.3f} < {p.min_fitness}")
    if icp.inlier_rmse > p.max_inlier_rmse:
        reasons.append(f"inlier RMSE {icp.inlier_rmse:.4f} > {p.max_inlier_rmse}")
    if correction_m > p.max_icp_correction_m or correction_deg > p.max_icp_correction_deg:
        reasons.append(f"ICP moved {correction_m:.3f} m / {correction_deg:.1f} deg from RANSAC")
    return RegistrationResult(T, float(icp.fitness), float(icp.inlier_rmse), float(ransac.fitness), n_corr, info,
                              not reasons, "; ".join(reasons) or "ok", time.perf_counter() - t0)
