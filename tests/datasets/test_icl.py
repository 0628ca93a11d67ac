"""ICL-NUIM / Open3D `.log` layout, on fixtures and on the shared real data."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cokoslam.datasets import load_dataset
from cokoslam.geometry.projection import depth_reprojection_agreement
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics


def test_loads_open3d_layout(make_icl):
    w = make_icl(frames=5)
    ds = load_dataset("icl", w.root)
    agent = ds.agents[0]
    assert ds.kind == "icl" and len(agent) == 5
    # Open3D's intrinsic_matrix is column-major: [fx 0 0, 0 fy 0, cx cy 1]
    assert agent.intrinsics == Intrinsics(20.0, 21.0, 15.5, 11.5, 32, 24)
    for i in range(5):
        np.testing.assert_array_equal(agent[i].rgb, w.rgb[i])
        np.testing.assert_allclose(agent[i].depth, w.depth_raw[i] / 1000.0, rtol=1e-6)
        np.testing.assert_allclose(agent.gt_poses[i], invert(w.poses[0]) @ w.poses[i], atol=1e-9)
    np.testing.assert_allclose(ds.gt_world_from_agent[0], w.poses[0], atol=1e-12)


def test_flat_intrinsics_rgb_folder_and_depth_scale(make_icl):
    w = make_icl(frames=3, rgb_dir="rgb")
    (w.root / "intrinsics.json").write_text(json.dumps({"fx": 40.0, "fy": 41.0, "cx": 16.0, "cy": 12.0}))
    ds = load_dataset("icl", w.root, depth_scale=5000.0, stride=2)
    agent = ds.agents[0]
    assert agent.intrinsics == Intrinsics(40.0, 41.0, 16.0, 12.0, 32, 24)
    assert len(agent) == 2
    np.testing.assert_allclose(agent[1].depth, w.depth_raw[2] / 5000.0, rtol=1e-6)
    np.testing.assert_allclose(agent.gt_poses[1], invert(w.poses[0]) @ w.poses[2], atol=1e-9)


def test_image_folder_numeric_order(make_image_folder):
    from cokoslam.datasets.icl import load  # the loader module itself, as the registry calls it

    w = make_image_folder(frames=12, rgb_dir="image", rgb_name="{}.png", depth_name="{}.png")
    (w.root / "intrinsics.json").write_text(json.dumps({"fx": 40.0, "fy": 41.0, "cx": 16.0, "cy": 12.0}))
    agent = load(w.root).agents[0]  # no .log: no ground truth
    assert agent.gt_poses is None
    np.testing.assert_array_equal(agent[10].rgb, w.rgb[10])  # 10.png after 9.png, not after 1.png
    np.testing.assert_array_equal(agent[2].rgb, w.rgb[2])


def test_choosing_among_several_logs(make_icl):
    w = make_icl(frames=3)
    (w.root / "trajectory.log").rename(w.root / "gt.log")
    (w.root / "odometry.log").write_text((w.root / "gt.log").read_text())
    with pytest.raises(DatasetError, match=r"several trajectories \(gt.log, odometry.log\)"):
        load_dataset("icl", w.root)
    agent = load_dataset("icl", w.root, trajectory="gt.log").agents[0]
    np.testing.assert_allclose(agent.gt_poses[2], invert(w.poses[0]) @ w.poses[2], atol=1e-9)


def test_more_poses_than_frames(make_icl):
    w = make_icl(frames=3)
    (w.root / "depth" / "00002.png").unlink()
    (w.root / "color" / "00002.png").unlink()
    with pytest.raises(DatasetError, match=r"trajectory.log: 3 poses for 2 frames"):
        load_dataset("icl", w.root)


# --------------------------------------------------------------------------------------------------
# Shared real data (../shared/data)


@pytest.mark.shared_data
def test_icl_living_room(shared_dataset):
    ds = load_dataset("auto", shared_dataset("icl_livingroom1_micro"))
    agent = ds.agents[0]
    assert ds.kind == "icl" and len(agent) == 211
    assert agent.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    assert agent.gt_poses.shape == (211, 4, 4)
    np.testing.assert_array_equal(agent.gt_poses[0], np.eye(4))
    steps = np.linalg.norm(np.diff(agent.gt_poses[:, :3, 3], axis=0), axis=1)
    assert 0.01 < np.median(steps) < 0.04  # ~2.4 cm per frame
    frame = agent[0]
    assert frame.rgb.shape == (480, 640, 3) and frame.depth.shape == (480, 640)
    median = np.median(frame.depth[frame.depth > 0])
    assert median > 1.0 and median < 3.0


@pytest.mark.shared_data
@pytest.mark.parametrize("pair", [(0, 5), (100, 110)])
def test_icl_depth_agrees_with_poses(shared_dataset, pair):
    """Frame i's depth, moved by the ground-truth poses into frame j, matches j's depth within 1 cm
    on > 95 % of co-visible pixels: poses, their direction, intrinsics and depth scale all agree."""
    agent = load_dataset("icl", shared_dataset("icl_livingroom1_micro")).agents[0]
    i, j = pair
    fi, fj = agent[i], agent[j]
    K = agent.intrinsics.K
    fraction, covisible = depth_reprojection_agreement(fi.depth, fj.depth, K, fi.gt_pose, fj.gt_pose, tol=0.01)
    assert covisible > 150_000
    assert fraction > 0.95, (fraction, covisible)
    # the inverse convention (world-to-camera read as camera-to-world) must be clearly worse
    wrong, _ = depth_reprojection_agreement(fi.depth, fj.depth, K, invert(fi.gt_pose), invert(fj.gt_pose), tol=0.01)
    assert not wrong > 0.5


@pytest.mark.shared_data
def test_open3d_rgbd_gt(shared_dataset):
    """5 frames with noisy depth and ground truth; trajectory.log is chosen over odometry.log."""
    ds = load_dataset("auto", shared_dataset("open3d_rgbd_gt"))
    agent = ds.agents[0]
    assert ds.kind == "icl" and len(agent) == 5
    assert agent.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 640, 480)
    # the ground truth starts far from the origin; gt_world_from_agent keeps it
    assert np.linalg.norm(ds.gt_world_from_agent[0][:3, 3]) > 1.0
    f0, f4 = agent[0], agent[4]
    fraction, _ = depth_reprojection_agreement(f0.depth, f4.depth, agent.intrinsics.K, f0.gt_pose, f4.gt_pose, tol=0.03)
    assert fraction > 0.9, fraction  # noisy depth: 3 cm tolerance


@pytest.mark.shared_data
def test_icl_depth_agreement_survives_resize(shared_dataset):
    """Half resolution: scaled intrinsics and nearest-neighbour depth keep the geometry consistent."""
    agent = load_dataset("icl", shared_dataset("icl_livingroom1_micro"), resize=(320, 240), stride=5).agents[0]
    assert agent.intrinsics == Intrinsics(262.5, 262.5, 159.5, 119.5, 320, 240)
    f0, f1 = agent[0], agent[1]  # source frames 0 and 5
    fraction, _ = depth_reprojection_agreement(f0.depth, f1.depth, agent.intrinsics.K, f0.gt_pose, f1.gt_pose, tol=0.01)
    assert fraction > 0.95, fraction
