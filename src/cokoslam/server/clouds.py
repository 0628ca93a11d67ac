"""The registration point cloud of a submap, per transmission mode (DESIGN §5, paper §3.3).

Every cloud is in the submap's *anchor camera frame* (its first keyframe's camera: OpenCV axes,
metres), so registering two clouds gives T_targetanchor_sourceanchor directly.

  rd  - render the submap's own Gaussians. The rasterizer returns the expected depth
        sum_i w_i z_i, which is pulled toward the camera wherever alpha < 1 (silhouettes, thin
        coverage); we keep only pixels with alpha >= min_alpha, so every point lies on a surface
        the submap is confident about (the authors' code kept every pixel), and optionally divide
        by alpha (`normalize`). Which depth is unbiased depends on how the map was fitted: our
        mapper fits sum_i w_i z_i itself to the measured depth, so Gaussians settle ~0.4 % behind
        the surface with alpha ~0.996 making up the difference. Measured on the demo scene (alpha
        >= 0.9): expected depth median error ~0.0 %, alpha-normalised +0.3 to +0.7 % (1-3 cm at
        4.5 m), which cost inter-agent registration 3-7 cm instead of ~1 cm. The pipeline
        therefore uses the expected depth (ServerParams.rd_normalize_depth = False); this
        function's default stays the textbook normalised depth.
        The paper renders the anchor view only (`views=1`). Because the server holds the whole
        submap, it may also render up to `views` of its keyframes (evenly spread, the anchor first)
        and fuse them in the anchor frame: the cloud then covers the whole submap, not one view,
        which is what makes submaps of different agents overlap enough to register (measured on
        the demo scene: anchor-view overlap of inter-agent pairs <= 25 %, multi-view 45-65 %).
        Colours come with it (rendered rgb / alpha) for registration's colour check.
  cd  - decode the transmitted lossless 16-bit depth PNG of the anchor keyframe; colours (for the
        colour check) from the submap rendered at the anchor, where that render is confident.
  pcd - the transmitted anchor point cloud (xyz, and rgb columns as colours).
"""

from __future__ import annotations

import logging

import cv2
import numpy as np
import torch

from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.projection import backproject_valid
from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.rasterizer import RasterSettings
from cokoslam.rasterizer.visibility import covisible_with
from cokoslam.threads import open3d
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

log = logging.getLogger(__name__)


REFERENCE_POINT_SPACING_M = 2.5 / 600.0  # Replica at full resolution: median depth / fx
REFERENCE_VOXEL_M = 0.02  # the reference registration voxel (RegistrationConfig.voxel_size at scene_scale 1)


def submap_model(msg: SubmapMessage) -> GaussianModel:
    """The submap's Gaussians as a model (raises ValueError for a submap without any)."""
    if msg.n_gaussians == 0:
        raise ValueError(f"submap ({msg.agent_id}, {msg.submap_id}): no Gaussians to render depth from (rd)")
    return GaussianModel.from_raw({k: torch.from_numpy(np.asarray(v, dtype=np.float32)) for k, v in msg.gaussians.items()})


