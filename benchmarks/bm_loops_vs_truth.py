"""Why a run's loops were or were not found: every proposed loop of a finished run against ground truth.

For each loop the server proposed (server.json), prints:
- how much the two submaps really overlap: over pairs of their keyframes, the largest share of one
  keyframe's depth points that the other sees at a consistent depth (ground-truth poses, every 4th
  pixel, 5 % depth tolerance), and the best cosine similarity of the two submaps' keyframe
  descriptors (what loop detection saw);
- what registration returned (from server.json): accepted or why not, the coarse stage and its
  keypoint inliers, fitness, colour agreement, how far its pose is from the true relative anchor
  pose, and an accepted loop's final weight in the robust pose graph;
- with `--icp-from-truth`: ICP and the acceptance tests started at the true pose, on the server's
  own registration clouds: could the loop have been accepted at all? (fitness at the truth below
  registration.min_fitness: no);
- with `--color-weight W` (W > 0): FPFH + RANSAC again with each point's RGB x W appended to its
  FPFH feature, so that matches must agree in colour too (one registration per loop: slow).

Usage:
    .venv/bin/python benchmarks/bm_loops_vs_truth.py runs/demo-2a-s1 --dataset ~/.cache/coko-slam/scenes/demo-2a-300f-320x240-s1
    .venv/bin/python benchmarks/bm_loops_vs_truth.py RUN --dataset SCENE --inter-agent --icp-from-truth --color-weight 400
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402
from bm_server import find_submaps, pose_error  # noqa: E402

DEPTH_TOLERANCE = 0.05  # relative
PIXEL_STEP = 4
MAX_KEYFRAMES = 8  # per submap, spread evenly, for the overlap search


def _points_world(frame, T_world_cam: np.ndarray) -> np.ndarray:
    from cokoslam.geometry.projection import backproject_valid
    from cokoslam.geometry.se3 import transform_points

    every = np.zeros(frame.depth.shape, bool)
    every[::PIXEL_STEP, ::PIXEL_STEP] = True
    return transform_points(backproject_valid(frame.depth, frame.intrinsics.K, every & (frame.depth > 0)), T_world_cam)


def _visible_share(points: np.ndarray, frame, T_world_cam: np.ndarray) -> float:
    """Share of `points` (world) that the camera sees at the depth its depth image has there."""
    from cokoslam.geometry.projection import project
    from cokoslam.geometry.se3 import invert, transform_points

    uv, z = project(transform_points(points, invert(T_world_cam)), frame.intrinsics.K)
    h, w = frame.depth.shape
    front = z > 0.1
    u, v = np.round(uv[front]).astype(int).T
    inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    zz = z[front][inside]
    seen = np.abs(frame.depth[v[inside], u[inside]] - zz) < DEPTH_TOLERANCE * zz
    return float(seen.sum()) / max(1, len(points))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("run", type=Path, help="a finished run folder (server.json, agent_*/submaps)")
    ap.add_argument("--dataset", type=Path, required=True, help="the run's dataset (ground truth)")
    ap.add_argument("--kind", default="replica_multiagent")
    ap.add_argument("--resize", default="320x240", help="frame size the agents mapped at (WxH)")
    ap.add_argument("--config", default=None, help="config for the server's clouds (default: the run's config.yaml)")
    ap.add_argument("--inter-agent", action="store_true", help="only loops between different agents")
    ap.add_argument("--icp-from-truth", action="store_true", help="ICP and the acceptance tests from the true pose")
    ap.add_argument("--color-weight", type=float, default=0.0, help="also RANSAC on FPFH + W x RGB features")
    args = ap.parse_args()

    from cokoslam.agent.agent import render_config
    from cokoslam.config.loader import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.geometry.se3 import invert
    from cokoslam.server.pipeline import ServerPipeline
    from cokoslam.server.registration import _features, _input_clouds, _refine_and_check
    from cokoslam.transport.wire import decode

    server_json = args.run / "server.json"
    if not server_json.is_file():
        print(f"error: {server_json}: missing (is {args.run} a finished run?)", file=sys.stderr)
        return 2
    summary = json.loads(server_json.read_text())
    cfg = load_config(args.config or str(args.run / "config.yaml"), [])
    w, h = (int(x) for x in args.resize.lower().split("x"))
    ds = load_dataset(args.kind, args.dataset, resize=(w, h), stride=cfg.dataset.stride)
    msgs = {(m.agent_id, m.submap_id): m for m in (decode(p.read_bytes()) for p in find_submaps(sorted(args.run.glob("agent_*"))))}
    ref = summary["reference_agent"]
    anchor = {k: ds.relative_gt(ref, m.agent_id) @ ds.agents[m.agent_id].gt_poses[int(m.keyframe_ids[0])] for k, m in msgs.items()}

    def world_pose(agent: int, frame: int) -> np.ndarray:
        return ds.relative_gt(ref, agent) @ ds.agents[agent].gt_poses[frame]

    def spread(ids: np.ndarray) -> list[int]:
        idx = np.unique(np.linspace(0, len(ids) - 1, min(MAX_KEYFRAMES, len(ids))).round().astype(int))
        return [int(ids[i]) for i in idx]

    def overlap(s, t) -> float:
        best = 0.0
        for a, b in ((s, t), (t, s)):  # either keyframe's points seen by the other
            for fa in spread(msgs[a].keyframe_ids):
                pts = _points_world(ds.agents[a[0]][fa], world_pose(a[0], fa))
                for fb in spread(msgs[b].keyframe_ids):
                    best = max(best, _visible_share(pts, ds.agents[b[0]][fb], world_pose(b[0], fb)))
        return best

    def descriptor_similarity(s, t) -> float:
        a, b = msgs[s].keyframe_features, msgs[t].keyframe_features
        a = a / np.linalg.norm(a, axis=1, keepdims=True)
        b = b / np.linalg.norm(b, axis=1, keepdims=True)
        return float((a @ b.T).max())

    pipe = None
    if args.icp_from_truth or args.color_weight > 0:
        import open3d as o3d

        pipe = ServerPipeline.from_config(cfg, args.run / "loops_vs_truth", render_config(cfg), progress=False)
        pipe.submaps.update(msgs)
        p = pipe.p.registration
        reg = o3d.pipelines.registration

    print(f"{args.run}: {summary['loops_proposed']} proposed, {summary['loops_accepted']} accepted; merged {summary['merged_agents']}, "
          f"unmerged {summary['unmerged_agents']}")
    import torch

    print(f"{machine(torch.get_num_threads())}\n")
    head = ["source", "target", "overlap", "descr. sim.", "accepted", "coarse", "keypoint inliers", "fitness", "colour", "pose error",
            "pose-graph weight", "reason"]
    if args.icp_from_truth:
        head += ["from truth: fitness", "colour", "accepted"]
    if args.color_weight > 0:
        head += [f"RGB x {args.color_weight:g}: fitness", "colour", "pose error", "accepted"]
    print("| " + " | ".join(head) + " |\n|" + "---|" * len(head))
    for rec in summary["loops"]:
        s, t = tuple(rec["source"]), tuple(rec["target"])
        if args.inter_agent and s[0] == t[0]:
            continue
        T_true = invert(anchor[t]) @ anchor[s]
        err = pose_error(np.array(rec["T_target_source"]), T_true) if rec["T_target_source"] is not None else None
        colour = "-" if rec.get("color_agreement") is None else f"{rec['color_agreement']:.2f}"
        weight = rec.get("robust_weight")  # the robust kernel's final weight of an accepted loop
        row = [str(s), str(t), f"{overlap(s, t):.2f}", f"{descriptor_similarity(s, t):.3f}", "yes" if rec["accepted"] else "no",
               rec.get("coarse") or "-", "-" if rec.get("keypoint_inliers") is None else str(rec["keypoint_inliers"]),
               "-" if rec.get("fitness") is None else f"{rec['fitness']:.2f}", colour,
               "-" if err is None else f"{err[0]:.1f} cm / {err[1]:.1f}°", "-" if weight is None else f"{weight:.3f}", rec["reason"]]
        if pipe is not None:
            (cs, col_s), (ct, col_t) = pipe.cloud(s), pipe.cloud(t)
            src, tgt, use_colors = _input_clouds(cs, ct, col_s, col_t)
        if args.icp_from_truth:
            at_truth = _refine_and_check(src, tgt, T_true, float("nan"), p, use_colors, time.perf_counter(), check_correction=False)
            row += [f"{at_truth.fitness:.2f}", "-" if at_truth.color_agreement is None else f"{at_truth.color_agreement:.2f}",
                    "yes" if at_truth.accepted else "no"]
        if args.color_weight > 0:
            o3d.utility.random.seed(p.seed)
            sd, sf = _features(src, p)
            td, tf = _features(tgt, p)

            def with_rgb(down, fpfh):
                f = reg.Feature()
                f.data = np.vstack([np.asarray(fpfh.data), args.color_weight * np.asarray(down.colors).T])
                return f

            ransac = reg.registration_ransac_based_on_feature_matching(
                sd, td, with_rgb(sd, sf), with_rgb(td, tf), True, p.ransac_distance, reg.TransformationEstimationPointToPoint(False), 3,
                [reg.CorrespondenceCheckerBasedOnEdgeLength(p.edge_length_ratio), reg.CorrespondenceCheckerBasedOnDistance(p.ransac_distance)],
                reg.RANSACConvergenceCriteria(p.ransac_iterations, p.ransac_confidence))
            res = _refine_and_check(src, tgt, np.asarray(ransac.transformation), float(ransac.fitness), p, use_colors, time.perf_counter(),
                                    check_correction=True)
            e = pose_error(res.T_target_source, T_true)
            row += [f"{res.fitness:.2f}", "-" if res.color_agreement is None else f"{res.color_agreement:.2f}",
                    f"{e[0]:.1f} cm / {e[1]:.1f}°", "yes" if res.accepted else "no"]
        print("| " + " | ".join(row) + " |", flush=True)
    print(f"\noverlap: over pairs of up to {MAX_KEYFRAMES} keyframes per submap, the largest share of one keyframe's depth points "
          f"the other sees within {DEPTH_TOLERANCE:.0%} of their depth (ground truth). pose error: against the true relative anchor pose.")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
