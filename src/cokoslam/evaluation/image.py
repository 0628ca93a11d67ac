"""Image metrics on torch tensors [H, W, 3] in [0, 1] (PSNR, SSIM, depth L1), plus a differentiable SSIM.

SSIM uses the standard 11x11 Gaussian window (sigma 1.5), C1 = 0.01^2, C2 = 0.03^2.
"""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


@functools.cache
def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    g = g / g.sum()
    return (g[:, None] * g[None, :])[None, None]  # [1, 1, S, S]


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of two images [H, W, C] in [0, 1] (differentiable; 'same' padding like 3DGS)."""
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"ssim expects two [H, W, C] images of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")
    c = a.shape[2]
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    w = _gaussian_window(window, sigma, a.dtype, str(a.device)).expand(c, 1, window, window)
    pad = window // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    sxx = F.conv2d(x * x, w, padding=pad, groups=c) - mu_x**2
    syy = F.conv2d(y * y, w, padding=pad, groups=c) - mu_y**2
    sxy = F.conv2d(x * y, w, padding=pad, groups=c) - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    num = (2 * mu_x * mu_y + c1) * (2 * sxy + c2)
    den = (mu_x**2 + mu_y**2 + c1) * (sxx + syy + c2)
    return (num / den).mean()


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """PSNR in dB of images in [0, 1] (the rendering is clamped to [0, 1] first)."""
    mse = torch.mean((a.clamp(0, 1) - b) ** 2).item()
    return float("inf") if mse == 0 else float(-10.0 * torch.log10(torch.tensor(mse)).item())


def depth_l1_cm(pred: torch.Tensor, gt: torch.Tensor) -> float:
    """Mean |pred - gt| in centimetres over valid ground-truth pixels (gt > 0)."""
    valid = gt > 0
    if not bool(valid.any()):
        return float("nan")
    return float(100.0 * (pred[valid] - gt[valid]).abs().mean().item())
