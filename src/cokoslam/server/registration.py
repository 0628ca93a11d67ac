"""Pairwise submap registration without an initial pose (DESIGN §5, paper §3.3).

Coarse: voxel downsample, normals, FPFH, RANSAC on mutual feature matches with edge-length and
distance checkers. Fine: point-to-plane ICP on the (lightly downsampled) full clouds starting from
RANSAC, coarse to fine. Accepted when the ICP fitness and inlier RMSE pass, and either the colour
check passes (below) or, for clouds without colours, ICP stayed close to RANSAC (a consistency
check: a good coarse match needs only a small fine correction). The information
matrix comes from the ICP correspondences (Open3D), rescaled to an effective number of
independent points so that thousands of correlated correspondences do not claim millimetre
certainty, and carried into the pose graph's coordinates (`pose_graph.information_left_to_right`).

Inlier RMSE check: every ICP inlier lies within icp_distance d, so an absolute RMSE bound at or
above d can never fail. The bound is a fraction of d instead (max_inlier_rmse_ratio, 0.65).
Inliers that are near each other only by chance (ICP converged on unrelated or misaligned
geometry) are spread over the correspondence ball: RMSE = sqrt(1/2) d = 0.71 d on a disc, sqrt(3/5)
d = 0.77 d in a ball. Measured (point-to-point RMSE / d): right registrations 0.23-0.27 (ICL-NUIM
frames, d = 4x the fine voxel; synthetic room) and 0.46-0.56 (demo rd clouds, scene_scale 8, fine
voxel = d: the sampling alone gives ~0.41 d); unrelated dense clouds accepted by fitness 0.69-0.74,
misaligned room ICP 0.69-0.72. Plane-on-plane wrong matches in rooms (the demo's, 0.54-0.56) are
geometrically consistent: no residual test separates them, the colour check does.

Colour check (when both clouds carry colours, rd and pcd): the fraction of ICP correspondences
whose colours agree (mean absolute RGB difference <= color_tolerance) must reach
min_color_agreement. It assumes the agents' cameras see similar colours; raise the tolerance for
cameras with very different exposure. Geometry alone is ambiguous in rooms: floors and walls let
wrong transforms reach the fitness of right ones (demo scene, scene_scale 8: fitness 0.31-0.58 for
matches metres off, 0.47-0.64 for right ones), while colours separate them clearly (agreement
0.11-0.28 vs 0.91-0.94).

Keypoint coarse pose (our addition, `registration.keypoints`): the pipeline matches SIFT keypoints
of the two submaps' rendered keyframes (server/keypoints.py) and passes the 3D matches; RANSAC on
them, refitted on its inliers, replaces FPFH + RANSAC when it has at least min_keypoint_inliers.
Such a pose is accepted on ICP's fitness relative to the overlap it implies (min_relative_fitness)
instead of the absolute min_fitness, with the same colour and inlier-RMSE tests. Measured on the
demo scene of seed 1 (BENCHMARKS.md): FPFH put all 12 inter-agent proposals 1.35-6.65 m off;
with keypoints 6 of them end within 26 cm (benchmarks/bm_server.py's loop table), and the true pose's absolute fitness there is 0.18-0.29.

Polish (our addition, `registration.polish_iterations`): an accepted pose is refined by two more
point-to-plane ICP stages at half and a quarter of icp_distance, on clouds at 1/8 and 1/16 of the
coarse voxel; the acceptance tests stay on the tuned stage, whose thresholds were set there. The
demo's x8 scale fits its rd clouds' spacing at ~x3.7, so the tuned stage stops where its voxels
do: 1.8 cm off on the demo's rd loops, 1.1 cm after the polish (benchmarks/bm_loop_accuracy.py).

Metric parameters are the reference (Replica) values times `scene_scale`.
"""

from __future__ import annotations

import logging
import time
from collections import OrderedDict
from collections.abc import Callable, Hashable
from dataclasses import dataclass, replace

import numpy as np

