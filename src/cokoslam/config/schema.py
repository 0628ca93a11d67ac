"""Typed configuration sections (pydantic). The defaults here are the single source of defaults.

Defaults are the reference values of DESIGN §4-§5 (the authors' Replica setting). Shipped YAML files
in `cokoslam/configs/` override only what differs (Aria, TUM, ICL, and the reduced CPU `synthetic`
default). Classes and native code never read these objects directly: only `build_<thing>(cfg)`
factories do, and they pass typed scalars on.
"""

from __future__ import annotations

import logging
from typing import Literal

from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator


class Section(BaseModel):
    """Base of every section: unknown keys are errors, assignments are validated."""

    model_config = ConfigDict(extra="forbid", validate_assignment=True)


TopicNames = str | list[str] | None


class RosbagConfig(Section):
    """Options of the `rosbag` kind (ROS 1 .bag, ROS 2 sqlite3 / MCAP; cokoslam.datasets.rosbag). A topic
    option is one name, or a list with one name per agent; null: auto-detected when unambiguous."""

    rgb_topic: TopicNames = Field(None, description="colour topic(s): sensor_msgs/Image rgb8, bgr8, rgba8, bgra8, mono8 or CompressedImage JPEG/PNG")
    depth_topic: TopicNames = Field(None, description="depth topic(s): Image 16UC1 (mm, or raw / dataset.depth_scale) or 32FC1 (m), or CompressedImage compressedDepth")
    camera_info_topic: TopicNames = Field(None, description="sensor_msgs/CameraInfo topic(s) for the intrinsics (null: the one beside the colour topic)")
    intrinsics: tuple[float, float, float, float] | None = Field(None, description="[fx, fy, cx, cy] of the colour images at their stored size, instead of CameraInfo")
    gt_topic: TopicNames = Field(None, description="ground truth: a PoseStamped or Odometry topic (no leading / = inside each agent's namespace), or the TF topic with gt_frame (null: /tf)")
    gt_frame: TopicNames = Field(None, description="ground truth from TF: the camera's (optical) child frame(s)")
    gt_parent_frame: str | None = Field(None, description="TF frame the gt_frame chain starts from (null: the root of its tree)")
    max_dt: float = Field(0.02, gt=0, description="seconds: rgb/depth pairs are matched by header stamp, nearest first, within this")
    pose_max_dt: float = Field(0.05, gt=0, description="seconds: a frame keeps ground truth only with a sample this close (others are dropped)")
    bags: list[str] | None = Field(None, description="bags inside dataset.path, one or more agents each (null: dataset.path is a bag, or every bag in that folder)")

    def loader_kwargs(self) -> dict:
        """The options that differ from the defaults, as the loader's keyword arguments."""
        kwargs = {k: v for k, v in self.model_dump(exclude_defaults=True).items() if k != "intrinsics"}
        if self.intrinsics is not None:
            kwargs.update(zip(("fx", "fy", "cx", "cy"), self.intrinsics))
        return kwargs


class DatasetConfig(Section):
    kind: str = Field("auto", description="dataset loader (replica_multiagent, aria_multiagent, tum, icl, pose_txt, folder, rosbag) or auto")
    path: str | None = Field(None, description="dataset folder or ROS bag; the CLI's --dataset overrides it")
    resize: tuple[int, int] | None = Field(None, description="downscale frames to [width, height] (intrinsics adjusted)")
    stride: int = Field(1, ge=1, description="use every k-th frame")
    frame_limit: int | None = Field(None, ge=1, description="use at most this many frames per agent (after stride)")
    depth_scale: float | None = Field(None, gt=0, description="override the loader's depth scale (raw units per metre)")
    split_agents: int = Field(1, ge=1, description="make one recorded sequence this many agents on overlapping stretches, each at its own origin")
    split_overlap: float = Field(0.3, ge=0, lt=1, description="fraction of each split agent's frames shared with the next")
    rosbag: RosbagConfig = Field(default_factory=RosbagConfig, description="options of the rosbag kind")

    @model_validator(mode="after")
    def _rosbag_options_need_rosbag(self) -> "DatasetConfig":
        if self.kind not in ("auto", "rosbag") and self.rosbag.loader_kwargs():
            raise ValueError(f"dataset.rosbag options apply to kind rosbag (or auto), not {self.kind}")
        return self

    def loader_kwargs(self) -> dict:
        """Keyword arguments for `load_dataset` beyond path, kind and the load options."""
        kwargs = {} if self.depth_scale is None else {"depth_scale": self.depth_scale}
        return {**kwargs, **self.rosbag.loader_kwargs()}


