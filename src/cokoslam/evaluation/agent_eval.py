"""Per-agent evaluation (offline): ATE of the estimated trajectory, and the agent's own submaps
rendered at their keyframes, and at the dataset's held-out test views, against the images (PSNR,
SSIM, depth L1)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.datasets.base import MultiAgentDataset, RGBDDataset
from cokoslam.evaluation.image import depth_l1_cm, psnr, ssim
from cokoslam.evaluation.render_eval import View, held_out_views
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


def _view_scores(model: GaussianModel, intrinsics, T_wc: np.ndarray, frame, render_cfg: RasterSettings):
    """The model rendered at T_wc against one frame's images: (psnr, ssim, depth L1 cm), the
    clamped render [H, W, 3], the image [H, W, 3] and the render's alpha."""
    out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, intrinsics,
                           torch.as_tensor(invert(T_wc), dtype=torch.float32), render_cfg)
    gt = torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0
    rgb = out.rgb.clamp(0, 1)
    scores = (psnr(rgb, gt), float(ssim(rgb, gt)), depth_l1_cm(out.depth, torch.as_tensor(frame.depth)))
    return scores, rgb, gt, out.alpha


def _summary(scores: list[tuple[float, float, float]], **extra) -> RenderMetrics:
    if not scores:
        return RenderMetrics(float("nan"), float("nan"), float("nan"), 0)
    p, s, d = zip(*scores)
    return RenderMetrics(float(np.mean(p)), float(np.mean(s)), float(np.nanmean(d)), len(scores), **extra)


@torch.no_grad()
def submap_render_metrics(messages: list[SubmapMessage], seq: RGBDDataset, render_cfg: RasterSettings) -> RenderMetrics:
    """Each submap rendered at each of its keyframe poses vs that frame's images (training views)."""
    scores = []
    for msg in messages:
        model = GaussianModel.from_raw({k: torch.from_numpy(v) for k, v in msg.gaussians.items()})
        for frame_index, T_wc in zip(msg.keyframe_ids.tolist(), msg.keyframe_poses):
            scores.append(_view_scores(model, msg.intrinsics, T_wc, seq[int(frame_index)], render_cfg)[0])
    return _summary(scores)


COVERED_ALPHA = 0.95


def agent_held_out_views(poses: list[np.ndarray], ds: MultiAgentDataset, agent_id: int) -> list[View]:
    """The agent's held-out test views in its own frame (render_eval.held_out_views with the agent
    as the reference and its whole estimated trajectory aligned onto ground truth); [] without them."""
    frames = np.arange(len(poses))
    return held_out_views({agent_id: (frames, np.stack(poses))}, ds, agent_id, notes=[])


@torch.no_grad()
def submap_held_out_metrics(messages: list[SubmapMessage], views: list[View], test_frames, render_cfg: RasterSettings) -> RenderMetrics:
    """The union of the agent's own submaps (all in its frame, as they left the agent: no merge,
    no refinement) at its held-out test views (`agent_held_out_views`; `test_frames` holds their
    images, indexed by View.frame). Also the PSNR over the pixels the map covers (alpha >=
    COVERED_ALPHA, all views' pixels pooled) and the covered fraction, which tell holes from fit."""
    if not messages or not views:
        return RenderMetrics(float("nan"), float("nan"), float("nan"), 0)
    model = GaussianModel.from_raw({k: torch.from_numpy(np.concatenate([m.gaussians[k] for m in messages]))
                                    for k in messages[0].gaussians})
    scores, cover = [], []
    covered_se, covered_n = 0.0, 0
    for view in views:
        score, rgb, gt, alpha = _view_scores(model, messages[0].intrinsics, view.T_wc, test_frames[view.frame], render_cfg)
        scores.append(score)
        covered = alpha.reshape(gt.shape[:2]) >= COVERED_ALPHA  # [H, W]
        cover.append(float(covered.float().mean()))
        covered_se += float(((rgb - gt)[covered] ** 2).sum())
        covered_n += 3 * int(covered.sum())
    covered_psnr = float(-10.0 * np.log10(covered_se / covered_n)) if covered_n and covered_se > 0 else float("nan")
    return _summary(scores, covered_psnr=covered_psnr, coverage=float(np.mean(cover)))
