"""Gauss-Newton normal equations of the tracking residual with respect to the camera pose.

Tracking minimises, over a small camera correction xi = (rho, phi) applied on the left
(X' = X + rho + phi x X for every Gaussian's camera-frame centre X), a robust sum over pixels of

    A^p * [ w * huber(C - C_gt) / h_c  +  (1 - w) * huber(D - D_gt) / h_d ]

(C colour, D expected depth, A alpha of the render; huber(r) / h behaves like |r| for |r| >> h, so
far from the optimum this is the tracking loss w * L1(colour) + (1 - w) * L1(depth)). One call
returns H = sum W J^T J and g = sum W J^T r at xi = 0 with the IRLS weights W of that loss; the
caller solves (H + lambda diag H) dxi = -g and moves the camera. J is taken through each Gaussian's
2D mean and depth; the 2D conics are held fixed (their change with a millimetre step is second
order), so J is the exact Jacobian of a renderer whose footprints do not rotate with the camera.

`pose_normal_equations` runs the native kernel (cpp/cokoslam/raster/pose_gn.cpp) in one pass over
the image. `pose_normal_equations_reference` is its pure-torch twin (float64, forward-mode
autograd through the reference compositor): the definition the tests compare against.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch

from cokoslam.rasterizer._backend import native_module
from cokoslam.rasterizer.camera import Camera
from cokoslam.rasterizer.settings import RasterSettings


@dataclass(frozen=True)
class PoseGNWeights:
    """The residual's weights (see the module docstring)."""

    w_color: float = 0.95
    huber_color: float = 0.02  # colour units in [0, 1]
    huber_depth: float = 0.02  # metres
    depth_outlier: float = float("inf")  # depth residuals at or above this (metres) are ignored
    alpha_power: float = 3.0
    color_needs_depth: bool = False  # colour residuals only where the measured depth is valid
    pixel_step: int = 1  # every k-th row and column

    def __post_init__(self) -> None:
        if not 0 <= self.w_color <= 1:
            raise ValueError(f"PoseGNWeights.w_color must be in [0, 1], got {self.w_color}")
        if self.huber_color <= 0 or self.huber_depth <= 0:
            raise ValueError("PoseGNWeights: huber thresholds must be > 0")
        if self.pixel_step < 1:
            raise ValueError(f"PoseGNWeights.pixel_step must be >= 1, got {self.pixel_step}")


class NormalEquations(NamedTuple):
    H: np.ndarray  # [6, 6] float64
    g: np.ndarray  # [6] float64
    cost: float  # the robust loss at xi = 0 (sum, not mean)
    count: int  # residuals used


def _check_identity_camera(camera: Camera) -> None:
    eye = torch.eye(4, dtype=camera.viewmat.dtype, device=camera.viewmat.device)
    if not torch.equal(camera.viewmat.detach(), eye):
        raise ValueError("pose_normal_equations: pass camera-frame Gaussians and an identity viewmat")


def pose_normal_equations(
    means_cam: torch.Tensor,  # [N, 3] camera frame
    quats_cam: torch.Tensor,  # [N, 4] camera frame
    scales: torch.Tensor,  # [N, 3]
    opacities: torch.Tensor,  # [N]
    colors: torch.Tensor,  # [N, 3]
    camera: Camera,  # identity viewmat
    settings: RasterSettings,
    gt_rgb: torch.Tensor,  # [H, W, 3] in [0, 1]
    gt_depth: torch.Tensor,  # [H, W] metres, 0 = invalid
    weights: PoseGNWeights,
) -> NormalEquations:
    """H, g, cost and count at xi = 0 from the native kernel (CPU tensors, float32 or float64)."""
    _check_identity_camera(camera)
    from cokoslam.rasterizer._cpu import _native_params

    nm = native_module()
    if nm is None:
        raise RuntimeError("pose_normal_equations needs the native extension (cokoslam.rasterizer._native)")
    cam, params = _native_params(camera, settings)
    threads = settings.num_threads
    n, dtype = means_cam.shape[0], means_cam.dtype
    m, q, s, o, c = (t.detach().contiguous() for t in (means_cam, quats_cam, scales, opacities, colors))
    means2d = torch.empty(n, 2, dtype=dtype)
    conics = torch.empty(n, 3, dtype=dtype)
    depths = torch.empty(n, dtype=dtype)
    radii = torch.empty(n, dtype=torch.int32)
    nm._project(m, q, s, cam, settings.eps2d, means2d, conics, depths, radii, threads)
    bins = nm._bin_tiles(means2d, conics, o, depths, radii, params, threads)
    w = weights
    H, g, cost, count = nm._pose_normal_equations(
        m, means2d, conics, o, c, depths, radii, *bins, params,
        gt_rgb.detach().to(dtype).contiguous(), gt_depth.detach().to(dtype).contiguous(),
        camera.fx, camera.fy, w.w_color, 1.0 - w.w_color, w.huber_color, w.huber_depth, w.depth_outlier,
        w.alpha_power, w.color_needs_depth, w.pixel_step, threads,
    )  # fmt: skip
    return NormalEquations(np.asarray(H).reshape(6, 6), np.asarray(g), float(cost), int(count))