class AgentConfig(Section):
    transmission: Literal["rd", "cd", "pcd"] = Field(
        "rd", description="what a finished submap carries for registration: rendered depth (Gaussians only), camera depth PNG, or point cloud"
    )
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="where tracking and mapping run: auto = CUDA when a GPU and gsplat are there, else CPU; cuda fails without them")
    overlap_mapping: bool = Field(
        False, description="map keyframes on a thread beside tracking (uses one more core); frames are then tracked against the submap "
        "as it was one keyframe earlier. Off: each keyframe is mapped before the next frame is tracked (the sequential, reference order)")


class TrackingConfig(Section):
    iterations: int = Field(60, ge=0, description="photometric refinement steps per frame")
    w_color: float = Field(0.95, ge=0, le=1, description="loss = w*L1(color) + (1-w)*L1(depth)")
    lr_rotation: float = Field(2e-4, gt=0)
    lr_translation: float = Field(2e-3, gt=0)
    odometry: Literal["open3d", "const_speed"] = Field("open3d", description="initial pose: Open3D multi-scale RGB-D odometry, or constant velocity")
    odometry_method: Literal["point_to_plane", "hybrid", "intensity"] = "point_to_plane"
    odometry_iterations: list[int] = Field(default_factory=lambda: [500, 500, 500], description="per scale, coarse to fine")
    odometry_depth_max: float = Field(10.0, gt=0)
    odometry_min_step: float = Field(
        0.0, ge=0, description="point-to-plane: stop a scale when its update is below this (metres and radians), with the previous "
        "frame's pyramid reused (agent/odometry.py); 0: Open3D's multi-scale function and its own stopping rule, as the reference")
    second_odometry_method: Literal["none", "point_to_plane", "hybrid", "intensity"] = Field(
        "hybrid", description="tried as another candidate when the first odometry fails or disagrees with constant velocity (needs select_init)")
    second_odometry_gate: float = Field(0.02, ge=0, description="metres of disagreement with constant velocity that trigger the second odometry")
    odometry_max_translation: float = Field(0.2, gt=0, description="metres per frame above which odometry counts as failed")
    init_error_ratio: float = Field(5.0, gt=0, description="iterations are multiplied when the initial loss exceeds this x the running median")
    extra_iterations_factor: int = Field(2, ge=1)
    filter_outlier_depth: bool = True
    outlier_depth_factor: float = Field(50.0, gt=0, description="depth residuals above this x median are masked")
    alpha_power: float = Field(3.0, ge=0, description="per-pixel loss weight alpha^p (soft alpha)")
    mask_invalid_depth: bool = Field(False, description="also mask the colour loss where depth is invalid")
    converge_tol: float = Field(0.0, ge=0, description="stop early when the best loss improved by less than this fraction over converge_patience steps (0 = never; the reference)")
    converge_patience: int = Field(5, ge=1)
    gn_iterations: int = Field(0, ge=0, description="Levenberg-Marquardt steps on the pose before the photometric steps, each one native pass accumulating the normal equations of the robust tracking residual (rasterizer/pose_gn.py; 0 = off, the reference)")
    gn_pixel_step: int = Field(1, ge=1, description="Gauss-Newton: use every k-th row and column")
    gn_fine_iterations: int = Field(0, ge=0, description="Gauss-Newton: then this many steps on every (k/2)-th row and column")
    gn_huber_color: float = Field(0.01, gt=0, description="Gauss-Newton: Huber threshold of the colour residual (colour in [0, 1])")
    gn_huber_depth: float = Field(0.01, gt=0, description="Gauss-Newton: Huber threshold of the depth residual (metres)")
    gn_depth_outlier: float = Field(0.1, gt=0, description="Gauss-Newton: depth residuals above this (metres) are ignored")
    gn_min_step: float = Field(1e-5, gt=0, description="Gauss-Newton: stop when the step is below this (metres, radians)")
    select_init: bool = Field(True, description="pick the initial pose among odometry and constant velocity by the residual against the submap (false: odometry whenever it succeeds)")


