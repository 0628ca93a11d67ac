"""The incremental server pipeline on submaps with known transforms: loop direction conventions,
merged / unmerged agents, corrections, and the files `finish` writes."""

import json

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cokoslam.config.schema import CokoConfig
from cokoslam.gaussians.model import rgb_to_sh
from cokoslam.gaussians.ply import read_ply
from cokoslam.geometry.se3 import invert, make_pose, quat_wxyz_to_rotmat, rotation_angle_deg
from cokoslam.server.refine import RefineParams
from cokoslam.server.pipeline import LoopParams, PoseGraphParams, ServerParams, ServerPipeline
from cokoslam.server.registration import RegistrationParams
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

INTR = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)


def pose(euler_deg, t):
    return make_pose(Rotation.from_euler("zyx", euler_deg, degrees=True).as_matrix(), np.asarray(t, float))


def room(rng):
    """World points of a room corner with boxes (FPFH needs planes at several orientations) and colours."""
    pts = []
    for _ in range(2500):
        pts.append([rng.uniform(0, 3), rng.uniform(0, 3), 0.0])
        pts.append([0.0, rng.uniform(0, 3), rng.uniform(0, 2.5)])
        pts.append([rng.uniform(0, 3), 0.0, rng.uniform(0, 2.5)])
    for cx, cy, s in [(1.0, 1.2, 0.5), (2.0, 0.6, 0.3), (0.6, 2.2, 0.4)]:
        for _ in range(700):
            a, b = rng.uniform(-s / 2, s / 2, 2)
            p = [[a, b, s], [s / 2, a, b + s / 2], [-s / 2, a, b + s / 2], [a, s / 2, b + s / 2], [a, -s / 2, b + s / 2]][rng.integers(0, 5)]
            pts.append([cx + p[0], cy + p[1], p[2]])
    pts = np.array(pts)
    colors = np.stack([0.5 + 0.4 * np.sin(2.1 * pts[:, 0] + 0.3), 0.5 + 0.4 * np.sin(1.7 * pts[:, 1] + 1.1), 0.5 + 0.4 * np.sin(2.9 * pts[:, 2])], 1)
    return pts, colors


def apply(T, p):
    return p @ T[:3, :3].T + T[:3, 3]


# Ground truth (world = agent 0's frame): agent origins and each submap's anchor in its agent frame.
ORIGIN = {0: np.eye(4), 1: pose([150, 10, -5], [4.0, 3.0, 0.2]), 2: pose([-60, 0, 0], [-5.0, 1.0, 0.0])}
ANCHOR = {(0, 0): np.eye(4), (0, 1): pose([35, -5, 3], [0.6, 0.4, 0.1]), (1, 0): np.eye(4), (2, 0): np.eye(4)}


def world_anchor(node):
    return ORIGIN[node[0]] @ ANCHOR[node]


def unit_rows(a):
    return a / np.linalg.norm(a, axis=1, keepdims=True)


@pytest.fixture(scope="module")
def scene():
    rng = np.random.default_rng(0)
    pts, colors = room(rng)
    places = unit_rows(rng.normal(size=(3, 16)))
    base = {p: unit_rows(places[p] + 0.05 * rng.normal(size=(3, 16))) for p in range(3)}
    place_of = {(0, 0): 0, (0, 1): 1, (1, 0): 1, (2, 0): 2}  # (0, 1) and (1, 0) see the same place
    msgs = {}
    for node, place in place_of.items():
        agent, submap = node
        T_wa = world_anchor(node)
        cam = apply(invert(T_wa), pts) + rng.normal(scale=0.002, size=pts.shape)  # the anchor camera's view of the room
        idx = rng.choice(len(pts), 80, replace=False)
        agent_pts = apply(invert(ORIGIN[agent]), pts[idx])  # Gaussians live in the agent frame
        n = len(idx)
        gaussians = {"means": agent_pts.astype(np.float32), "quats": unit_rows(rng.normal(size=(n, 4))).astype(np.float32),
                     "log_scales": np.full((n, 3), np.log(0.05), np.float32), "opacity_logits": np.full(n, 2.0, np.float32),
                     "f_dc": rgb_to_sh(torch.from_numpy(colors[idx])).numpy().astype(np.float32)}
        A = ANCHOR[node]
        kf_poses = np.stack([A, A @ pose([5, 0, 0], [0.1, 0, 0]), A @ pose([-5, 3, 0], [0, 0.1, 0.05])])
        msgs[node] = SubmapMessage(
            run_id="pipe", agent_id=agent, submap_id=submap, mode="pcd", intrinsics=INTR, gaussians=gaussians,
            keyframe_ids=np.array([100 * submap, 100 * submap + 4, 100 * submap + 9], np.int64), keyframe_poses=kf_poses,
            keyframe_features=base[place].astype(np.float32),
            point_cloud=np.concatenate([cam, colors], 1).astype(np.float32),
        )
    return msgs