@torch.no_grad()
def rendered_view(msg: SubmapMessage, render_cfg: RasterSettings, min_alpha: float, T_wc: np.ndarray | None = None,
                  model: GaussianModel | None = None, normalize: bool = True,
                  normalize_depth: bool | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Depth [H, W] (0 where alpha < min_alpha) and colour [H, W, 3] of the submap seen from T_wc
    (agent frame; default: the anchor). `normalize`: colour (and depth, unless `normalize_depth`
    says otherwise) divided by alpha."""
    model = submap_model(msg) if model is None else model
    T_wc = msg.anchor_pose if T_wc is None else T_wc
    viewmat = torch.as_tensor(invert(T_wc), dtype=model.dtype)
    out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, msg.intrinsics, viewmat, render_cfg)
    alpha = out.alpha.numpy().astype(np.float64)
    depth = out.depth.numpy().astype(np.float64)
    rgb = out.rgb.numpy().astype(np.float64)
    if normalize if normalize_depth is None else normalize_depth:
        depth = depth / np.maximum(alpha, 1e-6)
    if normalize:
        rgb = rgb / np.maximum(alpha, 1e-6)[..., None]
    keep = (alpha >= max(min_alpha, 1e-6)) & np.isfinite(depth) & (depth > 0)
    return np.where(keep, depth, 0.0), np.clip(rgb, 0.0, 1.0)


def rendered_depth(msg: SubmapMessage, render_cfg: RasterSettings, min_alpha: float, T_wc: np.ndarray | None = None) -> np.ndarray:
    """[H, W] alpha-normalised depth seen from T_wc (default: the anchor), 0 where alpha < min_alpha."""
    return rendered_view(msg, render_cfg, min_alpha, T_wc)[0]


def view_indices(n_keyframes: int, views: int) -> list[int]:
    """Up to `views` keyframe indices spread evenly over the submap, the anchor (0) first."""
    if views <= 1 or n_keyframes <= 1:
        return [0]
    return sorted(set(np.linspace(0, n_keyframes - 1, min(views, n_keyframes)).round().astype(int).tolist()))


def decode_depth_png(png: bytes, depth_scale: float, intr: Intrinsics) -> np.ndarray:
    """[H, W] metres from a 16-bit PNG (0 stays 0 = invalid); the size must match the intrinsics."""
    raw = cv2.imdecode(np.frombuffer(png, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if raw is None:
        raise ValueError("the depth PNG could not be decoded")
    if raw.dtype != np.uint16 or raw.ndim != 2:
        raise ValueError(f"the depth PNG must be 16-bit single channel, got {raw.dtype} {raw.shape}")
    if raw.shape != (intr.height, intr.width):
        raise ValueError(f"the depth PNG is {raw.shape[1]}x{raw.shape[0]}, the intrinsics say {intr.width}x{intr.height}")
    if not depth_scale > 0:
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    return raw.astype(np.float64) / depth_scale


def anchor_surface(msg: SubmapMessage, render_cfg: RasterSettings) -> np.ndarray:
    """[N] bool: the Gaussians of a `cd` submap on the surface its anchor's transmitted depth
    observes (`covisible_with`, the agent's own rule): the region the previous submap of its agent
    dropped before sending, as this submap mapped it again."""
    if msg.mode != "cd" or msg.depth_png is None:
        raise ValueError(f"submap ({msg.agent_id}, {msg.submap_id}): the anchor surface needs a cd submap with its depth PNG")
    if msg.n_gaussians == 0:
        return np.zeros(0, dtype=bool)
    depth = decode_depth_png(msg.depth_png, msg.depth_scale, msg.intrinsics)
    return covisible_with(submap_model(msg), msg.intrinsics, msg.anchor_pose, depth, render_cfg).cpu().numpy()


def submap_colored_cloud(msg: SubmapMessage, render_cfg: RasterSettings | None = None, min_alpha: float = 0.9, views: int = 1,
                         normalize_depth: bool = True) -> tuple[np.ndarray, np.ndarray | None]:
    """Points [M, 3] float64 in the anchor camera frame, and colours [M, 3] in [0, 1] (None: a cd
    submap without Gaussians, or a pcd cloud without rgb columns).

    `views` > 1 fuses renders of several keyframes (rd only; cd and pcd carry the anchor view only).
    """
    where = f"submap ({msg.agent_id}, {msg.submap_id}), mode {msg.mode}"
    if msg.mode == "rd":
        cfg = RasterSettings() if render_cfg is None else render_cfg
        model = submap_model(msg)
        inv_anchor = invert(msg.anchor_pose)
        pts, cols = [], []
        for i in view_indices(len(msg.keyframe_poses), views):
            T_wc = msg.keyframe_poses[i]
            depth, rgb = rendered_view(msg, cfg, min_alpha, T_wc, model, normalize_depth)
            p = backproject_valid(depth, msg.intrinsics.K)
            T_av = inv_anchor @ T_wc  # this view's camera -> anchor camera
            pts.append(transform_points(p, T_av))
            cols.append(rgb[depth > 0])
        return np.concatenate(pts, 0), np.concatenate(cols, 0)
    if msg.mode == "cd":
        if msg.depth_png is None:
            raise ValueError(f"{where}: no transmitted depth PNG (cd needs msg.depth_png)")
        depth = decode_depth_png(msg.depth_png, msg.depth_scale, msg.intrinsics)
        if msg.n_gaussians == 0:
            return backproject_valid(depth, msg.intrinsics.K), None
        # Colours for the registration's colour check come from the submap's own render at the
        # anchor (the Gaussians travel in every mode); without them a wrong cd loop went through
        # (measured: 6.1 m / 180 deg off, accepted). A cd submap lacks what the next anchor sees,
        # so its render has holes: every camera-depth point stays, uncovered ones get NaN colours,
        # which the colour check leaves out.
        rendered, rgb = rendered_view(msg, RasterSettings() if render_cfg is None else render_cfg, min_alpha)
        colours = np.where((rendered > 0)[..., None], rgb, np.nan)
        return backproject_valid(depth, msg.intrinsics.K), colours[depth > 0]
    if msg.mode == "pcd":
        if msg.point_cloud is None:
            raise ValueError(f"{where}: no transmitted point cloud (pcd needs msg.point_cloud)")
        pc = np.asarray(msg.point_cloud)
        if pc.ndim != 2 or pc.shape[1] < 3:
            raise ValueError(f"{where}: point_cloud must be [M, >=3], got {pc.shape}")
        colors = np.clip(pc[:, 3:6].astype(np.float64), 0.0, 1.0) if pc.shape[1] >= 6 else None
        return pc[:, :3].astype(np.float64), colors
    raise ValueError(f"{where}: unknown transmission mode")


def submap_cloud(msg: SubmapMessage, render_cfg: RasterSettings | None = None, min_alpha: float = 0.9, views: int = 1) -> np.ndarray:
    """[M, 3] float64 registration cloud of `msg` in its anchor camera frame (mode = msg.mode)."""
    return submap_colored_cloud(msg, render_cfg, min_alpha, views)[0]


def log_point_spacing(points: np.ndarray, fx: float, voxel: float) -> None:
    """Say how a cloud's point spacing compares with the reference the metric registration parameters
    were tuned for (Replica: about 4 mm at 2.5 m depth and fx = 600), i.e. which scene_scale fits."""
    spacing = float(np.median(points[:, 2])) / fx
    suggested = spacing / REFERENCE_POINT_SPACING_M
    level = logging.WARNING if not 0.5 < voxel / (REFERENCE_VOXEL_M * suggested) < 2.0 else logging.INFO
    log.log(level, "registration clouds: point spacing ~%.1f mm at the median depth; the reference parameters fit a "
            "scene_scale of ~%.1f here (voxel %.3f m now)", 1000 * spacing, suggested, voxel)


def voxel_downsample(points: np.ndarray, colors: np.ndarray | None, voxel: float) -> tuple[np.ndarray, np.ndarray | None]:
    """Average points (and colours) per voxel: bounds a cached cloud's size at the fine ICP resolution."""
    o3d = open3d()

    if voxel <= 0 or len(points) == 0:
        return points, colors
    if colors is not None:
        unknown = ~np.isfinite(colors).all(1)
        if unknown.any() and not unknown.all():
            # Averaging would spread NaN over every voxel a colourless point shares: keep the two apart.
            known_pts, known_cols = voxel_downsample(points[~unknown], colors[~unknown], voxel)
            other_pts, other_cols = voxel_downsample(points[unknown], colors[unknown], voxel)
            return np.concatenate([known_pts, other_pts]), np.concatenate([known_cols, np.full_like(other_cols, np.nan)])
    pc = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(np.asarray(points, np.float64)))
    if colors is not None:
        pc.colors = o3d.utility.Vector3dVector(np.asarray(colors, np.float64))
    down = pc.voxel_down_sample(voxel)
    return np.asarray(down.points), (np.asarray(down.colors) if colors is not None else None)
