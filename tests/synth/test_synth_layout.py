"""The ReplicaMultiagent layout, the manifest and the encodings, read back from disk."""

from __future__ import annotations

import cv2
import numpy as np

from cokoslam.synth.generate import DEPTH_SCALE, encode_depth
from cokoslam.synth.render import Camera, Renderer
from cokoslam.synth.scene import build_scene


def test_layout_and_file_counts(small):
    root = small.root
    assert sorted(p.name for p in root.iterdir()) == [
        "agent_0", "agent_1", "contact_sheet.png", "manifest.json", "trajectories_topview.png"]
    for agent in (0, 1):
        results = root / f"agent_{agent}" / "results"
        names = sorted(p.name for p in results.iterdir())
        assert names == sorted([f"frame{i:06d}.jpg" for i in range(40)] + [f"depth{i:06d}.png" for i in range(40)])
        lines = (root / f"agent_{agent}" / "traj.txt").read_text().strip().splitlines()
        assert len(lines) == 40
        assert all(len(line.split()) == 16 for line in lines)
        assert "e+00" in lines[0] or "e-0" in lines[0]  # '%.9e' like Replica


def test_manifest_content(small):
    m = small.manifest
    assert m["format"] == "coko-synth" and m["version"] == 1
    assert (m["seed"], m["width"], m["height"], m["frames"]) == (0, 96, 72, 40)
    assert m["fx"] == m["fy"] == 0.8 * 96
    assert (m["cx"], m["cy"]) == (47.5, 35.5)
    assert m["depth_scale"] == 6553.5 and m["depth_noise"] is False
    assert [a["id"] for a in m["agents"]] == [0, 1]
    assert [a["folder"] for a in m["agents"]] == ["agent_0", "agent_1"]
    for a, poses in zip(m["agents"], small.poses):
        T = np.array(a["T_world_first"])
        assert T.shape == (4, 4)
        np.testing.assert_allclose(T, poses[0], atol=1e-8)
        np.testing.assert_allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-8)
    room = m["scene"]["room"]
    assert len(room["size_m"]) == 3 and 2.5 < room["size_m"][2] < 3.0
    assert len(m["scene"]["objects"]) >= 8


def test_poses_are_rigid_camera_to_world(small):
    for poses in small.poses:
        R = poses[:, :3, :3]
        np.testing.assert_allclose(R @ np.swapaxes(R, 1, 2), np.broadcast_to(np.eye(3), R.shape), atol=1e-7)
        np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-7)
        np.testing.assert_array_equal(poses[:, 3], np.broadcast_to([0, 0, 0, 1.0], (len(poses), 4)))


def test_depth_encoding_round_trip():
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.1, 9.9, (50, 60)).astype(np.float32)
    depth[0, :5] = [0.0, 10.0, 12.0, np.nan, -1.0]  # invalid, not representable, not finite, negative
    png = encode_depth(depth)
    assert png.dtype == np.uint16
    np.testing.assert_array_equal(png[0, :5], 0)
    decoded = png.astype(np.float64) / DEPTH_SCALE
    ok = np.ones(depth.shape, bool)
    ok[0, :5] = False
    assert np.abs(decoded[ok] - depth[ok]).max() <= 0.5 / DEPTH_SCALE + 1e-6
    assert np.array_equal(png[ok], np.round(depth[ok].astype(np.float64) * 6553.5).astype(np.uint16))


def test_files_match_the_renderer(small):
    """Depth on disk is the camera z of the ray cast (quantised), RGB is stored BGR as cv2 does."""
    renderer = Renderer(build_scene(0), Camera.for_size(96, 72))
    for agent, i in [(0, 0), (1, 17)]:
        rgb, depth, _ = renderer.render(small.poses[agent][i])
        on_disk = small.depth(agent, i)
        assert np.abs(on_disk - depth).max() <= 0.5 / 6553.5 + 1e-6
        assert (on_disk > 0.4).all()  # closed room, nothing closer than 0.4 m
        jpg = small.rgb(agent, i).astype(float)
        err = np.abs(jpg - rgb).mean()
        swapped = np.abs(jpg[:, :, ::-1] - rgb).mean()
        assert err < 6.0 and swapped > 2 * err


def test_plots_are_images(small):
    for name in ("contact_sheet.png", "trajectories_topview.png"):
        img = cv2.imread(str(small.root / name))
        assert img is not None and img.shape[0] > 300 and img.shape[1] > 300
        assert img.std() > 20  # not blank
