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
    """[..., 4] wxyz (normalised here) -> [..., 3, 3]."""
    q = q / q.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        [
            1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y),
            2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x),
            2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y),
        ],
        -1,
    ).reshape(q.shape[:-1] + (3, 3))


def rotmat_to_quat(R: torch.Tensor) -> torch.Tensor:
    """[3, 3] -> [4] wxyz (w >= 0), numerically stable branch selection."""
    import numpy as np

    from cokoslam.geometry.se3 import rotmat_to_quat_wxyz

    return torch.as_tensor(rotmat_to_quat_wxyz(R.detach().cpu().numpy().astype(np.float64)), dtype=R.dtype)


def transform_gaussians(
    T: torch.Tensor,  # [4, 4] rigid
    means: torch.Tensor,  # [N, 3]
    quats: torch.Tensor,  # [N, 4] wxyz
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a rigid transform to Gaussian centres and orientations (R_new = R_T R, i.e. q_T ⊗ q)."""
    R, t = T[:3, :3], T[:3, 3]
    q_T = rotmat_to_quat(R).to(quats)
    return means @ R.T + t, quat_multiply(q_T.expand_as(quats), quats)


def pose_from_quat_trans(q: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """[4] wxyz (any norm), [3] -> [4, 4] differentiable rigid transform."""
    bottom = torch.tensor([[0.0, 0.0, 0.0, 1.0]], dtype=t.dtype, device=t.device)
    return torch.cat([torch.cat([quat_to_rotmat(q), t[:, None]], 1), bottom], 0)
