"""Pinhole projection and back-projection (numpy), and a depth consistency check between two views.

Conventions: OpenCV camera (x right, y down, z forward), pixel centres at integer coordinates
(u = column, v = row), u = fx * x / z + cx, v = fy * y / z + cy; depth is camera-space z in
metres, 0 = invalid; poses T_wc are camera-to-world 4x4 matrices.
"""

from __future__ import annotations

import numpy as np

from cokoslam.geometry.se3 import invert


def backproject_pixels(u: np.ndarray, v: np.ndarray, z: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [..., 3] of pixels at column u, row v [...] with depth z [...]."""
    return np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], -1)


def backproject(depth: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points [H, W, 3] of every pixel of depth [H, W] (invalid pixels give z = 0)."""
    depth = np.asarray(depth, np.float64)
    if depth.ndim != 2:
        raise ValueError(f"depth must be [H, W], got shape {depth.shape}")
    H, W = depth.shape
    u, v = np.meshgrid(np.arange(W, dtype=np.float64), np.arange(H, dtype=np.float64))
    return backproject_pixels(u, v, depth, K)


def backproject_valid(depth: np.ndarray, K: np.ndarray, valid: np.ndarray | None = None) -> np.ndarray:
    """Camera-frame points [M, 3] float64 of the pixels where `valid` [H, W] (default depth > 0),
    in row-major pixel order (the order of `depth[valid]`)."""
    depth = np.asarray(depth)
    v, u = np.nonzero(depth > 0 if valid is None else valid)
    return backproject_pixels(u, v, depth[v, u].astype(np.float64), K)


def project(points: np.ndarray, K: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates uv [..., 2] and depth z [...] of camera-frame points [..., 3].

    Points with z <= 0 (behind or on the camera plane) get uv = NaN.
    """
    points = np.asarray(points, np.float64)
    if points.shape[-1] != 3:
        raise ValueError(f"points must be [..., 3], got shape {points.shape}")
    z = points[..., 2]
    front = z > 0
    inv = np.divide(1.0, z, out=np.full(z.shape, np.nan), where=front)
    u = K[0, 0] * points[..., 0] * inv + K[0, 2]
    v = K[1, 1] * points[..., 1] * inv + K[1, 2]
    return np.stack([u, v], -1), z


def _sample_depth(depth: np.ndarray, uv: np.ndarray, max_step: float) -> tuple[np.ndarray, np.ndarray]:
    """Depth of `depth` [H, W] at sub-pixel points uv [N, 2], and where it is defined [N] bool.

    On a plane, inverse depth is affine in (u, v), so bilinear interpolation of 1/z over the
    2x2 pixels around a point is exact there. The interpolation is trusted only where the 4x4
    pixels around the point are valid and locally planar: every second difference of 1/z
    (along u, along v and mixed) is below what a depth step of `max_step` metres would give
    (|d2(1/z)| * z^2 <= max_step). Across a depth edge, a crease or a small step (a door
    2 cm proud of its wall) the depth between pixel centres is not known from the image.
    """
    H, W = depth.shape
    u0 = np.floor(uv[:, 0]).astype(int)
    v0 = np.floor(uv[:, 1]).astype(int)
    du, dv = uv[:, 0] - u0, uv[:, 1] - v0
    inside = (u0 >= 1) & (u0 <= W - 3) & (v0 >= 1) & (v0 <= H - 3)
    u0c, v0c = np.clip(u0, 1, W - 3), np.clip(v0, 1, H - 3)
    offsets = np.arange(-1, 3)
    patch = depth[(v0c[:, None] + offsets)[:, :, None], (u0c[:, None] + offsets)[:, None, :]]  # [N, 4, 4]
    ok = inside & (patch > 0).all((1, 2))
    inv = 1.0 / np.where(patch > 0, patch, 1.0)
    d2u = inv[:, 1:3, :-2] - 2 * inv[:, 1:3, 1:-1] + inv[:, 1:3, 2:]  # [N, 2, 2] along u, quad rows
    d2v = inv[:, :-2, 1:3] - 2 * inv[:, 1:-1, 1:3] + inv[:, 2:, 1:3]  # [N, 2, 2] along v, quad columns
    mixed = inv[:, 1, 1] + inv[:, 2, 2] - inv[:, 1, 2] - inv[:, 2, 1]  # [N]
    curvature = np.maximum(np.abs(d2u).max((1, 2)), np.abs(d2v).max((1, 2)))
    curvature = np.maximum(curvature, np.abs(mixed))
    quad = inv[:, 1:3, 1:3]  # [N, 2, 2]
    z_ref = 1.0 / quad.mean((1, 2))
    ok &= curvature * z_ref**2 <= max_step
    w = np.stack([(1 - dv) * (1 - du), (1 - dv) * du, dv * (1 - du), dv * du], 1)  # [N, 4]
    return 1.0 / (quad.reshape(-1, 4) * w).sum(1), ok


def _depth_normals(points: np.ndarray, depth: np.ndarray, max_ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Unit normals [H, W, 3] of a camera-frame point map [H, W, 3] from central differences,
    turned towards the camera, and where they are defined [H, W] bool (the pixel and its four
    neighbours valid, neighbours within `max_ratio` in depth: not on a depth edge)."""
    H, W = depth.shape
    ok = np.zeros((H, W), bool)
    normals = np.zeros((H, W, 3))
    c = depth[1:-1, 1:-1]
    nb = np.stack([depth[1:-1, :-2], depth[1:-1, 2:], depth[:-2, 1:-1], depth[2:, 1:-1]], -1)  # [H-2, W-2, 4]
    inner = (c > 0) & (nb > 0).all(-1)
    inner &= np.maximum(nb.max(-1), c) <= max_ratio * np.where(inner, np.minimum(nb.min(-1), c), 1.0)
    du = points[1:-1, 2:] - points[1:-1, :-2]
    dv = points[2:, 1:-1] - points[:-2, 1:-1]
    n = np.cross(du, dv)
    length = np.linalg.norm(n, axis=-1, keepdims=True)
    inner &= length[..., 0] > 0
    n = n / np.where(length > 0, length, 1.0)
    n *= np.where((n * points[1:-1, 1:-1]).sum(-1, keepdims=True) > 0, -1.0, 1.0)
    normals[1:-1, 1:-1] = n
    ok[1:-1, 1:-1] = inner
    return normals, ok


def depth_reprojection_agreement(
    depth_i: np.ndarray,
    depth_j: np.ndarray,
    K: np.ndarray,
    T_wc_i: np.ndarray,
    T_wc_j: np.ndarray,
    tol: float = 0.01,
    occlusion_margin: float = 0.05,
) -> tuple[float, int]:
    """How well two depth maps [H, W] (metres, 0 = invalid) of one scene agree given their poses.

    Every valid pixel of frame i is back-projected, moved into frame j (T_cw_j @ T_wc_i) and
    projected. It counts as co-visible when all of these hold:
    - its surface faces camera j (back-face test with the normal estimated from depth_i; pixels
      on a depth edge of frame i, whose normal is unknown, are left out). A face turned away from
      j, such as the edge of a table top seen from the side in i, is hidden in j however thin;
    - it lies in front of camera j and its nearest pixel is inside frame j with valid depth;
    - frame j's depth is defined at its sub-pixel location: the pixels around it are valid and
      locally planar to within tol / 2 (see `_sample_depth`; there the depth is interpolated, so
      steep surfaces such as a floor at a grazing angle compare fairly, while points landing on a
      depth edge or a crease, whose depth between two pixel centres is unknown, are left out);
    - it is not occluded in j: its projected z is at most `occlusion_margin` behind the depth
      frame j observes there. A point further behind is hidden by nearer geometry; a point in
      front of the observed surface is kept, since camera j would have seen it: that is a
      genuine disagreement.

    Returns (fraction of co-visible points with |z_proj - depth_j| < tol, number co-visible);
    the fraction is NaN when nothing is co-visible.
    """
    depth_i = np.asarray(depth_i, np.float64)
    depth_j = np.asarray(depth_j, np.float64)
    if depth_i.ndim != 2 or depth_j.ndim != 2:
        raise ValueError(f"depth maps must be [H, W], got {depth_i.shape} and {depth_j.shape}")
    if tol <= 0 or occlusion_margin < tol:
        raise ValueError(f"need tol > 0 and occlusion_margin >= tol, got {tol} and {occlusion_margin}")
    H, W = depth_j.shape
    max_ratio = 1.05
    points_i = backproject(depth_i, K)
    normals_i, has_normal = _depth_normals(points_i, depth_i, max_ratio)
    T_ji = invert(np.asarray(T_wc_j, np.float64)) @ np.asarray(T_wc_i, np.float64)
    R, t = T_ji[:3, :3], T_ji[:3, 3]
    pts_j = points_i[has_normal] @ R.T + t  # [N, 3]
    facing = ((normals_i[has_normal] @ R.T) * -pts_j).sum(1) > 0
    uv, z = project(pts_j[facing], K)
    with np.errstate(invalid="ignore"):
        col, row = np.rint(uv[:, 0]), np.rint(uv[:, 1])
        inside = (z > 0) & (col >= 0) & (col <= W - 1) & (row >= 0) & (row <= H - 1)
    uv, z = uv[inside], z[inside]
    observed_nearest = depth_j[np.rint(uv[:, 1]).astype(int), np.rint(uv[:, 0]).astype(int)]
    observed, defined = _sample_depth(depth_j, uv, max_step=tol / 2)
    covisible = (observed_nearest > 0) & defined & (z <= observed + occlusion_margin)
    n = int(covisible.sum())
    if n == 0:
        return float("nan"), 0
    agree = np.abs(z[covisible] - observed[covisible]) < tol
    return float(agree.mean()), n
