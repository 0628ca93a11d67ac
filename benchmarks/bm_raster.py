"""Rasterizer benchmark: native cpu backend vs the torch reference on a SLAM-like room scene.

    python benchmarks/bm_raster.py            # full table: N in {10k, 50k, 200k} x {160x120, 320x240, 640x480}
    python benchmarks/bm_raster.py --quick    # 10k/160x120 and 50k/320x240 only
    python benchmarks/bm_raster.py --json     # rows as JSON (machine info in every row)
    python benchmarks/bm_raster.py --omp-wait-policy passive   # on a machine shared with busy processes

Each (backend, N, resolution) case runs in its own subprocess; see
cokoslam.rasterizer.benchmark for what is measured.
"""

from __future__ import annotations

import argparse
import json

from cokoslam.rasterizer.benchmark import DEFAULT_RESOLUTIONS, DEFAULT_SIZES, format_table, run_raster_benchmark


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--json", action="store_true", help="print the rows as JSON instead of a table")
    parser.add_argument("--quick", action="store_true", help="only 10k/160x120 and 50k/320x240")
    parser.add_argument("--threads", type=int, default=0, help="threads for both backends (0 = all)")
    parser.add_argument("--repeats", type=int, default=5, help="timed runs per case (after one warm-up)")
    parser.add_argument(
        "--torch-max-gaussians", type=int, default=50_000, help="skip the torch backend above this N (0 = never skip)"
    )
    parser.add_argument(
        "--omp-wait-policy", choices=["passive", "active"], default=None,
        help="OMP_WAIT_POLICY for the measured processes (default: inherit); passive on shared machines",
    )  # fmt: skip
    args = parser.parse_args()
    limit = args.torch_max_gaussians or None
    if args.quick:
        common = {"repeats": args.repeats, "num_threads": args.threads, "omp_wait_policy": args.omp_wait_policy}
        rows = run_raster_benchmark((10_000,), ((160, 120),), **common)
        rows += run_raster_benchmark((50_000,), ((320, 240),), **common)
    else:
        rows = run_raster_benchmark(
            DEFAULT_SIZES,
            DEFAULT_RESOLUTIONS,
            repeats=args.repeats,
            num_threads=args.threads,
            torch_max_gaussians=limit,
            omp_wait_policy=args.omp_wait_policy,
        )
    print(json.dumps(rows, indent=2) if args.json else format_table(rows))


if __name__ == "__main__":
    main()