def params(**kw):
    reg = RegistrationParams(ransac_iterations=20000).scaled(3.0)
    return ServerParams(loop=LoopParams(), registration=reg, pose_graph=PoseGraphParams(), refine=RefineParams(8, 1e-3, 1e-2, 0.005, eval_views=2),
                        merge_min_opacity=0.005, **kw)


def close(T_est, T_true, cm=2.0, deg=1.0):
    E = invert(T_true) @ T_est
    return np.linalg.norm(E[:3, 3]) * 100 < cm and rotation_angle_deg(E[:3, :3]) < deg


@pytest.mark.parametrize("order", [[(0, 0), (1, 0), (0, 1), (2, 0)], [(0, 0), (0, 1), (1, 0), (2, 0)]])
def test_loop_direction_and_corrections(scene, tmp_path, order):
    server = ServerPipeline(params(), tmp_path, progress=False)
    records = []
    for node in order:
        records += server.add_submap(scene[node])
    accepted = [r for r in records if r.accepted]
    assert len(accepted) == 1, [(r.source, r.target, r.reason) for r in records]
    loop = accepted[0]
    # The source is the submap that arrived later; T_target_source maps its anchor camera frame
    # into the target's: p_anchorT = T p_anchorS, i.e. inv(world_anchor(T)) @ world_anchor(S).
    assert loop.source == order[2] and loop.target in {(1, 0), (0, 1)} - {order[2]}
    assert close(loop.T_target_source, invert(world_anchor(loop.target)) @ world_anchor(loop.source))
    assert loop.robust_weight is not None and loop.robust_weight > 0.5
    # No loop is proposed for the agent that saw a different place, and (0, 0)-(0, 1) are adjacent.
    assert all(r.source != (2, 0) and r.target != (2, 0) for r in records)

    res = server.solve()
    assert res.merged_agents == [0, 1] and res.unmerged_agents == [2]
    msg1 = server.pose_corrections(1)
    assert msg1.merged and msg1.submap_ids.tolist() == [0] and close(msg1.poses[0], ORIGIN[1] @ ANCHOR[(1, 0)])
    msg0 = server.pose_corrections(0)
    assert msg0.merged and all(close(P, world_anchor((0, s)), 0.01, 0.01) for s, P in zip(msg0.submap_ids, msg0.poses))
    msg2 = server.pose_corrections(2)
    assert not msg2.merged and msg2.poses.shape == (0, 4, 4)


