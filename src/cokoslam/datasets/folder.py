"""A plain folder of a user's own RGB-D data.

    rgb/                  *.png or *.jpg (sorted numerically, paired with depth/ by position)
    depth/                *.png (or .pgm) uint16; metres = value / depth_scale
    intrinsics.json       {"fx", "fy", "cx", "cy"[, "width", "height", "depth_scale"]}
      or intrinsics.txt   `fx fy cx cy` or a row-major 3x3 matrix
    poses.txt             optional camera-to-world per frame: 16 numbers per line (row-major 4x4),
                          or TUM-style `[timestamp] tx ty tz qx qy qz qw`

depth_scale: the keyword argument, else intrinsics.json's "depth_scale", else 1000 (millimetres).
"""

from __future__ import annotations

from pathlib import Path

from ._io import image_pairs, require_dir, resolve_camera, resolve_depth_scale
from ._poses import check_pose_count, read_pose_lines
from .base import FileRGBDSequence, LoadOptions, MultiAgentDataset, single_agent

DEPTH_SCALE = 1000.0


def load(
    path: Path,
    options: LoadOptions = LoadOptions(),
    *,
    depth_scale: float | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> MultiAgentDataset:
    folder = require_dir(Path(path), "dataset folder")
    rgb_dir = require_dir(folder / "rgb", "rgb folder")
    depth_dir = require_dir(folder / "depth", "depth folder")
    rgb_paths, depth_paths = image_pairs(rgb_dir, depth_dir, (".png", ".pgm"))
    intrinsics, file_scale = resolve_camera(folder, rgb_paths[0], fx=fx, fy=fy, cx=cx, cy=cy, what="folder dataset")
    scale = resolve_depth_scale(depth_scale, file_scale, DEPTH_SCALE)
    poses = None
    pose_path = folder / "poses.txt"
    if pose_path.is_file():
        poses = read_pose_lines(pose_path)  # [N, 4, 4]
        check_pose_count(pose_path, len(poses), len(rgb_paths))
    sequence = FileRGBDSequence(
        folder.name, rgb_paths, depth_paths, scale, intrinsics, world_poses=poses, options=options
    )
    return single_agent("folder", folder, sequence)
