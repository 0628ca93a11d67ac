"""The plot functions on explicit data (no run folder) and the report / terminal tables of a
hand-written metrics dict, including the awkward cases (no render, unmerged agent, nulls)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from cokoslam.evaluation.plots import (
    MapPoints, RenderSample, bytes_per_agent, keyframe_timeline, render_vs_gt, topview_plane, trajectories_topview,
)
from cokoslam.evaluation.report import PLOT_CAPTIONS, format_table, write_report

PNG = b"\x89PNG\r\n\x1a\n"

METRICS = {
    "schema": 1, "run_id": "run_x", "dataset": "office0", "mode": "cd", "keyframing": True, "compaction": False,
    "agents": {
        "0": {"frames": 300, "keyframes": 41, "submaps": 3, "gaussians_sent": 123456, "bytes_sent": 7_500_000,
              "ate_rmse_cm": 0.51, "merged": True},
        "1": {"frames": 300, "keyframes": 38, "submaps": 3, "gaussians_sent": 100000, "bytes_sent": 6_000_000,
              "ate_rmse_cm": 0.72, "merged": True},
        "2": {"frames": 280, "keyframes": 30, "submaps": 2, "gaussians_sent": 90000, "bytes_sent": 5_000_000,
              "ate_rmse_cm": None, "merged": False},
    },
    "merge": {"merged_agents": [0, 1], "unmerged_agents": [2], "reference_agent": 0, "loops_proposed": 9, "loops_accepted": 4,
              "loops_rejected_by_reason": {"low_fitness": 5},
              "relative_pose_error": {"1": {"trans_cm": 1.234, "rot_deg": 0.321}},
              "keyframe_ate": {"rmse_cm": 0.9, "rmse_cm_unaligned": 1.1, "keyframes": 79, "per_agent_cm": {"0": 0.8, "1": 1.0},
                               "per_agent_unaligned_cm": {"0": 0.85, "1": 1.3}}},
    "render": {"train": {"psnr": 33.12, "ssim": 0.95, "ms_ssim": 0.971, "lpips": None, "depth_l1_cm": 1.5, "views": 60,
                         "keyframes": 79, "view_stride": 2},
               "held_out": {"psnr": 30.5, "ssim": 0.9, "ms_ssim": 0.96, "lpips": 0.12, "depth_l1_cm": 2.5, "views": 40,
                            "test_views": 40, "view_stride": 1},
               "non_keyframes": None,
               "agents_submaps": {"psnr": 34.0, "ssim": 0.96, "ms_ssim": 0.98, "lpips": None, "depth_l1_cm": 1.2, "views": 60,
                                  "keyframes": 109, "view_stride": 2},
               "ms_ssim_scales": 4},
    "timing_s": {"total": 812.5, "agents": {"0": 700.0, "1": 690.0, "2": 650.0}, "evaluation": 12.0},
    "notes": ["render.train: 60 of 79 merged keyframes (1 in 2)"],
    "plots": ["plots/trajectories_topview.png"],
}


def test_trajectories_topview_writes_a_png(tmp_path):
    t = np.linspace(0, 2 * np.pi, 30)
    est = {0: np.stack([np.cos(t), 0.1 * np.sin(3 * t), np.sin(t)], 1), 1: np.stack([2 + np.cos(t), 0 * t, np.sin(t)], 1)}
    gt = {a: p + 0.02 for a, p in est.items()}
    out = trajectories_topview(tmp_path / "top.png", est, gt, [(est[0][0], est[1][5])], title="test")
    data = out.read_bytes()
    assert data[:8] == PNG and len(data) > 5000
    # Without GT or loops, and with a degenerate (single-point) trajectory, it still draws.
    assert trajectories_topview(tmp_path / "one.png", {3: np.zeros((1, 3))}).read_bytes()[:8] == PNG


def test_topview_plane_is_the_plane_of_motion():
    rng = np.random.default_rng(0)
    xz = rng.uniform(-2, 2, (200, 2))
    points = np.stack([xz[:, 0], 0.01 * rng.standard_normal(200), xz[:, 1]], 1)  # camera frame: y is "down"
    plane = topview_plane(points)
    assert plane.shape == (2, 3) and np.allclose(plane @ plane.T, np.eye(2), atol=1e-9)
    assert np.abs(plane[:, 1]).max() < 0.05  # the vertical axis is left out
    assert np.array_equal(topview_plane(points), plane)  # deterministic signs


def test_render_vs_gt_and_bytes_per_agent(tmp_path):
    rng = np.random.default_rng(1)
    samples = [RenderSample(f"agent 0 frame {i}", rng.random((24, 32, 3)), rng.random((24, 32, 3)),
                            rng.uniform(1, 3, (24, 32)), np.where(rng.random((24, 32)) > 0.1, 2.0, 0.0)) for i in range(3)]
    assert render_vs_gt(tmp_path / "r.png", samples).read_bytes()[:8] == PNG
    with pytest.raises(ValueError):
        render_vs_gt(tmp_path / "none.png", [])
    kinds = {0: {"submap": 7_000_000, "heartbeat": 20_000}, 1: {"submap": 5_000_000, "done": 200, "other": 300}}
    data = bytes_per_agent(tmp_path / "b.png", kinds).read_bytes()
    assert data[:8] == PNG and len(data) > 5000


def test_report_has_the_tables_and_links(tmp_path):
    path = write_report(METRICS, tmp_path)
    text = path.read_text()
    assert path == tmp_path / "report.md"
    assert ("| agent | frames | keyframes | submaps | Gaussians sent | MB sent | ATE merged [cm] | ATE merged, unaligned [cm] "
            "| ATE own frame [cm] | merged |") in text
    assert "| 0 (ref) | 300 | 41 | 3 | 123,456 | 7.50 | 0.80 | 0.85 | 0.51 | yes |" in text
    assert "| 2 | 280 | 30 | 2 | 90,000 | 5.00 | - | - | - | no |" in text
    assert "| all | 880 | 109 | 8 | 313,456 | 18.50 | 0.90 | 1.10 |  |  |" in text
    assert "| merged map (train: keyframes) | 33.12 | 0.950 | 0.971 | - | 1.50 | 60 of 79 (1 in 2) |" in text
    assert "| merged map (novel: held-out views, GT poses) | 30.50 | 0.900 | 0.960 | 0.120 | 2.50 | 40 |" in text
    assert text.index("held-out views") < text.index("train: keyframes")  # the held-out row leads
    assert "loops proposed / accepted: 9 / 4 (rejected: low_fitness 5)" in text
    assert "| 1 | 1.23 | 0.32 | 1.00 |" in text
    assert "unmerged: [2]" in text and "![trajectories_topview](plots/trajectories_topview.png)" in text
    assert "## Notes" in text


def test_format_table_is_aligned_plain_text():
    text = format_table(METRICS)
    lines = text.splitlines()
    header = next(line for line in lines if line.startswith("agent") and "frames" in line)
    rule = lines[lines.index(header) + 1]
    assert set(rule) <= {"-", " "} and len(rule) == len(header)
    assert "33.12" in text and "loops proposed / accepted: 9 / 4" in text and "\x1b" not in text


def test_report_without_render_or_merge():
    m = copy.deepcopy(METRICS)
    m["render"]["train"] = None
    m["render"]["agents_submaps"] = {"psnr": None, "ssim": None, "ms_ssim": None, "lpips": None, "depth_l1_cm": None, "views": 0}
    m["merge"].update(merged_agents=[0], relative_pose_error={}, keyframe_ate=None)
    text = format_table(m)
    assert "RPE" not in text and "merged map (train)" not in text


def _pixels(path) -> np.ndarray:
    from matplotlib.image import imread

    return imread(str(path))[..., :3]  # [H, W, 3] float in [0, 1]


def _has_colour(image: np.ndarray, rgb, tol: float = 0.04) -> bool:
    return bool((np.abs(image - np.asarray(rgb)[:3]).max(-1) < tol).any())


def _room_map(n: int, opacity_logit: float) -> MapPoints:
    """n pure-red Gaussians spread over a 4 m x 4 m floor (camera frame: y is down), all of one opacity."""
    rng = np.random.default_rng(2)
    means = np.stack([rng.uniform(-2, 2, n), rng.normal(0, 0.01, n), rng.uniform(-2, 2, n)], 1)
    f_dc = np.tile([(1.0 - 0.5) / 0.28209479, (0.0 - 0.5) / 0.28209479, (0.0 - 0.5) / 0.28209479], (n, 1))
    return MapPoints.from_raw({"means": means, "f_dc": f_dc, "opacity_logits": np.full(n, opacity_logit)})


def test_map_points_from_raw_and_the_drawn_subset():
    points = MapPoints.from_raw({"means": np.zeros((3, 3)), "f_dc": np.array([[0.0, 0, 0], [10, 10, 10], [-10, -10, -10]]),
                                 "opacity_logits": np.array([0.0, 5.0, -5.0])})
    assert np.allclose(points.rgb, [[0.5] * 3, [1.0] * 3, [0.0] * 3])  # SH0 -> RGB, clipped
    assert np.allclose(points.opacity, [0.5, 1 / (1 + np.exp(-5.0)), 1 / (1 + np.exp(5.0))])
    means, rgb = points.drawn()
    assert len(means) == 1 and np.allclose(rgb, [[1.0, 1.0, 1.0]])  # only opacity > 0.5 is drawn
    room = _room_map(1000, 4.0)
    first, again = room.drawn(max_points=100), room.drawn(max_points=100)
    assert len(first[0]) == 100 and np.array_equal(first[0], again[0])  # fixed seed: the same subset every time
    assert len(room.drawn(max_points=5000)[0]) == 1000


def test_trajectories_topview_draws_the_map_under_the_trajectories(tmp_path):
    t = np.linspace(0, np.pi, 20)
    est = {0: np.stack([np.cos(t), 0 * t, np.sin(t)], 1)}
    plain = _pixels(trajectories_topview(tmp_path / "plain.png", est, title="t"))
    over_map = _pixels(trajectories_topview(tmp_path / "map.png", est, title="t", background=_room_map(3000, 4.0)))
    assert plain.shape != over_map.shape or not np.array_equal(plain, over_map)
    reddish = (over_map[..., 0] > 0.8) & (over_map[..., 1] < 0.75) & (over_map[..., 2] < 0.75)  # light red points
    assert reddish.sum() > 200 and not ((plain[..., 0] > 0.8) & (plain[..., 1] < 0.75) & (plain[..., 2] < 0.75)).any()
    # A map of faint Gaussians only draws nothing: the image is the one without a map.
    faint = _pixels(trajectories_topview(tmp_path / "faint.png", est, title="t", background=_room_map(3000, -2.0)))
    assert np.array_equal(plain, faint)


def test_keyframe_timeline_has_a_row_in_each_agents_colour(tmp_path):
    from matplotlib import colormaps
    from matplotlib.colors import to_rgb

    timelines = {
        0: [(0, 0, "new_submap"), (5, 0, "keyframe"), (12, 0, "keyframe"), (20, 1, "new_submap"), (31, 1, "keyframe")],
        1: [(0, 0, "new_submap"), (9, 0, "keyframe"), (40, 2, "new_submap"), (44, 2, "keyframe")],  # submap ids skip 1
    }
    both = _pixels(keyframe_timeline(tmp_path / "tl.png", timelines, {0: 50, 1: 60}))
    blue, orange = np.array(to_rgb(colormaps["tab10"](0))), np.array(to_rgb(colormaps["tab10"](1)))
    assert _has_colour(both, blue) and _has_colour(both, orange)
    assert _has_colour(both, 0.55 * blue) and _has_colour(both, 0.55 * orange)  # the second submap of each agent
    only_0 = _pixels(keyframe_timeline(tmp_path / "tl0.png", {0: timelines[0]}))  # frames default: last keyframe + 1
    assert _has_colour(only_0, blue) and not _has_colour(only_0, orange)
    # An agent without keyframes still gets its row; no agents at all is an error, not an empty picture.
    assert keyframe_timeline(tmp_path / "empty_row.png", {0: [], 1: timelines[1]}).read_bytes()[:8] == PNG
    with pytest.raises(ValueError):
        keyframe_timeline(tmp_path / "none.png", {})
    assert not (tmp_path / "none.png").exists()


def test_report_captions_every_plot(tmp_path):
    m = copy.deepcopy(METRICS)
    m["plots"] = [f"plots/{stem}.png" for stem in ("trajectories_topview", "keyframe_timeline", "render_vs_gt", "bytes_per_agent")]
    lines = write_report(m, tmp_path).read_text().splitlines()
    for stem in ("trajectories_topview", "keyframe_timeline", "render_vs_gt", "bytes_per_agent"):
        i = lines.index(f"![{stem}](plots/{stem}.png)")
        assert lines[i + 2] == PLOT_CAPTIONS[stem]


def test_write_plots_reads_the_run_folder(tmp_path):
    """run_eval's plot step on a tiny run folder: the map background from map.ply, the timeline
    from agent_<i>/keyframes.json; a malformed keyframes.json leaves a note, not a failure."""
    import json

    from cokoslam.evaluation.run_eval import _write_plots
    from cokoslam.gaussians.ply import write_ply

    room = _room_map(500, 4.0)
    n = len(room.means)
    write_ply(tmp_path / "map.ply", room.means, np.tile([1.0, 0, 0, 0], (n, 1)), np.full((n, 3), -4.0), np.full(n, 4.0),
              (room.rgb - 0.5) / 0.28209479)
    (tmp_path / "agent_0").mkdir()
    (tmp_path / "agent_0" / "keyframes.json").write_text(json.dumps(
        [{"frame": 0, "submap": 0, "decision": "new_submap"}, {"frame": 4, "submap": 0, "decision": "keyframe"}]))
    (tmp_path / "agent_1").mkdir()
    (tmp_path / "agent_1" / "keyframes.json").write_text(json.dumps([{"frame": 0}]))
    metrics = {"dataset": "toy", "merge": {"reference_agent": 0}, "agents": {"0": {"frames": 10}, "1": {"frames": 10}}, "notes": []}
    poses = np.tile(np.eye(4), (5, 1, 1))
    poses[:, 0, 3] = np.linspace(0, 1, 5)
    written = _write_plots(tmp_path, metrics, {0: (np.arange(5), poses)}, {}, {}, [], {})
    assert written == ["plots/trajectories_topview.png", "plots/keyframe_timeline.png"]
    assert len(metrics["notes"]) == 1 and "agent_1/keyframes.json" in metrics["notes"][0]
    assert _has_colour(_pixels(tmp_path / "plots" / "keyframe_timeline.png"), (0.12156863, 0.46666667, 0.70588235))  # tab10 blue
