"""Per-agent evaluation (offline): ATE of the estimated trajectory, and the agent's own submaps
rendered at their keyframes against the dataset's images (PSNR, SSIM, depth L1)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
import torch

from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.datasets.base import RGBDDataset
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
