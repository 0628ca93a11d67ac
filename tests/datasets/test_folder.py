"""A plain folder of a user's own data: rgb/, depth/, intrinsics, optional poses.txt."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.datasets import load_dataset
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics


def matrix_lines(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n" for T in poses)


def quaternion_line(T: np.ndarray) -> str:
    """`tx ty tz qx qy qz qw` (xyzw on disk)."""
    return " ".join(f"{v:.17g}" for v in (*T[:3, 3], *Rotation.from_matrix(T[:3, :3]).as_quat()))


def test_flat_json_without_poses(make_folder):
    w = make_folder(frames=3)
    ds = load_dataset("folder", w.root)
    agent = ds.agents[0]
    assert ds.kind == "folder" and len(agent) == 3
    assert agent.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24)
    assert agent.gt_poses is None and ds.gt_world_from_agent is None
    np.testing.assert_array_equal(agent[2].rgb, w.rgb[2])
    np.testing.assert_allclose(agent[2].depth, w.depth_raw[2] / 1000.0, rtol=1e-6)


def test_depth_scale_from_json_and_keyword(make_folder):
    w = make_folder(frames=2, intrinsics={"fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5, "depth_scale": 5000})
    np.testing.assert_allclose(load_dataset("folder", w.root).agents[0][0].depth, w.depth_raw[0] / 5000.0, rtol=1e-6)
    agent = load_dataset("folder", w.root, depth_scale=250.0).agents[0]  # the keyword wins
    np.testing.assert_allclose(agent[0].depth, w.depth_raw[0] / 250.0, rtol=1e-6)


def test_intrinsics_txt_matrix(make_folder):
    w = make_folder(frames=2)
    (w.root / "intrinsics.json").unlink()
    (w.root / "intrinsics.txt").write_text("30 0 15.5\n0 31 11.5\n0 0 1\n")
    assert load_dataset("auto", w.root).agents[0].intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24)


def test_matrix_poses(make_folder, make_poses):
    w = make_folder(frames=4)
    poses = make_poses(4)
    (w.root / "poses.txt").write_text(matrix_lines(poses))
    ds = load_dataset("folder", w.root, stride=3)
    agent = ds.agents[0]
    assert len(agent) == 2
    np.testing.assert_allclose(agent.gt_poses[1], invert(poses[0]) @ poses[3], atol=1e-9)
    np.testing.assert_allclose(ds.gt_world_from_agent[0], poses[0], atol=1e-12)


@pytest.mark.parametrize("with_timestamp", [True, False])
def test_tum_style_poses(make_folder, make_poses, with_timestamp):
    w = make_folder(frames=3)
    poses = make_poses(3)
    lines = [(f"{0.1 * i:.3f} " if with_timestamp else "") + quaternion_line(T) for i, T in enumerate(poses)]
    (w.root / "poses.txt").write_text("# my poses\n" + "\n".join(lines) + "\n")
    agent = load_dataset("folder", w.root).agents[0]
    for i in range(3):
        np.testing.assert_allclose(agent.gt_poses[i], invert(poses[0]) @ poses[i], atol=1e-9)


def test_unknown_pose_layout(make_folder):
    w = make_folder(frames=2)
    (w.root / "poses.txt").write_text("1 2 3\n4 5 6\n")
    with pytest.raises(DatasetError, match=r"poses.txt: line 1: expected 16 numbers \(4x4\) or 7/8"):
        load_dataset("folder", w.root)


def test_rounded_matrices_are_snapped_to_rotations(make_folder, make_poses):
    """4-decimal matrices (rigidity error ~1e-4) are accepted and made exactly rigid."""
    w = make_folder(frames=3)
    poses = make_poses(3)
    (w.root / "poses.txt").write_text("".join(" ".join(f"{v:.4f}" for v in T.reshape(-1)) + "\n" for T in poses))
    agent = load_dataset("folder", w.root).agents[0]
    for T in agent.gt_poses:
        assert np.abs(T[:3, :3].T @ T[:3, :3] - np.eye(3)).max() < 1e-12
    np.testing.assert_allclose(agent.gt_poses[2], invert(poses[0]) @ poses[2], atol=1e-3)
