"""TUM RGB-D sequences (https://cvg.cit.tum.de/data/datasets/rgbd-dataset).

    rgb.txt, depth.txt     `timestamp path` per line, `#` comments; paths relative to the folder
    groundtruth.txt        `timestamp tx ty tz qx qy qz qw`, camera-to-world (xyzw on disk); optional
    depth PNGs             uint16, metres = value / 5000

Association, as in TUM's associate.py: every (rgb, depth) pair closer than `max_dt` (0.02 s) is a
candidate, the closest pairs are taken first, and each rgb and each depth image is used at most once.

Ground truth (motion capture at 100 Hz, a different clock than the camera): a frame's pose is
interpolated at its rgb timestamp (linear in translation, slerp in rotation) between the two
bracketing samples, provided the nearest sample is within `pose_max_dt` (0.02 s). Frames outside the
ground truth's time span or with no sample that close (mocap dropouts) are DROPPED, with a logged
warning: a made-up or time-shifted pose would corrupt the evaluation, and so every kept frame has a
true pose. Without groundtruth.txt every associated frame is kept and gt_poses is None.

Intrinsics: fx, fy, cx, cy keyword arguments, else the published calibration for a folder whose name
contains freiburg1/2/3, else the TUM defaults fx=fy=525, cx=319.5, cy=239.5. Images are not undistorted.
"""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np

from cokoslam.errors import DatasetError

from ._io import image_size, make_intrinsics, require_dir, require_file
from ._poses import interpolate_poses, read_quaternion_lines
from .base import FileRGBDSequence, LoadOptions, MultiAgentDataset, single_agent

logger = logging.getLogger(__name__)

DEFAULT_CAMERA = (525.0, 525.0, 319.5, 239.5)  # fx, fy, cx, cy
CAMERAS = {  # published ROS-default calibrations, keyed by a substring of the sequence folder name
    "freiburg1": (517.3, 516.5, 318.6, 255.3),
    "freiburg2": (520.9, 521.0, 325.1, 249.7),
    "freiburg3": (535.4, 539.2, 320.1, 247.6),
}
DEPTH_SCALE = 5000.0


def read_file_list(path: Path) -> tuple[np.ndarray, list[str]]:
    """`timestamp path` lines -> (timestamps [N], relative paths)."""
    require_file(path, "file list")
    stamps, names = [], []
    for number, line in enumerate(path.read_text().splitlines(), start=1):
        stripped = line.strip()
        if not stripped or stripped.startswith("#"):
            continue
        tokens = stripped.split()
        if len(tokens) < 2:
            raise DatasetError(f"{path}: line {number}: expected 'timestamp path'")
        try:
            stamp = float(tokens[0])
        except ValueError:
            raise DatasetError(f"{path}: line {number}: bad timestamp {tokens[0]!r}") from None
        if not np.isfinite(stamp):
            raise DatasetError(f"{path}: line {number}: non-finite timestamp")
        stamps.append(stamp)
        names.append(tokens[1])
    if not stamps:
        raise DatasetError(f"{path}: no entries")
    return np.array(stamps), names


def associate(first: np.ndarray, second: np.ndarray, max_dt: float) -> list[tuple[int, int]]:
    """Pairs (i, j) with |first[i] - second[j]| <= max_dt, closest first, each index used once,
    returned in order of first[i]. first [N], second [M]."""
    order = np.argsort(second, kind="stable")
    sorted_second = second[order]
    candidates = []
    for i, t in enumerate(first):
        lo = np.searchsorted(sorted_second, t - max_dt, side="left")
        hi = np.searchsorted(sorted_second, t + max_dt, side="right")
        candidates.extend((abs(t - sorted_second[k]), i, int(order[k])) for k in range(lo, hi))
    candidates.sort()
    used_first, used_second, pairs = set(), set(), []
    for _, i, j in candidates:
        if i not in used_first and j not in used_second:
            used_first.add(i)
            used_second.add(j)
            pairs.append((i, j))
    return sorted(pairs, key=lambda p: (first[p[0]], p[0]))


def camera_for(folder: Path) -> tuple[float, float, float, float]:
    name = folder.name.lower()
    for key, camera in CAMERAS.items():
        if key in name:
            return camera
    return DEFAULT_CAMERA


def load(
    path: Path,
    options: LoadOptions = LoadOptions(),
    *,
    max_dt: float = 0.02,
    pose_max_dt: float = 0.02,
    depth_scale: float = DEPTH_SCALE,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
) -> MultiAgentDataset:
    folder = require_dir(Path(path), "TUM sequence folder")
    if not (max_dt > 0 and pose_max_dt > 0):
        raise ValueError(f"max_dt and pose_max_dt must be positive, got {max_dt}, {pose_max_dt}")
    rgb_stamps, rgb_names = read_file_list(folder / "rgb.txt")
    depth_stamps, depth_names = read_file_list(folder / "depth.txt")
    pairs = associate(rgb_stamps, depth_stamps, max_dt)
    if not pairs:
        raise DatasetError(
            f"{folder / 'depth.txt'}: no depth image within {max_dt} s of any rgb image in rgb.txt"
        )
    stamps = np.array([rgb_stamps[i] for i, _ in pairs])  # [F]
    rgb_paths = [folder / rgb_names[i] for i, _ in pairs]
    depth_paths = [folder / depth_names[j] for _, j in pairs]
    for listing, paths in (("rgb.txt", rgb_paths), ("depth.txt", depth_paths)):
        for p in paths:
            if not p.is_file():
                raise DatasetError(f"{p}: image listed in {listing} not found")

    poses = None
    notes: tuple[str, ...] = ()
    gt_path = folder / "groundtruth.txt"
    if gt_path.is_file():
        gt_poses, gt_stamps = read_quaternion_lines(gt_path, with_timestamp=True)
        assert gt_stamps is not None
        poses, covered = interpolate_poses(gt_stamps, gt_poses, stamps, pose_max_dt)
        if not covered.any():
            raise DatasetError(f"{gt_path}: no ground-truth pose within {pose_max_dt} s of any frame")
        dropped = int((~covered).sum())
        if dropped:
            message = f"{dropped} of {len(stamps)} frames dropped: no ground-truth pose within {pose_max_dt} s"
            logger.warning("%s: %s", gt_path, message)
            notes = (message,)
            keep = np.flatnonzero(covered)
            stamps, poses = stamps[keep], poses[keep]
            rgb_paths = [rgb_paths[k] for k in keep]
            depth_paths = [depth_paths[k] for k in keep]

    given = [v is not None for v in (fx, fy, cx, cy)]
    if any(given) and not all(given):
        raise ValueError("give all of fx, fy, cx, cy or none of them")
    camera = (fx, fy, cx, cy) if all(given) else camera_for(folder)
    width, height = image_size(rgb_paths[0])
    intrinsics = make_intrinsics(*camera, width, height, folder)
    sequence = FileRGBDSequence(
        folder.name, rgb_paths, depth_paths, depth_scale, intrinsics,
        world_poses=poses, timestamps=stamps, options=options,
    )
    return single_agent("tum", folder, sequence, notes)
