"""slambook-style pose.txt folders, on fixtures and on the shared Kinect dining frames."""

from __future__ import annotations

import json

import numpy as np
import pytest

from cokoslam.datasets import load_dataset
from cokoslam.geometry.projection import depth_reprojection_agreement
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics

KINECT = {"fx": 518.0, "fy": 519.0, "cx": 325.5, "cy": 253.5}


def test_loads_with_keyword_intrinsics(make_pose_txt):
    w = make_pose_txt(frames=11)
    ds = load_dataset("pose_txt", w.root, fx=30.0, fy=31.0, cx=15.5, cy=11.5)
    agent = ds.agents[0]
    assert ds.kind == "pose_txt" and len(agent) == 11
    assert agent.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24)
    for i in (0, 1, 9, 10):  # 1.png ... 11.png in numeric order
        np.testing.assert_array_equal(agent[i].rgb, w.rgb[i])
        np.testing.assert_allclose(agent[i].depth, w.depth_raw[i] / 1000.0, rtol=1e-6)
        np.testing.assert_allclose(agent.gt_poses[i], invert(w.poses[0]) @ w.poses[i], atol=1e-9)
    np.testing.assert_allclose(ds.gt_world_from_agent[0], w.poses[0], atol=1e-9)


def test_intrinsics_file_and_options(make_pose_txt):
    w = make_pose_txt(frames=5)
    (w.root / "intrinsics.txt").write_text("# fx fy cx cy\n30 31 15.5 11.5\n")
    ds = load_dataset("auto", w.root, frame_limit=3, resize=0.5, depth_scale=2000.0)
    agent = ds.agents[0]
    assert ds.kind == "pose_txt" and len(agent) == 3
    assert agent.intrinsics == Intrinsics(30.0, 31.0, 15.5, 11.5, 32, 24).scaled(16, 12)
    assert agent[2].depth.shape == (12, 16)
    assert agent.depth_scale == 2000.0


def test_missing_intrinsics_is_explained(make_pose_txt):
    w = make_pose_txt(frames=2)
    with pytest.raises(DatasetError, match=r"slam: no intrinsics .* pass fx=, fy=, cx=, cy="):
        load_dataset("pose_txt", w.root)
    with pytest.raises(ValueError, match="all of fx, fy, cx, cy"):
        load_dataset("pose_txt", w.root, fx=1.0)


def test_intrinsics_size_must_match_images(make_pose_txt):
    w = make_pose_txt(frames=2)
    (w.root / "intrinsics.json").write_text(json.dumps({**KINECT, "width": 640, "height": 480}))
    with pytest.raises(DatasetError, match=r"intrinsics.json: intrinsics are for 640x480 but .*1.png is 32x24"):
        load_dataset("pose_txt", w.root)


@pytest.mark.shared_data
def test_kinect_dining(shared_dataset):
    ds = load_dataset("auto", shared_dataset("kinect_dining5"), **KINECT)
    agent = ds.agents[0]
    assert ds.kind == "pose_txt" and len(agent) == 5
    assert agent.intrinsics == Intrinsics(518.0, 519.0, 325.5, 253.5, 640, 480)
    np.testing.assert_array_equal(agent.gt_poses[0], np.eye(4))
    frame = agent[0]
    valid = frame.depth > 0
    assert 0.6 < valid.mean() < 0.75  # ~68 % valid Kinect depth
    median = np.median(frame.depth[valid])
    assert median > 1.0 and median < 5.0
    # poses are approximate (cm-level): only check that camera-to-world is the right reading
    f3, f4 = agent[3], agent[4]
    K = agent.intrinsics.K
    right, _ = depth_reprojection_agreement(f3.depth, f4.depth, K, f3.gt_pose, f4.gt_pose, tol=0.05, occlusion_margin=0.1)
    wrong, _ = depth_reprojection_agreement(f3.depth, f4.depth, K, invert(f3.gt_pose), invert(f4.gt_pose), tol=0.05, occlusion_margin=0.1)
    assert right > 0.5 and not wrong > 0.3, (right, wrong)
