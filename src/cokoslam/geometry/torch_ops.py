"""Differentiable rigid-transform helpers in torch (wxyz quaternions)."""

from __future__ import annotations

import torch


def quat_multiply(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a ⊗ b of wxyz quaternions [..., 4] (broadcasting)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        -1,
    )


def quat_to_rotmat(q: torch.Tensor) -> torch.Tensor:
    """[..., 4] wxyz, any norm (normalised here) -> [..., 3, 3]; a zero quaternion gives the
    identity with a zero gradient (the rasterizer's convention for a Gaussian without rotation)."""
    q0, q1, q2, q3 = q.unbind(-1)
    sq = q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3  # [...]
    ok = sq > 0
    safe = torch.sqrt(torch.where(ok, sq, torch.ones_like(sq)))  # sqrt'(0) would give NaN gradients
    w = torch.where(ok, q0 / safe, torch.ones_like(q0))
    x = torch.where(ok, q1 / safe, torch.zeros_like(q1))
    y = torch.where(ok, q2 / safe, torch.zeros_like(q2))
    z = torch.where(ok, q3 / safe, torch.zeros_like(q3))
    rows = [
        1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
        2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
        2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
    ]  # fmt: skip
    return torch.stack(rows, dim=-1).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] proper rotations -> [..., 4] unit wxyz with w >= 0, differentiable (Shepperd:
    the best-conditioned of four formulas per matrix). The numpy twin is `se3.rotmat_to_quat_wxyz`."""
    m00, m01, m02 = R[..., 0, :].unbind(-1)
    m10, m11, m12 = R[..., 1, :].unbind(-1)
    m20, m21, m22 = R[..., 2, :].unbind(-1)
    candidates = torch.stack(
        [
            torch.stack([1 + m00 + m11 + m22, m21 - m12, m02 - m20, m10 - m01], -1),
            torch.stack([m21 - m12, 1 + m00 - m11 - m22, m01 + m10, m02 + m20], -1),
            torch.stack([m02 - m20, m01 + m10, 1 - m00 + m11 - m22, m12 + m21], -1),
            torch.stack([m10 - m01, m02 + m20, m12 + m21, 1 - m00 - m11 + m22], -1),
        ],
        dim=-2,
    )  # [..., 4 candidates, 4]
    largest = torch.stack([m00 + m11 + m22, m00, m11, m22], -1).argmax(-1)  # [...]
    q = torch.take_along_dim(candidates, largest[..., None, None].expand(largest.shape + (1, 4)), dim=-2)[..., 0, :]
    q = q / q.norm(dim=-1, keepdim=True)
    return torch.where(q[..., :1] < 0, -q, q)


def transform_gaussians(
    T: torch.Tensor,  # [4, 4] rigid
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] wxyz
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a rigid transform to Gaussian centres and orientations (R_new = R_T R, i.e. q_T ⊗ q)."""
    R, t = T[:3, :3], T[:3, 3]
    q_T = rotmat_to_quat(R.double()).to(quats)
    return means @ R.T + t, quat_multiply(q_T.expand_as(quats), quats)


def pose_from_quat_trans(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[4] wxyz (any norm), [3] -> [4, 4] differentiable rigid transform."""
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=t.dtype, device=t.device)
    return torch.cat([torch.cat([quat_to_rotmat(q), t[:, None]], 1), bottom], 0)
