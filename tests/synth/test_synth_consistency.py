"""Depth and poses on disk agree with each other: frames a few apart and across agents."""

from __future__ import annotations

import numpy as np

from cokoslam.geometry.projection import backproject, depth_reprojection_agreement


def _agreement(ds, a, i, b, j, T_j=None):
    return depth_reprojection_agreement(ds.depth(a, i), ds.depth(b, j), ds.K, ds.poses[a][i],
                                        ds.poses[b][j] if T_j is None else T_j)


def test_frames_a_few_apart_agree_at_full_size(full_size):
    npix = 320 * 240
    for agent in (0, 1):
        for i, j in [(0, 3), (2, 5), (5, 1)]:
            fraction, n = _agreement(full_size, agent, i, agent, j)
            assert n > 0.4 * npix, (agent, i, j, n)
            assert fraction > 0.95, (agent, i, j, fraction)


def test_frames_a_few_apart_agree_small(small):
    for agent in (0, 1):
        for i in (0, 12, 30):
            fraction, n = _agreement(small, agent, i, agent, i + 6)
            assert n > 0.2 * 96 * 72 and fraction > 0.95, (agent, i, fraction, n)


def test_cross_agent_pair_sees_the_same_place_and_agrees(small):
    best = (0, None)
    for i in range(0, 40, 4):
        for j in range(0, 40, 4):
            fraction, n = _agreement(small, 0, i, 1, j)
            if n > best[0]:
                best = (n, fraction, i, j)
    n, fraction, i, j = best
    assert n > 0.1 * 96 * 72, best  # a real overlap, not a few stray pixels
    assert fraction > 0.95, best


def test_wrong_pose_or_ray_length_depth_disagree(full_size):
    """The check can fail: a 2 cm pose error, or depth stored as ray length, are caught."""
    T = full_size.poses[0][3].copy()
    T[:3, 3] += [0.02, 0.0, 0.0]
    fraction, _ = _agreement(full_size, 0, 0, 0, 3, T_j=T)
    assert fraction < 0.8
    ray_length = [np.linalg.norm(backproject(full_size.depth(0, k), full_size.K), axis=-1) for k in (0, 3)]
    fraction, _ = depth_reprojection_agreement(ray_length[0], ray_length[1], full_size.K,
                                               full_size.poses[0][0], full_size.poses[0][3])
    assert fraction < 0.9
