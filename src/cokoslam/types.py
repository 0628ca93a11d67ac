"""Small value types shared by every layer. Shapes are documented once, here.

Conventions (docs/conventions.md): OpenCV camera axes (x right, y down, z forward); poses are
camera-to-world 4x4 matrices `T_wc` unless a name says `viewmat` (= `T_cw`, world-to-camera);
quaternions are wxyz in memory; metres for depth and translation.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics of an image of `width` x `height` pixels (pixel centres at integer coordinates)."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self) -> None:
        values = (self.fx, self.fy, self.cx, self.cy)
        if not all(np.isfinite(v) for v in values) or self.fx <= 0 or self.fy <= 0:
            raise ValueError(f"intrinsics must be finite with positive focal lengths, got {self}")
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:  # [3, 3]
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def scaled(self, width: int, height: int) -> "Intrinsics":
        """Intrinsics of the same camera resized to `width` x `height` (pixel-centre convention)."""
        sx, sy = width / self.width, height / self.height
        return Intrinsics(
            fx=self.fx * sx,
            fy=self.fy * sy,
            cx=(self.cx + 0.5) * sx - 0.5,
            cy=(self.cy + 0.5) * sy - 0.5,
            width=width,
            height=height,
        )

    def to_dict(self) -> dict:
        return {"fx": self.fx, "fy": self.fy, "cx": self.cx, "cy": self.cy, "width": self.width, "height": self.height}


@dataclass(frozen=True)
class RGBDFrame:
    """One RGB-D frame of one agent.

    rgb:   [H, W, 3] uint8
    depth: [H, W] float32 metres, 0 where invalid
    gt_pose: [4, 4] float64 camera-to-world ground truth relative to the agent's first frame, or None.
             Evaluation only: nothing in the live SLAM path may read it.
    """

    index: int
    rgb: np.ndarray
    depth: np.ndarray
    intrinsics: Intrinsics
    gt_pose: np.ndarray | None = None
    timestamp: float | None = None
