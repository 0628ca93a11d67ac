"""Agent throughput benchmark: frames per second, seconds per frame by stage, ATE and keyframe PSNR.

Runs agent 0 of the demo scene (made with `coko synth` into a cache folder if missing), every frame,
with the CPU default config (`synthetic`) and, in the same run, the previous CPU default (every
frame mapped at 160x120, 30 Adam tracking steps from Open3D odometry) for a ratio. Quality: ATE,
the submaps at their keyframes, and the union of the agent's submaps at its held-out test views
(frames it never saw): PSNR over whole images, over the pixels the map covers (alpha >= 0.95), and
the covered fraction, which tell holes from fit. Torch and OpenMP
are limited to one thread (`--threads` to change). Prints a table and the machine.

Usage:
    .venv/bin/python benchmarks/bm_agent.py                 # 120 frames of agent 0
    .venv/bin/python benchmarks/bm_agent.py --frames 300 --json
    .venv/bin/python benchmarks/bm_agent.py --variants avx2,new      # AVX2 vs the best kernels (AVX-512 here)
    .venv/bin/python benchmarks/bm_agent.py --variants new  # only the current default
    .venv/bin/python benchmarks/bm_agent.py --variants overlap,new  # mapping thread vs sequential
    .venv/bin/python benchmarks/bm_agent.py --variants new --variant "finalize 200:compaction.finalize_iterations=200"

With `overlap` the agent maps on a second thread (agent.overlap_mapping), so with `--threads 1`
it uses two cores; its stage seconds overlap in time, and `waiting_for_mapping` is the time
tracking waited for the map. frames/s is wall time.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402

# The previous CPU default (before Gauss-Newton tracking and 320x240 mapping), as overrides of today's
# `synthetic` config: what BENCHMARKS.md measured at 1.10 frames/s (every 3rd frame) before.
PREVIOUS_DEFAULT = [
    "dataset.resize=[160,120]",
    "tracking.iterations=30", "tracking.lr_rotation=0.001", "tracking.lr_translation=0.005",
    "tracking.gn_iterations=0", "tracking.odometry=open3d", "tracking.select_init=true",
    "mapping.iterations=30", "mapping.new_submap_iterations=300", "mapping.new_submap_points=4000",
    "mapping.new_submap_gradient_points=400", "mapping.keyframes_per_iteration=3",
    "compaction.finalize_iterations=300", "compaction.finalize_keyframes_per_iteration=null",
]

VARIANTS = {
    "new": ("CPU default (synthetic)", []),
    # Mapping on a thread beside tracking: a second core when --threads 1 (one per thread).
    "overlap": ("CPU default, mapping thread beside tracking", ["agent.overlap_mapping=true"]),
    "previous": ("previous CPU default (160x120, Adam tracking)", PREVIOUS_DEFAULT),
    # The descriptor's matrix products in float32 and in bfloat16 (keyframing.descriptor_precision).
    "fp32": ("CPU default, float32 descriptor", ["keyframing.descriptor_precision=float32"]),
    "bf16": ("CPU default, bfloat16 descriptor", ["keyframing.descriptor_precision=bfloat16"]),
    # `simd=LEVEL` is not a config key: it caps the compositing kernels' instruction set.
    "avx2": ("CPU default, AVX2 compositing kernels", ["simd=avx2"]),
    # A keyframe seeds its edge pixels and a quarter of its other unexplained pixels (mapping.keyframe_seed_fraction).
    "sparse": ("CPU default, keyframe seeds: edges + a quarter of the rest", ["mapping.keyframe_seed_fraction=0.25"]),
}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--agent", type=int, default=0)
    ap.add_argument("--scene", type=Path, default=Path(".cache/bench_scene"))
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--variants", default="new,previous", help="comma-separated: " + ", ".join(VARIANTS))
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="extra override for every variant")
    ap.add_argument("--variant", action="append", default=[], metavar="LABEL:KEY=VALUE[;KEY=VALUE]",
                    help="an extra variant after --variants (e.g. a point of a budget curve)")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = str(args.threads)
    import torch

    torch.set_num_threads(args.threads)
    from cokoslam.agent.agent import render_config
    from cokoslam.agent.run import run_agent
    from cokoslam.config import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.evaluation.agent_eval import agent_held_out_views, submap_held_out_metrics, submap_render_metrics, trajectory_ate_cm
    from cokoslam.synth import generate_dataset, matches_manifest

    if not matches_manifest(args.scene, agents=2, frames=300, width=320, height=240, seed=0, depth_noise=False):
        generate_dataset(args.scene, agents=2, frames=300, width=320, height=240, seed=0, progress=False)
    variants = [VARIANTS[key.strip()] for key in args.variants.split(",") if key.strip()]
    for spec in args.variant:
        label, _, sets = spec.partition(":")
        variants.append((label, [x for x in sets.split(";") if x]))
    from cokoslam.rasterizer._backend import native_module

    native = native_module()
    rows = []
    for name, overrides in variants:
        simd = [x.partition("=")[2] for x in overrides if x.startswith("simd=")]
        overrides = [x for x in overrides if not x.startswith("simd=")]
        if simd:
            native._set_simd_level(simd[-1])
        cfg = load_config("synthetic", [f"dataset.path={args.scene}", f"dataset.frame_limit={args.frames}", f"raster.num_threads={args.threads}",
                                        *overrides, *args.set])
        ds = load_dataset(cfg.dataset.kind, args.scene, resize=cfg.dataset.resize, stride=cfg.dataset.stride, frame_limit=args.frames)
        seq = ds.agents[args.agent]
        with tempfile.TemporaryDirectory() as tmp:
            result, agent, writer = run_agent(cfg, seq, args.agent, Path(tmp), "bench", progress=False)
            render = submap_render_metrics(writer.messages, seq, render_config(cfg)).to_dict()
            views = agent_held_out_views(agent.poses, ds, args.agent)
            held_out = submap_held_out_metrics(writer.messages, views, ds.test_views[args.agent].frames if views else None,
                                               render_config(cfg)).to_dict()
        stages = {k: v["seconds"] / result.frames for k, v in agent.timer.as_dict().items()}
        w, h = seq.intrinsics.width, seq.intrinsics.height
        kernels = native._simd_variant()
        if simd:
            native._set_simd_level("avx512")  # back to the best the CPU has
        rows.append({"variant": name, "simd": kernels, "mapping_size": f"{w}x{h}", "stride": cfg.dataset.stride, "frames": result.frames,
                     "keyframes": result.keyframes, "submaps": result.submaps, "gaussians_sent": result.gaussians_sent,
                     "seconds": round(result.seconds, 2), "fps": round(result.frames / result.seconds, 3),
                     "ate_cm": trajectory_ate_cm(agent.poses, seq), "keyframe_psnr": render.get("psnr"),
                     "held_out_psnr": held_out.get("psnr"), "held_out_views": held_out["views"],
                     "held_out_covered_psnr": held_out.get("covered_psnr"), "held_out_coverage": held_out.get("coverage"), "s_per_frame": stages})
    if args.json:
        print(json.dumps({"machine": machine(args.threads), "rows": rows}, indent=2))
        return 0
    print(f"machine: {machine(args.threads)}")
    print(f"agent {args.agent} of {args.scene}, {args.frames} frames\n")
    stages = sorted({s for r in rows for s in r["s_per_frame"]})
    print("| variant | kernels | mapped at | frames | keyframes | Gaussians sent | frames/s | ATE [cm] | keyframe PSNR [dB] | held-out PSNR [dB] (views) | held-out, covered pixels [dB] | covered | "
          + " | ".join(f"{s} [s/frame]" for s in stages) + " |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|" + "---|" * len(stages))
    for r in rows:
        held = "- | - | -" if r["held_out_psnr"] is None else (
            f"{r['held_out_psnr']:.2f} ({r['held_out_views']}) | {r['held_out_covered_psnr']:.2f} | {100 * r['held_out_coverage']:.1f} %")
        print(f"| {r['variant']} | {r['simd']} | {r['mapping_size']} | {r['frames']} | {r['keyframes']} | {r['gaussians_sent']:,} | {r['fps']:.2f} | "
              f"{r['ate_cm']:.2f} | {r['keyframe_psnr']:.2f} | {held} | " + " | ".join(f"{r['s_per_frame'].get(s, 0):.3f}" for s in stages) + " |")
    if len(rows) > 1:
        base = rows[-1]
        for r in rows[:-1]:
            print(f"\nframes/s {r['variant']} / {base['variant']}: {r['fps'] / base['fps']:.2f}x")
            for s in stages:
                if base["s_per_frame"].get(s) and r["s_per_frame"].get(s):
                    print(f"  {s}: {base['s_per_frame'][s] / r['s_per_frame'][s]:.2f}x faster")
    return 0


if __name__ == "__main__":
    sys.exit(main())
