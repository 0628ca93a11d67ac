"""Input checks at the public boundary: clear ValueErrors instead of NaNs or crashes downstream."""

from __future__ import annotations

import math

import torch

from cokoslam.rasterizer.camera import Camera

_FLOAT_DTYPES = (torch.float32, torch.float64)


def check_gaussians(
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4]
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
) -> None:
    """Shapes, one dtype (float32 or float64), one device, finite values, valid ranges."""
    tensors = {"means": means, "quats": quats, "scales": scales, "opacities": opacities, "colors": colors}
    for name, t in tensors.items():
        if not isinstance(t, torch.Tensor):
            raise ValueError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if means.dim() != 2 or means.shape[1] != 3:
        raise ValueError(f"means must have shape [N, 3], got {list(means.shape)}")
    n = means.shape[0]
    expected = {"quats": (n, 4), "scales": (n, 3), "opacities": (n,), "colors": (n, 3)}
    for name, shape in expected.items():
        if tuple(tensors[name].shape) != shape:
            raise ValueError(
                f"{name} must have shape {list(shape)} (N={n} from means), got {list(tensors[name].shape)}"
            )
    dtype, device = means.dtype, means.device
    if dtype not in _FLOAT_DTYPES:
        raise ValueError(f"means must be float32 or float64, got {dtype}")
    for name, t in tensors.items():
        if t.dtype != dtype:
            raise ValueError(f"{name} has dtype {t.dtype} but means has {dtype}; use one dtype for all inputs")
        if t.device != device:
            raise ValueError(f"{name} is on {t.device} but means is on {device}; use one device for all inputs")
    if n == 0:
        return
    # One min/max reduction per tensor (NaN propagates into both, +-inf shows in one) instead of
    # isfinite().all() and range masks: no [N]-sized temporaries, about 7x faster at 50k Gaussians.
    bounds = torch.stack([torch.stack(torch.aminmax(t.detach())) for t in tensors.values()]).tolist()
    for name, (lo, hi) in zip(tensors, bounds):
        if not (math.isfinite(lo) and math.isfinite(hi)):
            raise ValueError(f"{name} contains non-finite values (NaN or inf)")
    if bounds[2][0] < 0:
        raise ValueError("scales must be >= 0 (linear scales, e.g. exp(log_scales), not log scales)")
    if bounds[3][0] < 0 or bounds[3][1] > 1:
        raise ValueError("opacities must lie in [0, 1] (activated, e.g. sigmoid(logits))")


def check_camera(camera: Camera, device: torch.device) -> None:
    if not isinstance(camera, Camera):
        raise ValueError(f"camera must be a cokoslam.rasterizer.Camera, got {type(camera).__name__}")
    if camera.viewmat.device != device:
        raise ValueError(f"camera.viewmat is on {camera.viewmat.device} but the Gaussians are on {device}")
