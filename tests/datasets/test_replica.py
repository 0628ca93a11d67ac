"""ReplicaMultiagent / AriaMultiagent / coko-synth manifest layout."""

from __future__ import annotations

import json
import logging

import numpy as np
import pytest

from cokoslam.datasets import LoadOptions, load_dataset
from cokoslam.datasets.replica import AriaMultiagent, ReplicaMultiagent
from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics


def _check_agent_poses(ds, written):
    for agent_id, w in enumerate(written):
        agent = ds.agents[agent_id]
        np.testing.assert_array_equal(agent.gt_poses[0], np.eye(4))
        for i in range(len(agent)):
            np.testing.assert_allclose(agent.gt_poses[i], invert(w.poses[0]) @ w.poses[i], atol=1e-9)
        np.testing.assert_allclose(ds.gt_world_from_agent[agent_id], w.poses[0], atol=1e-12)


def test_replica_defaults(make_replica, caplog):
    scene, written = make_replica(agents=2, frames=3, extra_poses=2)  # CP-SLAM's extra traj rows
    with caplog.at_level(logging.INFO, logger="cokoslam.datasets.replica"):
        ds = ReplicaMultiagent.load(scene)
    assert "5 poses for 3 frames" in caplog.text
    assert ds.kind == "replica_multiagent" and ds.name == "scene" and ds.path == scene
    assert sorted(ds.agents) == [0, 1]
    assert ds.agents[0].intrinsics == Intrinsics(600.0, 600.0, 599.5, 339.5, 1200, 680)
    assert ds.agents[0].depth_scale == 6553.5
    frame = ds.agents[1][2]
    np.testing.assert_array_equal(frame.rgb, written[1].rgb[2])
    np.testing.assert_allclose(frame.depth, written[1].depth_raw[2] / 6553.5, rtol=1e-6)
    _check_agent_poses(ds, written)
    # relative_gt maps agent 1's first-frame frame into agent 0's
    np.testing.assert_allclose(
        ds.relative_gt(0, 1), invert(written[0].poses[0]) @ written[1].poses[0], atol=1e-9
    )
    assert ds.agents[1].gt_poses.shape == (3, 4, 4)


def test_aria_defaults(make_replica):
    scene, written = make_replica(agents=1, frames=2, size=(512, 512), rgb_ext=".jpg")
    ds = AriaMultiagent.load(scene)
    assert ds.kind == "aria_multiagent"
    assert ds.agents[0].intrinsics == Intrinsics(280.0, 280.0, 255.5, 255.5, 512, 512)
    frame = ds.agents[0][1]
    assert frame.rgb.shape == (512, 512, 3)
    assert np.abs(frame.rgb.astype(int) - written[0].rgb[1]).mean() < 60  # jpg of noise: lossy
    np.testing.assert_allclose(frame.depth, written[0].depth_raw[1] / 6553.5, rtol=1e-6)


def test_manifest_sets_intrinsics_and_scale(make_replica):
    manifest = {"fx": 20.0, "fy": 21.0, "cx": 15.5, "cy": 11.5}
    scene, written = make_replica(agents=3, frames=5, size=(32, 24), scale=1000.0, manifest=manifest)
    ds = load_dataset("replica_multiagent", scene)
    assert sorted(ds.agents) == [0, 1, 2]
    assert ds.agents[2].intrinsics == Intrinsics(20.0, 21.0, 15.5, 11.5, 32, 24)
    np.testing.assert_allclose(ds.agents[2][4].depth, written[2].depth_raw[4] / 1000.0, rtol=1e-6)
    _check_agent_poses(ds, written)


def test_manifest_agent_order_and_options(make_replica):
    names = ["b_agent", "a_agent"]
    scene, written = make_replica(
        frames=7, size=(32, 24), scale=1000.0, manifest={"fx": 20.0, "fy": 20.0, "cx": 15.5, "cy": 11.5},
        folder_names=names,
    )
    # The manifest lists b_agent as id 0 even though it sorts second.
    ds = load_dataset("replica_multiagent", scene, resize=0.5, stride=3, frame_limit=2)
    agent = ds.agents[0]
    assert agent.name == "scene/b_agent"
    assert len(agent) == 2 and list(agent.source_indices) == [0, 3]
    assert agent.intrinsics == Intrinsics(20.0, 20.0, 15.5, 11.5, 32, 24).scaled(16, 12)
    assert agent[1].rgb.shape == (12, 16, 3)
    np.testing.assert_allclose(agent.gt_poses[1], invert(written[0].poses[0]) @ written[0].poses[3], atol=1e-9)
    np.testing.assert_allclose(ds.gt_world_from_agent[0], written[0].poses[0], atol=1e-12)