class MappingConfig(Section):
    iterations: int = Field(50, ge=0, description="optimisation iterations for a keyframe of an existing submap")
    new_submap_iterations: int = Field(1000, ge=0, description="iterations for the first keyframe of a new submap")
    new_submap_points: int = Field(60000, ge=0, description="random pixels seeded for a new submap")
    new_submap_gradient_points: int = Field(5000, ge=0, description="gradient-weighted pixels seeded for a new submap")
    keyframe_seed_fraction: float = Field(1.0, gt=0, le=1, description="a keyframe of an existing submap seeds this random fraction of the pixels it does not explain (1 = all of them, the reference)")
    keyframe_seed_edges: bool = Field(True, description="with keyframe_seed_fraction < 1: keep every unexplained pixel on an image edge (Canny, as a new submap seeds) and sample the fraction from the rest")
    seed_alpha_threshold: float = Field(0.6, ge=0, le=1, description="seed where rendered alpha is below this")
    seed_depth_outlier_factor: float = Field(40.0, gt=0, description="seed where rendered depth is behind by more than this x median error")
    seed_depth_factor: float = Field(1.005, gt=0, description="back-project seeds slightly behind the surface")
    init_opacity: float = Field(0.5, gt=0, lt=1)
    init_scale_factor: float = Field(0.05, gt=0, description="initial isotropic scale = sqrt(factor * mean squared 3-NN distance)")
    prune_opacity: float = Field(0.1, ge=0, lt=1)
    ssim_weight: float = Field(0.2, ge=0, le=1, description="rho in (1-rho)*L1 + rho*(1-SSIM)")
    lambda_color: float = Field(1.0, ge=0)
    lambda_depth: float = Field(1.0, ge=0)
    lambda_reg: float = Field(1.0, ge=0)
    lr_means: float = Field(9.6e-4, gt=0)
    lr_colors: float = Field(2.5e-3, gt=0)
    lr_opacities: float = Field(0.05, gt=0)
    lr_scales: float = Field(6e-3, gt=0)
    lr_quats: float = Field(1e-3, gt=0)
    keyframes_per_iteration: int = Field(0, ge=0, description="keyframes rendered per step: the current one plus random others; 0 = all (the reference)")


class KeyframingConfig(Section):
    mode: Literal["feature", "every_n"] = Field("feature", description="feature distance (the paper) or every n-th frame (MAGiC-SLAM baseline)")
    descriptor: Literal["dinov2", "efficientnet"] = "dinov2"
    descriptor_precision: Literal["auto", "float32", "bfloat16"] = Field(
        "auto", description="the descriptor network's matrix products: auto = bfloat16 where the CPU has bf16 instructions (AVX512-BF16, AMX), else float32 (benchmarks/bm_descriptor_precision.py)")
    threshold: float | None = Field(None, gt=0, description="alpha: a frame is a keyframe when its cosine distance to every keyframe of the submap is >= this (null: the descriptor's calibrated value, docs/descriptors.md)")
    new_submap_threshold: float | None = Field(None, gt=0, description="new submap when the cosine distance to the submap's first frame exceeds this ... (null: calibrated)")
    min_keyframes_per_submap: int = Field(10, ge=1, description="... and the submap holds at least this many keyframes")
    max_keyframes_per_submap: int = Field(30, ge=1, description="upper bound: a submap never grows beyond this")
    every_n: int = Field(5, ge=1, description="baseline: keyframe every n-th frame")
    new_submap_every: int = Field(50, ge=1, description="baseline: new submap every m frames")

    @model_validator(mode="after")
    def _bounds(self) -> "KeyframingConfig":
        if self.max_keyframes_per_submap < self.min_keyframes_per_submap:
            raise ValueError("max_keyframes_per_submap must be >= min_keyframes_per_submap")
        return self


