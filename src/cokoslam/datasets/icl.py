"""ICL-NUIM and Open3D-style RGB-D folders with a `.log` trajectory.

    trajectory.log             Open3D .log: per frame a metadata line `i j n` then 4 rows of a
                               camera-to-world 4x4; optional (no file: no ground truth)
    depth/*.png                uint16 millimetres (metres = value / 1000 unless depth_scale=)
    rgb/ | color/ | image/     *.jpg or *.png
    intrinsics.json            flat {"fx", "fy", "cx", "cy"} or Open3D's PinholeCameraIntrinsic
                               {"width", "height", "intrinsic_matrix": [9, column-major]}

Frames are sorted numerically by file name and rgb/depth are paired by position. When several .log
files exist, `trajectory.log` is used (Open3D's test data also ships odometry.log); otherwise name one
with trajectory=.
"""

from __future__ import annotations

from pathlib import Path

from cokoslam.errors import DatasetError

from ._io import first_existing_dir, image_pairs, require_dir, require_file, resolve_camera, resolve_depth_scale
from ._poses import check_pose_count, read_log_trajectory
from .base import FileRGBDSequence, LoadOptions, MultiAgentDataset, single_agent

RGB_FOLDERS = ("rgb", "color", "image")
DEPTH_SCALE = 1000.0


def find_trajectory(folder: Path, trajectory: str | None = None) -> Path | None:
    """The trajectory file: the one named, else trajectory.log, else the only *.log, else None."""
    if trajectory is not None:
        return require_file(folder / trajectory, "trajectory")
    if (folder / "trajectory.log").is_file():
        return folder / "trajectory.log"
    logs = sorted(p for p in folder.glob("*.log") if p.is_file() and not p.name.startswith("."))
    if len(logs) > 1:
        names = ", ".join(p.name for p in logs)
        raise DatasetError(f"{folder}: several trajectories ({names}); choose one with trajectory=")
    return logs[0] if logs else None


def load(
    path: Path,
    options: LoadOptions = LoadOptions(),
    *,
    trajectory: str | None = None,
    depth_scale: float | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> MultiAgentDataset:
    folder = require_dir(Path(path), "dataset folder")
    depth_dir = require_dir(folder / "depth", "depth folder")
    rgb_dir = first_existing_dir(folder, RGB_FOLDERS, "rgb")
    rgb_paths, depth_paths = image_pairs(rgb_dir, depth_dir, (".png",))
    intrinsics, file_scale = resolve_camera(folder, rgb_paths[0], fx=fx, fy=fy, cx=cx, cy=cy, what="ICL dataset")
    scale = resolve_depth_scale(depth_scale, file_scale, DEPTH_SCALE)

    poses = None
    log_path = find_trajectory(folder, trajectory)
    if log_path is not None:
        poses = read_log_trajectory(log_path)  # [N, 4, 4]
        check_pose_count(log_path, len(poses), len(rgb_paths))
    sequence = FileRGBDSequence(
        folder.name, rgb_paths, depth_paths, scale, intrinsics, world_poses=poses, options=options
    )
    return single_agent("icl", folder, sequence)
