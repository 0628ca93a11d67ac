"""Camera motion: realistic speed, smooth, inside the room, agents starting apart."""

from __future__ import annotations

import numpy as np
import pytest

from cokoslam.geometry.se3 import rotation_angle_deg
from cokoslam.synth.paths import plan_paths
from cokoslam.synth.scene import build_scene


def _steps(poses):  # per-frame translation (cm) and rotation (deg)
    cm = np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1) * 100
    deg = np.array([rotation_angle_deg(a[:3, :3].T @ b[:3, :3]) for a, b in zip(poses[:-1], poses[1:])])
    return cm, deg


def _yaw(T):
    return np.degrees(np.arctan2(T[1, 2], T[0, 2]))


def _check_motion(poses):
    cm, deg = _steps(poses)
    assert cm.mean() >= 1.0 and cm.mean() <= 3.0 and cm.max() <= 3.0, (cm.mean(), cm.max())
    assert 0.5 <= deg.mean() <= 2.0 and deg.max() <= 2.5, (deg.mean(), deg.max())
    # Smooth: no jumps in velocity (second difference of position well below the step size).
    accel = np.linalg.norm(np.diff(poses[:, :3, 3], 2, axis=0), axis=1) * 100
    assert accel.max() < 0.3, accel.max()
    height = poses[:, 2, 3]
    assert height.min() >= 1.0 and height.max() <= 1.8
    pitch = np.degrees(np.arcsin(poses[:, 2, 2]))  # optical axis elevation
    assert np.abs(pitch).max() < 25 and pitch.mean() < 0  # mostly horizontal, a little down


def _check_starts(poses_per_agent):
    first = [p[0] for p in poses_per_agent]
    for T in first[1:]:
        dyaw = abs((_yaw(T) - _yaw(first[0]) + 180) % 360 - 180)
        assert dyaw > 90, dyaw
        assert np.linalg.norm(T[:2, 3] - first[0][:2, 3]) > 2.0


def test_motion_read_from_disk(small):
    for poses in small.poses:
        _check_motion(poses)
    _check_starts(small.poses)


@pytest.mark.parametrize("seed, agents, frames", [(0, 4, 300), (1, 2, 300), (2, 8, 80)])
def test_planned_paths(seed, agents, frames):
    scene = build_scene(seed)
    paths = plan_paths(scene, agents, frames, seed)
    assert len(paths) == agents
    rc = scene.raycasting_scene()
    import open3d as o3d

    for path in paths:
        assert path.poses.shape == (frames, 4, 4)
        _check_motion(path.poses)
        eyes = path.poses[:, :3, 3]
        assert scene.contains(eyes[:, :2]).all()
        clearance = rc.compute_distance(o3d.core.Tensor(eyes.astype(np.float32))).numpy()
        assert clearance.min() >= 0.5  # never inside an object, never near a surface
    _check_starts([p.poses for p in paths])


def test_orientation_is_look_at_with_roll():
    """The vectorised poses are se3.look_at towards the optical axis, rolled about it."""
    from cokoslam.geometry.se3 import look_at

    for path in plan_paths(build_scene(3), 1, 30, 3):
        for T in path.poses[::7]:
            ref = look_at(T[:3, 3], T[:3, 3] + T[:3, 2])
            np.testing.assert_allclose(ref[:3, 2], T[:3, 2], atol=1e-12)
            roll = np.degrees(np.arctan2(ref[:3, 1] @ T[:3, 0], ref[:3, 0] @ T[:3, 0]))
            assert abs(roll) < 2.5  # the gentle handheld roll, nothing else