class CompactionConfig(Section):
    enabled: bool = True
    phase: Literal["finalize", "mapping", "both"] = Field(
        "finalize", description="finalize: once per finished submap over all its keyframes; mapping: inside every mapping call (the paper's Algorithm 1 placement)")
    finalize_iterations: int = Field(300, ge=0, description="finalize phase: optimisation steps over the submap's keyframes")
    finalize_kappa: float = Field(0.68, gt=0, le=1, description="finalize phase: keep this fraction of the submap's Gaussians")
    finalize_start: float = Field(0.0, ge=0, le=1, description="finalize phase: ADMM window start (fraction of its steps)")
    finalize_end: float = Field(0.4, ge=0, le=1, description="finalize phase: window end; the remaining steps let the kept Gaussians recover")
    finalize_keyframes_per_iteration: int | None = Field(
        None, ge=0, description="finalize phase: random keyframes rendered per step (0 = all); null: mapping.keyframes_per_iteration")
    delta: float = Field(5e-4, gt=0, description="ADMM penalty parameter")
    kappa: float = Field(0.95, gt=0, le=1, description="target: keep this fraction of the Gaussians per mapping call")
    epsilon: float = Field(0.005, ge=0, description="stop when ||a - z||^2 <= epsilon")
    start: float = Field(0.7, ge=0, le=1, description="window start, fraction of a mapping call's iterations")
    end: float = Field(0.95, ge=0, le=1, description="window end (zeroed Gaussians removed here)")

    @model_validator(mode="after")
    def _window(self) -> "CompactionConfig":
        if self.end <= self.start:
            raise ValueError("compaction.end must be greater than compaction.start")
        if self.finalize_end <= self.finalize_start:
            raise ValueError("compaction.finalize_end must be greater than compaction.finalize_start")
        return self


class ServerConfig(Section):
    loop_rule: Literal["percentile", "nearest"] = Field("percentile", description="the paper's percentile test, or the authors' nearest-neighbour rule")
    loop_percentile: float = Field(50.0, ge=0, le=100, description="p of the percentile test")
    loop_nearest_min_cos: float = Field(0.95, ge=-1, le=1, description="nearest rule: cosine above which a loop is proposed")
    skip_adjacent: bool = Field(True, description="skip the immediately adjacent submaps of the same agent")
    max_candidates_per_submap: int = Field(3, ge=1)
    loop_rank: Literal["similarity", "margin"] = Field(
        "similarity", description="percentile rule: rank candidates by the most similar keyframe pair's cosine, or by the largest percentile margin")


