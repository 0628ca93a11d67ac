"""SSIM (11x11 Gaussian window, sigma 1.5, C1 = 0.01^2, C2 = 0.03^2), differentiable: the mapping
loss's term and the evaluation's metric (cokoslam.evaluation.image re-exports it)."""

from __future__ import annotations

import functools

import torch
import torch.nn.functional as F


@functools.cache
def _gaussian_1d(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype, device: str) -> torch.Tensor:
    g = _gaussian_1d(size, sigma, dtype, device)
    return (g[:, None] * g[None, :])[None, None]  # [1, 1, S, S]


def _ssim_from_moments(mu_x, mu_y, exx, eyy, exy) -> tuple[torch.Tensor, torch.Tensor]:
    sxx, syy, sxy = exx - mu_x**2, eyy - mu_y**2, exy - mu_x * mu_y
    c1, c2 = 0.01**2, 0.03**2
    cs = (2 * sxy + c2) / (sxx + syy + c2)
    luminance = (2 * mu_x * mu_y + c1) / (mu_x**2 + mu_y**2 + c1)
    return luminance * cs, cs


def _ssim_terms(x: torch.Tensor, y: torch.Tensor, window: int, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel SSIM and its contrast-structure factor cs for batched images [1, C, H, W].

    The Gaussian window is separable, so the five local moments are filtered together by a row and
    then a column pass (2 x 11 instead of 121 taps a pixel, two conv calls instead of five); with
    zero padding this equals the 2D filter exactly (`_ssim_terms_reference`, compared in the tests).
    It was a third of the mapping time on the CPU default."""
    n, c, h, w = x.shape
    g = _gaussian_1d(window, sigma, x.dtype, str(x.device))
    pad = window // 2
    stacked = torch.cat([x, y, x * x, y * y, x * y], 1)  # [N, 5C, H, W]
    k = 5 * c
    rows = F.conv2d(stacked, g.view(1, 1, 1, window).expand(k, 1, 1, window), padding=(0, pad), groups=k)
    moments = F.conv2d(rows, g.view(1, 1, window, 1).expand(k, 1, window, 1), padding=(pad, 0), groups=k)
    return _ssim_from_moments(*moments.split(c, 1))


def _ssim_terms_reference(x: torch.Tensor, y: torch.Tensor, window: int, sigma: float) -> tuple[torch.Tensor, torch.Tensor]:
    """The plain definition: five 2D Gaussian-window filterings."""
    c = x.shape[1]
    w = _gaussian_window(window, sigma, x.dtype, str(x.device)).expand(c, 1, window, window)
    pad = window // 2
    mu_x = F.conv2d(x, w, padding=pad, groups=c)
    mu_y = F.conv2d(y, w, padding=pad, groups=c)
    return _ssim_from_moments(mu_x, mu_y, F.conv2d(x * x, w, padding=pad, groups=c), F.conv2d(y * y, w, padding=pad, groups=c),
                              F.conv2d(x * y, w, padding=pad, groups=c))


def _check_pair(name: str, a: torch.Tensor, b: torch.Tensor) -> None:
    if a.shape != b.shape or a.ndim != 3:
        raise ValueError(f"{name} expects two [H, W, C] images of the same shape, got {tuple(a.shape)} and {tuple(b.shape)}")


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Mean SSIM of two images [H, W, C] in [0, 1] (differentiable; 'same' padding like 3DGS)."""
    _check_pair("ssim", a, b)
    ssim_map, _ = _ssim_terms(a.permute(2, 0, 1)[None], b.permute(2, 0, 1)[None], window, sigma)
    return ssim_map.mean()
