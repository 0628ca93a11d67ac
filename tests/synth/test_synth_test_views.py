"""Held-out test views: written beside each agent, off its path, looking at what it saw."""

from __future__ import annotations

import cv2
import numpy as np

from cokoslam.synth import generate_dataset
from cokoslam.synth.generate import DEPTH_SCALE
from cokoslam.synth.render import Camera, Renderer
from cokoslam.synth.scene import build_scene
from cokoslam.synth.test_views import COVERAGE_RADIUS_M, MIN_COVERAGE, MIN_OFF_PATH_M, plan_test_views


def test_test_views_are_written_off_the_path_and_match_the_renderer(small):
    renderer = Renderer(build_scene(0), Camera.for_size(96, 72))
    for entry, path in zip(small.manifest["agents"], small.poses):
        folder = small.root / entry["test_folder"]
        poses = np.loadtxt(folder / "traj.txt").reshape(-1, 4, 4)
        sources = np.asarray(entry["test_source_frames"])
        assert len(poses) == len(sources) == len(entry["test_coverage"]) >= 15  # of the 20 asked for
        assert min(entry["test_coverage"]) >= MIN_COVERAGE
        assert np.all(np.diff(sources) > 0) and sources.min() >= 0 and sources.max() < 40
        # Moved off the path: away from every frame's camera centre.
        gaps = np.linalg.norm(poses[:, None, :3, 3] - path[None, :, :3, 3], axis=2).min(1)
        assert gaps.min() >= MIN_OFF_PATH_M
        np.testing.assert_allclose(poses[:, :3, :3] @ np.swapaxes(poses[:, :3, :3], 1, 2),
                                   np.broadcast_to(np.eye(3), (len(poses), 3, 3)), atol=1e-7)
        for i in (0, len(poses) - 1):  # the files are the renderer's images at those poses
            _, depth, _ = renderer.render(poses[i])
            png = cv2.imread(str(folder / "results" / f"depth{i:06d}.png"), cv2.IMREAD_UNCHANGED)
            np.testing.assert_allclose(png / DEPTH_SCALE, depth, atol=1.0 / DEPTH_SCALE)
            assert (folder / "results" / f"frame{i:06d}.jpg").is_file()


def test_coverage_is_what_the_agent_saw():
    """A view of the far side of the room is refused; views next to the path pass."""
    scene = build_scene(0)
    from cokoslam.synth.paths import plan_paths

    poses = plan_paths(scene, 1, 40, 0)[0].poses
    views = plan_test_views(scene, poses, 10, 0, 0)
    assert len(views.poses) >= 8 and views.coverage.min() >= MIN_COVERAGE
    turned = views.poses[0].copy()
    c, s = np.cos(np.pi), np.sin(np.pi)
    turned[:3, :3] = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]]) @ turned[:3, :3]  # look the other way
    from scipy.spatial import cKDTree

    sampler = Renderer(scene, Camera.for_size(24, 18))
    seen = sampler.hit_points(poses[::2]).reshape(-1, 3)
    tree = cKDTree(seen[np.isfinite(seen).all(1)])
    pts = sampler.hit_points(turned[None]).reshape(-1, 3)
    share = (tree.query(pts, distance_upper_bound=COVERAGE_RADIUS_M)[0] < COVERAGE_RADIUS_M).mean()
    assert share < 0.5


def test_test_views_leave_the_agents_frames_unchanged(tmp_path):
    kwargs = dict(agents=1, frames=6, width=64, height=48, seed=0, progress=False)
    with_views = generate_dataset(tmp_path / "a", **kwargs).out_dir
    without = generate_dataset(tmp_path / "b", test_views=0, **kwargs).out_dir
    for name in ("agent_0/traj.txt", "agent_0/results/frame000003.jpg", "agent_0/results/depth000003.png"):
        assert (with_views / name).read_bytes() == (without / name).read_bytes()
    assert not (without / "agent_0" / "test").exists()
