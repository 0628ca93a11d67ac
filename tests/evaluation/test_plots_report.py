"""The plot functions on explicit data (no run folder) and the report / terminal tables of a
hand-written metrics dict, including the awkward cases (no render, unmerged agent, nulls)."""

from __future__ import annotations

import copy

import numpy as np
import pytest

from cokoslam.evaluation.plots import RenderSample, bytes_per_agent, render_vs_gt, topview_plane, trajectories_topview
from cokoslam.evaluation.report import format_table, write_report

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
              "keyframe_ate": {"rmse_cm": 0.9, "rmse_cm_unaligned": 1.1, "keyframes": 79, "per_agent_cm": {"0": 0.8, "1": 1.0}}},
    "render": {"train": {"psnr": 33.12, "ssim": 0.95, "ms_ssim": 0.971, "lpips": None, "depth_l1_cm": 1.5, "views": 60,
                         "keyframes": 79, "view_stride": 2},
               "novel": None,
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
    assert "| agent | frames | keyframes | submaps | Gaussians sent | MB sent | ATE [cm] | merged |" in text
    assert "| 0 (ref) | 300 | 41 | 3 | 123,456 | 7.50 | 0.51 | yes |" in text
    assert "| 2 | 280 | 30 | 2 | 90,000 | 5.00 | - | no |" in text
    assert "| all | 880 | 109 | 8 |" in text
    assert "| merged map (train) | 33.12 | 0.950 | 0.971 | - | 1.50 | 60 of 79 (1 in 2) |" in text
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