class RegistrationConfig(Section):
    method: Literal["global", "icp_from_odometry"] = Field(
        "global", description="FPFH + RANSAC then ICP with no initial pose, or ICP from the agents' own odometry frames (MAGiC-SLAM; the magic preset)")
    scene_scale: float = Field(1.0, gt=0, description="metric parameters below are multiplied by this (tuned for Replica = 1)")
    voxel_size: float = Field(0.02, gt=0)
    normal_radius: float = Field(0.04, gt=0)
    fpfh_radius: float = Field(0.10, gt=0)
    ransac_distance: float = Field(0.03, gt=0)
    ransac_iterations: int = Field(100_000, ge=1)
    ransac_confidence: float = Field(0.999, gt=0, lt=1)
    edge_length_ratio: float = Field(0.9, gt=0, lt=1)
    icp_distance: float = Field(0.005, gt=0)
    icp_iterations: int = Field(500, ge=1)
    polish_iterations: int = Field(
        30, ge=0, description="an accepted pose is polished by two more point-to-plane ICP stages at 1/2 and 1/4 of icp_distance "
        "(voxels 1/8 and 1/16 of voxel_size), at most this many iterations each; 0: off. The acceptance tests stay on the tuned stage. "
        "Measured (benchmarks/bm_loop_accuracy.py, 12 rd loops of the demo scene): loop error median 1.82 -> 1.14 cm, ~3 s a loop")
    min_fitness: float = Field(0.35, ge=0, le=1)
    max_inlier_rmse_ratio: float = Field(
        0.65, gt=0, le=1, description="reject when ICP's inlier RMSE exceeds this fraction of icp_distance (scene-free). Inliers scattered "
        "at random within the ICP distance give 0.71 (disc) to 0.77 (ball); measured right registrations 0.23-0.56, unrelated dense "
        "clouds that pass the fitness test 0.69-0.74 (server/registration.py). Lower it for clouds much finer than icp_distance (ICL test: 0.35)")
    rd_min_alpha: float = Field(0.9, ge=0, le=1, description="rendered-depth clouds keep pixels with alpha above this")
    rd_views: int = Field(8, ge=1, description="rd: keyframe renders fused into a submap's cloud (1 = the anchor view only, the paper; measured: anchor-only clouds of two agents overlap too little)")
    rd_normalize_depth: bool = Field(False, description="rd: divide rendered depth by alpha (biases depth: the mapper fits the undivided depth; server/clouds.py)")
    color_check: bool = Field(True, description="reject registrations whose matched points disagree in colour (rd, pcd)")
    color_tolerance: float = Field(0.05, gt=0, description="mean absolute RGB difference under which a matched point agrees")
    min_color_agreement: float = Field(0.8, ge=0, le=1, description="fraction of matched points that must agree in colour")
    keypoints: bool = Field(
        True, description="coarse pose from SIFT matches between the two submaps' rendered keyframes (our addition, server/keypoints.py), "
        "FPFH + RANSAC (the paper) only when they give fewer than min_keypoint_inliers; false: FPFH only")
    keypoint_ratio: float = Field(0.8, gt=0, le=1, description="Lowe's ratio test for keypoint matches")
    fpfh_fallback: bool = Field(
        True, description="with keypoints: FPFH + RANSAC when the keypoints give fewer than min_keypoint_inliers (false: such a pair is "
        "rejected without it). Measured on the synthetic scenes (7 demo runs): 0 of 34 fallback registrations accepted, 13-84 s of "
        "registration each run (BENCHMARKS.md, \"The FPFH fallback\")")
    keypoint_distance: float = Field(0.0125, gt=0, description="RANSAC inlier distance of matched 3D keypoints (x scene_scale)")
    min_keypoint_inliers: int = Field(20, ge=3, description="keypoint RANSAC inliers a coarse pose needs to be used")
    min_relative_fitness: float = Field(
        0.5, ge=0, le=1, description="keypoint coarse poses: instead of min_fitness, the ICP fitness over the share of source points "
        "within 4x icp_distance of the target (the overlap the pose implies) must reach this")

    max_inlier_rmse: float | None = Field(
        None, description="deprecated, ignored: the absolute bound of older configs (0.01, above the ICP distance, so it never rejected); "
        "kept so that their run folders still load. Use max_inlier_rmse_ratio")

    @model_validator(mode="after")
    def _warn_absolute_rmse(self):
        if self.max_inlier_rmse is not None:
            logging.getLogger(__name__).warning("registration.max_inlier_rmse is ignored: max_inlier_rmse_ratio (%s) bounds the RMSE",
                                                self.max_inlier_rmse_ratio)
        return self


