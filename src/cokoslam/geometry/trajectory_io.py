"""TUM trajectories: `timestamp tx ty tz qx qy qz qw` per line, camera-to-world, xyzw on disk
(wxyz in memory, docs/conventions.md), the layout evo reads.

In `geometry`, the lowest layer, so that the agent (its trajectory.tum), the server (the merged
trajectories/agent_<id>.tum), the datasets (ground truth) and the evaluation share one reader and
one writer; it needs only numpy and scipy.
"""

from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from cokoslam.geometry.se3 import quat_wxyz_to_rotmat, rotmat_to_quat_wxyz


def tum_to_poses(rows: np.ndarray) -> np.ndarray:
    """[N, 7] `tx ty tz qx qy qz qw` (quaternions of any non-zero norm) -> [N, 4, 4] T_wc."""
    rows = np.asarray(rows, np.float64)
    if rows.ndim != 2 or rows.shape[1] != 7:
        raise ValueError(f"TUM pose rows must be [N, 7] (tx ty tz qx qy qz qw), got shape {rows.shape}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, :3]
    if len(rows):
        poses[:, :3, :3] = quat_wxyz_to_rotmat(rows[:, [6, 3, 4, 5]])
    return poses


def poses_to_tum(poses: np.ndarray) -> np.ndarray:
    """[N, 4, 4] T_wc -> [N, 7] `tx ty tz qx qy qz qw` (unit quaternions, qw >= 0)."""
    poses = np.asarray(poses, np.float64).reshape(-1, 4, 4)
    rows = np.zeros((len(poses), 7))
    rows[:, :3] = poses[:, :3, 3]
    if len(poses):
        rows[:, [6, 3, 4, 5]] = rotmat_to_quat_wxyz(poses[:, :3, :3])
    return rows


def write_tum(path: Path, timestamps: Iterable[float], poses: Iterable[np.ndarray]) -> None:
    """One `timestamp tx ty tz qx qy qz qw` line per pose (6 decimals for time, 9 for the rest)."""
    timestamps = list(timestamps)
    rows = poses_to_tum(np.array(list(poses), np.float64).reshape(-1, 4, 4))
    if len(rows) != len(timestamps):
        raise ValueError(f"{len(timestamps)} timestamps for {len(rows)} poses")
    lines = [f"{ts:.6f} " + " ".join(f"{v:.9f}" for v in row) for ts, row in zip(timestamps, rows)]
    Path(path).write_text("\n".join(lines) + "\n")


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """timestamps [N], poses [N, 4, 4] of a TUM file (`#` comments allowed); ValueError naming the
    file when it cannot be read or is not 8 columns."""
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path}: not a readable TUM trajectory ({exc})") from exc
    if rows.size == 0:
        return np.zeros(0), np.zeros((0, 4, 4))
    if rows.shape[1] != 8:
        raise ValueError(f"{path}: a TUM trajectory has 8 columns, found {rows.shape[1]}")
    try:
        poses = tum_to_poses(rows[:, 1:])
    except ValueError as exc:  # a zero quaternion
        raise ValueError(f"{path}: not a readable TUM trajectory ({exc})") from exc
    return rows[:, 0], poses