def projected_radii(means_cam: torch.Tensor, quats_cam: torch.Tensor, scales: torch.Tensor, camera: Camera,
                    settings: RasterSettings) -> torch.Tensor:
    """[N] int32 footprint radii from the native projection alone (0 = culled): which Gaussians can
    reach the image, for a tracker that drops the others once before its passes."""
    from cokoslam.rasterizer._cpu import _native_params

    cam, _ = _native_params(camera, settings)
    n, dtype = means_cam.shape[0], means_cam.dtype
    means2d, conics, depths = torch.empty(n, 2, dtype=dtype), torch.empty(n, 3, dtype=dtype), torch.empty(n, dtype=dtype)
    radii = torch.empty(n, dtype=torch.int32)
    native_module()._project(means_cam.detach().contiguous(), quats_cam.detach().contiguous(), scales.detach().contiguous(), cam,
                             settings.eps2d, means2d, conics, depths, radii, settings.num_threads)
    return radii


def _huber_weight(r: torch.Tensor, h: float) -> torch.Tensor:
    return 1.0 / torch.clamp(r.abs(), min=h)


def _huber_cost(r: torch.Tensor, h: float) -> torch.Tensor:
    a = r.abs()
    return torch.where(a <= h, 0.5 * r * r / h, a - 0.5 * h)


def pose_normal_equations_reference(
    means_cam: torch.Tensor,
    quats_cam: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    colors: torch.Tensor,
    camera: Camera,
    settings: RasterSettings,
    gt_rgb: torch.Tensor,
    gt_depth: torch.Tensor,
    weights: PoseGNWeights,
) -> NormalEquations:
    """The same quantities in pure torch: the per-pixel Jacobian [H, W, 4, 6] by forward-mode
    autograd of the reference compositor (conics fixed), then the weighted sums."""
    from cokoslam.rasterizer._reference import _bin_tiles, _composite, _project

    _check_identity_camera(camera)
    dtype = means_cam.dtype
    m, q, s, o, c = (t.detach() for t in (means_cam, quats_cam, scales, opacities, colors))
    with torch.no_grad():
        means2d0, conics, depths0, radii = _project(m, q, s, camera, settings.eps2d)
        tile_offsets, tile_gauss = _bin_tiles(means2d0, depths0, radii, camera.width, camera.height, settings.tile_size)

    def outputs(xi: torch.Tensor) -> torch.Tensor:  # [6] -> [H, W, 5]: rgb, depth, alpha
        X = m + xi[:3] + torch.linalg.cross(xi[3:].expand_as(m), m, dim=-1)
        means2d = torch.stack([camera.fx * X[:, 0] / X[:, 2] + camera.cx, camera.fy * X[:, 1] / X[:, 2] + camera.cy], -1)
        means2d = torch.where((radii > 0)[:, None], means2d, means2d0)
        rgb, depth, alpha = _composite(means2d, conics, o, c, X[:, 2], radii, tile_offsets, tile_gauss,
                                       camera.width, camera.height, settings)
        return torch.cat([rgb, depth[..., None], alpha[..., None]], -1)

    xi0 = torch.zeros(6, dtype=dtype)
    with torch.no_grad():  # forward-mode AD only (no checkpointed reverse graph)
        out = outputs(xi0)
        J = torch.func.jacfwd(outputs)(xi0)  # [H, W, 5, 6]
    w = weights
    step = w.pixel_step
    out, J = out[::step, ::step], J[::step, ::step]
    gt_rgb, gt_depth = gt_rgb.to(dtype)[::step, ::step], gt_depth.to(dtype)[::step, ::step]
    A = out[..., 4]
    covered = A > 0
    wa = A ** w.alpha_power if w.alpha_power > 0 else torch.ones_like(A)
    valid = gt_depth > 0
    color_ok = covered & (valid if w.color_needs_depth else torch.ones_like(valid))
    rc = out[..., :3] - gt_rgb
    rd = out[..., 3] - gt_depth
    depth_ok = covered & valid & (rd.abs() < w.depth_outlier)
    Wc = torch.where(color_ok[..., None], wa[..., None] * w.w_color * _huber_weight(rc, w.huber_color), 0)
    Wd = torch.where(depth_ok, wa * (1 - w.w_color) * _huber_weight(rd, w.huber_depth), 0)
    Jc, Jd = J[..., :3, :], J[..., 3, :]
    H = torch.einsum("hwk,hwka,hwkb->ab", Wc, Jc, Jc) + torch.einsum("hw,hwa,hwb->ab", Wd, Jd, Jd)
    g = torch.einsum("hwk,hwka,hwk->a", Wc, Jc, rc) + torch.einsum("hw,hwa,hw->a", Wd, Jd, rd)
    cost = (torch.where(color_ok[..., None], wa[..., None] * w.w_color * _huber_cost(rc, w.huber_color), 0).sum()
            + torch.where(depth_ok, wa * (1 - w.w_color) * _huber_cost(rd, w.huber_depth), 0).sum())
    count = int(color_ok.sum()) * 3 + int(depth_ok.sum())
    return NormalEquations(H.double().numpy(), g.double().numpy(), float(cost), count)


def left_perturbation(xi: np.ndarray) -> np.ndarray:
    """[4, 4] exp of the twist xi = (rho, phi) as the step X' = R(phi) X + rho, phi as a rotation
    vector (Rodrigues); to first order X + rho + phi x X, the perturbation the Jacobian is taken for."""
    rho, phi = np.asarray(xi[:3], dtype=np.float64), np.asarray(xi[3:], dtype=np.float64)
    theta = float(np.linalg.norm(phi))
    K = np.array([[0, -phi[2], phi[1]], [phi[2], 0, -phi[0]], [-phi[1], phi[0], 0]])
    if theta < 1e-12:
        R = np.eye(3) + K
    else:
        R = np.eye(3) + np.sin(theta) / theta * K + (1 - np.cos(theta)) / theta**2 * K @ K
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, rho
    return T