from cokoslam.config.params import schema_defaults
from cokoslam.config.schema import RegistrationConfig
from cokoslam.geometry.se3 import rotation_angle_deg, transform_points
from cokoslam.server.pose_graph import information_left_to_right
from cokoslam.threads import open3d

log = logging.getLogger(__name__)

# The colour check needs enough correspondences whose both points carry a colour (cd clouds have
# uncoloured points); with fewer it cannot verify the pose and the loop is rejected.
MIN_COLORED_CORRESPONDENCES = 100
MIN_COLORED_FRACTION = 0.2
KEYPOINT_RANSAC_CONFIDENCE = 0.99999
# The overlap a pose implies: the share of source points within this many ICP distances of the target.
OVERLAP_DISTANCE_FACTOR = 4.0


@dataclass(frozen=True)
@schema_defaults(RegistrationConfig)
class RegistrationParams:
    """The registration.* keys of the same names (defaults: config/schema.py RegistrationConfig), unscaled
    until `scaled(scene_scale)`, and a few bounds that are not configurable."""

    voxel_size: float
    normal_radius: float
    fpfh_radius: float
    ransac_distance: float
    ransac_iterations: int
    ransac_confidence: float
    edge_length_ratio: float
    icp_distance: float
    icp_iterations: int
    polish_iterations: int
    min_fitness: float
    max_inlier_rmse_ratio: float  # fraction of icp_distance
    color_tolerance: float
    min_color_agreement: float
    keypoints: bool  # the pipeline matches rendered-keyframe keypoints and passes them to `register`
    fpfh_fallback: bool  # FPFH + RANSAC when the keypoint matches give too few inliers
    keypoint_ratio: float
    keypoint_distance: float
    min_keypoint_inliers: int
    min_relative_fitness: float
    max_icp_correction_m: float = 0.10
    max_icp_correction_deg: float = 10.0
    information_points: int = 200
    seed: int = 0

    def scaled(self, s: float) -> "RegistrationParams":
        return replace(
            self,
            voxel_size=self.voxel_size * s,
            normal_radius=self.normal_radius * s,
            fpfh_radius=self.fpfh_radius * s,
            ransac_distance=self.ransac_distance * s,
            icp_distance=self.icp_distance * s,
            keypoint_distance=self.keypoint_distance * s,
            max_icp_correction_m=self.max_icp_correction_m * s,
        )


@dataclass(frozen=True)
class RegistrationResult:
    T_target_source: np.ndarray  # [4, 4]: p_target = T p_source (anchor camera frames)
    fitness: float
    inlier_rmse: float
    ransac_fitness: float
    n_correspondences: int
    information: np.ndarray  # [6, 6] for xi = (rotation, translation) with T' = T_target_source @ Exp(xi) (GTSAM's local coordinates)
    accepted: bool
    reason: str
    seconds: float
    color_agreement: float | None = None  # fraction of ICP correspondences with agreeing colours (None: no colours)
    coarse: str = "fpfh"  # where the coarse pose came from: "keypoints" (rendered-keyframe matches) or "fpfh" (the paper)
    keypoint_inliers: int | None = None  # keypoint RANSAC inliers (None: no keypoint matches given)
    relative_fitness: float | None = None  # keypoint poses: ICP fitness / the overlap the pose implies


def _cloud(points: np.ndarray, colors: np.ndarray | None = None):
    o3d = open3d()

    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, dtype=np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, dtype=np.float64))
    return pc


