"""The mapper's per-view loss (agent/mapper.py, DESIGN §4) with a native value-and-gradient kernel.

    mask = depth_gt > 0, n = max(#mask, 1)
    L = lambda_c [(1 - rho) L1(colour) + rho (1 - SSIM)] + lambda_d L1(depth)

L1(colour) = sum_mask sum_c |rgb - rgb_gt| / (3 n), L1(depth) = sum_mask |depth - depth_gt| / n,
SSIM = cokoslam.evaluation.image.ssim (11x11 Gaussian window, sigma 1.5, zero padding, mean over
all pixels and channels); the SSIM term is left out when rho <= 0.

backend="native" computes the value and d L / d rgb, d L / d depth in one C++/OpenMP call
(cpp/cokoslam/loss/mapping_loss.cpp) and its backward only scales those stored gradients;
backend="torch" is the reference twin (the mapper's torch code, autograd through every op).
"auto" picks native for CPU float32/float64 tensors when the extension is built and the targets
do not require grad, else torch.
"""

from __future__ import annotations

from typing import Any

import torch
from torch.autograd.function import once_differentiable

from cokoslam.errors import BackendUnavailable
from cokoslam.losses.ssim import ssim
from cokoslam.rasterizer import native_module

BACKENDS = ("auto", "native", "torch")


def mapping_loss_torch(
    rgb: torch.Tensor,  # [H, W, 3] rendered
    depth: torch.Tensor,  # [H, W] rendered
    rgb_gt: torch.Tensor,  # [H, W, 3]
    depth_gt: torch.Tensor,  # [H, W], 0 = invalid
    rho: float,
    lambda_c: float,
    lambda_d: float,
) -> torch.Tensor:
    """The reference: the torch formula the mapper used (autograd through every op)."""
    mask = depth_gt > 0
    n = mask.sum().clamp_min(1)
    l1_color = ((rgb - rgb_gt).abs().sum(-1) * mask).sum() / (3 * n)
    color = (1 - rho) * l1_color + (rho * (1 - ssim(rgb, rgb_gt)) if rho > 0 else 0.0)
    depth_l1 = ((depth - depth_gt).abs() * mask).sum() / n
    return lambda_c * color + lambda_d * depth_l1


class _NativeMappingLoss(torch.autograd.Function):
    @staticmethod
    def forward(  # type: ignore[override]
        ctx: Any,
        rgb: torch.Tensor,
        depth: torch.Tensor,
        rgb_gt: torch.Tensor,
        depth_gt: torch.Tensor,
        rho: float,
        lambda_c: float,
        lambda_d: float,
        num_threads: int,
    ) -> torch.Tensor:
        nm = native_module()
        need_grad = bool(ctx.needs_input_grad[0] or ctx.needs_input_grad[1])
        a, d, a_gt, d_gt = (t.detach().contiguous() for t in (rgb, depth, rgb_gt, depth_gt))
        grad_rgb = torch.empty_like(a)
        grad_depth = torch.empty_like(d)
        value = nm._mapping_loss(a, d, a_gt, d_gt, rho, lambda_c, lambda_d, need_grad, grad_rgb, grad_depth, num_threads)
        if need_grad:
            ctx.save_for_backward(grad_rgb, grad_depth)
        return torch.tensor(value[0], dtype=rgb.dtype)

    @staticmethod
    @once_differentiable
    def backward(ctx: Any, grad_out: torch.Tensor) -> tuple[torch.Tensor | None, ...]:  # type: ignore[override]
        grad_rgb, grad_depth = ctx.saved_tensors
        need_rgb, need_depth = ctx.needs_input_grad[:2]
        return (
            grad_rgb * grad_out if need_rgb else None,
            grad_depth * grad_out if need_depth else None,
            None, None, None, None, None, None,
        )  # fmt: skip


def _check(rgb: torch.Tensor, depth: torch.Tensor, rgb_gt: torch.Tensor, depth_gt: torch.Tensor) -> None:
    if rgb.ndim != 3 or rgb.shape[-1] != 3 or rgb_gt.shape != rgb.shape:
        raise ValueError(f"mapping_loss expects rgb and rgb_gt [H, W, 3], got {tuple(rgb.shape)} and {tuple(rgb_gt.shape)}")
    if depth.shape != rgb.shape[:2] or depth_gt.shape != rgb.shape[:2]:
        raise ValueError(
            f"mapping_loss expects depth and depth_gt [H, W] = {tuple(rgb.shape[:2])}, "
            f"got {tuple(depth.shape)} and {tuple(depth_gt.shape)}"
        )


def _native_reason(rgb: torch.Tensor, depth: torch.Tensor, rgb_gt: torch.Tensor, depth_gt: torch.Tensor) -> str | None:
    """Why the native kernel cannot take these tensors (None: it can)."""
    tensors = (rgb, depth, rgb_gt, depth_gt)
    if any(t.device.type != "cpu" for t in tensors):
        return "the native mapping loss needs CPU tensors"
    if rgb.dtype not in (torch.float32, torch.float64) or any(t.dtype != rgb.dtype for t in tensors):
        return f"the native mapping loss needs one dtype, float32 or float64, got {[t.dtype for t in tensors]}"
    if torch.is_grad_enabled() and (rgb_gt.requires_grad or depth_gt.requires_grad):
        return "the native mapping loss does not differentiate the targets rgb_gt, depth_gt"
    if rgb.numel() == 0:
        return "the native mapping loss needs at least one pixel"
    return None


def _native_built() -> bool:
    try:
        native_module()
    except BackendUnavailable:
        return False
    return True


def mapping_loss(
    rgb: torch.Tensor,  # [H, W, 3] rendered
    depth: torch.Tensor,  # [H, W] rendered (expected depth)
    rgb_gt: torch.Tensor,  # [H, W, 3] measured colour in [0, 1]
    depth_gt: torch.Tensor,  # [H, W] measured depth, 0 = invalid
    rho: float,
    lambda_c: float,
    lambda_d: float,
    backend: str = "auto",
    num_threads: int = 0,
) -> torch.Tensor:
    """lambda_c [(1 - rho) L1(colour) + rho (1 - SSIM)] + lambda_d L1(depth), a scalar tensor.

    Differentiable w.r.t. rgb and depth (the torch backend also w.r.t. the targets). `num_threads`:
    the native kernel's OpenMP threads, 0 = all (the result does not depend on it). Naming "native"
    for inputs it cannot take raises ValueError (BackendUnavailable when it is not built).
    """
    if backend not in BACKENDS:
        raise ValueError(f"mapping_loss backend must be one of {BACKENDS}, got {backend!r}")
    _check(rgb, depth, rgb_gt, depth_gt)
    rho, lambda_c, lambda_d = float(rho), float(lambda_c), float(lambda_d)
    if backend == "auto":
        backend = "native" if _native_reason(rgb, depth, rgb_gt, depth_gt) is None and _native_built() else "torch"
    if backend == "native":
        native_module()  # raises BackendUnavailable with the build hint
        reason = _native_reason(rgb, depth, rgb_gt, depth_gt)
        if reason is not None:
            raise ValueError(reason)
        return _NativeMappingLoss.apply(rgb, depth, rgb_gt, depth_gt, rho, lambda_c, lambda_d, int(num_threads))
    return mapping_loss_torch(rgb, depth, rgb_gt, depth_gt, rho, lambda_c, lambda_d)

