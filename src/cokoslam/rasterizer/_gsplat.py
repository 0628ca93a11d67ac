"""backend="gsplat": adapter over `gsplat.rasterization` (optional extra `[cuda]`, gsplat==1.5.3).

gsplat is imported lazily, inside `render`, so `import cokoslam.rasterizer` never imports it.
Differences in convention handled here (docs/conventions.md):
- gsplat puts pixel centres at j + 0.5, ours are at j: its principal point is ours + 0.5.
- render_mode "RGB+D" gives the accumulated depth sum_i w_i z_i, which is our `depth`
  ("RGB+ED" would divide it by alpha).
- gsplat hard-codes alpha_min = 1/255, alpha_max = 0.99 and T_min = 1e-4; other settings are refused.
- Zero quaternions are replaced by the identity here (gsplat would normalise them to NaN).
Known small differences from the cpu/torch backends: gsplat binds Gaussians to whole tiles (we
cut footprints at the pixel square of radius 3 sigma), and computes radii its own way; both only
change pixels where a Gaussian's alpha is below about 0.011.
"""

from __future__ import annotations

import math

import torch

from cokoslam.errors import BackendUnavailable
from cokoslam.rasterizer.camera import Camera
from cokoslam.rasterizer.settings import RasterSettings, RenderOutput

_INSTALL_HINT = "pip install coko-slam[cuda]"
_GSPLAT_CONSTANTS = {"alpha_min": 1.0 / 255.0, "alpha_max": 0.99, "transmittance_min": 1e-4}


def _import_gsplat():  # noqa: ANN202 - returns the module
    try:
        import gsplat
    except ImportError as exc:
        raise BackendUnavailable(f"the gsplat backend needs gsplat: {_INSTALL_HINT} ({exc})") from exc
    if not torch.cuda.is_available():
        raise BackendUnavailable(
            f"the gsplat backend needs a CUDA GPU (torch.cuda.is_available() is False); {_INSTALL_HINT}"
        )
    return gsplat


def render(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    camera: Camera,
    settings: RasterSettings,
) -> RenderOutput:
    """backend="gsplat"; inputs are already checked (one device, one float dtype)."""
    gsplat = _import_gsplat()
    if means.device.type != "cuda":
        raise ValueError(f"the gsplat backend needs CUDA tensors, got tensors on {means.device}")
    if means.dtype != torch.float32:
        raise ValueError(f"the gsplat backend needs float32 tensors, got {means.dtype}")
    for name, value in _GSPLAT_CONSTANTS.items():
        if not math.isclose(getattr(settings, name), value, rel_tol=1e-9):
            raise ValueError(f"the gsplat backend supports only {name}={value}, got {getattr(settings, name)}")
    device, dtype = means.device, means.dtype
    # Our convention: a zero quaternion is the identity with zero gradient (gsplat would divide by 0).
    zero = (quats * quats).sum(-1, keepdim=True) == 0
    quats = torch.where(zero, torch.tensor([1.0, 0.0, 0.0, 0.0], dtype=dtype, device=device), quats)
    K = torch.tensor(
        [[camera.fx, 0.0, camera.cx + 0.5], [0.0, camera.fy, camera.cy + 0.5], [0.0, 0.0, 1.0]],
        dtype=dtype,
        device=device,
    )
    viewmat = camera.viewmat.to(device=device, dtype=dtype)
    background = torch.tensor(settings.background, dtype=dtype, device=device)
    render_colors, render_alphas, meta = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        colors,
        viewmat[None],
        K[None],
        camera.width,
        camera.height,
        near_plane=camera.near,
        far_plane=camera.far,
        eps2d=settings.eps2d,
        packed=False,
        tile_size=settings.tile_size,
        backgrounds=background[None],
        render_mode="RGB+D",
        rasterize_mode="classic",
    )
    rgb = render_colors[0, ..., :3]  # [H, W, 3]
    depth = render_colors[0, ..., 3]  # [H, W]
    alpha = render_alphas[0, ..., 0]  # [H, W]
    radii = meta["radii"][0]  # [N] or [N, 2] (per-axis radii in recent gsplat)
    if radii.dim() == 2:
        radii = torch.where((radii > 0).all(dim=-1), radii.max(dim=-1).values, 0)
    radii = radii.to(torch.int32)
    return RenderOutput(rgb, depth, alpha, radii, radii > 0)
