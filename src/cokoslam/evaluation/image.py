"""Image metrics on torch tensors [H, W, 3] in [0, 1] (PSNR, SSIM, MS-SSIM, depth L1); SSIM is differentiable.

SSIM uses the standard 11x11 Gaussian window (sigma 1.5), C1 = 0.01^2, C2 = 0.03^2.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


from cokoslam.losses.ssim import _check_pair, _gaussian_1d, _gaussian_window, _ssim_terms, _ssim_terms_reference, ssim  # noqa: F401


# Wang, Simoncelli & Bovik, "Multi-scale structural similarity for image quality assessment" (2003):
# the exponents of scales 1 (full resolution) to 5.
MS_SSIM_WEIGHTS = (0.0448, 0.2856, 0.3001, 0.2363, 0.1333)


def ms_ssim_scales(height: int, width: int, window: int = 11, max_scales: int = len(MS_SSIM_WEIGHTS)) -> int:
    """How many MS-SSIM scales fit an image: scale m (1-based) is downsampled 2^(m-1) times, and
    the usual rule (as in the reference implementations) wants the smaller side to exceed
    (window - 1) * 2^(m-1), i.e. > 160 px for 5 scales with 11x11 windows. Our CPU-sized frames
    (160x120) get 4 scales, 96x72 gets 3; at least 1 is always used."""
    side = min(height, width)
    scales = 1
    while scales < max_scales and side > (window - 1) * 2**scales:
        scales += 1
    return scales


def ms_ssim(
    a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5, scales: int | None = None
) -> torch.Tensor:
    """Multi-scale SSIM (Wang et al. 2003) of two images [H, W, C] in [0, 1].

    MS-SSIM = cs_1^w1 * ... * cs_(M-1)^w(M-1) * ssim_M^wM, with each term averaged over its scale,
    2x2 average pooling between scales and the 2003 weights. The paper uses M = 5 scales, which
    needs images of at least 161 px on the smaller side; smaller images use as many scales as fit
    (`ms_ssim_scales`) with the first M weights renormalised to sum to 1, so M = 1 is plain SSIM.
    Negative terms (anti-correlated structure) are clamped to 0 before the fractional powers, as
    the common implementations do. `scales` forces M (1..5). Same window and padding as `ssim`.
    """
    _check_pair("ms_ssim", a, b)
    h, w = a.shape[:2]
    if scales is None:
        scales = ms_ssim_scales(h, w, window)
    if not 1 <= scales <= len(MS_SSIM_WEIGHTS):
        raise ValueError(f"ms_ssim scales must be in 1..{len(MS_SSIM_WEIGHTS)}, got {scales}")
    if min(h, w) < 2 ** (scales - 1):
        raise ValueError(f"a {w}x{h} image is too small for {scales} MS-SSIM scales")
    weights = torch.tensor(MS_SSIM_WEIGHTS[:scales], dtype=a.dtype, device=a.device)
    weights = weights / weights.sum()
    x = a.permute(2, 0, 1)[None]
    y = b.permute(2, 0, 1)[None]
    terms = []
    for m in range(scales):
        ssim_map, cs_map = _ssim_terms(x, y, window, sigma)
        terms.append((ssim_map if m == scales - 1 else cs_map).mean().clamp_min(0.0))
        if m < scales - 1:
            x = F.avg_pool2d(x, 2)
            y = F.avg_pool2d(y, 2)
    return torch.prod(torch.stack(terms) ** weights)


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
