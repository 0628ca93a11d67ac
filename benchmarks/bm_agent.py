"""Agent throughput benchmark: frames per second and seconds per stage of one agent, on one core.

Runs one agent of a synthetic scene (made with `coko synth` into a cache folder if missing) with
the CPU default config (`synthetic`) and, in the same run, the MAGiC-SLAM-like baseline keyframing
(every 5th frame, a new submap every 50 frames, no compaction) for a ratio. Torch and OpenMP are
limited to one thread (the target is 2 frames per second on one core). Prints a table and the
machine.

Usage:
    .venv/bin/python benchmarks/bm_agent.py                 # 120 frames of agent 0
    .venv/bin/python benchmarks/bm_agent.py --frames 300 --json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path


def machine() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import torch

    return f"{model}, {os.cpu_count()} cores, 1 thread used, torch {torch.__version__}, Python {platform.python_version()}"


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=120)
    ap.add_argument("--scene", type=Path, default=Path(".cache/bench_scene"))
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    os.environ["OMP_NUM_THREADS"] = "1"
    import torch

    torch.set_num_threads(1)
    from cokoslam.agent.run import run_agent
    from cokoslam.config import load_config
    from cokoslam.datasets import load_dataset
    from cokoslam.synth import generate_dataset, matches_manifest

    if not matches_manifest(args.scene, agents=2, frames=300, width=320, height=240, seed=0, depth_noise=False):
        generate_dataset(args.scene, agents=2, frames=300, width=320, height=240, seed=0, progress=False)
    variants = {
        "coko (feature KF + compaction)": [],
        "baseline (every 5th, no compaction)": ["keyframing.mode=every_n", "compaction.enabled=false"],
    }
    rows = []
    for name, overrides in variants.items():
        cfg = load_config("synthetic", [f"dataset.path={args.scene}", f"dataset.frame_limit={args.frames}", "raster.num_threads=1", *overrides])
        seq = load_dataset(cfg.dataset.kind, args.scene, resize=cfg.dataset.resize, frame_limit=args.frames).agents[0]
        with tempfile.TemporaryDirectory() as tmp:
            result, agent, writer = run_agent(cfg, seq, 0, Path(tmp), "bench", progress=False)
        stages = {k: v["seconds"] for k, v in agent.timer.as_dict().items()}
        rows.append({"variant": name, "frames": result.frames, "keyframes": result.keyframes, "seconds": round(result.seconds, 2),
                     "fps": round(result.frames / result.seconds, 3), "stages_s": stages})
    if args.json:
        print(json.dumps({"machine": machine(), "rows": rows}, indent=2))
        return 0
    print(f"machine: {machine()}")
    stages = sorted({s for r in rows for s in r["stages_s"]})
    print("| variant | frames | keyframes | total s | fps | " + " | ".join(f"{s} s" for s in stages) + " |")
    print("|---|---|---|---|---|" + "---|" * len(stages))
    for r in rows:
        print(f"| {r['variant']} | {r['frames']} | {r['keyframes']} | {r['seconds']} | {r['fps']} | "
              + " | ".join(f"{r['stages_s'].get(s, 0):.2f}" for s in stages) + " |")
    print(f"\nfps ratio coko / baseline: {rows[0]['fps'] / rows[1]['fps']:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
