"""Rendering from a pinhole camera given as intrinsics + a world-to-camera matrix: the one door to the
rasterizer that agents, the server and the evaluation share (each renders Gaussians at a pose)."""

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


def settings_from(raster) -> RasterSettings:
    """RasterSettings of a config's `raster` section (anything with backend, tile_size, num_threads, eps2d)."""
    return RasterSettings(backend=raster.backend, tile_size=raster.tile_size, num_threads=raster.num_threads, eps2d=raster.eps2d)
