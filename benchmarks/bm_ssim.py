"""SSIM loss benchmark: the separable filter used in mapping vs the plain 2D-window definition.

Forward + backward of `1 - SSIM` (11x11 Gaussian window) of an RGB image against a target, as the
mapper's loss does every step; both implementations in the same run, median of repeated timings.

Usage:
    .venv/bin/python benchmarks/bm_ssim.py               # 1 torch thread (the agents' setting)
    .venv/bin/python benchmarks/bm_ssim.py --threads 2 --repeats 50
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import torch

from cokoslam.evaluation.image import _ssim_terms, _ssim_terms_reference

SIZES = ((160, 120), (320, 240), (640, 480))


def time_ms(fn, x: torch.Tensor, y: torch.Tensor, repeats: int) -> float:
    times = []
    for i in range(repeats + 2):
        x.grad = None
        t0 = time.perf_counter()
        ssim_map, _ = fn(x, y, 11, 1.5)
        (1.0 - ssim_map.mean()).backward()
        if i >= 2:  # two warm-ups
            times.append(1e3 * (time.perf_counter() - t0))
    return statistics.median(times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    cpu = next((l.split(":", 1)[1].strip() for l in open("/proc/cpuinfo") if l.startswith("model name")), platform.processor())
    print(f"machine: {cpu}, {os.cpu_count()} cores; torch {torch.__version__}, {args.threads} thread(s); median of {args.repeats}\n")
    print("| image | separable fwd+bwd [ms] | 2D window fwd+bwd [ms] | ratio |")
    print("|---|---|---|---|")
    gen = torch.Generator().manual_seed(0)
    for w, h in SIZES:
        x = torch.rand(1, 3, h, w, generator=gen).requires_grad_(True)
        y = torch.rand(1, 3, h, w, generator=gen)
        fast = time_ms(_ssim_terms, x, y, args.repeats)
        ref = time_ms(_ssim_terms_reference, x, y, args.repeats)
        print(f"| {w}x{h} | {fast:.2f} | {ref:.2f} | {ref / fast:.1f}x |")


if __name__ == "__main__":
    main()