class RegistrationCloud:
    """A registration cloud (points [M, 3], colours [M, 3] in [0, 1] or None) and its thinned copies.

    Each voxel level, with or without normals at a radius, is computed on first use and kept: the
    server registers one submap in several loops, and the fine stages' downsampling and normal
    estimation were a quarter of its registration time. Open3D's voxel downsampling and normal
    estimation are deterministic, so a kept level is what a fresh computation gives (the points
    do not depend on whether the cloud carries colours). Levels are read only, never modified."""

    def __init__(self, points: np.ndarray, colors: np.ndarray | None = None) -> None:
        self.points = np.asarray(points, dtype=np.float64)
        self.colors = None if colors is None else np.asarray(colors, dtype=np.float64)
        self._full = None
        self._levels: dict[tuple[float, float | None], object] = {}

    def __len__(self) -> int:
        return len(self.points)

    def full(self):
        """The whole cloud as an Open3D point cloud."""
        if self._full is None:
            self._full = _cloud(self.points, self.colors)
        return self._full

    def level(self, voxel: float, normal_radius: float | None = None):
        """The cloud voxel-downsampled at `voxel` (Open3D), with normals (hybrid search: `normal_radius`,
        30 neighbours) when a radius is given."""
        key = (float(voxel), None if normal_radius is None else float(normal_radius))
        if key not in self._levels:
            down = self.full().voxel_down_sample(voxel)
            if normal_radius is not None:
                down.estimate_normals(open3d().geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
            self._levels[key] = down
        return self._levels[key]


class RegistrationCloudCache:
    """The RegistrationClouds of the `max_entries` most recently used keys (submaps), levels and all
    (about 30 MB a submap at the demo's sizes: a long run's submaps would not all fit)."""

    def __init__(self, max_entries: int = 16) -> None:
        self.max_entries = max_entries
        self._clouds: OrderedDict[Hashable, RegistrationCloud] = OrderedDict()

    def get(self, key: Hashable, points_and_colors: Callable[[], tuple[np.ndarray, np.ndarray | None]]) -> RegistrationCloud:
        """The kept cloud of `key`, or a new one from `points_and_colors()` (which may raise)."""
        if key in self._clouds:
            self._clouds.move_to_end(key)
        else:
            self._clouds[key] = RegistrationCloud(*points_and_colors())
            while len(self._clouds) > self.max_entries:
                self._clouds.popitem(last=False)
        return self._clouds[key]


def _features(cloud: RegistrationCloud, p: RegistrationParams):
    o3d = open3d()

    down = cloud.level(p.voxel_size, p.normal_radius)
    fpfh = o3d.pipelines.registration.compute_fpfh_feature(down, o3d.geometry.KDTreeSearchParamHybrid(radius=p.fpfh_radius, max_nn=100))
    return down, fpfh


def _failed(reason: str, t0: float) -> RegistrationResult:
    return RegistrationResult(np.eye(4), 0.0, float("inf"), 0.0, 0, np.zeros((6, 6)), False, reason, time.perf_counter() - t0)


def _input_clouds(source_points, target_points, source_colors, target_colors):
    """Both inputs as RegistrationClouds (arrays are wrapped, RegistrationClouds pass through with
    their own colours), and whether both carry colours: (src, tgt, use_colors)."""
    for cloud, colors, role in ((source_points, source_colors, "source"), (target_points, target_colors, "target")):
        if isinstance(cloud, RegistrationCloud) and colors is not None:
            raise ValueError(f"registration: {role} colours given beside a RegistrationCloud, which carries its own")
    src = source_points if isinstance(source_points, RegistrationCloud) else RegistrationCloud(source_points, source_colors)
    tgt = target_points if isinstance(target_points, RegistrationCloud) else RegistrationCloud(target_points, target_colors)
    return src, tgt, src.colors is not None and tgt.colors is not None


def register(source_points: np.ndarray | RegistrationCloud, target_points: np.ndarray | RegistrationCloud,
             p: RegistrationParams = RegistrationParams(), source_colors: np.ndarray | None = None,
             target_colors: np.ndarray | None = None,
             keypoint_matches: tuple[np.ndarray, np.ndarray] | None = None) -> RegistrationResult:
    """Register two clouds [M, 3] (each in its own anchor camera frame) with no initial guess.

    Colours [M, 3] in [0, 1], when given for both clouds, enable the colour check. A
    RegistrationCloud instead of an array brings its own colours and keeps its thinned levels for
    the next registration. `keypoint_matches`
    (source [m, 3], target [m, 3] matched 3D keypoints, server/keypoints.py): RANSAC on them gives
    the coarse pose when it finds at least min_keypoint_inliers; otherwise FPFH + RANSAC does
    (with p.fpfh_fallback; without it the pair is rejected)."""
    o3d = open3d()

    reg = o3d.pipelines.registration
    t0 = time.perf_counter()
    fail = lambda reason: _failed(reason, t0)  # noqa: E731
    if len(source_points) < 100 or len(target_points) < 100:
        return fail(f"too few points ({len(source_points)}, {len(target_points)})")
    o3d.utility.random.seed(p.seed)
    src, tgt, use_colors = _input_clouds(source_points, target_points, source_colors, target_colors)
    keypoint_inliers = None
    if keypoint_matches is not None:
        T_kp, keypoint_inliers = keypoint_coarse_pose(*keypoint_matches, p)
        if keypoint_inliers >= p.min_keypoint_inliers:
            return _refine_and_check(src, tgt, T_kp, float("nan"), p, use_colors, t0, check_correction=True, keypoint_inliers=keypoint_inliers)
        if not p.fpfh_fallback:
            return replace(fail(f"{keypoint_inliers} keypoint inliers < {p.min_keypoint_inliers}, no FPFH fallback"), coarse="keypoints",
                           keypoint_inliers=keypoint_inliers)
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
    res = _refine_and_check(src, tgt, T_coarse, float(ransac.fitness), p, use_colors, t0, check_correction=True)
    if keypoint_inliers is not None:
        res = replace(res, keypoint_inliers=keypoint_inliers)
    return res


def _pairs(idx: np.ndarray):
    """Open3D correspondences (i, i): source[i] is matched with target[i]."""
    o3d = open3d()

    return o3d.utility.Vector2iVector(np.repeat(np.asarray(idx, np.int32)[:, None], 2, axis=1))


def keypoint_coarse_pose(source: np.ndarray, target: np.ndarray, p: RegistrationParams) -> tuple[np.ndarray, int]:
    """(T_target_source [4, 4], inliers): RANSAC over matched 3D keypoints (source[i] <-> target[i]),
    then a least-squares refit on the inliers at keypoint_distance and at half of it."""
    o3d = open3d()

    reg = o3d.pipelines.registration
    if len(source) < 3:
        return np.eye(4), 0
    src, tgt = _cloud(source), _cloud(target)
    d = p.keypoint_distance
    ransac = reg.registration_ransac_based_on_correspondence(
        src, tgt, _pairs(np.arange(len(source))), d, reg.TransformationEstimationPointToPoint(False), 3,
        [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length_ratio), reg.CorrespondenceCheckerBasedOnDistance(d)],
        # Matches are few (hundreds): a high confidence costs little and stops RANSAC from settling on
        # a hypothesis with fewer inliers than the true pose has (measured with 0.999).
        reg.RANSACConvergenceCriteria(p.ransac_iterations, KEYPOINT_RANSAC_CONFIDENCE))
    T = np.asarray(ransac.transformation).copy()

    def inliers(T: np.ndarray, dist: float) -> np.ndarray:
        return np.flatnonzero(np.linalg.norm(transform_points(source, T) - target, axis=1) < dist)

    for dist in (d, d / 2):
        keep = inliers(T, dist)
        if len(keep) < 3:
            break
        T = np.asarray(reg.TransformationEstimationPointToPoint(False).compute_transformation(src, tgt, _pairs(keep)))
    return T, int(len(inliers(T, d)))


