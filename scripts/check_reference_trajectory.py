#!/usr/bin/env python3
"""Check a dataset's reference trajectory against its own depth images, and score a run per segment.

For every consecutive frame pair it prints the depth reprojection agreement (within --tol) under
the reference poses, and with --run under the run's tracked poses too; pairs where the reference
agrees less than --min-agreement start a new segment. With --run it then prints the run's ATE over
all frames and over each consistent segment aligned on its own (cokoslam.evaluation.reference_check).

    .venv/bin/python scripts/check_reference_trajectory.py ../shared/data/icl_livingroom1_micro \
        --run runs/icl --agent 0
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from cokoslam.datasets import load_dataset
from cokoslam.errors import CokoError
from cokoslam.evaluation.reference_check import ate_by_segment, breaks, consecutive_agreement
from cokoslam.evaluation.run_eval import read_tum
from cokoslam.evaluation.trajectory import ate


class _Depths:
    def __init__(self, seq):
        self.seq = seq

    def __getitem__(self, i):
        return self.seq[i].depth


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dataset", type=Path)
    ap.add_argument("--kind", default="auto")
    ap.add_argument("--agent", type=int, default=0)
    ap.add_argument("--resize", default="none", help="check at this size, e.g. 160x120 (faster, less sensitive); none = as stored")
    ap.add_argument("--tol", type=float, default=0.01, help="metres")
    ap.add_argument("--min-agreement", type=float, default=0.98)
    ap.add_argument("--run", type=Path, help="a run folder with agent_<id>/trajectory.tum over the same frames")
    args = ap.parse_args()
    try:
        ds = load_dataset(args.kind, args.dataset, resize=None if args.resize == "none" else args.resize)
    except CokoError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    seq = ds.agents.get(args.agent)
    if seq is None or seq.gt_poses is None:
        print(f"error: {args.dataset}: agent {args.agent} has no reference trajectory", file=sys.stderr)
        return 2
    gt = seq.gt_poses
    est = None
    if args.run is not None:
        _, est = read_tum(args.run / f"agent_{args.agent}" / "trajectory.tum")
        if len(est) != len(gt):
            print(f"error: {args.run}: {len(est)} tracked poses for {len(gt)} dataset frames (same stride and frame limit?)", file=sys.stderr)
            return 2
    K = seq.intrinsics.K
    depths = _Depths(seq)
    ref = consecutive_agreement(depths, K, gt, args.tol, progress=lambda r: tqdm(r, desc="reference pairs", leave=False))
    ours = consecutive_agreement(depths, K, est, args.tol, progress=lambda r: tqdm(r, desc="run pairs", leave=False)) if est is not None else None
    agree = np.array([p.agreement for p in ref])
    print(f"{args.dataset} agent {args.agent}: {len(gt)} frames at {depths[0].shape[1]}x{depths[0].shape[0]}, "
          f"agreement within {100 * args.tol:g} cm of consecutive pairs under the reference poses: "
          f"median {np.median(agree):.4f}, min {agree.min():.4f}")
    starts = breaks(ref, args.min_agreement)
    print(f"\npairs below {args.min_agreement}: {len(starts)}\n")
    print("| pair | reference poses | run poses | co-visible px |")
    print("|---|---|---|---|")
    for p in ref:
        if p.agreement < args.min_agreement:
            mine = f"{ours[p.i].agreement:.4f}" if ours is not None else "-"
            print(f"| ({p.i}, {p.i + 1}) | {p.agreement:.4f} | {mine} | {p.covisible} |")
    if est is not None:
        a = np.array([p.agreement for p in ours])
        print(f"\nrun poses: median {np.median(a):.4f}, min {a.min():.4f} over all consecutive pairs")
        print(f"\nATE over all {len(gt)} frames: {ate(est, gt).rmse_cm:.2f} cm")
        for s, e, res in ate_by_segment(est, gt, starts):
            print(f"ATE frames {s}-{e - 1} (aligned on their own): {res.rmse_cm:.2f} cm")
    return 0


if __name__ == "__main__":
    sys.exit(main())
