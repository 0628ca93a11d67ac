"""The backward replaying the forward's per-tile gather (`_CompositeRecord`) against gathering
again, on the same renders in one process.

Each case renders one view with the native cpu backend and times the forward plus backward of
<random weights, (rgb, depth, alpha)> through autograd, as the mapper's loss reaches the
rasterizer, with the record (the shipped path) and without it (`rasterizer._cpu.REPLAY_GATHER`
off: the backward gathers each tile's batches again and makes its own splats). The two alternate
within every repeat, so a change in machine load hits both alike; best and median of the repeats.
Beside the times: whether the gradients and images are bitwise equal, and the record's size.

Cases: the synthetic room scene at 50k Gaussians, 320x240 and 640x480; with `--run RUN` also every
submap of a finished run's store from its middle keyframe (benchmarks/bm_simd.py's cases).

Usage:
    .venv/bin/python benchmarks/bm_replay.py                        # room scene, 1 thread
    .venv/bin/python benchmarks/bm_replay.py --run runs/demo-2a --threads 1,2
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
from bm_simd import forward_backward, loss_weights, room_cases, store_cases  # noqa: E402


def measure(cases, threads: int, repeats: int) -> list[dict]:  # noqa: ANN001
    import torch

    from cokoslam.rasterizer import RasterSettings
    from cokoslam.rasterizer import _cpu

    torch.set_num_threads(threads)
    settings = RasterSettings(num_threads=threads)
    rows = []
    for name, tensors, camera in cases:
        weights = loss_weights(camera)
        times: dict[bool, list[float]] = {True: [], False: []}
        results = {}
        try:
            for rep in range(repeats + 1):  # the first round warms up
                for replay in (False, True):
                    _cpu.REPLAY_GATHER = replay
                    t0 = time.perf_counter()
                    results[replay] = forward_backward(tensors, camera, settings, weights)
                    if rep:
                        times[replay].append((time.perf_counter() - t0) * 1e3)
        finally:
            _cpu.REPLAY_GATHER = True
        (out_a, grads_a), (out_b, grads_b) = results[False], results[True]
        equal = all(torch.equal(getattr(out_a, k), getattr(out_b, k)) for k in ("rgb", "depth", "alpha")) and all(
            torch.equal(a, b) for a, b in zip(grads_a, grads_b))
        row = {"case": name, "threads": threads, "bitwise_equal": equal, "record_mb": record_mb(tensors, camera, settings)}
        for replay, key in ((False, "gather"), (True, "replay")):
            row[f"{key}_ms_best"], row[f"{key}_ms_median"] = min(times[replay]), statistics.median(times[replay])
        rows.append(row)
    return rows


def record_mb(tensors, camera, settings) -> float:  # noqa: ANN001
    """Size of the record one forward of this view fills."""
    import torch

    from cokoslam.rasterizer._backend import native_module
    from cokoslam.rasterizer._cpu import _native_params

    nm = native_module()
    cam, params = _native_params(camera, settings)
    m, q, s, o, c = (t.detach().contiguous() for t in tensors)
    n, h, w = m.shape[0], camera.height, camera.width
    means2d, conics, depths, radii = torch.empty(n, 2), torch.empty(n, 3), torch.empty(n), torch.empty(n, dtype=torch.int32)
    nm._project(m, q, s, cam, settings.eps2d, means2d, conics, depths, radii, settings.num_threads)
    bins = nm._bin_tiles(means2d, conics, o, depths, radii, params, settings.num_threads)
    out = [torch.empty(h, w, 3), torch.empty(h, w), torch.empty(h, w), torch.empty(h, w), torch.empty(h, w, dtype=torch.int32)]
    record = nm._CompositeRecord()
    nm._rasterize_fwd(means2d, conics, o, c, depths, radii, *bins, params, *out, settings.num_threads, record)
    return record.nbytes / 1e6


def format_rows(rows: list[dict]) -> str:
    lines = ["| case | threads | fwd+bwd gathering again [ms] best (median) | replaying the record [ms] best (median) | speed-up | bitwise equal | record [MB] |",
             "|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['case']} | {r['threads']} | {r['gather_ms_best']:.1f} ({r['gather_ms_median']:.1f}) | "
                     f"{r['replay_ms_best']:.1f} ({r['replay_ms_median']:.1f}) | {r['gather_ms_best'] / r['replay_ms_best']:.2f}x | "
                     f"{'yes' if r['bitwise_equal'] else 'NO'} | {r['record_mb']:.1f} |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", type=Path, help="a finished run (its store/): also time its submaps at their keyframes")
    ap.add_argument("--threads", default="1", help="comma-separated thread counts (default 1: an agent's core)")
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--no-room", action="store_true", help="only the run's submaps")
    ap.add_argument("--json", action="store_true")
    args = ap.parse_args()
    cases = [] if args.no_room else room_cases()
    if args.run is not None:
        cases += store_cases(args.run)
    if not cases:
        raise SystemExit("error: no cases (--no-room needs --run)")
    thread_counts = [int(x) for x in args.threads.split(",")]
    rows = [row for threads in thread_counts for row in measure(cases, threads, args.repeats)]
    if args.json:
        print(json.dumps({"machine": machine(max(thread_counts)), "rows": rows}, indent=2))
        return 0
    print(f"machine: {machine(max(thread_counts))}\n")
    print(format_rows(rows))
    totals = {t: [sum(r[k] for r in rows if r["threads"] == t) for k in ("gather_ms_best", "replay_ms_best")] for t in thread_counts}
    for t, (g, r) in totals.items():
        print(f"\nall cases, {t} thread(s): {g:.1f} -> {r:.1f} ms ({g / r:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
