"""TUM RGB-D: association, depth / 5000, interpolated ground truth, intrinsics table."""

from __future__ import annotations

import logging

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.datasets import load_dataset
from cokoslam.datasets import tum
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics


def test_loads_associated_frames(make_tum):
    w, stamps = make_tum(frames=6)
    ds = load_dataset("tum", w.root)
    agent = ds.agents[0]
    assert ds.kind == "tum" and list(ds.agents) == [0]
    assert len(agent) == 6  # the stray depth image at t=150 is not used
    np.testing.assert_allclose(agent.timestamps, np.round(stamps, 6), atol=1e-9)
    for i in range(6):
        frame = agent[i]
        np.testing.assert_array_equal(frame.rgb, w.rgb[i])
        np.testing.assert_allclose(frame.depth, w.depth_raw[i] / 5000.0, rtol=1e-6)
    # freiburg1 in the folder name selects its published calibration
    assert agent.intrinsics == Intrinsics(517.3, 516.5, 318.6, 255.3, 32, 24)


def test_ground_truth_is_interpolated_and_relative(make_tum):
    w, _ = make_tum(frames=6)
    ds = load_dataset("tum", w.root)
    agent = ds.agents[0]
    np.testing.assert_array_equal(agent.gt_poses[0], np.eye(4))
    for i in range(6):
        # frames fall between 100 Hz samples; lerp + slerp reproduce the constant-velocity motion
        np.testing.assert_allclose(agent.gt_poses[i], invert(w.poses[0]) @ w.poses[i], atol=1e-6)
    np.testing.assert_allclose(ds.gt_world_from_agent[0], w.poses[0], atol=1e-6)


def test_frames_without_ground_truth_are_dropped(make_tum, caplog):
    w, stamps = make_tum(frames=6, gt_start=100.06)  # mocap starts after the first 2 frames
    with caplog.at_level(logging.WARNING, logger="cokoslam.datasets.tum"):
        ds = load_dataset("tum", w.root)
    agent = ds.agents[0]
    assert "groundtruth.txt: 2 of 6 frames dropped" in caplog.text
    assert ds.notes and "2 of 6 frames dropped" in ds.notes[0]
    assert len(agent) == 4
    np.testing.assert_array_equal(agent[0].rgb, w.rgb[2])
    np.testing.assert_allclose(agent.gt_poses[3], invert(w.poses[2]) @ w.poses[5], atol=1e-6)


def test_no_groundtruth_keeps_all_frames(make_tum):
    w, _ = make_tum(frames=4, with_gt=False, name="my_sequence")
    ds = load_dataset("tum", w.root, depth_scale=1000.0)
    agent = ds.agents[0]
    assert len(agent) == 4 and agent.gt_poses is None and ds.gt_world_from_agent is None
    assert agent.intrinsics == Intrinsics(525.0, 525.0, 319.5, 239.5, 32, 24)
    np.testing.assert_allclose(agent[0].depth, w.depth_raw[0] / 1000.0, rtol=1e-6)


def test_intrinsics_keywords_and_options(make_tum):
    w, _ = make_tum(frames=6, name="rgbd_dataset_freiburg3_x")
    assert load_dataset("tum", w.root).agents[0].intrinsics.fx == 535.4
    ds = load_dataset("tum", w.root, fx=100.0, fy=101.0, cx=15.5, cy=11.5, stride=2, resize=(16, 12))
    agent = ds.agents[0]
    assert agent.intrinsics == Intrinsics(100.0, 101.0, 15.5, 11.5, 32, 24).scaled(16, 12)
    assert len(agent) == 3 and agent[2].rgb.shape == (12, 16, 3)
    np.testing.assert_allclose(agent.gt_poses[1], invert(w.poses[0]) @ w.poses[2], atol=1e-6)


def test_associate_uses_each_depth_once():
    rgb = np.array([0.0, 0.010, 0.020, 1.0])
    depth = np.array([0.004, 0.5, 1.019])
    # rgb 0.000 and 0.010 both want depth 0.004: the closer (0.000, dt 0.004) wins, 0.010 gets nothing
    assert tum.associate(rgb, depth, 0.02) == [(0, 0), (3, 2)]
    assert tum.associate(rgb, depth, 0.001) == []


def test_quaternion_order_on_disk(tmp_path, make_tum):
    """groundtruth.txt is xyzw: a 90-degree turn about z must come back as that turn."""
    w, stamps = make_tum(frames=2)
    R = Rotation.from_euler("z", 90, degrees=True)
    qx, qy, qz, qw = R.as_quat()
    lines = [f"{t:.6f} 1 2 3 0 0 0 1" if k == 0 else f"{t:.6f} 4 5 6 {qx} {qy} {qz} {qw}" for k, t in enumerate(stamps)]
    (w.root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
    ds = load_dataset("tum", w.root)
    np.testing.assert_allclose(ds.agents[0].gt_poses[1][:3, :3], R.as_matrix(), atol=1e-9)
    np.testing.assert_allclose(ds.agents[0].gt_poses[1][:3, 3], [3, 3, 3], atol=1e-9)


def test_listed_file_missing(make_tum):
    w, stamps = make_tum(frames=3)
    (w.root / "rgb" / f"{stamps[1]:.6f}.png").unlink()
    with pytest.raises(DatasetError, match=rf"rgb/{stamps[1]:.6f}.png: image listed in rgb.txt not found"):
        load_dataset("tum", w.root)


def test_no_association(make_tum):
    w, _ = make_tum(frames=3)
    with pytest.raises(DatasetError, match=r"depth.txt: no depth image within 0.001 s"):
        load_dataset("tum", w.root, max_dt=0.001)  # depth lags rgb by 4 ms in the fixture
    (w.root / "depth.txt").write_text("500.0 depth/150.000000.png\n")
    with pytest.raises(DatasetError, match=r"depth.txt: no depth image within 0.02 s"):
        load_dataset("tum", w.root)


def test_bad_list_line(make_tum):
    w, _ = make_tum(frames=3)
    (w.root / "rgb.txt").write_text("# comment\nabc rgb/x.png\n")
    with pytest.raises(DatasetError, match=r"rgb.txt: line 2: bad timestamp 'abc'"):
        load_dataset("tum", w.root)


def test_groundtruth_in_another_clock(make_tum):
    w, _ = make_tum(frames=3, gt_start=500.0, gt_end=501.0)
    with pytest.raises(DatasetError, match=r"groundtruth.txt: no ground-truth pose within 0.02 s"):
        load_dataset("tum", w.root)


@pytest.mark.shared_data
def test_tum_single_frame_as_folder(tmp_path, shared_dataset):
    """The shared TUM frame, arranged as a plain folder (depth / 5000 via intrinsics.json)."""
    source = shared_dataset("single_frames")
    root = tmp_path / "tum_one"
    (root / "rgb").mkdir(parents=True)
    (root / "depth").mkdir()
    (root / "rgb" / "0.png").symlink_to(source / "TUM_color.png")
    (root / "depth" / "0.png").symlink_to(source / "TUM_depth.png")
    (root / "intrinsics.json").write_text('{"fx": 525, "fy": 525, "cx": 319.5, "cy": 239.5, "depth_scale": 5000}')
    ds = load_dataset("auto", root)
    frame = ds.agents[0][0]
    assert ds.kind == "folder" and frame.rgb.shape == (480, 640, 3)
    valid = frame.depth[frame.depth > 0]
    assert 0.75 < valid.size / frame.depth.size < 0.85
    median = float(np.median(valid))
    assert median > 1.0 and median < 4.0  # a desk scene: metres, so the scale is right
