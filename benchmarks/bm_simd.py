"""The compositing kernels' instruction sets against each other: AVX-512 (16-pixel chunks) vs AVX2
(8-pixel chunks), and the portable SSE2 build, on the same renders in one process.

Each case renders one view with the native cpu backend and times the forward (projection, binning,
compositing) and the forward plus backward of <random weights, (rgb, depth, alpha)> through
autograd, as the mapper's loss reaches the rasterizer. The levels alternate within every repeat
(avx2, avx512, avx2, ...), so a change in machine load hits all of them alike; best and median of
the repeats. Beside the times: whether each level's image is bitwise the AVX2 image, and the
largest relative difference of its gradients from AVX2's (the per-lane sums are added in another
order).

Cases: the synthetic room scene (cokoslam.rasterizer.benchmark.make_room_scene) at 50k Gaussians,
320x240 and 640x480; with `--run RUN` also every submap of a finished run's store, rendered from
its middle keyframe (what an agent's mapping and compaction steps render).

Usage:
    .venv/bin/python benchmarks/bm_simd.py                       # room scene, 1 thread
    .venv/bin/python benchmarks/bm_simd.py --run runs/demo-2a --threads 1,2
    .venv/bin/python benchmarks/bm_simd.py --levels generic,avx2,avx512
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")
sys.path.insert(0, str(Path(__file__).resolve().parent))
from _machine import machine  # noqa: E402


def room_cases() -> list[tuple[str, tuple, object]]:
    from cokoslam.rasterizer.benchmark import make_room_scene

    cases = []
    for width, height in ((320, 240), (640, 480)):
        *tensors, camera = make_room_scene(50_000, width, height)
        cases.append((f"room scene, 50k, {width}x{height}", tuple(tensors), camera))
    return cases


def store_cases(run: Path) -> list[tuple[str, tuple, object]]:
    import numpy as np
    import torch

    from cokoslam.geometry.se3 import invert
    from cokoslam.rasterizer.camera import Camera
    from cokoslam.server.store import SubmapStore

    messages, _ = SubmapStore(run / "store").load()
    if not messages:
        raise SystemExit(f"error: {run / 'store'} holds no submaps")
    cases = []
    for msg in messages:
        g, k = msg.gaussians, msg.intrinsics
        tensors = (
            torch.from_numpy(np.ascontiguousarray(g["means"], np.float32)),
            torch.from_numpy(np.ascontiguousarray(g["quats"], np.float32)),
            torch.from_numpy(np.exp(np.asarray(g["log_scales"], np.float32))),
            torch.sigmoid(torch.from_numpy(np.asarray(g["opacity_logits"], np.float32))).contiguous(),
            torch.rand(len(g["means"]), 3, generator=torch.Generator().manual_seed(msg.submap_id)),
        )
        viewmat = torch.as_tensor(invert(msg.keyframe_poses[len(msg.keyframe_poses) // 2]), dtype=torch.float32)
        camera = Camera(viewmat, k.fx, k.fy, k.cx, k.cy, k.width, k.height)
        cases.append((f"agent {msg.agent_id} submap {msg.submap_id}, {len(tensors[0]) // 1000}k, {k.width}x{k.height}",
                      tensors, camera))
    return cases


def loss_weights(camera):  # noqa: ANN001, ANN201
    """Fixed random per-pixel weights of (rgb, depth, alpha): the loss <weights, outputs>."""
    import torch

    gen = torch.Generator().manual_seed(0)
    h, w = camera.height, camera.width
    return torch.rand(h, w, 3, generator=gen), torch.rand(h, w, generator=gen), torch.rand(h, w, generator=gen)


def forward_backward(tensors, camera, settings, weights):  # noqa: ANN001, ANN201
    """One render through autograd and the backward of <weights, (rgb, depth, alpha)>, as the
    mapper's loss reaches the rasterizer: (the render, the gradients of the five inputs)."""
    from cokoslam.rasterizer import render

    params = [t.detach().requires_grad_() for t in tensors]
    out = render(*params, camera, settings, backend="cpu")
    loss = (out.rgb * weights[0]).sum() + (out.depth * weights[1]).sum() + (out.alpha * weights[2]).sum()
    loss.backward()
    return out, [p.grad for p in params]