def register_from_guess(source_points: np.ndarray | RegistrationCloud, target_points: np.ndarray | RegistrationCloud, T_guess: np.ndarray,
                        p: RegistrationParams = RegistrationParams(), source_colors: np.ndarray | None = None,
                        target_colors: np.ndarray | None = None) -> RegistrationResult:
    """ICP only, from an initial guess (MAGiC-SLAM's registration, the `magic` preset's baseline).

    The guess comes from the agents' own odometry frames. Between agents that do not share an
    origin it is arbitrary, which is the failure this baseline shows."""
    t0 = time.perf_counter()
    if len(source_points) < 100 or len(target_points) < 100:
        return _failed(f"too few points ({len(source_points)}, {len(target_points)})", t0)
    src, tgt, use_colors = _input_clouds(source_points, target_points, source_colors, target_colors)
    return _refine_and_check(src, tgt, np.asarray(T_guess, dtype=np.float64), float("nan"), p, use_colors, t0, check_correction=False)


def _information(src_fine, tgt_fine, T: np.ndarray, n_corr: int, p: RegistrationParams) -> np.ndarray:
    """The pose's information matrix in the pose graph's coordinates (zero without correspondences)."""
    o3d = open3d()

    if n_corr == 0:
        return np.zeros((6, 6))
    raw = o3d.pipelines.registration.get_information_matrix_from_point_clouds(src_fine, tgt_fine, p.icp_distance, T)
    # Open3D sums J^T J over correspondences with unit noise; rescale to `information_points`
    # independent observations with noise sigma = icp_distance. Open3D's matrix is for a
    # perturbation on the left of T (target frame); the pose graph's factor wants the right.
    info = np.asarray(raw) * (min(n_corr, p.information_points) / n_corr) / (p.icp_distance**2)
    return information_left_to_right(info, T)