def test_finish_writes_the_run_outputs(scene, tmp_path):
    server = ServerPipeline(params(), tmp_path, progress=False)
    for node in [(0, 0), (1, 0), (0, 1), (2, 0)]:
        server.add_submap(scene[node])
    assert server.add_submap(scene[(0, 1)]) == []  # a duplicate is ignored
    summary = server.finish()
    on_disk = json.loads((tmp_path / "server.json").read_text())
    assert on_disk == json.loads(json.dumps(summary))
    for key in ("schema", "run_id", "mode", "reference_agent", "merged_agents", "unmerged_agents", "loops", "loops_proposed",
                "loops_accepted", "agent_to_merged", "submaps", "gaussians", "timing_s"):
        assert key in summary, key
    assert summary["schema"] == 1 and summary["run_id"] == "pipe" and summary["mode"] == "pcd" and summary["reference_agent"] == 0
    assert summary["merged_agents"] == [0, 1] and summary["unmerged_agents"] == [2]
    assert summary["loops_accepted"] == 1 and summary["loops_proposed"] == len(summary["loops"]) >= 1
    for rec in summary["loops"]:
        assert set(rec) >= {"source", "target", "score", "accepted", "reason", "fitness", "inlier_rmse", "robust_weight", "seconds"}
        # an accepted loop's information is kept (benchmarks/bm_pose_graph.py re-solves from it), positive definite
        assert (rec["information"] is None) != rec["accepted"]
        if rec["accepted"]:
            assert np.linalg.eigvalsh(np.array(rec["information"])).min() > 0
    assert set(summary["agent_to_merged"]) == {"0", "1"}
    assert close(np.array(summary["agent_to_merged"]["1"]), ORIGIN[1])
    assert close(np.array(summary["agent_to_merged"]["0"]), np.eye(4), 0.01, 0.01)
    by_node = {(s["agent"], s["submap"]): s for s in summary["submaps"]}
    assert by_node[(2, 0)]["anchor_pose_merged"] is None and by_node[(1, 0)]["anchor_pose_merged"] is not None
    assert by_node[(0, 1)]["keyframe_ids"] == [100, 104, 109]
    assert set(summary["timing_s"]) == {"loop_detection", "registration", "pose_graph", "merge", "refine", "total"}

    # The unmerged agent's Gaussians are not in the map; the others are, moved into the merged frame.
    g = summary["gaussians"]
    assert g["received"] == 4 * 80 and g["coarse"] == 3 * 80 and g["refined"] <= g["coarse"]
    coarse = read_ply(tmp_path / "map_coarse.ply")
    assert len(coarse["means"]) == g["coarse"] and len(read_ply(tmp_path / "map.ply")["means"]) == g["refined"]
    src = scene[(1, 0)].gaussians["means"]
    np.testing.assert_allclose(coarse["means"][160:240], apply(ORIGIN[1], src), atol=0.03)  # submaps in (agent, submap) order

    # Trajectories: every keyframe of the merged agents, merged frame, timestamp = frame index.
    assert sorted(p.name for p in (tmp_path / "trajectories").iterdir()) == ["agent_0.tum", "agent_1.tum"]
    rows = np.loadtxt(tmp_path / "trajectories" / "agent_1.tum")
    assert rows[:, 0].tolist() == [0, 4, 9]
    for row, T_agent in zip(rows, scene[(1, 0)].keyframe_poses):
        expected = ORIGIN[1] @ T_agent
        np.testing.assert_allclose(row[1:4], expected[:3, 3], atol=0.02)
        x, y, z, w = row[4:]
        assert rotation_angle_deg(quat_wxyz_to_rotmat(np.array([w, x, y, z])).T @ expected[:3, :3]) < 1.0
    assert np.loadtxt(tmp_path / "trajectories" / "agent_0.tum")[:, 0].tolist() == [0, 4, 9, 100, 104, 109]


def test_rejected_loop_leaves_agents_unmerged(scene, tmp_path):
    """A candidate whose clouds do not match (another room part) is rejected with a reason."""
    broken = dict(scene)
    m = scene[(1, 0)]
    rng = np.random.default_rng(7)
    noise = np.concatenate([rng.uniform(-2, 2, size=(6000, 3)), rng.uniform(0, 1, size=(6000, 3))], 1).astype(np.float32)
    broken[(1, 0)] = SubmapMessage(m.run_id, m.agent_id, m.submap_id, m.mode, m.intrinsics, m.gaussians, m.keyframe_ids,
                                   m.keyframe_poses, m.keyframe_features, point_cloud=noise)
    server = ServerPipeline(params(), tmp_path, progress=False)
    recs = []
    for node in [(0, 0), (0, 1), (1, 0)]:
        recs += server.add_submap(broken[node])
    assert recs and not any(r.accepted for r in recs) and all(r.reason != "ok" for r in recs)
    assert server.solve().unmerged_agents == [1]


def test_missing_cloud_data_is_a_logged_rejection(scene, tmp_path):
    m = scene[(1, 0)]
    no_cloud = SubmapMessage(m.run_id, m.agent_id, m.submap_id, m.mode, m.intrinsics, m.gaussians, m.keyframe_ids,
                             m.keyframe_poses, m.keyframe_features)
    server = ServerPipeline(params(), tmp_path, progress=False)
    server.add_submap(scene[(0, 1)])
    recs = server.add_submap(no_cloud)
    assert len(recs) == 1 and not recs[0].accepted and recs[0].reason.startswith("no cloud")


def test_factory_reads_the_config(tmp_path):
    cfg = CokoConfig()
    cfg.registration.scene_scale = 2.0
    cfg.merge.refine_iterations = 7
    server = ServerPipeline(cfg, tmp_path, progress=False)
    assert server.p.registration.voxel_size == pytest.approx(0.04) and server.p.registration.icp_distance == pytest.approx(0.01)
    assert server.p.refine.iterations == 7 and server.p.loop.loop_rule == cfg.server.loop_rule
    other = ServerPipeline.from_config(cfg, tmp_path, progress=False, refine_iterations=3, rd_views=1)
    assert other.p.refine.iterations == 3 and other.p.rd_views == 1
