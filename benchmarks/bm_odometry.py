"""The tracker's initial pose: Open3D's multi-scale point-to-plane odometry against the agent's own
coarse-to-fine loop over Open3D's one-iteration kernel (`agent/odometry.py`), which stops a scale
when its update is below `min_step` and reuses the previous frame's depth pyramid.

Every consecutive pair of a sequence runs through each variant (the previous frame as target, as
the tracker does), with the shipped iteration caps (100/60/30, coarse to fine). Per variant:
milliseconds per frame, the iterations each scale ran (own loop only), and the error of T_prev_cur
against the ground-truth relative motion (translation in millimetres, rotation in degrees;
median, 90th percentile, max), and failures. Sequences: agent 0 and 1 of the demo scene (every
frame, and agent 1 every 3rd frame: ~3x the motion between frames), and ICL-NUIM's living room
(real-scene geometry, ~2.4 cm a frame) at the icl config's 160x120 and at 320x240 when its folder
is there.

Usage:
    .venv/bin/python benchmarks/bm_odometry.py [--frames 150] [--min-steps 0,1e-6,1e-5,1e-4,1e-3] [--json]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402

CAPS = (100, 60, 30)  # the synthetic config's tracking.odometry_iterations


def sequences(args) -> list[tuple[str, list]]:
    from cokoslam.datasets.registry import load_dataset
    from cokoslam.synth import generate_dataset, matches_manifest

    if not matches_manifest(args.scene, agents=2, frames=300, width=320, height=240, seed=0, depth_noise=False):
        generate_dataset(args.scene, agents=2, frames=300, width=320, height=240, seed=0, progress=False)
    out = []
    for agent, stride in ((0, 1), (1, 1), (1, 3)):
        ds = load_dataset("replica_multiagent", args.scene, resize=(320, 240), stride=stride, frame_limit=args.frames)
        seq = ds.agents[agent]
        out.append((f"demo agent {agent}, every {'frame' if stride == 1 else f'{stride}rd frame'}", [seq[i] for i in range(len(seq))]))
    if args.icl.is_dir():
        for size in ((160, 120), (320, 240)):
            seq = load_dataset("icl", args.icl, resize=size, frame_limit=args.frames).agents[0]
            out.append((f"ICL living room, {size[0]}x{size[1]}", [seq[i] for i in range(len(seq))]))
    else:
        print(f"(no ICL-NUIM folder at {args.icl}: its rows are left out)")
    return out


def run_variant(frames, min_step: float) -> dict:
    from cokoslam.agent.odometry import RGBDOdometry
    from cokoslam.geometry.se3 import invert, rotation_angle_deg

    odo = RGBDOdometry(frames[0].intrinsics.K, iterations=CAPS, min_step=min_step)
    trans, rot, iters, seconds, failures = [], [], [], 0.0, 0
    for prev, cur in zip(frames, frames[1:]):
        t0 = time.perf_counter()
        res = odo.estimate(prev.rgb, prev.depth, cur.rgb, cur.depth)
        seconds += time.perf_counter() - t0
        failures += not res.ok
        E = invert(invert(prev.gt_pose) @ cur.gt_pose) @ res.T_prev_cur
        trans.append(1000 * float(np.linalg.norm(E[:3, 3])))
        rot.append(rotation_angle_deg(E[:3, :3]))
        if res.iterations:
            iters.append(res.iterations)
    trans_a, rot_a = np.array(trans), np.array(rot)
    return {
        "min_step": min_step, "ms_per_frame": 1000 * seconds / len(trans), "failures": failures,
        "iterations": [round(float(x), 1) for x in np.mean(iters, axis=0)] if iters else None,
        "trans_mm": {"median": float(np.median(trans_a)), "p90": float(np.percentile(trans_a, 90)), "max": float(trans_a.max())},
        "rot_deg": {"median": float(np.median(rot_a)), "max": float(rot_a.max())},
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", type=Path, default=Path(".cache/bench_scene"))
    ap.add_argument("--icl", type=Path, default=Path("../shared/data/icl_livingroom1_micro"))
    ap.add_argument("--frames", type=int, default=150, help="frames per sequence (after the stride)")
    ap.add_argument("--min-steps", default="0,1e-6,1e-5,1e-4,1e-3", help="0 = Open3D's multi-scale function")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    from cokoslam.threads import set_open3d_threads

    set_open3d_threads(args.threads)
    min_steps = [float(s) for s in args.min_steps.split(",")]
    results = {}
    for name, frames in sequences(args):
        results[name] = [run_variant(frames, s) for s in min_steps]
    if args.json:
        print(json.dumps({"machine": machine(args.threads), "caps": CAPS, "results": results}, indent=1))
        return
    print(f"odometry caps {'/'.join(map(str, CAPS))} (coarse to fine), {args.frames} frames a sequence\n")
    print("| sequence | variant | ms / frame | vs Open3D | iterations per scale | translation error median / p90 / max [mm] | rotation error median / max [deg] | failures |")
    print("|---|---|---|---|---|---|---|---|")
    for name, rows in results.items():
        base = next((r["ms_per_frame"] for r in rows if r["min_step"] == 0), None)
        for r in rows:
            label = "Open3D multi-scale" if r["min_step"] == 0 else f"own loop, step < {r['min_step']:g}"
            ratio = f"{base / r['ms_per_frame']:.2f}x" if base else "-"
            its = "/".join(f"{x:g}" for x in r["iterations"]) if r["iterations"] else "-"
            t, q = r["trans_mm"], r["rot_deg"]
            print(f"| {name} | {label} | {r['ms_per_frame']:.1f} | {ratio} | {its} | {t['median']:.3f} / {t['p90']:.3f} / {t['max']:.3f} | "
                  f"{q['median']:.4f} / {q['max']:.4f} | {r['failures']} |")
    print(f"\n{machine(args.threads)}")


if __name__ == "__main__":
    main()
