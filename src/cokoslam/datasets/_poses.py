"""Pose-file parsers and checks shared by the loaders.

All poses are camera-to-world 4x4 float64. Files on disk use TUM's xyzw quaternion order; the
conversion is `cokoslam.geometry.trajectory_io.tum_to_poses`. Parsers name the file and the 1-based line of
every problem, because a trajectory with one bad line is the common failure.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import rigidity_error
from cokoslam.geometry.trajectory_io import tum_to_poses

RIGIDITY_TOLERANCE = 1e-3  # max |R^T R - I|, |det R - 1|, |last row - e4| accepted from a file
QUATERNION_NORM_TOLERANCE = 1e-2  # |‖q‖ - 1| beyond this means misread columns, not rounding


def _data_lines(path: Path) -> list[tuple[int, list[str]]]:
    """(1-based line number, tokens) of every non-empty, non-comment line."""
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise DatasetError(f"{path}: pose file not found") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read pose file ({exc})") from None
    rows = []
    for number, line in enumerate(text.splitlines(), start=1):
        stripped = line.strip()
        if stripped and not stripped.startswith("#"):
            rows.append((number, stripped.replace(",", " ").split()))
    return rows


def _is_float(token: str) -> bool:
    try:
        float(token)
    except ValueError:
        return False
    return True


def _floats(tokens: list[str], path: Path, line: int) -> np.ndarray:
    try:
        values = np.array([float(t) for t in tokens])
    except ValueError:
        bad = next(t for t in tokens if not _is_float(t))
        raise DatasetError(f"{path}: line {line}: not a number: {bad[:40]!r}") from None
    if not np.isfinite(values).all():
        raise DatasetError(f"{path}: line {line}: non-finite pose value (nan or inf)")
    return values


def check_rigid(T: np.ndarray, path: Path, line: int, frame: int) -> np.ndarray:
    """Reject a non-rigid matrix, then snap R onto SO(3) so that later exact inverses are exact."""
    error = rigidity_error(T)
    if error > RIGIDITY_TOLERANCE:
        raise DatasetError(
            f"{path}: line {line} (frame {frame}): not a rigid transform "
            f"(rigidity error {error:.2g} > {RIGIDITY_TOLERANCE:g})"
        )
    U, _, Vt = np.linalg.svd(T[:3, :3])
    out = np.eye(4)
    out[:3, :3] = U @ Vt
    out[:3, 3] = T[:3, 3]
    return out


def quaternion_pose(values: np.ndarray, path: Path, line: int) -> np.ndarray:
    """[tx ty tz qx qy qz qw] (TUM, xyzw on disk) -> [4, 4] camera-to-world."""
    q_xyzw = values[3:7]
    norm = float(np.linalg.norm(q_xyzw))
    if abs(norm - 1.0) > QUATERNION_NORM_TOLERANCE:
        raise DatasetError(
            f"{path}: line {line}: quaternion norm {norm:.4g} is not 1 (expected 'tx ty tz qx qy qz qw')"
        )
    return tum_to_poses(np.asarray(values, np.float64)[None, :7])[0]


def read_matrix_lines(path: Path) -> np.ndarray:
    """One row-major 4x4 camera-to-world per line (16 numbers), e.g. Replica's traj.txt -> [F, 4, 4]."""
    poses = []
    for frame, (line, tokens) in enumerate(_data_lines(path)):
        if len(tokens) != 16:
            raise DatasetError(f"{path}: line {line}: expected 16 numbers (row-major 4x4), got {len(tokens)}")
        T = _floats(tokens, path, line).reshape(4, 4)
        poses.append(check_rigid(T, path, line, frame))
    if not poses:
        raise DatasetError(f"{path}: no poses in file")
    return np.stack(poses)


def read_quaternion_lines(path: Path, with_timestamp: bool | None) -> tuple[np.ndarray, np.ndarray | None]:
    """Lines `[timestamp] tx ty tz qx qy qz qw` -> (poses [F, 4, 4], timestamps [F] or None).

    with_timestamp: True requires 8 columns, False requires 7, None takes whichever the first line has.
    """
    rows = _data_lines(path)
    if not rows:
        raise DatasetError(f"{path}: no poses in file")
    if with_timestamp is None:
        with_timestamp = len(rows[0][1]) == 8
    width = 8 if with_timestamp else 7
    layout = "timestamp tx ty tz qx qy qz qw" if with_timestamp else "tx ty tz qx qy qz qw"
    poses, stamps = [], []
    for line, tokens in rows:
        if len(tokens) != width:
            raise DatasetError(f"{path}: line {line}: expected {width} numbers ({layout}), got {len(tokens)}")
        values = _floats(tokens, path, line)
        if with_timestamp:
            stamps.append(values[0])
            values = values[1:]
        poses.append(quaternion_pose(values, path, line))
    return np.stack(poses), (np.array(stamps) if with_timestamp else None)


