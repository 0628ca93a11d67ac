"""The point-to-plane odometry's own coarse-to-fine loop (agent/odometry.py) against Open3D's
multi-scale function: the same pyramid, the same result at equal iterations, the stop rule, and
the previous frame's pyramid reused only when the depth is the same."""

import numpy as np
import pytest

import cokoslam.agent.odometry as odometry_module
from cokoslam.agent.odometry import RGBDOdometry, pyr_down_depth
from cokoslam.geometry.se3 import invert
from cokoslam.threads import open3d

CAPS = (10, 10, 10)


def pyr_down_reference(depth: np.ndarray, depth_diff: float) -> np.ndarray:
    """The rule written out pixel by pixel: the 5x5 binomial average around (2y, 2x) of the valid
    neighbours within depth_diff of the centre, NaN where the centre is NaN or none qualifies."""
    g = (0.375, 0.25, 0.0625)
    rows, cols = depth.shape
    out = np.full((rows // 2, cols // 2), np.nan, np.float32)
    for y in range(rows // 2):
        for x in range(cols // 2):
            c = depth[2 * y, 2 * x]
            if np.isnan(c):
                continue
            v_sum = w_sum = np.float32(0)
            for yk in range(max(0, 2 * y - 2), min(rows - 1, 2 * y + 2) + 1):
                for xk in range(max(0, 2 * x - 2), min(cols - 1, 2 * x + 2) + 1):
                    v = depth[yk, xk]
                    if not np.isnan(v) and abs(v - c) < depth_diff:
                        w = np.float32(g[abs(xk - 2 * x)] * g[abs(yk - 2 * y)])
                        v_sum, w_sum = v_sum + w * v, w_sum + w
            if w_sum > 0:
                out[y, x] = v_sum / w_sum
    return out


def test_pyr_down_depth_matches_the_rule_pixel_by_pixel():
    rng = np.random.default_rng(0)
    depth = rng.uniform(1.0, 1.2, (23, 30)).astype(np.float32)
    depth[:, 15:] += 1.0  # a depth edge: neighbours across it are left out
    depth[rng.random(depth.shape) < 0.15] = np.nan
    fast, slow = pyr_down_depth(depth, 0.14), pyr_down_reference(depth, 0.14)
    assert fast.shape == (11, 15) and fast.dtype == np.float32
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(slow))
    np.testing.assert_allclose(fast, slow, rtol=1e-6, equal_nan=True)
    assert np.isnan(fast).any() and not np.isnan(fast).all()


def open3d_loop(K, caps):
    """Open3D's multi-scale function with its early exit off, so it runs every capped iteration."""
    odo = RGBDOdometry(K, iterations=caps)
    crit = open3d().t.pipelines.odometry.OdometryConvergenceCriteria
    odo._criteria = [crit(n, 0.0, 0.0) for n in caps]
    return odo


@pytest.mark.parametrize("caps", [CAPS, (5, 0, 0), (0, 5, 0)])
def test_own_loop_is_open3ds_multi_scale_at_equal_iterations(tiny_seq, caps):
    """(5, 0, 0) and (0, 5, 0) end at a coarse scale, so they see its depth, normals and intrinsics;
    a full run would converge at the finest scale whatever the coarse ones did."""
    K = tiny_seq.intrinsics.K
    ours, theirs = RGBDOdometry(K, iterations=caps, min_step=1e-30), open3d_loop(K, caps)
    for i in (1, 2, 3):
        prev, cur = tiny_seq[i - 1], tiny_seq[i]
        a = ours.estimate(prev.rgb, prev.depth, cur.rgb, cur.depth)
        b = theirs.estimate(prev.rgb, prev.depth, cur.rgb, cur.depth)
        assert a.ok and b.ok and a.iterations == caps and b.iterations == ()
        np.testing.assert_allclose(a.T_prev_cur, b.T_prev_cur, atol=1e-6)
        assert a.fitness == pytest.approx(b.fitness, abs=1e-6)
        assert a.inlier_rmse == pytest.approx(b.inlier_rmse, rel=1e-4)


def test_the_stop_rule_keeps_the_motion_in_fewer_iterations(tiny_seq):
    K = tiny_seq.intrinsics.K
    full, stopped = RGBDOdometry(K, iterations=(100, 60, 30), min_step=1e-30), RGBDOdometry(K, iterations=(100, 60, 30), min_step=1e-5)
    for i in (1, 5, 9):
        prev, cur = tiny_seq[i - 1], tiny_seq[i]
        a = full.estimate(prev.rgb, prev.depth, cur.rgb, cur.depth)
        b = stopped.estimate(prev.rgb, prev.depth, cur.rgb, cur.depth)
        assert b.ok and sum(b.iterations) < sum(a.iterations) // 2, (a.iterations, b.iterations)
        assert np.abs(a.T_prev_cur[:3, 3] - b.T_prev_cur[:3, 3]).max() < 5e-5  # metres
        truth = invert(prev.gt_pose) @ cur.gt_pose
        assert np.linalg.norm(b.T_prev_cur[:3, 3] - truth[:3, 3]) < 0.2 * np.linalg.norm(truth[:3, 3])


def test_the_previous_pyramid_is_reused_only_for_the_same_depth(tiny_seq, monkeypatch):
    built = []
    real = odometry_module.depth_pyramid
    monkeypatch.setattr(odometry_module, "depth_pyramid", lambda *a: built.append(1) or real(*a))
    K = tiny_seq.intrinsics.K
    odo = RGBDOdometry(K, iterations=CAPS, min_step=1e-5)
    frames = [tiny_seq[i] for i in range(4)]
    results = [odo.estimate(p.rgb, p.depth, c.rgb, c.depth) for p, c in zip(frames, frames[1:])]
    assert len(built) == 2 + 1 + 1  # both frames once, then only the new one
    for (p, c), reused in zip(zip(frames, frames[1:]), results):
        fresh = RGBDOdometry(K, iterations=CAPS, min_step=1e-5).estimate(p.rgb, p.depth, c.rgb, c.depth)
        np.testing.assert_allclose(reused.T_prev_cur, fresh.T_prev_cur, atol=1e-6)  # Open3D's threaded sums vary in the last bits
    # One buffer refilled in place with another frame's depth is not the frame last seen.
    buffer = np.array(frames[3].depth)
    odo.estimate(frames[3].rgb, frames[3].depth, frames[3].rgb, buffer)
    built.clear()
    buffer[:] = frames[0].depth
    odo.estimate(frames[3].rgb, buffer, frames[1].rgb, frames[1].depth)
    assert len(built) == 2


def test_a_negative_min_step_is_refused(tiny_seq):
    with pytest.raises(ValueError, match="min_step must be >= 0"):
        RGBDOdometry(tiny_seq.intrinsics.K, min_step=-1.0)
