"""Per-agent evaluation (offline): ATE of the estimated trajectory, and the agent's own submaps
rendered at their keyframes, and at the dataset's held-out test views, against the images (PSNR,
SSIM, depth L1)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.datasets.base import HeldOutViews, RGBDDataset
from cokoslam.evaluation.image import depth_l1_cm, psnr, ssim
from cokoslam.evaluation.trajectory import ate
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.se3 import invert
from cokoslam.rasterizer import RasterSettings
from cokoslam.transport.messages import SubmapMessage


@dataclass(frozen=True)
class RenderMetrics:
    psnr: float
    ssim: float
    depth_l1_cm: float
    views: int
    # Held-out views only: PSNR over the pixels the map covers (rendered alpha >= COVERED_ALPHA),
    # and the mean fraction of such pixels, so that fit and coverage (holes) can be told apart.
    covered_psnr: float = float("nan")
    coverage: float = float("nan")

    def to_dict(self) -> dict:
        return {k: (None if isinstance(v, float) and not np.isfinite(v) else v) for k, v in asdict(self).items()}


def trajectory_ate_cm(poses: list[np.ndarray], seq: RGBDDataset) -> float | None:
    if seq.gt_poses is None:
        return None
    return ate(np.stack(poses), np.asarray(seq.gt_poses)[: len(poses)]).rmse_cm


@torch.no_grad()
def submap_render_metrics(messages: list[SubmapMessage], seq: RGBDDataset, render_cfg: RasterSettings) -> RenderMetrics:
    """Each submap rendered at each of its keyframe poses vs that frame's images (training views)."""
    p, s, d = [], [], []
    for msg in messages:
        model = GaussianModel.from_raw({k: torch.from_numpy(v) for k, v in msg.gaussians.items()})
        for frame_index, T_wc in zip(msg.keyframe_ids.tolist(), msg.keyframe_poses):
            frame = seq[int(frame_index)]
            out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, msg.intrinsics,
                                   torch.as_tensor(invert(T_wc), dtype=torch.float32), render_cfg)
            gt = torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0
            rgb = out.rgb.clamp(0, 1)
            p.append(psnr(rgb, gt))
            s.append(float(ssim(rgb, gt)))
            d.append(depth_l1_cm(out.depth, torch.as_tensor(frame.depth)))
    if not p:
        return RenderMetrics(float("nan"), float("nan"), float("nan"), 0)
    return RenderMetrics(float(np.mean(p)), float(np.mean(s)), float(np.nanmean(d)), len(p))


COVERED_ALPHA = 0.95


@torch.no_grad()
def submap_held_out_metrics(messages: list[SubmapMessage], poses: list[np.ndarray], seq: RGBDDataset, test_views: HeldOutViews,
                            gt_world_from_agent: np.ndarray, render_cfg: RasterSettings) -> RenderMetrics:
    """The union of the agent's own submaps (all in its frame, as they left the agent: no merge,
    no refinement) at its held-out test views (frames it never saw, at ground-truth poses), the
    views drawn next to the frames it processed. A view's ground-truth pose is carried into the
    agent's frame by inv(A) inv(W): W its first frame in the world, A the rigid alignment of its
    estimated trajectory onto the ground truth. Also the PSNR over covered pixels (alpha >=
    COVERED_ALPHA, all views' pixels pooled) and the covered fraction."""
    if seq.gt_poses is None or not messages or len(poses) < 3:
        return RenderMetrics(float("nan"), float("nan"), float("nan"), 0)
    A = ate(np.stack(poses), np.asarray(seq.gt_poses)[: len(poses)]).alignment
    to_agent = invert(A) @ invert(gt_world_from_agent)
    last = int(seq.source_indices[len(poses) - 1]) if hasattr(seq, "source_indices") else len(poses) - 1
    model = GaussianModel.from_raw({k: torch.from_numpy(np.concatenate([m.gaussians[k] for m in messages]))
                                    for k in messages[0].gaussians})
    p, s, d, cover = [], [], [], []
    covered_se, covered_n = 0.0, 0
    for i in range(len(test_views.frames)):
        if int(test_views.source_frames[i]) > last:
            continue
        frame = test_views.frames[i]
        out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, messages[0].intrinsics,
                               torch.as_tensor(invert(to_agent @ test_views.world_poses[i]), dtype=torch.float32), render_cfg)
        gt = torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0
        rgb = out.rgb.clamp(0, 1)
        p.append(psnr(rgb, gt))
        s.append(float(ssim(rgb, gt)))
        d.append(depth_l1_cm(out.depth, torch.as_tensor(frame.depth)))
        covered = out.alpha.reshape(gt.shape[:2]) >= COVERED_ALPHA  # [H, W]
        cover.append(float(covered.float().mean()))
        covered_se += float(((rgb - gt)[covered] ** 2).sum())
        covered_n += 3 * int(covered.sum())
    if not p:
        return RenderMetrics(float("nan"), float("nan"), float("nan"), 0)
    covered_psnr = float(-10.0 * np.log10(covered_se / covered_n)) if covered_n and covered_se > 0 else float("nan")
    return RenderMetrics(float(np.mean(p)), float(np.mean(s)), float(np.nanmean(d)), len(p), covered_psnr, float(np.mean(cover)))
