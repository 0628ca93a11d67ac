"""The reference-trajectory consistency check: segments, per-segment ATE, and the ICL fragment join it finds."""

from pathlib import Path

import numpy as np
import pytest

from cokoslam.evaluation.reference_check import ate_by_segment, breaks, consecutive_agreement, PairAgreement, segments
from cokoslam.evaluation.trajectory import ate
from cokoslam.geometry.se3 import look_at

SHARED_ICL = Path(__file__).resolve().parents[2].parent / "shared" / "data" / "icl_livingroom1_micro"


def test_segments_and_breaks():
    assert segments(10, []) == [(0, 10)]
    assert segments(10, [4, 0, 10, 4, 7]) == [(0, 4), (4, 7), (7, 10)]
    pairs = [PairAgreement(i, a, 100) for i, a in enumerate([1.0, 0.99, 0.84, 1.0, 0.97])]
    assert breaks(pairs, 0.98) == [3, 5] and breaks(pairs, 0.9) == [3]


def test_a_jump_in_the_reference_is_charged_to_the_whole_ate_but_not_to_the_segments():
    rng = np.random.default_rng(0)
    t = np.linspace(0, 2 * np.pi, 120)
    gt = np.stack([look_at(np.array([2 * np.cos(a), 2 * np.sin(a), 1.0 + 0.2 * np.sin(3 * a)]), np.zeros(3)) for a in t])
    est = gt.copy()
    est[:, :3, 3] += rng.normal(scale=1e-3, size=(len(t), 3))  # a good estimate: 1 mm noise
    bad_ref = gt.copy()
    bad_ref[60:, :3, 3] += np.array([0.03, -0.02, 0.0])  # the reference jumps 3.6 cm at frame 60
    assert ate(est, bad_ref).rmse_cm > 1.0
    parts = ate_by_segment(est, bad_ref, [60])
    assert [(a, b) for a, b, _ in parts] == [(0, 60), (60, 120)]
    assert all(r.rmse_cm < 0.3 for _, _, r in parts)
    assert [(a, b) for a, b, _ in ate_by_segment(est, bad_ref, [2, 60])] == [(2, 60), (60, 120)]  # < 3 frames left out


@pytest.mark.shared_data
def test_icl_reference_jumps_at_the_fragment_join_between_frames_99_and_100():
    if not SHARED_ICL.is_dir():
        pytest.skip(f"../shared/data not found: {SHARED_ICL}")
    from cokoslam.datasets import load_dataset

    seq = load_dataset("icl", SHARED_ICL, resize=(160, 120)).agents[0]
    frames = range(97, 102)
    depths = [seq[i].depth for i in frames]
    pairs = consecutive_agreement(depths, seq.intrinsics.K, seq.gt_poses[97:102])
    by_pair = {97 + p.i: round(p.agreement, 3) for p in pairs}
    assert by_pair[99] < 0.9, by_pair  # the join: the reference's poses explain < 90 % of the depth pixels within 1 cm
    assert all(a > 0.99 for i, a in by_pair.items() if i != 99), by_pair
    assert [97 + b for b in breaks(pairs)] == [100]