def _polish(src, tgt, T: np.ndarray, p: RegistrationParams) -> np.ndarray:
    """An accepted pose refined at finer scales: point-to-plane ICP at 1/2 and 1/4 of icp_distance on
    clouds at 1/8 and 1/16 of the coarse voxel. The tuned stage's distance is 4x the voxel its
    clouds are thinned to; on the demo's rd loops its poses were 1.8 cm off (median), these stages
    bring them to 1.1 cm (benchmarks/bm_loop_accuracy.py). A polish that moves the pose by more
    than icp_distance or 2 degrees slid somewhere else: the accepted pose is kept."""
    o3d = open3d()

    reg = o3d.pipelines.registration
    T_polished = T.copy()
    for distance, voxel in ((p.icp_distance / 2, p.voxel_size / 8), (p.icp_distance / 4, p.voxel_size / 16)):
        s, t = src.level(voxel), tgt.level(voxel, p.normal_radius / 4)
        T_polished = np.asarray(reg.registration_icp(s, t, distance, T_polished, reg.TransformationEstimationPointToPlane(),
                                                     reg.ICPConvergenceCriteria(1e-6, 1e-6, p.polish_iterations)).transformation).copy()
    dT = np.linalg.inv(T) @ T_polished
    if np.linalg.norm(dT[:3, 3]) > p.icp_distance or rotation_angle_deg(dT[:3, :3]) > 2.0:
        return T
    return T_polished