def test_sorted_folders_hidden_ignored_and_png_frames(make_replica):
    scene, written = make_replica(agents=2, frames=2, folder_names=["part2", "part1"], rgb_ext=".png")
    (scene / ".cache").mkdir()
    (scene / "notes").mkdir()  # no results/ or traj.txt: not an agent
    ds = ReplicaMultiagent.load(scene)
    assert [ds.agents[i].name for i in (0, 1)] == ["scene/part1", "scene/part2"]
    np.testing.assert_array_equal(ds.agents[0][0].rgb, written[1].rgb[0])


def test_single_agent_folder(make_replica):
    scene, written = make_replica(agents=1, frames=2)
    ds = ReplicaMultiagent.load(scene / "agent_0")
    assert list(ds.agents) == [0]
    np.testing.assert_array_equal(ds.agents[0][1].rgb, written[0].rgb[1])


def test_numeric_frame_order(make_replica):
    scene, written = make_replica(agents=1, frames=11, size=(32, 24), manifest={"fx": 9.0, "fy": 9.0, "cx": 15.5, "cy": 11.5})
    agent = load_dataset("replica_multiagent", scene).agents[0]
    np.testing.assert_array_equal(agent[10].rgb, written[0].rgb[10])
    np.testing.assert_array_equal(agent[9].rgb, written[0].rgb[9])


def test_manifest_pose_mismatch(make_replica):
    scene, _ = make_replica(agents=2, frames=2, size=(32, 24), manifest={"fx": 9.0, "fy": 9.0, "cx": 15.5, "cy": 11.5})
    data = json.loads((scene / "manifest.json").read_text())
    data["agents"][1]["T_world_first"] = np.eye(4).tolist()
    (scene / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"agent_1/traj.txt: first pose differs"):
        ReplicaMultiagent.load(scene, LoadOptions())


def test_manifest_frame_count_mismatch(make_replica):
    scene, _ = make_replica(agents=1, frames=2, size=(32, 24), manifest={"fx": 9.0, "fy": 9.0, "cx": 15.5, "cy": 11.5, "frames": 3})
    with pytest.raises(DatasetError, match=r"results: 2 frames but .*manifest.json says 3"):
        ReplicaMultiagent.load(scene)


def test_manifest_bad_ids(make_replica):
    scene, _ = make_replica(agents=2, frames=1, size=(32, 24), manifest={"fx": 9.0, "fy": 9.0, "cx": 15.5, "cy": 11.5})
    data = json.loads((scene / "manifest.json").read_text())
    data["agents"][1]["id"] = 5
    (scene / "manifest.json").write_text(json.dumps(data))
    with pytest.raises(DatasetError, match=r"manifest.json: agent ids must be 0..1"):
        ReplicaMultiagent.load(scene)


def test_foreign_manifest_is_ignored(make_replica):
    scene, _ = make_replica(agents=1, frames=1)
    (scene / "manifest.json").write_text(json.dumps({"format": "something-else"}))
    assert ReplicaMultiagent.load(scene).agents[0].intrinsics.width == 1200


def test_missing_depth_for_a_frame(make_replica):
    scene, _ = make_replica(agents=1, frames=3, size=(32, 24), manifest={"fx": 9.0, "fy": 9.0, "cx": 15.5, "cy": 11.5})
    (scene / "agent_0" / "results" / "depth000001.png").unlink()
    with pytest.raises(DatasetError, match=r"results: 3 rgb but 2 depth images \(no depth000001.png for frame000001.png\)"):
        ReplicaMultiagent.load(scene)


def test_fewer_poses_than_frames(make_replica):
    scene, written = make_replica(agents=1, frames=3)
    lines = (scene / "agent_0" / "traj.txt").read_text().splitlines()
    (scene / "agent_0" / "traj.txt").write_text("\n".join(lines[:2]) + "\n")
    with pytest.raises(DatasetError, match=r"agent_0/traj.txt: 2 poses for 3 frames"):
        ReplicaMultiagent.load(scene)


def test_wrong_image_size_for_defaults(make_replica):
    scene, _ = make_replica(agents=1, frames=1, size=(32, 24))
    with pytest.raises(DatasetError, match=r"frame000000.png: image is 32x24 but the intrinsics are for 1200x680"):
        ReplicaMultiagent.load(scene)


def test_no_agents(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DatasetError, match=r"empty: no agent folders"):
        ReplicaMultiagent.load(tmp_path / "empty")
