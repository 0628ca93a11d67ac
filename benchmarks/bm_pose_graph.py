"""The pose graph's noise model against ground truth: finished runs' loops and odometry re-solved.

For each finished run (server.json, agent_*/submaps, config.yaml), with the dataset's ground truth:

1. **Calibration.** Every odometry edge (consecutive anchors of one agent, as the agent sent them)
   and every accepted loop (its T_target_source) against the true relative anchor pose: the error
   (cm, degrees) and its chi-square under the run's noise model, e^T I e with e = Log(T^-1 T_true)
   in the factor's (rotation, translation) coordinates. A calibrated model gives a mean chi-square
   of about 6 (6 degrees of freedom); far above means overconfident.
2. **Re-solve.** The same graph (the run's anchors and accepted loops, nothing re-registered)
   solved with each noise model of the grid: the registration information alone or with an error
   floor added to its covariance (pose_graph.loop_sigma_trans / loop_sigma_rot), and odometry
   sigmas as shipped or as given. Reported: the merged anchors' error against the truth (RMS over
   every merged submap, in the merged frame, whose root is fixed), and each agent's relative pose
   error (its first submap's correction against the true agent-to-reference pose, as metrics.json's
   merge.relative_pose_error).

Each loop's information is read from server.json when the run recorded it; otherwise it is
recomputed the way registration makes it (ICP from the recorded pose on the server's own clouds).
Nothing is rendered or refined: a few seconds per run plus the clouds of the loops' submaps.

Usage:
    .venv/bin/python benchmarks/bm_pose_graph.py runs/demo-3b=~/.cache/coko-slam/scenes/demo-3a-300f-320x240-s0 \\
        runs/four-4b=~/.cache/coko-slam/scenes/four-4a-300f-320x240-s0 [--floors 0,0.005,0.01,0.02,0.04] [--json]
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


def log_se3(T: np.ndarray) -> np.ndarray:
    """GTSAM Pose3.Logmap order (rotation vector, translation part of the twist)."""
    import gtsam

    return np.asarray(gtsam.Pose3.Logmap(gtsam.Pose3(T)))


def load_run(run: Path, dataset: Path, kind: str, resize: str, recompute: bool) -> dict:
    """Anchors, loops with their information, and the ground-truth anchors (in the reference agent's frame)."""
    from cokoslam.agent.agent import render_config
    from cokoslam.config.loader import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.server.pipeline import ServerPipeline
    from cokoslam.server.registration import register_from_guess
    from cokoslam.transport.wire import decode

    summary = json.loads((run / "server.json").read_text())
    cfg = load_config(str(run / "config.yaml"), [])
    w, h = (int(x) for x in resize.lower().split("x"))
    ds = load_dataset(kind, dataset, resize=(w, h), stride=cfg.dataset.stride)
    msgs = {(m.agent_id, m.submap_id): m for m in (decode(p.read_bytes()) for p in find_submaps(sorted(run.glob("agent_*"))))}
    ref = summary["reference_agent"]
    truth = {k: ds.relative_gt(ref, m.agent_id) @ ds.agents[m.agent_id].gt_poses[int(m.keyframe_ids[0])] for k, m in msgs.items()}
    pipe = None
    loops = []
    t0 = time.perf_counter()
    for rec in summary["loops"]:
        if not rec["accepted"]:
            continue
        s, t = tuple(rec["source"]), tuple(rec["target"])
        T = np.array(rec["T_target_source"])
        info = rec.get("information")
        if info is None or recompute:
            if pipe is None:
                pipe = ServerPipeline.from_config(cfg, run / "pose_graph_check", render_config(cfg), progress=False)
                pipe.submaps.update(msgs)
            (cs, col_s), (ct, col_t) = pipe.cloud(s), pipe.cloud(t)
            info = register_from_guess(cs, ct, T, pipe.p.registration, col_s, col_t).information
        loops.append({"source": s, "target": t, "T": T, "information": np.asarray(info, dtype=np.float64)})
    return {"run": run, "cfg": cfg, "ref": ref, "anchors": {k: m.anchor_pose for k, m in msgs.items()}, "truth": truth, "loops": loops,
            "agent_truth": {a: ds.relative_gt(ref, a) for a in {k[0] for k in msgs}}, "seconds": time.perf_counter() - t0}


def calibration(data: dict, graph) -> dict:
    """Errors of the odometry edges and the loops against the truth, and their chi-square under `graph`'s model."""
    from cokoslam.geometry.se3 import invert

    truth = data["truth"]
    odo = []
    for a, b, T_ab in graph._odometry_edges():
        e = log_se3(invert(T_ab) @ invert(truth[a]) @ truth[b])
        odo.append((*pose_error(T_ab, invert(truth[a]) @ truth[b]), float(e @ np.diag(graph.odo_sigmas**-2.0) @ e)))
    loops = []
    for lp in data["loops"]:
        T_true = invert(truth[lp["target"]]) @ truth[lp["source"]]
        e = log_se3(invert(lp["T"]) @ T_true)
        loops.append((*pose_error(lp["T"], T_true), float(e @ graph.loop_information(lp["information"]) @ e), lp["source"], lp["target"]))
    return {"odometry": odo, "loops": loops}


def solve(data: dict, graph_kwargs: dict) -> dict:
    """Solve the run's graph with a noise model; errors of the merged anchors against the truth."""
    from cokoslam.geometry.se3 import invert
    from cokoslam.server.pose_graph import LoopEdge, PoseGraph

    graph = PoseGraph(**graph_kwargs)
    for k, A in data["anchors"].items():
        graph.add_submap(k[0], k[1], A)
    for lp in data["loops"]:
        graph.add_loop(LoopEdge(lp["source"], lp["target"], lp["T"], lp["information"]))
    res = graph.solve(data["ref"])
    truth = data["truth"]
    root = (data["ref"], min(s for a, s in data["anchors"] if a == data["ref"]))
    errs = {}
    for n, M in res.poses.items():
        est, gt = invert(res.poses[root]) @ M, invert(truth[root]) @ truth[n]
        errs[n] = pose_error(est, gt)
    rpe = {}
    for a in res.merged_agents:
        if a == data["ref"]:
            continue
        first = (a, min(s for b, s in data["anchors"] if b == a))
        rpe[a] = pose_error(res.poses[first] @ invert(data["anchors"][first]), data["agent_truth"][a])  # as metrics.json's
    trans = np.array([e[0] for e in errs.values()])
    return {"graph": graph, "merged": res.merged_agents, "anchor_rms_cm": float(np.sqrt(np.mean(trans**2))) if len(trans) else float("nan"),
            "anchor_max_cm": float(trans.max()) if len(trans) else float("nan"), "rpe": rpe,
            "weights": res.loop_weights}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="RUN=DATASET pairs: a finished run folder and the dataset it ran on")
    ap.add_argument("--kind", default="replica_multiagent")
    ap.add_argument("--resize", default="320x240")
    ap.add_argument("--floors", default="0,0.005,0.01,0.02,0.04", help="loop translation floors [m] (rotation floor = floor x --rot-per-m)")
    ap.add_argument("--rot-per-m", type=float, default=0.1, help="loop rotation floor [rad] per metre of translation floor")
    ap.add_argument("--odometry", default="0.01:0.02,0.002:0.005", help="odometry sigmas rot[rad]:trans[m], comma-separated")
    ap.add_argument("--recompute", action="store_true", help="recompute the loop information even where server.json has it")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()

    import torch

    floors = [float(x) for x in args.floors.split(",")]
    odometry = [tuple(float(v) for v in x.split(":")) for x in args.odometry.split(",")]
    datas = []
    for spec in args.runs:
        run, _, dataset = spec.partition("=")
        if not dataset:
            print(f"error: {spec}: expected RUN=DATASET", file=sys.stderr)
            return 2
        run = Path(run).expanduser()
        if not (run / "server.json").is_file():
            print(f"error: {run / 'server.json'}: missing (is {run} a finished run?)", file=sys.stderr)
            return 2
        datas.append(load_run(run, Path(dataset).expanduser(), args.kind, args.resize, args.recompute))

    out = {"machine": machine(torch.get_num_threads()), "runs": []}
    print(out["machine"])
    for d in datas:
        g = d["cfg"].pose_graph
        shipped = {"robust_kernel": g.robust_kernel, "kernel_scale": g.kernel_scale, "odometry_sigma_rot": g.odometry_sigma_rot,
                   "odometry_sigma_trans": g.odometry_sigma_trans, "max_iterations": g.max_iterations}
        base = solve(d, shipped)
        cal = calibration(d, base["graph"])
        odo, loops = np.array([r[:3] for r in cal["odometry"]]), np.array([r[:3] for r in cal["loops"]])
        row = {"run": str(d["run"]), "loops": len(d["loops"]), "odometry_edges": len(odo), "information_seconds": round(d["seconds"], 1),
               "odometry_error": {"rms_cm": float(np.sqrt((odo[:, 0] ** 2).mean())), "rms_deg": float(np.sqrt((odo[:, 1] ** 2).mean())),
                                  "mean_chi2": float(odo[:, 2].mean())} if len(odo) else None,
               "loop_error": {"median_cm": float(np.median(loops[:, 0])), "median_deg": float(np.median(loops[:, 1])),
                              "median_chi2": float(np.median(loops[:, 2]))} if len(loops) else None,
               "loops_detail": [{"source": r[3], "target": r[4], "cm": r[0], "deg": r[1], "chi2": r[2]} for r in cal["loops"]],
               "grid": []}
        for o_rot, o_trans in odometry:
            for f in floors:
                kw = dict(shipped, odometry_sigma_rot=o_rot, odometry_sigma_trans=o_trans, loop_sigma_trans=f, loop_sigma_rot=f * args.rot_per_m)
                r = solve(d, kw)
                row["grid"].append({"odometry_sigma_rot": o_rot, "odometry_sigma_trans": o_trans, "loop_sigma_trans": f,
                                    "loop_sigma_rot": f * args.rot_per_m, "merged": r["merged"], "anchor_rms_cm": r["anchor_rms_cm"],
                                    "anchor_max_cm": r["anchor_max_cm"], "rpe_cm": {a: e[0] for a, e in r["rpe"].items()},
                                    "low_weight_loops": sum(w < 0.5 for w in r["weights"].values())})
        out["runs"].append(row)
        if args.json:
            continue
        print(f"\n## {d['run']}: {row['loops']} accepted loops, {row['odometry_edges']} odometry edges "
              f"(loop information {'read from server.json' if not args.recompute and d['seconds'] < 1 else 'recomputed'}, {d['seconds']:.0f} s)")
        if row["odometry_error"]:
            o = row["odometry_error"]
            print(f"odometry edges vs truth: RMS {o['rms_cm']:.2f} cm / {o['rms_deg']:.3f}°, mean chi-square under the run's model "
                  f"{o['mean_chi2']:.2f} (6 = calibrated)")
        print("accepted loops vs truth (chi-square under the run's model, registration information alone):")
        for lr in row["loops_detail"]:
            print(f"  {lr['source']} -> {lr['target']}: {lr['cm']:.1f} cm / {lr['deg']:.2f}°, chi-square {lr['chi2']:.0f}")
        print("\n| odometry sigma rot / trans | loop floor trans / rot | merged | anchors RMS [cm] | anchors max [cm] | "
              "relative pose error per agent [cm] | loops weighted < 0.5 |\n|---|---|---|---|---|---|---|")
        for gr in row["grid"]:
            print(f"| {gr['odometry_sigma_rot']:g} rad / {gr['odometry_sigma_trans'] * 100:g} cm | {gr['loop_sigma_trans'] * 100:g} cm / "
                  f"{gr['loop_sigma_rot']:g} rad | {gr['merged']} | {gr['anchor_rms_cm']:.2f} | {gr['anchor_max_cm']:.2f} | "
                  f"{', '.join(f'{a}: {v:.2f}' for a, v in gr['rpe_cm'].items())} | {gr['low_weight_loops']} |")
    if args.json:
        print(json.dumps(out, indent=1, default=str))
    elif len(datas) > 1:
        print("\n## mean over the runs\n\n| odometry sigma rot / trans | loop floor trans | anchors RMS [cm], mean | worst run's anchors RMS [cm] |"
              "\n|---|---|---|---|")
        for i, gr in enumerate(out["runs"][0]["grid"]):
            vals = [r["grid"][i]["anchor_rms_cm"] for r in out["runs"]]
            print(f"| {gr['odometry_sigma_rot']:g} / {gr['odometry_sigma_trans'] * 100:g} cm | {gr['loop_sigma_trans'] * 100:g} cm | "
                  f"{np.mean(vals):.2f} | {np.max(vals):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
