"""Tracking kernel benchmark: one Gauss-Newton pass (native normal equations of the pose) against
one photometric Adam step (render forward + backward to the camera-frame means), in the same run.

Scene: `make_room_scene` (the rasterizer benchmark's room, rasterizer/benchmark.py), camera-frame
Gaussians, targets = the scene's own render. Each row: best and median of `--repeats` calls after
one warm-up, in ms. The CPU default runs its Gauss-Newton passes on every 4th row and column
(`tracking.gn_pixel_step=4`), so that column is the one to compare with an Adam step.

Usage:
    .venv/bin/python benchmarks/bm_tracking.py            # 1 thread
    .venv/bin/python benchmarks/bm_tracking.py --threads 2 --json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402

CASES = ((10_000, 160, 120), (30_000, 320, 240), (50_000, 320, 240), (50_000, 640, 480))


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    from cokoslam.geometry.torch_ops import transform_gaussians
    from cokoslam.rasterizer import Camera, RasterSettings, render
    from cokoslam.rasterizer.benchmark import make_room_scene
    from cokoslam.rasterizer.pose_gn import PoseGNWeights, pose_normal_equations

    def timed(fn) -> tuple[float, float]:  # noqa: ANN001
        fn()
        ts = []
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            fn()
            ts.append(1e3 * (time.perf_counter() - t0))
        return min(ts), statistics.median(ts)

    rows = []
    for n, w, h in CASES:
        means, quats, scales, opac, colors, cam = make_room_scene(n, w, h)
        mc, qc = transform_gaussians(cam.viewmat, means, quats)
        ident = Camera(torch.eye(4), cam.fx, cam.fy, cam.cx, cam.cy, w, h)
        settings = RasterSettings(num_threads=args.threads)
        with torch.no_grad():
            out = render(mc, qc, scales, opac, colors, ident, settings)
        gt_rgb, gt_depth = out.rgb.clone(), out.depth.clone()

        def adam_step() -> None:
            m = mc.clone().requires_grad_(True)
            r = render(m, qc, scales, opac, colors, ident, settings)
            loss = (r.rgb - gt_rgb).abs().sum() + (r.depth - gt_depth).abs().sum()
            loss.backward()

        row = {"gaussians": n, "image": f"{w}x{h}", "adam_step_ms": timed(adam_step)}
        for step in (1, 2, 4):
            weights = PoseGNWeights(pixel_step=step)
            row[f"gn_pass_step{step}_ms"] = timed(lambda: pose_normal_equations(mc, qc, scales, opac, colors, ident, settings,
                                                                                 gt_rgb, gt_depth, weights))
        rows.append(row)
    if args.json:
        print(json.dumps({"machine": machine(args.threads), "rows": rows}, indent=2))
        return 0
    print(f"machine: {machine(args.threads)}\nms, best (median) of {args.repeats}\n")
    print("| Gaussians | image | Adam step (fwd+bwd) | GN pass, every pixel | every 2nd row/column | every 4th | every 4th / Adam step |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        a, g1, g2, g4 = r["adam_step_ms"], r["gn_pass_step1_ms"], r["gn_pass_step2_ms"], r["gn_pass_step4_ms"]
        print(f"| {r['gaussians']:,} | {r['image']} | {a[0]:.1f} ({a[1]:.1f}) | {g1[0]:.1f} ({g1[1]:.1f}) | {g2[0]:.1f} ({g2[1]:.1f}) | "
              f"{g4[0]:.1f} ({g4[1]:.1f}) | {g4[0] / a[0]:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