def read_pose_lines(path: Path) -> np.ndarray:
    """A user's poses.txt: every line 16 numbers (4x4 c2w) or every line TUM-style 7/8 numbers -> [F, 4, 4]."""
    rows = _data_lines(path)
    if not rows:
        raise DatasetError(f"{path}: no poses in file")
    first = len(rows[0][1])
    if first == 16:
        return read_matrix_lines(path)
    if first in (7, 8):
        return read_quaternion_lines(path, with_timestamp=first == 8)[0]
    raise DatasetError(
        f"{path}: line {rows[0][0]}: expected 16 numbers (4x4) or 7/8 (TUM [timestamp] tx ty tz qx qy qz qw), "
        f"got {first}"
    )


def read_log_trajectory(path: Path) -> np.ndarray:
    """Open3D / ICL-NUIM `.log`: blocks of a metadata line `i j n` then 4 rows of a 4x4 c2w -> [F, 4, 4]."""
    rows = _data_lines(path)
    if not rows:
        raise DatasetError(f"{path}: no poses in file")
    if len(rows) % 5 != 0:
        line = rows[len(rows) - len(rows) % 5][0]
        raise DatasetError(f"{path}: line {line}: file ends inside a 5-line block (metadata + 4 matrix rows)")
    poses = []
    for frame, start in enumerate(range(0, len(rows), 5)):
        meta_line, meta = rows[start]
        if len(meta) != 3 or not all(t.lstrip("-").isdigit() for t in meta):
            raise DatasetError(f"{path}: line {meta_line}: expected a metadata line of 3 integers 'i j n'")
        matrix = []
        for line, tokens in rows[start + 1 : start + 5]:
            if len(tokens) != 4:
                raise DatasetError(f"{path}: line {line}: expected 4 numbers (a matrix row), got {len(tokens)}")
            matrix.append(_floats(tokens, path, line))
        poses.append(check_rigid(np.stack(matrix), path, rows[start + 1][0], frame))
    return np.stack(poses)


def interpolate_poses(
    stamps: np.ndarray, poses: np.ndarray, query: np.ndarray, max_dt: float
) -> tuple[np.ndarray, np.ndarray]:
    """Poses at `query` times: linear in translation and slerp in rotation between the two bracketing
    samples. A query is covered only when it lies within the samples' time span (no extrapolation,
    so no pose is shifted in time) and its nearest sample is within `max_dt` seconds.

    stamps [N] sorted, poses [N, 4, 4], query [M] -> (poses [M, 4, 4], covered [M] bool).
    """
    order = np.argsort(stamps, kind="stable")
    stamps, poses = stamps[order], poses[order]
    right = np.clip(np.searchsorted(stamps, query), 0, len(stamps) - 1)  # first sample >= query
    left = np.clip(right - 1, 0, len(stamps) - 1)
    nearest_dt = np.minimum(np.abs(stamps[left] - query), np.abs(stamps[right] - query))
    covered = (nearest_dt <= max_dt) & (query >= stamps[0]) & (query <= stamps[-1])

    out = np.tile(np.eye(4), (len(query), 1, 1))
    rotations = Rotation.from_matrix(poses[:, :3, :3])
    for k in np.flatnonzero(covered):
        a, b, t = left[k], right[k], query[k]
        if stamps[a] < t < stamps[b]:
            w = (t - stamps[a]) / (stamps[b] - stamps[a])
            out[k, :3, :3] = Slerp([0.0, 1.0], rotations[[a, b]])([w]).as_matrix()[0]
            out[k, :3, 3] = (1.0 - w) * poses[a, :3, 3] + w * poses[b, :3, 3]
        else:  # exactly on a sample
            out[k] = poses[a] if stamps[a] == t else poses[b]
    return out, covered


def check_pose_count(path: Path, n_poses: int, n_frames: int) -> None:
    if n_poses != n_frames:
        raise DatasetError(f"{path}: {n_poses} poses for {n_frames} frames (expected one pose per frame)")
