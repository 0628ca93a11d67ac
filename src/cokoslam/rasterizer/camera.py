"""The pinhole camera the rasterizer renders with (conventions: docs/conventions.md)."""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch


@dataclass(frozen=True, eq=False)
class Camera:
    """A pinhole camera in the OpenCV convention (x right, y down, z forward).

    `viewmat` is the world-to-camera transform T_cw (the inverse of the camera pose T_wc), a
    [4, 4] tensor. It is not differentiated by the native backends: to optimise a pose, apply it
    to the Gaussians in torch and render with an identity viewmat (docs/conventions.md).
    Pixel (u, v) has its centre at integer coordinates: u = fx * x / z + cx.
    """

    viewmat: torch.Tensor  # [4, 4] T_cw
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int
    near: float = 0.01
    far: float = 100.0

    def __post_init__(self) -> None:
        if not isinstance(self.viewmat, torch.Tensor):
            raise ValueError(f"Camera.viewmat must be a torch.Tensor, got {type(self.viewmat).__name__}")
        if tuple(self.viewmat.shape) != (4, 4):
            raise ValueError(f"Camera.viewmat must have shape [4, 4], got {list(self.viewmat.shape)}")
        if not self.viewmat.is_floating_point():
            raise ValueError(f"Camera.viewmat must be a floating-point tensor, got {self.viewmat.dtype}")
        if not bool(torch.isfinite(self.viewmat).all()):
            raise ValueError("Camera.viewmat contains non-finite values")
        for name in ("width", "height"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value <= 0:
                raise ValueError(f"Camera.{name} must be a positive int, got {value!r}")
        for name in ("fx", "fy", "cx", "cy", "near", "far"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ValueError(f"Camera.{name} must be a finite number, got {value!r}")
            object.__setattr__(self, name, float(value))
        if self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"Camera focal lengths must be positive, got fx={self.fx}, fy={self.fy}")
        if not 0 < self.near < self.far:
            raise ValueError(f"Camera needs 0 < near < far, got near={self.near}, far={self.far}")

    def jacobian_limits(self) -> tuple[float, float, float, float]:
        """Bounds (x_neg, x_pos, y_neg, y_pos) on x/z and y/z inside the projection Jacobian.

        As in standard 3DGS: the image extent plus 30 % of tan(fov/2) on each side, i.e.
        1.3 tan(fov/2) for a centred principal point. Same doubles, same order as the C++
        (cpp/cokoslam/raster/camera.hpp).
        """
        tan_x = 0.5 * self.width / self.fx
        tan_y = 0.5 * self.height / self.fy
        return (
            (self.cx + 0.5) / self.fx + 0.3 * tan_x,
            (self.width - 0.5 - self.cx) / self.fx + 0.3 * tan_x,
            (self.cy + 0.5) / self.fy + 0.3 * tan_y,
            (self.height - 0.5 - self.cy) / self.fy + 0.3 * tan_y,
        )