def measure(cases, levels: list[str], threads: int, repeats: int) -> list[dict]:  # noqa: ANN001
    import torch

    from cokoslam.rasterizer import RasterSettings, render
    from cokoslam.rasterizer._backend import native_module

    native = native_module()
    torch.set_num_threads(threads)
    settings = RasterSettings(num_threads=threads)
    rows = []
    for name, tensors, camera in cases:
        weights = loss_weights(camera)

        def forward():  # noqa: ANN202
            with torch.no_grad():
                return render(*tensors, camera, settings, backend="cpu")

        times = {level: {"fwd": [], "fwdbwd": []} for level in levels}
        results = {}
        for rep in range(repeats + 1):  # the first round warms up
            for level in levels:
                native._set_simd_level(level)
                t0 = time.perf_counter()
                forward()
                t1 = time.perf_counter()
                out, grads = forward_backward(tensors, camera, settings, weights)
                t2 = time.perf_counter()
                if rep:
                    times[level]["fwd"].append((t1 - t0) * 1e3)
                    times[level]["fwdbwd"].append((t2 - t1) * 1e3)
                else:
                    results[level] = (out, grads)
        native._set_simd_level("avx512")
        base = results.get("avx2")
        for level in levels:
            out, grads = results[level]
            row = {"case": name, "threads": threads, "level": level, "visible": int(out.visible.sum())}
            for key, values in times[level].items():
                row[f"{key}_ms_best"], row[f"{key}_ms_median"] = min(values), statistics.median(values)
            if base is not None:
                row["image_equal"] = all(torch.equal(getattr(out, k), getattr(base[0], k)) for k in ("rgb", "depth", "alpha"))
                row["grad_rel_diff"] = max(float((a - b).abs().max() / b.abs().max().clamp_min(1e-30))
                                           for a, b in zip(grads, base[1]))
            rows.append(row)
    return rows


def format_rows(rows: list[dict]) -> str:
    lines = ["| case | threads | kernels | fwd [ms] best (median) | fwd+bwd [ms] best (median) | fwd+bwd vs avx2 | image = avx2's | gradients vs avx2 (max rel.) |",
             "|---|---|---|---|---|---|---|---|"]
    base = {(r["case"], r["threads"]): r for r in rows if r["level"] == "avx2"}
    for r in rows:
        b = base.get((r["case"], r["threads"]))
        speed = f"{b['fwdbwd_ms_best'] / r['fwdbwd_ms_best']:.2f}x" if b else "-"
        equal = ("yes" if r["image_equal"] else "no") if "image_equal" in r else "-"
        diff = f"{r['grad_rel_diff']:.1e}" if "grad_rel_diff" in r else "-"
        lines.append(f"| {r['case']} | {r['threads']} | {r['level']} | {r['fwd_ms_best']:.1f} ({r['fwd_ms_median']:.1f}) | "
                     f"{r['fwdbwd_ms_best']:.1f} ({r['fwdbwd_ms_median']:.1f}) | {speed} | {equal} | {diff} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="a finished run (its store/): also time its submaps at their keyframes")
    ap.add_argument("--levels", default="avx2,avx512", help="comma-separated, of generic, avx2, avx512")
    ap.add_argument("--threads", default="1", help="comma-separated thread counts (default 1: an agent's core)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-room", action="store_true", help="only the run's submaps")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    from cokoslam.rasterizer._backend import native_module

    native = native_module()
    levels = [x.strip() for x in args.levels.split(",") if x.strip()]
    best = native._simd_variant()  # the best this CPU has, unless COKO_SIMD caps it
    order = ("generic", "avx2", "avx512")
    for level in levels:
        if level not in order or order.index(level) > order.index(best):
            raise SystemExit(f"error: --levels {level}: not one this CPU and build can run (generic up to {best})")
    cases = [] if args.no_room else room_cases()
    if args.run is not None:
        cases += store_cases(args.run)
    if not cases:
        raise SystemExit("error: no cases (--no-room needs --run)")
    rows = []
    thread_counts = [int(x) for x in args.threads.split(",")]
    for threads in thread_counts:
        rows += measure(cases, levels, threads, args.repeats)
    if args.json:
        print(json.dumps({"machine": machine(max(thread_counts)), "rows": rows}, indent=2))
        return 0
    print(f"machine: {machine(max(thread_counts))}\n")
    print(format_rows(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
