"""Differentiable Gaussian rasterizer (DESIGN §3). `render` is the public entry point.

Backends: "cpu" (native C++/OpenMP, hand-written backward), "torch" (pure-PyTorch reference,
the definition of the math), "gsplat" (NVIDIA GPUs, optional extra [cuda]), "auto".
Conventions (camera axes, viewmat, quaternions, depth, pixel centres): docs/conventions.md.
"""

from __future__ import annotations

import torch

from cokoslam.rasterizer._backend import available_backends, native_module, resolve_backend, resolve_device
from cokoslam.rasterizer._checks import check_camera, check_gaussians
from cokoslam.rasterizer.camera import Camera
from cokoslam.rasterizer.settings import RasterSettings, RenderOutput

__all__ = ["Camera", "RasterSettings", "RenderOutput", "available_backends", "native_module", "render", "resolve_device"]


def render(
    means: torch.Tensor,  # [N, 3] world frame, metres
    quats: torch.Tensor,  # [N, 4] wxyz, normalised inside (zero -> identity)
    scales: torch.Tensor,  # [N, 3] linear standard deviations, metres
    opacities: torch.Tensor,  # [N] in [0, 1]
    colors: torch.Tensor,  # [N, 3]
    camera: Camera,
    settings: RasterSettings | None = None,
    backend: str | None = None,
) -> RenderOutput:
    """Render N 3D Gaussians into one view; differentiable w.r.t. every Gaussian input.

    Returns rgb [H, W, 3], depth [H, W] = sum_i w_i z_i (expected depth, not divided by alpha),
    alpha [H, W] = sum_i w_i, radii [N] int32 (0 = culled) and visible [N] bool.
    `camera.viewmat` is not differentiated by the cpu backend: to get camera-pose gradients,
    transform the Gaussians in torch (means' = R means + t, quats' = q_cam * quats) and render
    with an identity viewmat. All tensors share one dtype (float32 or float64) and one device.
    `backend` (auto, cpu, torch, gsplat) defaults to `settings.backend`.
    """
    settings = RasterSettings() if settings is None else settings
    if not isinstance(settings, RasterSettings):
        raise ValueError(f"settings must be a RasterSettings, got {type(settings).__name__}")
    check_gaussians(means, quats, scales, opacities, colors)
    check_camera(camera, means.device)
    name = resolve_backend(settings.backend if backend is None else backend, means.device)
    if name == "cpu":
        if camera.viewmat.requires_grad:
            raise ValueError(
                "camera.viewmat requires grad, but the cpu backend does not differentiate the viewmat; "
                "apply the pose to the Gaussians in torch and render with an identity viewmat "
                "(docs/conventions.md), or use backend='torch'"
            )
        from cokoslam.rasterizer import _cpu

        return _cpu.render(means, quats, scales, opacities, colors, camera, settings)
    if name == "gsplat":
        from cokoslam.rasterizer import _gsplat

        return _gsplat.render(means, quats, scales, opacities, colors, camera, settings)
    from cokoslam.rasterizer import _reference

    return _reference.render(means, quats, scales, opacities, colors, camera, settings)
