"""Is the reference trajectory itself consistent with the images? (A check before blaming the tracker.)

A dataset's "ground truth" can be a reconstruction. Open3D's copy of ICL-NUIM living room 1 (in
../shared/data) was built in fragments of 100 frames, and at the fragment joins its poses jump:
the pose pair (99, 100) explains only 84 % of frame 99's depth pixels in frame 100 to within 1 cm,
while every pair inside a fragment explains 100 %. An ATE over such a reference charges those
jumps to the estimate. This module finds the consecutive pairs whose reference poses disagree with
the depth images, and scores an estimate per consistent segment between them.

Command: `.venv/bin/python scripts/check_reference_trajectory.py DATASET [--run RUN_DIR]`.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from cokoslam.evaluation.trajectory import ATEResult, ate
from cokoslam.geometry.projection import depth_reprojection_agreement


@dataclass(frozen=True)
class PairAgreement:
    i: int  # frame index of the first frame of the consecutive pair (i, i + 1)
    agreement: float  # fraction of co-visible depth pixels within tol under the given poses
    covisible: int


def consecutive_agreement(depths, K: np.ndarray, poses: np.ndarray, tol: float = 0.01, progress=None) -> list[PairAgreement]:
    """Depth reprojection agreement of every consecutive pair (i, i + 1) under `poses` [N, 4, 4].

    `depths` is any sequence of [H, W] depth maps (metres, 0 = invalid) indexable like the poses."""
    out = []
    pairs = range(len(poses) - 1)
    for i in (progress(pairs) if progress else pairs):
        a, n = depth_reprojection_agreement(np.asarray(depths[i]), np.asarray(depths[i + 1]), K, poses[i], poses[i + 1], tol=tol)
        out.append(PairAgreement(i, float(a), int(n)))
    return out


def breaks(agreements: list[PairAgreement], min_agreement: float = 0.95) -> list[int]:
    """Frames where a new consistent segment starts: i + 1 for every pair below min_agreement."""
    return [p.i + 1 for p in agreements if p.agreement < min_agreement]


def segments(n: int, starts: list[int]) -> list[tuple[int, int]]:
    """[start, end) ranges covering 0..n split at `starts`."""
    cuts = [0, *sorted(s for s in set(starts) if 0 < s < n), n]
    return [(a, b) for a, b in zip(cuts[:-1], cuts[1:])]


def ate_by_segment(est_poses: np.ndarray, gt_poses: np.ndarray, starts: list[int]) -> list[tuple[int, int, ATEResult]]:
    """ATE of each segment, each aligned on its own (segments of fewer than 3 frames are left out)."""
    return [(a, b, ate(est_poses[a:b], gt_poses[a:b])) for a, b in segments(len(gt_poses), starts) if b - a >= 3]
