"""Server replay benchmark: feed recorded submaps (.coko files) to the ServerPipeline as a live run
would (interleaved by submap id), then merge, refine and measure against the dataset's ground truth.

Measures: loops proposed / accepted (and, with ground truth, how far each accepted loop is from the
true relative anchor pose), the relative pose error of every merged agent (agent_to_merged vs
ds.relative_gt(reference, agent)), PSNR of the coarse and refined merged maps rendered at the
corrected keyframe poses vs the dataset's images at those frames, next to the agents' own
submap PSNR (each submap alone at its keyframes), and wall time per server stage.
Ground truth is read only here, after the server has finished. With `--registration-only` the
server stops after its loops and the pose graph (no merge, no refinement, no renders): the loop
table, the merged agents' relative pose error and the registration seconds, in a minute or two.

Usage:
    .venv/bin/python benchmarks/bm_server.py out/run_rd_a0 out/run_rd_a1 --dataset out/demo_scene
    .venv/bin/python benchmarks/bm_server.py RUN... --dataset DS --set registration.scene_scale=6 --json
    .venv/bin/python benchmarks/bm_server.py runs/demo-2a --dataset DS --resize 320x240 --registration-only \
        --set registration.icp_iterations=50
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")  # as the coko command: no spinning threads on a shared 2-core machine


def find_submaps(folders: list[Path]) -> list[Path]:
    files = sorted({p for f in folders for p in (Path(f).rglob("*.coko") if Path(f).is_dir() else [Path(f)])})
    if not files:
        raise SystemExit(f"no .coko files under {', '.join(map(str, folders))}")
    return files


def pose_error(T_est: np.ndarray, T_gt: np.ndarray) -> tuple[float, float]:
    from cokoslam.geometry.se3 import invert, rotation_angle_deg

    E = invert(T_gt) @ T_est
    return float(np.linalg.norm(E[:3, 3]) * 100), rotation_angle_deg(E[:3, :3])


def render_psnr(raw: dict, views: list[tuple[object, int, np.ndarray]], ds, render_cfg) -> float:
    """Mean PSNR of the Gaussians `raw` at (intrinsics, frame, T_merged_camera) of agent ... views."""
    import torch

    from cokoslam.agent.rendering import render_gaussians
    from cokoslam.evaluation.image import psnr
    from cokoslam.gaussians.model import sh_to_rgb
    from cokoslam.geometry.se3 import invert

    p = {k: torch.from_numpy(np.ascontiguousarray(v, np.float32)) for k, v in raw.items()}
    vals = []
    with torch.no_grad():
        for intr, agent, frame, T in views:
            out = render_gaussians(p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]), sh_to_rgb(p["f_dc"]),
                                   intr, torch.as_tensor(invert(T), dtype=torch.float32), render_cfg)
            gt = torch.as_tensor(ds.agents[agent][frame].rgb, dtype=torch.float32) / 255.0
            vals.append(psnr(out.rgb, gt))
    return float(np.mean(vals)) if vals else float("nan")


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("runs", nargs="+", type=Path, help="folders (searched recursively) or .coko files")
    ap.add_argument("--dataset", type=Path, required=True, help="the dataset the agents ran on (ground truth for the metrics)")
    ap.add_argument("--kind", default="replica_multiagent")
    ap.add_argument("--resize", default="160x120", help="frame size the agents mapped at (WxH)")
    ap.add_argument("--stride", type=int, default=1, help="the run's dataset.stride (keyframe ids count strided frames; the demo uses 2)")
    ap.add_argument("--config", default="synthetic", help="config name or path (server sections are used)")
    ap.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value (repeatable)")
    ap.add_argument("--out", type=Path, default=None, help="server output folder (default: a temporary one)")
    ap.add_argument("--registration-only", action="store_true", help="stop after the loops and the pose graph (no merge, refinement or renders)")
    ap.add_argument("--json", action="store_true")
    ap.add_argument("-v", "--verbose", action="store_true")
    args = ap.parse_args()
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    from cokoslam.agent.agent import render_config
    from cokoslam.config.loader import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.evaluation.agent_eval import submap_render_metrics
    from cokoslam.gaussians.ply import read_ply
    from cokoslam.geometry.se3 import invert
    from cokoslam.server.pipeline import ServerPipeline
    from cokoslam.transport.wire import decode

    cfg = load_config(args.config, args.overrides)
    w, h = (int(x) for x in args.resize.lower().split("x"))
    ds = load_dataset(args.kind, args.dataset, resize=(w, h), stride=args.stride)
    t0 = time.perf_counter()
    msgs = [decode(p.read_bytes()) for p in find_submaps(args.runs)]
    msgs.sort(key=lambda m: (m.submap_id, m.agent_id))  # a live run's arrival order, roughly
    decode_s = time.perf_counter() - t0

    out_dir = args.out or Path(tempfile.mkdtemp(prefix="bm_server_"))
    rcfg = render_config(cfg)
    server = ServerPipeline.from_config(cfg, out_dir, rcfg, progress=not args.json)
    wall0 = time.perf_counter()
    for m in msgs:
        server.add_submap(m)
    if args.registration_only:
        res = server.solve()
        summary = server._summary(res, server.corrections(), sum(m.n_gaussians for m in msgs), 0, 0)
    else:
        summary = server.finish()
    wall = time.perf_counter() - wall0

    # ----- evaluation (ground truth from here on) -----------------------------------------------
    ref = summary["reference_agent"]
    rpe = {}
    for a, T in summary["agent_to_merged"].items():
        if int(a) != ref:
            rpe[a] = dict(zip(("trans_cm", "rot_deg"), pose_error(np.array(T), ds.relative_gt(ref, int(a)))))
    gt_anchor = {}
    for m in msgs:
        gt_anchor[(m.agent_id, m.submap_id)] = ds.relative_gt(ref, m.agent_id) @ ds.agents[m.agent_id].gt_poses[int(m.keyframe_ids[0])]
    loops = []
    for rec in summary["loops"]:
        s, t = tuple(rec["source"]), tuple(rec["target"])
        T_gt = invert(gt_anchor[t]) @ gt_anchor[s]
        row = {"source": s, "target": t, "accepted": rec["accepted"], "fitness": rec["fitness"], "color": rec["color_agreement"],
               "seconds": rec["seconds"], "reason": rec["reason"], "coarse": rec.get("coarse"), "keypoint_inliers": rec.get("keypoint_inliers"),
               "relative_fitness": rec.get("relative_fitness")}
        if rec["T_target_source"] is not None:
            row["err_cm"], row["err_deg"] = pose_error(np.array(rec["T_target_source"]), T_gt)
        loops.append(row)

    if args.registration_only:
        return _report_registration(args, msgs, summary, loops, rpe, cfg, decode_s, wall)
    corrections = server.corrections()
    views = []
    for a in summary["merged_agents"]:
        frames, poses = server.merged_keyframe_poses(a, corrections)
        intr = next(m.intrinsics for m in msgs if m.agent_id == a)
        views += [(intr, a, f, T) for f, T in zip(frames, poses)]
    psnr_coarse = render_psnr(read_ply(out_dir / "map_coarse.ply"), views, ds, rcfg)
    psnr_refined = render_psnr(read_ply(out_dir / "map.ply"), views, ds, rcfg)
    own = {}
    for a in sorted({m.agent_id for m in msgs}):
        own[a] = submap_render_metrics([m for m in msgs if m.agent_id == a], ds.agents[a], rcfg).psnr
    merged_own = [own[a] for a in summary["merged_agents"]]
    n_views = {a: sum(len(m.keyframe_ids) for m in msgs if m.agent_id == a) for a in summary["merged_agents"]}
    own_mean = float(np.average(merged_own, weights=[n_views[a] for a in summary["merged_agents"]])) if merged_own else float("nan")

    result = {
        "submaps": len(msgs), "agents": sorted({m.agent_id for m in msgs}), "merged_agents": summary["merged_agents"],
        "unmerged_agents": summary["unmerged_agents"], "loops_proposed": summary["loops_proposed"],
        "loops_accepted": summary["loops_accepted"], "loops": loops, "relative_pose_error": rpe,
        "psnr": {"submaps_own": own, "submaps_own_mean_merged": own_mean, "merged_coarse": psnr_coarse, "merged_refined": psnr_refined,
                 "views": len(views)},
        "gaussians": summary["gaussians"], "refine": summary["refine"], "timing_s": summary["timing_s"],
        "wall_s": {"decode": round(decode_s, 2), "server": round(wall, 2)}, "out_dir": str(out_dir),
        "settings": {"scene_scale": cfg.registration.scene_scale, "min_fitness": cfg.registration.min_fitness, "views": cfg.registration.rd_views,
                     "colors": cfg.registration.color_check, "normalize_depth": cfg.registration.rd_normalize_depth,
                     "refine_iterations": cfg.merge.refine_iterations, "refine_lr_colors": cfg.merge.refine_lr_colors,
                     "refine_lr_means": cfg.merge.refine_lr_means, "refine_lr_opacity": cfg.merge.refine_lr_opacities,
                     "ransac_iterations": cfg.registration.ransac_iterations, "max_candidates": cfg.server.max_candidates_per_submap},
    }
    if args.json:
        print(json.dumps(result, indent=1, default=str))
        return 0
    print(f"\n{len(msgs)} submaps from agents {result['agents']}; merged {result['merged_agents']}, unmerged {result['unmerged_agents']}")
    print(f"settings: {result['settings']}")
    print(f"\nloops: {result['loops_proposed']} proposed, {result['loops_accepted']} accepted")
    _print_loops_and_rpe(loops, rpe)
    print(f"\nPSNR on {len(views)} keyframe views: submaps alone {own_mean:.2f} dB (per agent {', '.join(f'{a}: {v:.2f}' for a, v in own.items())}), "
          f"merged coarse {psnr_coarse:.2f} dB, merged refined {psnr_refined:.2f} dB")
    print(f"Gaussians: {summary['gaussians']}; refine: {summary['refine']}")
    print("\nseconds per stage: " + ", ".join(f"{k} {v:.2f}" for k, v in summary["timing_s"].items()) + f"; wall {wall:.1f}")
    print(f"outputs: {out_dir}")
    return 0


def _report_registration(args, msgs, summary, loops, rpe, cfg, decode_s, wall) -> int:  # noqa: ANN001
    import torch
    from _machine import machine

    result = {"submaps": len(msgs), "merged_agents": summary["merged_agents"], "unmerged_agents": summary["unmerged_agents"],
              "loops_proposed": summary["loops_proposed"], "loops_accepted": summary["loops_accepted"], "loops": loops,
              "relative_pose_error": rpe, "timing_s": {k: summary["timing_s"][k] for k in ("loop_detection", "registration", "pose_graph")}, "wall_s": {"decode": round(decode_s, 2), "server": round(wall, 2)},
              "settings": {"icp_iterations": cfg.registration.icp_iterations, "polish_iterations": cfg.registration.polish_iterations},
              "machine": machine(torch.get_num_threads())}
    if args.json:
        print(json.dumps(result, indent=1, default=str))
        return 0
    print(f"machine: {result['machine']}")
    print(f"\n{len(msgs)} submaps; merged {result['merged_agents']}, unmerged {result['unmerged_agents']}; settings {result['settings']}")
    print(f"loops: {result['loops_proposed']} proposed, {result['loops_accepted']} accepted")
    _print_loops_and_rpe(loops, rpe)
    stages = ("loop_detection", "registration", "pose_graph")  # the others run in finish(), not here
    print("\nseconds per stage: " + ", ".join(f"{k} {summary['timing_s'][k]:.2f}" for k in stages) + f"; wall {wall:.1f}")
    return 0


def _print_loops_and_rpe(loops: list[dict], rpe: dict) -> None:
    print(f"{'source':>8} {'target':>8} {'acc':>4} {'coarse':>9} {'kp inl':>6} {'fitness':>8} {'rel fit':>7} {'colour':>7} {'err cm':>7} "
          f"{'err deg':>8} {'s':>6}  reason")
    for r in loops:
        f = lambda x, fmt: "-" if x is None else format(x, fmt)  # noqa: E731
        print(f"{str(r['source']):>8} {str(r['target']):>8} {'yes' if r['accepted'] else 'no':>4} {f(r['coarse'], '>9')} "
              f"{f(r['keypoint_inliers'], '6d')} {f(r['fitness'], '8.3f')} {f(r['relative_fitness'], '7.2f')} {f(r['color'], '7.2f')} {f(r.get('err_cm'), '7.1f')} {f(r.get('err_deg'), '8.2f')} {r['seconds']:6.1f}  {r['reason']}")
    print("\nrelative pose error (agent_to_merged vs ground truth):")
    for a, e in rpe.items():
        print(f"  agent {a}: {e['trans_cm']:.2f} cm, {e['rot_deg']:.3f} deg")


if __name__ == "__main__":
    sys.exit(main())
