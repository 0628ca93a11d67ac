"""Rasterizer settings and the typed render result."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch


@dataclass(frozen=True)
class RasterSettings:
    """How to rasterize; the defaults are the usual 3DGS ones (DESIGN §3).

    background: rgb added with the final transmittance, rgb = sum_i w_i c_i + T_final * background
        (not differentiated).
    tile_size: tile edge in pixels for binning (the image does not depend on it).
    num_threads: CPU threads for the native backend, 0 = all OpenMP threads.
    eps2d: low-pass filter added to the diagonal of every 2D covariance, in pixels^2.
    alpha_min: alphas below this are skipped. alpha_max: alphas are capped at this.
    transmittance_min: a pixel stops before the Gaussian that would bring T to <= this.
    backend: what `render` uses unless its `backend=` argument says otherwise (auto, cpu, torch,
        gsplat); the config section `raster` (RasterConfig) is read into one of these.
    """

    background: tuple[float, float, float] = (0.0, 0.0, 0.0)
    tile_size: int = 16
    num_threads: int = 0
    eps2d: float = 0.3
    alpha_min: float = 1.0 / 255.0
    alpha_max: float = 0.99
    transmittance_min: float = 1e-4
    backend: str = "auto"

    def __post_init__(self) -> None:
        bg = self.background
        if isinstance(bg, torch.Tensor):
            bg = bg.detach().cpu().reshape(-1).tolist()
        bg = tuple(float(v) for v in bg)
        if len(bg) != 3 or not all(math.isfinite(v) for v in bg):
            raise ValueError(f"RasterSettings.background must be 3 finite numbers, got {self.background!r}")
        object.__setattr__(self, "background", bg)
        for name in ("tile_size", "num_threads"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int):
                raise ValueError(f"RasterSettings.{name} must be an int, got {value!r}")
        if not 1 <= self.tile_size <= 256:
            raise ValueError(f"RasterSettings.tile_size must be in [1, 256], got {self.tile_size}")
        if self.num_threads < 0:
            raise ValueError(f"RasterSettings.num_threads must be >= 0 (0 = auto), got {self.num_threads}")
        if not (math.isfinite(self.eps2d) and self.eps2d >= 0):
            raise ValueError(f"RasterSettings.eps2d must be >= 0, got {self.eps2d}")
        if not 0 < self.alpha_min < self.alpha_max < 1:
            raise ValueError(
                f"RasterSettings needs 0 < alpha_min < alpha_max < 1, got {self.alpha_min}, {self.alpha_max}"
            )
        if not isinstance(self.backend, str):
            raise ValueError(f"RasterSettings.backend must be a backend name, got {self.backend!r}")
        if not 0 <= self.transmittance_min < 1:
            raise ValueError(f"RasterSettings.transmittance_min must be in [0, 1), got {self.transmittance_min}")


class RenderOutput(NamedTuple):
    """One rendered view. w_i = alpha_i T_i are the compositing weights (docs/conventions.md)."""

    rgb: torch.Tensor  # [H, W, 3] sum_i w_i c_i + T_final * background
    depth: torch.Tensor  # [H, W] expected depth sum_i w_i z_i, NOT divided by alpha
    alpha: torch.Tensor  # [H, W] sum_i w_i
    radii: torch.Tensor  # [N] int32 pixel radius, 0 = culled
    visible: torch.Tensor  # [N] bool, radii > 0