class PoseGraphConfig(Section):
    robust_kernel: Literal["cauchy", "geman_mcclure", "huber", "none"] = "cauchy"
    kernel_scale: float = Field(1.0, gt=0)
    odometry_sigma_rot: float = Field(0.01, gt=0, description="radians")
    odometry_sigma_trans: float = Field(0.02, gt=0, description="metres")
    loop_sigma_rot: float = Field(0.0, ge=0, description="radians: error floor added to each loop's ICP covariance (0 = ICP's alone)")
    loop_sigma_trans: float = Field(0.0, ge=0, description="metres: the same for translation (server/pose_graph.py loop_information)")
    max_iterations: int = Field(100, ge=1)


class MergeConfig(Section):
    min_opacity: float = Field(0.005, ge=0, lt=1, description="drop Gaussians below this opacity when merging")
    carve_margin: float = Field(0.05, ge=0, description="metres: drop Gaussians of one submap floating this far in front of a surface another submap observed (0 = off)")
    carve_relative_margin: float = Field(0.02, ge=0, description="... or this fraction of that surface's depth, whichever is larger")
    carve_dedupe: bool = Field(False, description="also drop later submaps' Gaussians on surfaces an earlier submap observed (server/refine.py)")
    refine_iterations: int = Field(3000, ge=0)
    refine_min_passes: float = Field(
        0.0, ge=0, description="at least this many passes over the merged submaps' keyframe views (steps = max(refine_iterations, "
        "passes x views): the budget grows with the map; 0 = refine_iterations alone, as the paper)")
    refine_lr_means: float = Field(1.6e-4, gt=0)
    refine_lr_colors: float = Field(2.5e-3, gt=0)
    refine_lr_opacities: float = Field(0.0, ge=0, description="0 = colour and position only (the paper)")
    refine_lr_scales: float = Field(0.0, ge=0, description="log-scales refined too at this rate (0 = fixed, as the paper)")
    refine_coarse_fraction: float = Field(
        0.0, ge=0, le=1, description="the first this fraction of the refinement steps render at half resolution against 2x2-averaged "
        "targets; 0 = every step at full resolution, as the paper. Measured on the demo's map (benchmarks/bm_refine.py): a half-size "
        "step costs ~80 % of a full one (per-Gaussian work dominates), 0.5 saved 6-19 % of the time for -0.14 dB at the keyframes")
    prune_opacity: float = Field(0.005, ge=0, lt=1)
    device: Literal["auto", "cpu", "cuda"] = Field(
        "auto", description="where the merged map's refinement runs: auto = CUDA when a GPU and gsplat are there, else CPU; cuda fails without them")


class TransportConfig(Section):
    precision: Literal["fp32", "fp16"] = "fp32"
    gaussian_codec: Literal["float", "quantized"] = Field(
        "quantized", description="how a submap's Gaussians travel: quantized (the default) = transport/gaussian_codec.py (16-bit "
                                 "positions on the submap's box, smallest-three quaternions, 8-bit scales, opacity and colours, "
                                 "Morton order, LZMA2): 11.6 B a Gaussian on the demo, 0.004 dB below fp32 per submap and the same "
                                 "merged map (32.49 vs 32.48 dB, server replayed on the same submaps; BENCHMARKS.md \"Gaussian codec\"); "
                                 "float = five float tensors at `precision` (56 B a Gaussian at fp32)")
    ack_timeout_s: float = Field(5.0, gt=0, description="resend a submap not acknowledged within this")
    connect_timeout_s: float = Field(30.0, gt=0, description="an agent gives up when the server is not reachable within this")
    done_timeout_s: float = Field(120.0, gt=0, description="after its last frame, an agent waits this long for every acknowledgement")
    poses_timeout_s: float = Field(900.0, gt=0, description="then this long for the server's pose corrections (sent after the merge)")
    heartbeat_s: float = Field(1.0, gt=0)
    max_message_mb: float = Field(256.0, gt=0, description="MiB: the largest message the server accepts (its decoder's and Zenoh router's cap)")
    link_rate_mbit: float | None = Field(None, gt=0, description="optional link model: rate limit in Mbit/s")
    link_loss: float = Field(0.0, ge=0, lt=1, description="optional link model: message loss rate")
    link_duplicate: float = Field(0.0, ge=0, lt=1, description="optional link model (fault injection): probability a message is sent twice")
    link_reorder: float = Field(0.0, ge=0, lt=1, description="optional link model (fault injection): probability a message is held back "
                                                            "and sent after the next one")
    hmac_secret_file: str | None = Field(
        None, description="file holding a shared secret: every message is then HMAC-signed and verified (the secret itself never goes "
                          "into the config, which is copied into run folders); the environment variable COKO_HMAC_SECRET, when set, wins"
    )


