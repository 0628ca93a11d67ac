"""slambook-style folders: `pose.txt` with one `tx ty tz qx qy qz qw` line per frame.

    pose.txt              camera-to-world per frame, TUM quaternion order (xyzw), no timestamps
    color/ | rgb/         *.png or *.jpg
    depth/                *.pgm or *.png, uint16 millimetres (metres = value / 1000 unless depth_scale=)
    intrinsics.json|txt   optional; otherwise fx=, fy=, cx=, cy= are required

Frames are sorted numerically by file name (1.png, 2.png, ..., 10.png) and paired by position.
"""

from __future__ import annotations

from pathlib import Path

from ._io import first_existing_dir, image_pairs, require_dir, require_file, resolve_camera, resolve_depth_scale
from ._poses import check_pose_count, read_quaternion_lines
from .base import FileRGBDSequence, LoadOptions, MultiAgentDataset, single_agent

RGB_FOLDERS = ("color", "rgb")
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
    pose_path = require_file(folder / "pose.txt", "pose file")
    rgb_dir = first_existing_dir(folder, RGB_FOLDERS, "rgb")
    depth_dir = require_dir(folder / "depth", "depth folder")
    rgb_paths, depth_paths = image_pairs(rgb_dir, depth_dir, (".pgm", ".png"))
    poses, _ = read_quaternion_lines(pose_path, with_timestamp=False)  # [N, 4, 4]
    check_pose_count(pose_path, len(poses), len(rgb_paths))
    intrinsics, file_scale = resolve_camera(folder, rgb_paths[0], fx=fx, fy=fy, cx=cx, cy=cy, what="pose.txt dataset")
    scale = resolve_depth_scale(depth_scale, file_scale, DEPTH_SCALE)
    sequence = FileRGBDSequence(
        folder.name, rgb_paths, depth_paths, scale, intrinsics, world_poses=poses, options=options
    )
    return single_agent("pose_txt", folder, sequence)