def _refine_and_check(src, tgt, T_coarse: np.ndarray, ransac_fitness: float, p: RegistrationParams, use_colors: bool, t0: float,
                      check_correction: bool, keypoint_inliers: int | None = None) -> RegistrationResult:
    """Coarse-to-fine point-to-plane ICP from T_coarse, then the acceptance tests.

    `keypoint_inliers` given (a keypoint coarse pose): the fitness test is relative to the overlap
    the pose implies. Fused multi-view clouds of two submaps overlap in part only, so at the true
    pose the absolute fitness of inter-agent pairs was 0.18-0.29 (seed 1 of the demo), below
    min_fitness; wrong FPFH poses that slide walls onto walls reach more. The keypoint matches
    already say which pose; the dense tests check that ICP converged (relative fitness) and that
    colours agree."""
    o3d = open3d()

    reg = o3d.pipelines.registration
    # Fine stage: point-to-plane ICP from the RANSAC pose, coarse to fine: 4x and 2x icp_distance on
    # clouds at half the coarse voxel, then icp_distance on clouds at a quarter of it. RANSAC on
    # coarse voxels can be tens of centimetres off; one ICP at the final small distance then has
    # too few correspondences to pull in and stops in a nearby minimum.
    T = T_coarse.copy()
    icp = None
    for factor, voxel in ((4.0, p.voxel_size / 2), (2.0, p.voxel_size / 2), (1.0, p.voxel_size / 4)):
        src_fine, tgt_fine = src.level(voxel), tgt.level(voxel, p.normal_radius)  # kept: the second stage reuses the first's
        icp = reg.registration_icp(src_fine, tgt_fine, factor * p.icp_distance, T, reg.TransformationEstimationPointToPlane(),
                                   reg.ICPConvergenceCriteria(1e-6, 1e-6, p.icp_iterations))
        T = np.asarray(icp.transformation).copy()
    n_corr = len(icp.correspondence_set)
    info = _information(src_fine, tgt_fine, T, n_corr, p)
    color_agreement = None
    colored = 0
    if use_colors and n_corr > 0:
        corr = np.asarray(icp.correspondence_set)
        diff = np.abs(np.asarray(src_fine.colors)[corr[:, 0]] - np.asarray(tgt_fine.colors)[corr[:, 1]]).mean(1)
        known = np.isfinite(diff)  # NaN: a point without colour (cd clouds where the submap's render has holes)
        colored = int(known.sum())
        if colored >= max(MIN_COLORED_CORRESPONDENCES, MIN_COLORED_FRACTION * n_corr):
            color_agreement = float((diff[known] <= p.color_tolerance).mean())
    dT = np.linalg.inv(T_coarse) @ T
    correction_m, correction_deg = float(np.linalg.norm(dT[:3, 3])), rotation_angle_deg(dT[:3, :3])
    reasons = []
    relative_fitness = None
    if keypoint_inliers is not None:
        overlap = reg.evaluate_registration(src_fine, tgt_fine, OVERLAP_DISTANCE_FACTOR * p.icp_distance, T).fitness
        relative_fitness = float(icp.fitness / overlap) if overlap > 0 else 0.0
        if relative_fitness < p.min_relative_fitness:
            reasons.append(f"fitness {icp.fitness:.3f} is {relative_fitness:.2f} of the implied overlap {overlap:.3f} < {p.min_relative_fitness}")
    elif icp.fitness < p.min_fitness:
        reasons.append(f"fitness {icp.fitness:.3f} < {p.min_fitness}")
    max_rmse = p.max_inlier_rmse_ratio * p.icp_distance
    if n_corr > 0 and icp.inlier_rmse > max_rmse:
        reasons.append(f"inlier RMSE {icp.inlier_rmse:.4f} > {max_rmse:.4f} ({p.max_inlier_rmse_ratio} x ICP distance)")
    # Without colours, a large ICP move from RANSAC is a sign of sliding into a wrong minimum. With
    # colours the final pose is verified directly, and RANSAC on coarse voxels is often this far off.
    if check_correction and not use_colors and (correction_m > p.max_icp_correction_m or correction_deg > p.max_icp_correction_deg):
        reasons.append(f"ICP moved {correction_m:.3f} m / {correction_deg:.1f} deg from RANSAC")
    if use_colors and color_agreement is None:
        reasons.append(f"too few coloured correspondences ({colored} of {n_corr}) for the colour check")
    elif use_colors and color_agreement < p.min_color_agreement:
        reasons.append(f"colour agreement {color_agreement:.2f} < {p.min_color_agreement}")
    if not reasons and p.polish_iterations > 0:
        T = _polish(src, tgt, T, p)
        info = _information(src_fine, tgt_fine, T, n_corr, p)
    return RegistrationResult(T, float(icp.fitness), float(icp.inlier_rmse), ransac_fitness, n_corr, info,
                              not reasons, "; ".join(reasons) or "ok", time.perf_counter() - t0, color_agreement,
                              "fpfh" if keypoint_inliers is None else "keypoints", keypoint_inliers, relative_fitness)