class RasterConfig(Section):
    backend: Literal["auto", "cpu", "gsplat", "torch"] = "auto"
    tile_size: int = Field(16, ge=4, le=64)
    num_threads: int = Field(0, ge=0, description="0 = all cores")
    eps2d: float = Field(0.3, ge=0, description="screen-space low-pass (pixels^2)")


class LiveConfig(Section):
    """The live view in Rerun (cokoslam.live; needs the [live] extra). Off, nothing imports rerun."""

    enabled: bool = Field(False, description="log the run to Rerun: the merged map, trajectories, loops, keyframe thumbnails")
    recording: str = Field("live.rrd", description="file name of each process's recording: RUN/<name> (server), RUN/agent_<i>/<name>; "
                                                  "replay with `rerun RUN/live.rrd RUN/agent_*/live.rrd`")
    viewer: Literal["none", "spawn", "web"] = Field(
        "none", description="also stream to a viewer: none = the files only; spawn = start the native Rerun viewer (needs a display); "
                            "web = start `rerun --serve-web`, a web viewer at http://127.0.0.1:<web_port>")
    port: int = Field(9876, ge=1, le=65535, description="the viewer's gRPC port (Rerun's default), on this machine")
    web_port: int = Field(9090, ge=1, le=65535, description="viewer = web: the port of the web viewer")
    map_points: int = Field(50_000, ge=1, description="world/map draws at most this many Gaussians of the merged map (a random subset when it has more)")
    thumbnail_width: int = Field(80, ge=8, description="keyframe thumbnails are this many pixels wide (aspect kept)")

    @field_validator("recording")
    @classmethod
    def _plain_rrd_name(cls, v: str) -> str:
        if "/" in v or "\\" in v or not v.endswith(".rrd") or v == ".rrd":
            raise ValueError(f"live.recording must be a file name ending in .rrd (it goes into the run folder), got {v!r}")
        return v


class CokoConfig(Section):
    """The whole resolved configuration of a run."""

    name: str = "default"
    seed: int = 0
    agents: list[int] | None = Field(None, description="which agents of the dataset to run (default: all)")
    dataset: DatasetConfig = Field(default_factory=DatasetConfig)
    agent: AgentConfig = Field(default_factory=AgentConfig)
    tracking: TrackingConfig = Field(default_factory=TrackingConfig)
    mapping: MappingConfig = Field(default_factory=MappingConfig)
    keyframing: KeyframingConfig = Field(default_factory=KeyframingConfig)
    compaction: CompactionConfig = Field(default_factory=CompactionConfig)
    server: ServerConfig = Field(default_factory=ServerConfig)
    registration: RegistrationConfig = Field(default_factory=RegistrationConfig)
    pose_graph: PoseGraphConfig = Field(default_factory=PoseGraphConfig)
    merge: MergeConfig = Field(default_factory=MergeConfig)
    transport: TransportConfig = Field(default_factory=TransportConfig)
    raster: RasterConfig = Field(default_factory=RasterConfig)
    live: LiveConfig = Field(default_factory=LiveConfig)

    @field_validator("agents")
    @classmethod
    def _unique_agents(cls, v: list[int] | None) -> list[int] | None:
        if v is not None:
            if not v:
                raise ValueError("agents must not be empty (use null for all agents)")
            if len(set(v)) != len(v) or min(v) < 0:
                raise ValueError("agents must be distinct non-negative ids")
        return v
