"""How accurate is a loop's pose, and what limits it: finished runs' accepted loops re-refined.

Every accepted loop of each run is refined again from its recorded pose by the registration's
fine stage (coarse-to-fine point-to-plane ICP, server/registration.py) on clouds built in several
ways, and each result is compared with the true relative anchor pose:

- `as run`: the loop's recorded pose (what the pose graph got);
- `refit`: the same clouds and today's registration from the recorded pose (with the polish,
  registration.polish_iterations, unless the run's config turns it off); `nopolish`: without it;
- `views=N`: rd clouds fused from N keyframe renders instead of the run's registration.rd_views;
- `alpha=A`: rd clouds keep pixels with alpha >= A (the run's registration.rd_min_alpha otherwise);
- `normalized`: rd clouds with the rendered depth divided by alpha;
- `scale=S`: the fine stage's voxels and distances as at registration.scene_scale = S (finer clouds);
- `colored`: Open3D's coloured ICP (Park et al. 2017) as the last stage, geometry and colour;
- `polish=V:D/V:D...`: from the recorded pose, further point-to-plane ICP stages at voxel V and
  distance D (metres), at most `--polish-iterations` each (finer stages after the shipped ones).

Then each variant's loops replace the run's in its pose graph (bm_pose_graph.py's re-solve), so a
more accurate loop shows up where it matters: the merged anchors' error against the truth.
Nothing is rendered but the clouds; about a minute a run.

Usage:
    .venv/bin/python benchmarks/bm_loop_accuracy.py runs/demo-3b=~/.cache/coko-slam/scenes/demo-3a-300f-320x240-s0 \\
        [--variants "as run,refit,views=1,colored"]
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402
from bm_pose_graph import load_run, solve  # noqa: E402
from bm_server import find_submaps, pose_error  # noqa: E402

DEFAULT_VARIANTS = "as run,nopolish,refit,polish=0.02:0.02,views=16,alpha=0.99,scale=4"  # scale=2: ~50 s a loop


def colored_refit(src_pts, tgt_pts, src_col, tgt_col, T0: np.ndarray, p) -> np.ndarray:
    """The shipped coarse-to-fine point-to-plane stages, then coloured ICP at the finest."""
    import open3d as o3d

    from cokoslam.server.registration import _input_clouds

    reg = o3d.pipelines.registration
    src, tgt, use_colors = _input_clouds(src_pts, tgt_pts, src_col, tgt_col)
    src, tgt = src.full(), tgt.full()  # Open3D clouds: their downsampled copies get normals below
    T = T0.copy()
    for factor, voxel in ((4.0, p.voxel_size / 2), (2.0, p.voxel_size / 2), (1.0, p.voxel_size / 4)):
        s, t = src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)
        t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius, max_nn=30))
        T = np.asarray(reg.registration_icp(s, t, factor * p.icp_distance, T, reg.TransformationEstimationPointToPlane(),
                                            reg.ICPConvergenceCriteria(1e-6, 1e-6, p.icp_iterations)).transformation).copy()
    if not use_colors:
        return T
    s.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius, max_nn=30))
    return np.asarray(reg.registration_colored_icp(s, t, p.icp_distance, T, reg.TransformationEstimationForColoredICP(),
                                                   reg.ICPConvergenceCriteria(1e-6, 1e-6, p.icp_iterations)).transformation).copy()


def polish_refit(src_pts, tgt_pts, T0: np.ndarray, stages: list[tuple[float, float]], normal_radius: float, iterations: int) -> np.ndarray:
    """Point-to-plane ICP from T0 through `stages` of (voxel, distance) in metres."""
    import open3d as o3d

    from cokoslam.server.registration import _input_clouds

    reg = o3d.pipelines.registration
    src, tgt, _ = _input_clouds(src_pts, tgt_pts, None, None)
    src, tgt = src.full(), tgt.full()
    T = T0.copy()
    for voxel, distance in stages:
        s, t = src.voxel_down_sample(voxel), tgt.voxel_down_sample(voxel)
        t.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=normal_radius, max_nn=30))
        T = np.asarray(reg.registration_icp(s, t, distance, T, reg.TransformationEstimationPointToPlane(),
                                            reg.ICPConvergenceCriteria(1e-6, 1e-6, iterations)).transformation).copy()
    return T


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", help="RUN=DATASET pairs: a finished run folder and the dataset it ran on")
    ap.add_argument("--kind", default="replica_multiagent")
    ap.add_argument("--resize", default="320x240")
    ap.add_argument("--variants", default=DEFAULT_VARIANTS)
    ap.add_argument("--polish-iterations", type=int, default=30, help="ICP iterations per polish stage at most")
    args = ap.parse_args()

    import torch

    from cokoslam.agent.agent import render_config
    from cokoslam.geometry.se3 import invert
    from cokoslam.server.pipeline import ServerPipeline
    from cokoslam.server.registration import register_from_guess
    from cokoslam.transport.wire import decode

    variants = [v.strip() for v in args.variants.split(",") if v.strip()]
    print(machine(torch.get_num_threads()))
    table = {v: {"errors": [], "anchors": []} for v in variants}
    for spec in args.runs:
        run, _, dataset = spec.partition("=")
        data = load_run(Path(run).expanduser(), Path(dataset).expanduser(), args.kind, args.resize, recompute=False)
        cfg = data["cfg"]
        base = ServerPipeline.from_config(cfg, Path("/tmp/bm_loop_accuracy"), render_config(cfg), progress=False)
        base.submaps.update({(m.agent_id, m.submap_id): m for m in (decode(p.read_bytes()) for p in find_submaps(sorted(data["run"].glob("agent_*"))))})
        shipped = {"robust_kernel": cfg.pose_graph.robust_kernel, "kernel_scale": cfg.pose_graph.kernel_scale,
                   "odometry_sigma_rot": cfg.pose_graph.odometry_sigma_rot, "odometry_sigma_trans": cfg.pose_graph.odometry_sigma_trans,
                   "max_iterations": cfg.pose_graph.max_iterations}
        print(f"\n## {data['run']}: {len(data['loops'])} accepted loops")
        print("| variant | loop error median [cm] | quartiles [cm] | median [deg] | anchors RMS [cm] | relative pose error [cm] | s |\n"
              "|---|---|---|---|---|---|---|")
        for v in variants:
            t0 = time.perf_counter()
            pipe = base
            if v.startswith(("views=", "alpha=", "normalized", "scale=", "nopolish")):
                key, _, val = v.partition("=")
                if key == "nopolish":
                    change = {"registration": dataclasses.replace(base.p.registration, polish_iterations=0)}
                elif key == "views":
                    change = {"rd_views": int(val)}
                elif key == "alpha":
                    change = {"rd_min_alpha": float(val)}
                elif key == "scale":  # the fine stage's distances and voxels as at registration.scene_scale = val
                    change = {"registration": base.p.registration.scaled(float(val) / cfg.registration.scene_scale)}
                else:
                    change = {"rd_normalize_depth": True}
                pipe = ServerPipeline(dataclasses.replace(base.p, **change), Path("/tmp/bm_loop_accuracy"), base.render_cfg, progress=False)
                pipe.submaps.update(base.submaps)
            loops = []
            for lp in data["loops"]:
                if v == "as run":
                    T = lp["T"]
                    info = lp["information"]
                elif v.startswith("polish="):
                    stages = [tuple(float(x) for x in st.split(":")) for st in v.partition("=")[2].split("/")]
                    (cs, _), (ct, _) = pipe.cloud(lp["source"]), pipe.cloud(lp["target"])
                    T = polish_refit(cs, ct, lp["T"], stages, pipe.p.registration.normal_radius / 4, args.polish_iterations)
                    info = lp["information"]
                else:
                    (cs, col_s), (ct, col_t) = pipe.cloud(lp["source"]), pipe.cloud(lp["target"])
                    res = register_from_guess(cs, ct, lp["T"], pipe.p.registration, col_s, col_t)
                    T, info = res.T_target_source, res.information
                    if v == "colored":
                        T = colored_refit(cs, ct, col_s, col_t, lp["T"], pipe.p.registration)
                truth = invert(data["truth"][lp["target"]]) @ data["truth"][lp["source"]]
                loops.append({**lp, "T": T, "information": info, "error": pose_error(T, truth)})
            res = solve({**data, "loops": loops}, shipped)
            err = np.array([lp["error"] for lp in loops])
            table[v]["errors"] += list(err[:, 0])
            table[v]["anchors"].append(res["anchor_rms_cm"])
            q = np.percentile(err[:, 0], [25, 75])
            print(f"| {v} | {np.median(err[:, 0]):.2f} | {q[0]:.2f}-{q[1]:.2f} | {np.median(err[:, 1]):.3f} | {res['anchor_rms_cm']:.2f} | "
                  f"{', '.join(f'{a}: {e[0]:.2f}' for a, e in res['rpe'].items())} | {time.perf_counter() - t0:.0f} |", flush=True)
    if len(args.runs) > 1:
        print("\n## all runs\n\n| variant | loop error median [cm] | anchors RMS per run [cm] | mean |\n|---|---|---|---|")
        for v in variants:
            a = table[v]["anchors"]
            print(f"| {v} | {np.median(table[v]['errors']):.2f} | {' / '.join(f'{x:.2f}' for x in a)} | {np.mean(a):.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
