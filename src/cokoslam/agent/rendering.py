"""The agent's one door to the rasterizer: render Gaussians from a camera given as intrinsics + viewmat."""

from __future__ import annotations

import torch

from cokoslam.rasterizer import Camera, RasterSettings, RenderOutput, render
from cokoslam.types import Intrinsics


def camera_for(intr: Intrinsics, viewmat: torch.Tensor) -> Camera:
    return Camera(viewmat=viewmat, fx=intr.fx, fy=intr.fy, cx=intr.cx, cy=intr.cy, width=intr.width, height=intr.height)


def render_gaussians(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    intr: Intrinsics,
    viewmat: torch.Tensor,  # [4, 4] world-to-camera
    settings: RasterSettings,
) -> RenderOutput:
    return render(means, quats, scales, opacities, colors, camera_for(intr, viewmat), settings)
