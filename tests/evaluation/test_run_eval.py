"""evaluate_run on real, tiny run folders built from a synthetic scene's ground truth.

The "map" is the GT depth of a few keyframes back-projected into the reference agent's frame, so
the expected metrics are known: RPE ~0 with GT transforms (and exactly a known perturbation with
perturbed ones), ATE ~0, a good PSNR that drops when the map is shifted by 20 cm.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch
from plyfile import PlyData, PlyElement
from scipy.spatial.transform import Rotation

from cokoslam.geometry.trajectory_io import write_tum
from cokoslam.config.loader import dump_config, load_config
from cokoslam.datasets import MultiAgentDataset, load_dataset
from cokoslam.errors import CokoError
from cokoslam.evaluation.run_eval import (
    RunFolderError,
    evaluate_run,
    frame_indices,
    read_gaussian_ply,
    read_tum,
    relative_pose_error,
    view_stride,
)
from cokoslam.evaluation.run_eval import _timing
from cokoslam.gaussians.model import rgb_to_sh
from cokoslam.gaussians.ply import write_ply
from cokoslam.geometry.se3 import make_pose
from cokoslam.synth import generate_dataset
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import encode

KEYFRAMES = [0, 4, 8, 12, 16]
SUBMAPS = [[0, 4, 8], [12, 16]]  # keyframes of each agent's two submaps
PERTURBATION = make_pose(Rotation.from_rotvec(np.radians(1.0) * np.array([0.0, 0.6, 0.8])).as_matrix(), [0.03, 0.0, 0.0])


# ----------------------------------------------------------------------------------------------
# building a run folder
# ----------------------------------------------------------------------------------------------
def backproject(ds: MultiAgentDataset, agent: int, frames: list[int], T_target_agent: np.ndarray, step: int = 1) -> dict[str, np.ndarray]:
    """Raw Gaussians (GaussianModel names) from GT depth + colour of `frames`, in the target frame."""
    seq = ds.agents[agent]
    K = seq.intrinsics
    parts = []
    for f in frames:
        frame = seq[f]
        v, u = np.mgrid[0 : K.height : step, 0 : K.width : step]
        d = frame.depth[v, u]
        ok = d > 0
        u, v, d = u[ok], v[ok], d[ok]
        cam = np.stack([(u - K.cx) / K.fx * d, (v - K.cy) / K.fy * d, d, np.ones_like(d)], 1)
        world = (T_target_agent @ seq.gt_poses[f] @ cam.T).T[:, :3]
        rgb = frame.rgb[v, u].astype(np.float64) / 255.0
        parts.append((world, rgb, 0.5 * d / K.fx))
    means = np.concatenate([p[0] for p in parts])
    n = len(means)
    return {
        "means": means.astype(np.float32),
        "quats": np.tile(np.array([1.0, 0, 0, 0], np.float32), (n, 1)),
        "log_scales": np.repeat(np.log(np.concatenate([p[2] for p in parts]))[:, None], 3, 1).astype(np.float32),
        "opacity_logits": np.full(n, math.log(0.99 / 0.01), np.float32),
        "f_dc": rgb_to_sh(torch.from_numpy(np.concatenate([p[1] for p in parts]))).numpy().astype(np.float32),
    }


def write_inria_ply(path: Path, raw: dict[str, np.ndarray]) -> None:
    write_ply(path, raw["means"], raw["quats"], raw["log_scales"], raw["opacity_logits"], raw["f_dc"])


def build_run(
    run: Path, scene: Path, ds: MultiAgentDataset, *, perturb: np.ndarray | None = None, shift: float = 0.0,
    merged: tuple[int, ...] = (0, 1),
) -> Path:
    """A complete run folder of the §10 contract from ground truth (reference agent 0)."""
    run.mkdir(parents=True)
    cfg = load_config("synthetic", [f"dataset.path={scene}", "dataset.resize=null", "raster.backend=auto", "raster.eps2d=0.05"])
    dump_config(cfg, run / "config.yaml")
    to_merged = {a: ds.relative_gt(0, a) for a in merged}
    if perturb is not None and 1 in to_merged:
        to_merged[1] = to_merged[1] @ perturb
    raw = [backproject(ds, a, KEYFRAMES, ds.relative_gt(0, a)) for a in merged]
    map_raw = {k: np.concatenate([r[k] for r in raw]) for k in raw[0]}
    map_raw["means"] = map_raw["means"] + np.array([shift, 0.0, 0.0], np.float32)
    write_inria_ply(run / "map.ply", map_raw)
    (run / "trajectories").mkdir()
    submaps = []
    for a in sorted(ds.agents):
        seq = ds.agents[a]
        folder = run / f"agent_{a}"
        folder.mkdir()
        write_tum(folder / "trajectory.tum", [float(i) for i in range(len(seq))], list(seq.gt_poses))
        (folder / "keyframes.json").write_text(json.dumps(
            [{"frame": f, "submap": int(f >= 12), "decision": "new_submap" if f in (0, 12) else "keyframe"} for f in KEYFRAMES]))
        (folder / "timings.json").write_text(json.dumps(
            {"total_s": 10.0 + a, "frames": len(seq), "fps": len(seq) / (10.0 + a), "stages": {"tracking": {"seconds": 6.0, "calls": 20}}}))
        store = run / "store" / f"agent_{a}"
        store.mkdir(parents=True)
        payload = 0
        for k, kfs in enumerate(SUBMAPS):
            msg = SubmapMessage(
                run_id=run.name, agent_id=a, submap_id=k, mode="rd", intrinsics=seq.intrinsics,
                gaussians=backproject(ds, a, kfs, np.eye(4), step=2), keyframe_ids=np.array(kfs, np.int64),
                keyframe_poses=np.stack([seq.gt_poses[f] for f in kfs]), keyframe_features=np.ones((len(kfs), 8), np.float32),
            )
            data = encode(msg)
            payload += len(data)
            (store / f"submap_{k}.coko").write_bytes(data)
            anchor = seq.gt_poses[kfs[0]]
            submaps.append({"agent": a, "submap": k, "gaussians": msg.n_gaussians, "keyframe_ids": kfs,
                            "anchor_pose_agent": anchor.tolist(),
                            "anchor_pose_merged": (to_merged[a] @ anchor).tolist() if a in to_merged else None})
        (folder / "bytes.json").write_text(json.dumps({
            "submap": {"messages": 2, "payload": payload - 400, "framing": 400, "resent": 0},
            "done": {"messages": 1, "payload": 0, "framing": 150, "resent": 0},
            "heartbeat": {"messages": 10, "payload": 0, "framing": 1200, "resent": 0},
            "total": payload + 150 + 1200 + 50, "link": None}))
        if a in to_merged:
            write_tum(run / "trajectories" / f"agent_{a}.tum", [float(f) for f in KEYFRAMES],
                      [to_merged[a] @ seq.gt_poses[f] for f in KEYFRAMES])
    server = {
        "schema": 1, "run_id": run.name, "mode": "rd", "reference_agent": 0, "merged_agents": list(merged),
        "unmerged_agents": [a for a in sorted(ds.agents) if a not in merged],
        "loops": [
            {"source": [1, 0], "target": [0, 0], "score": 0.9, "accepted": True, "reason": "ok", "fitness": 0.8,
             "inlier_rmse": 0.004, "robust_weight": 1.0, "seconds": 0.5},
            {"source": [1, 1], "target": [0, 1], "score": 0.7, "accepted": False, "reason": "low_fitness", "fitness": 0.1,
             "inlier_rmse": 0.02, "robust_weight": 0.0, "seconds": 0.4},
        ],
        "loops_proposed": 2, "loops_accepted": 1,
        "agent_to_merged": {str(a): T.tolist() for a, T in to_merged.items()},
        "submaps": submaps,
        "gaussians": {"received": 1000, "coarse": 900, "refined": 800},
        "timing_s": {"registration": 1.0, "merge": 2.0, "total": 15.0},
    }
    (run / "server.json").write_text(json.dumps(server))
    return run


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> tuple[Path, MultiAgentDataset]:
    root = tmp_path_factory.mktemp("eval") / "scene"
    generate_dataset(root, agents=2, frames=20, width=96, height=72, seed=0, progress=False)
    return root, load_dataset("auto", root)


@pytest.fixture(scope="module")
def gt_run(scene, tmp_path_factory) -> tuple[Path, dict]:
    root, ds = scene
    run = build_run(tmp_path_factory.mktemp("eval") / "run_gt", root, ds)
    return run, evaluate_run(run, progress=False)


# ----------------------------------------------------------------------------------------------
# tests
# ----------------------------------------------------------------------------------------------
def test_metrics_json_has_every_design_key_with_the_right_types(scene, gt_run):
    run, m = gt_run
    assert json.loads((run / "metrics.json").read_text()) == m
    assert m["schema"] == 1 and isinstance(m["dataset"], str) and m["mode"] in ("rd", "cd", "pcd")
    assert m["keyframing"] is True and m["compaction"] is True  # the synthetic config's defaults
    assert set(m["agents"]) == {"0", "1"}
    for a in m["agents"].values():
        for key, kind in (("frames", int), ("keyframes", int), ("submaps", int), ("gaussians_sent", int), ("bytes_sent", int)):
            assert isinstance(a[key], kind), (key, a[key])
        assert isinstance(a["ate_rmse_cm"], float)
        assert a["frames"] == 20 and a["keyframes"] == 5 and a["submaps"] == 2
    merge = m["merge"]
    assert merge["merged_agents"] == [0, 1] and merge["loops_proposed"] == 2 and merge["loops_accepted"] == 1
    assert set(merge["relative_pose_error"]) == {"1"}
    assert set(merge["relative_pose_error"]["1"]) == {"trans_cm", "rot_deg"}
    train = m["render"]["train"]
    for key in ("psnr", "ssim", "ms_ssim", "depth_l1_cm"):
        assert isinstance(train[key], float), key
    assert isinstance(train["lpips"], float) and 0.0 < train["lpips"] < 1.0
    non_kf = m["render"]["non_keyframes"]  # the 15 non-keyframe frames of each agent, at their tracked poses
    assert non_kf["frames"] == 30 and non_kf["views"] == 30 and set(non_kf["per_agent"]) == {"0", "1"}
    assert all(isinstance(non_kf[key], float) for key in ("psnr", "ssim", "ms_ssim", "lpips", "depth_l1_cm"))
    held_out = m["render"]["held_out"]  # the synthetic scene's test views of both agents, at GT poses
    n_test = {str(a): len(tv.frames) for a, tv in scene[1].test_views.items()}
    assert min(n_test.values()) >= 3  # of the 20 asked for: a 20-frame path sees little of the room
    assert held_out["test_views"] == held_out["views"] == sum(n_test.values())
    assert {a: e["views"] for a, e in held_out["per_agent"].items()} == n_test
    assert all(isinstance(held_out[key], float) for key in ("psnr", "ssim", "ms_ssim", "lpips", "depth_l1_cm"))
    assert train["views"] == 10 and train["view_stride"] == 1
    assert isinstance(m["timing_s"]["total"], float) and m["timing_s"]["total"] == 15.0


def test_gt_run_has_zero_errors_and_a_good_render(gt_run):
    _, m = gt_run
    rpe = m["merge"]["relative_pose_error"]["1"]
    assert rpe["trans_cm"] < 1e-3 and rpe["rot_deg"] < 1e-3
    for a in m["agents"].values():
        assert a["ate_rmse_cm"] < 1e-3
    kf = m["merge"]["keyframe_ate"]
    assert kf["keyframes"] == 10 and kf["rmse_cm"] < 1e-3 and kf["rmse_cm_unaligned"] < 1e-3
    train = m["render"]["train"]
    assert train["psnr"] > 18.0 and train["ssim"] > 0.3 and 0.0 < train["ms_ssim"] <= 1.0
    assert train["depth_l1_cm"] < 50.0
    base = m["render"]["agents_submaps"]
    assert base["views"] == 10 and set(base["per_agent"]) == {"0", "1"} and base["psnr"] > 15.0


def test_bytes_and_extras(gt_run):
    _, m = gt_run
    a = m["agents"]["0"]
    kinds = a["bytes_by_kind"]
    assert set(kinds) == {"submap", "done", "heartbeat", "other"} and kinds["other"] == 50
    assert sum(kinds.values()) == a["bytes_sent"] and math.isclose(a["mb_sent"], a["bytes_sent"] / 1e6)
    assert a["gaussians_sent"] > 0 and m["merge"]["unmerged_agents"] == []
    assert m["render"]["ms_ssim_scales"] == 3  # 96x72 frames


def test_perturbed_transform_gives_the_known_rpe(scene, tmp_path):
    root, ds = scene
    run = build_run(tmp_path / "run", root, ds, perturb=PERTURBATION)
    m = evaluate_run(run, progress=False, plots=False, report=False)
    rpe = m["merge"]["relative_pose_error"]["1"]
    assert rpe["trans_cm"] == pytest.approx(3.0, abs=1e-4)
    assert rpe["rot_deg"] == pytest.approx(1.0, abs=1e-4)
    assert m["merge"]["keyframe_ate"]["rmse_cm_unaligned"] > 1.0


def test_shifted_map_renders_worse(scene, gt_run, tmp_path):
    root, ds = scene
    run = build_run(tmp_path / "run", root, ds, shift=0.2)
    m = evaluate_run(run, progress=False, plots=False, report=False)
    good, shifted = gt_run[1]["render"]["train"], m["render"]["train"]
    assert shifted["views"] == good["views"] == 10  # the same views
    assert shifted["psnr"] < good["psnr"] - 3.0, (shifted["psnr"], good["psnr"])
    assert shifted["depth_l1_cm"] > good["depth_l1_cm"]


def test_unmerged_agent_has_no_rpe_and_views_are_capped(scene, tmp_path):
    root, ds = scene
    run = build_run(tmp_path / "run", root, ds, merged=(0,))
    m = evaluate_run(run, progress=False, plots=False, report=False, max_views=2)
    assert m["merge"]["merged_agents"] == [0] and m["merge"]["unmerged_agents"] == [1]
    assert m["merge"]["relative_pose_error"] == {}
    assert m["agents"]["1"]["merged"] is False and m["agents"]["1"]["ate_rmse_cm"] < 1e-3
    train = m["render"]["train"]
    assert train["keyframes"] == 5 and train["view_stride"] == 3 and train["views"] == 2 and train["max_views"] == 2
    assert any("render.train: 2 of 5 merged keyframes (1 in 3)" in n for n in m["notes"])
    base = m["render"]["agents_submaps"]  # headline over the merged agents, per agent for all
    assert base["agents"] == [0] and set(base["per_agent"]) == {"0", "1"}


def test_missing_server_json_is_one_clear_error(scene, tmp_path):
    root, ds = scene
    run = build_run(tmp_path / "run", root, ds)
    (run / "server.json").unlink()
    with pytest.raises(RunFolderError, match=r"server\.json: missing") as info:
        evaluate_run(run, progress=False)
    assert isinstance(info.value, CokoError) and "\n" not in str(info.value)


def test_plots_and_report_are_written(gt_run):
    run, m = gt_run
    assert sorted(m["plots"]) == ["plots/bytes_per_agent.png", "plots/keyframe_timeline.png", "plots/render_vs_gt.png", "plots/trajectories_topview.png"]
    for p in m["plots"]:
        data = (run / p).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 2000
    report = (run / "report.md").read_text()
    assert "| agent | frames | keyframes |" in report and "PSNR [dB]" in report and "RPE trans [cm]" in report
    assert "(plots/trajectories_topview.png)" in report


# ----- the small pieces -----------------------------------------------------------------------
def test_relative_pose_error_of_a_known_offset():
    gt = make_pose(Rotation.from_euler("xyz", [10, -20, 30], degrees=True).as_matrix(), [1.0, 2.0, 3.0])
    e = relative_pose_error(gt @ PERTURBATION, gt)
    assert e["trans_cm"] == pytest.approx(3.0, abs=1e-6) and e["rot_deg"] == pytest.approx(1.0, abs=1e-6)


def test_tum_round_trip_and_frame_matching(tmp_path):
    poses = [make_pose(Rotation.from_rotvec([0.1 * i, 0.2, -0.3]).as_matrix(), [i, 2 * i, 0.5]) for i in range(4)]
    write_tum(tmp_path / "t.tum", [0.0, 1.0, 2.0, 3.0], poses)
    ts, back = read_tum(tmp_path / "t.tum")
    assert np.allclose(back, np.stack(poses), atol=1e-8) and list(ts) == [0, 1, 2, 3]

    class Seq:
        timestamps = np.array([100.0, 100.5, 101.0, 101.5])

        def __len__(self):
            return 4

    assert list(frame_indices(np.array([100.5, 101.5, 7.0]), Seq())) == [1, 3, -1]
    assert list(frame_indices(np.array([0.0, 2.0, 9.0]), Seq())) == [0, 2, -1]  # frame indices win
    assert view_stride(10, 60) == 1 and view_stride(121, 60) == 3


def test_ply_reader_checks_the_layout(tmp_path):
    raw = {"means": np.zeros((2, 3), np.float32), "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (2, 1)),
           "log_scales": np.full((2, 3), -3, np.float32), "opacity_logits": np.zeros(2, np.float32), "f_dc": np.ones((2, 3), np.float32)}
    write_inria_ply(tmp_path / "m.ply", raw)
    back = read_gaussian_ply(tmp_path / "m.ply")
    assert all(np.array_equal(back[k], raw[k]) for k in raw)
    data = np.zeros(2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    PlyData([PlyElement.describe(data, "vertex")]).write(str(tmp_path / "bad.ply"))
    with pytest.raises(RunFolderError, match=r"bad.ply: not a readable Gaussian PLY .*missing properties"):
        read_gaussian_ply(tmp_path / "bad.ply")


def test_total_time_is_the_wall_time_when_the_launcher_measured_it():
    agents = {0: {"total_s": 10.0, "stages": {"tracking": {"seconds": 6.0, "calls": 3}}}, 1: {"total_s": 12.0, "stages": {"tracking": {"seconds": 7.0}}}}
    t = _timing({"timing_s": {"total": 4.0, "wall": 20.5}}, agents, 1.0)
    assert t["total"] == 20.5 and t["total_source"] == "wall" and t["agent_stages_summed"] == {"tracking": 13.0}
    t = _timing({"timing_s": {"total": 4.0}}, agents, 1.0)
    assert t["total"] == 12.0 and t["total_source"] == "longest process"
    assert _timing({}, {}, 0.0)["total"] == 0.0


def test_held_out_views_are_the_test_views_at_their_ground_truth_poses_in_the_merged_frame(scene, gt_run):
    from cokoslam.evaluation.run_eval import _held_out_views, _merged_keyframes

    run, m = gt_run
    _, ds = scene
    notes: list[str] = []
    views = _held_out_views(_merged_keyframes(run, [0, 1], ds, notes), ds, 0, notes)
    assert not notes and [v.agent for v in views] == [0] * len(ds.test_views[0].frames) + [1] * len(ds.test_views[1].frames)
    W0 = ds.gt_world_from_agent[0]
    for v in views:  # the GT run's keyframes are exact: the alignment is the identity
        np.testing.assert_allclose(v.T_wc, np.linalg.inv(W0) @ ds.test_views[v.agent].world_poses[v.frame], atol=1e-5)
        # off the agent's path: no test view within 15 cm of a frame the agent was at
        path = W0 @ ds.relative_gt(0, v.agent) @ ds.agents[v.agent].gt_poses
        assert np.linalg.norm(path[:, :3, 3] - ds.test_views[v.agent].world_poses[v.frame][:3, 3], axis=1).min() > 0.15
    # the map is back-projected keyframes of both agents, seen from elsewhere: worse than at the keyframes
    assert 14.0 < m["render"]["held_out"]["psnr"] < m["render"]["train"]["psnr"]


def test_held_out_views_follow_the_reference_agents_alignment(scene, tmp_path):
    """A merged frame off the GT reference frame by a rigid motion: the test poses follow it."""
    from cokoslam.evaluation.run_eval import _held_out_views

    _, ds = scene
    moved = make_pose(Rotation.from_rotvec([0.0, 0.0, 0.3]).as_matrix(), [0.5, -0.2, 0.1])
    keyframes = {a: (np.array(KEYFRAMES), np.stack([moved @ ds.relative_gt(0, a) @ ds.agents[a].gt_poses[f] for f in KEYFRAMES]))
                 for a in (0, 1)}
    notes: list[str] = []
    views = _held_out_views(keyframes, ds, 0, notes)
    W0 = ds.gt_world_from_agent[0]
    for v in views:
        np.testing.assert_allclose(v.T_wc, moved @ np.linalg.inv(W0) @ ds.test_views[v.agent].world_poses[v.frame], atol=1e-6)
    # a run that processed only the first 10 frames keeps the views drawn next to them
    short = MultiAgentDataset(ds.name, {a: _FirstFrames(ds.agents[a], 10) for a in ds.agents}, ds.gt_world_from_agent,
                              test_views=ds.test_views)
    kept = _held_out_views(keyframes, short, 0, notes)
    assert 0 < len(kept) < len(views)
    assert all(ds.test_views[v.agent].source_frames[v.frame] <= 9 for v in kept)


class _FirstFrames:
    """The first n frames of a sequence (what a frame_limit run processes)."""

    def __init__(self, seq, n: int):
        self._seq, self.source_indices, self.gt_poses = seq, np.arange(n), seq.gt_poses  # poses of all: the keyframes index them

    def __len__(self) -> int:
        return len(self.source_indices)


def test_a_dataset_without_test_views_reports_none(scene):
    from cokoslam.evaluation.run_eval import _held_out_views

    _, ds = scene
    bare = MultiAgentDataset(ds.name, ds.agents, ds.gt_world_from_agent)
    notes: list[str] = []
    assert _held_out_views({0: (np.array(KEYFRAMES), ds.agents[0].gt_poses[KEYFRAMES])}, bare, 0, notes) == []
    assert notes == ["the dataset has no held-out test views: render.held_out not evaluated"]


def test_non_keyframe_views_are_the_other_frames_at_their_tracked_poses_in_the_merged_frame(scene, gt_run):
    from cokoslam.evaluation.run_eval import _merged_keyframes, _non_keyframe_views

    run, _ = gt_run
    _, ds = scene
    notes: list[str] = []
    views = _non_keyframe_views(run, _merged_keyframes(run, [0, 1], ds, notes), ds, notes)
    assert not notes and len(views) == 30
    for v in views:
        assert v.frame not in KEYFRAMES
        np.testing.assert_allclose(v.T_wc, ds.relative_gt(0, v.agent) @ ds.agents[v.agent].gt_poses[v.frame], atol=1e-5)
