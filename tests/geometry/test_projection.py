"""Pinhole projection, back-projection and the depth consistency check."""

from __future__ import annotations

import numpy as np
import pytest

from cokoslam.geometry.projection import backproject, depth_reprojection_agreement, project
from cokoslam.geometry.se3 import invert, look_at

K = np.array([[80.0, 0.0, 39.5], [0.0, 80.0, 29.5], [0.0, 0.0, 1.0]])
H, W = 60, 80


def test_project_known_points():
    uv, z = project(np.array([[0.0, 0.0, 2.0], [1.0, -0.5, 4.0]]), K)
    np.testing.assert_allclose(uv, [[39.5, 29.5], [39.5 + 20.0, 29.5 - 10.0]])
    np.testing.assert_allclose(z, [2.0, 4.0])
    uv, z = project(np.array([[1.0, 1.0, 0.0], [1.0, 1.0, -2.0]]), K)
    assert np.isnan(uv).all() and list(z) == [0.0, -2.0]


def test_backproject_project_round_trip():
    depth = np.random.default_rng(0).uniform(0.3, 8.0, (H, W))
    points = backproject(depth, K)
    assert points.shape == (H, W, 3)
    np.testing.assert_allclose(points[..., 2], depth)
    uv, z = project(points, K)
    v, u = np.mgrid[0:H, 0:W]
    np.testing.assert_allclose(uv[..., 0], u, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], v, atol=1e-9)
    np.testing.assert_allclose(z, depth)


def test_shapes_are_checked():
    with pytest.raises(ValueError):
        backproject(np.ones((2, 3, 1)), K)
    with pytest.raises(ValueError):
        project(np.ones((4, 2)), K)


def _plane_depth(T_wc, normal, offset):
    """Exact depth [H, W] of the world plane normal . X = offset seen from T_wc (0 if behind)."""
    v, u = np.mgrid[0:H, 0:W]
    rays = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones(u.shape)], -1)  # z = 1
    n_c = T_wc[:3, :3].T @ normal
    d_c = offset - normal @ T_wc[:3, 3]
    z = d_c / (rays @ n_c)
    return np.where(z > 0, z, 0.0)


def _two_views():
    T_i = look_at(np.array([0.0, -3.0, 1.5]), np.array([0.3, 0.0, 0.2]))
    T_j = look_at(np.array([0.8, -2.6, 1.2]), np.array([0.0, 0.2, 0.0]))
    normal, offset = np.array([0.1, 1.0, 0.3]) / np.linalg.norm([0.1, 1.0, 0.3]), 0.2
    return T_i, T_j, _plane_depth(T_i, normal, offset), _plane_depth(T_j, normal, offset)


def test_exact_depth_of_a_tilted_plane_agrees():
    T_i, T_j, d_i, d_j = _two_views()
    fraction, n = depth_reprojection_agreement(d_i, d_j, K, T_i, T_j)
    assert n > 0.5 * H * W and fraction > 0.999
    fraction_same, n_same = depth_reprojection_agreement(d_i, d_i, K, T_i, T_i)
    assert fraction_same == 1.0 and n_same > 0.9 * H * W


def test_errors_are_detected():
    T_i, T_j, d_i, d_j = _two_views()
    shifted = T_j.copy()
    shifted[:3, 3] += invert(T_j)[:3, :3].T @ np.array([0.0, 0.0, 0.03])  # 3 cm along j's optical axis
    assert depth_reprojection_agreement(d_i, d_j, K, T_i, shifted)[0] < 0.1
    assert depth_reprojection_agreement(d_i, d_j * 1.01, K, T_i, T_j)[0] < 0.5  # 1 % scale error


def test_occluded_points_are_not_covisible():
    T_i, T_j, d_i, d_j = _two_views()
    full, n_full = depth_reprojection_agreement(d_i, d_j, K, T_i, T_j)
    occluded = d_j.copy()
    occluded[20:40, 30:50] = 0.5 * occluded[20:40, 30:50]  # something much nearer in front, in j only
    fraction, n = depth_reprojection_agreement(d_i, occluded, K, T_i, T_j)
    assert n < n_full - 300  # hidden points left out ...
    assert fraction > 0.999  # ... not counted as disagreeing


def test_no_overlap_gives_nan():
    T_i, _, d_i, _ = _two_views()
    T_away = T_i @ np.diag([-1.0, 1.0, -1.0, 1.0])  # turned around
    fraction, n = depth_reprojection_agreement(d_i, d_i, K, T_i, T_away)
    assert n == 0 and np.isnan(fraction)


def test_transform_points_matches_the_homogeneous_product_and_inverts():
    from cokoslam.geometry.se3 import transform_points

    rng = np.random.default_rng(3)
    T = look_at(rng.normal(size=3), rng.normal(size=3) + 5.0)
    pts = rng.normal(size=(50, 3))
    homogeneous = (T @ np.c_[pts, np.ones(50)].T).T[:, :3]
    np.testing.assert_allclose(transform_points(pts, T), homogeneous, atol=1e-12)
    np.testing.assert_allclose(transform_points(transform_points(pts, T), invert(T)), pts, atol=1e-12)
    assert transform_points(pts.reshape(5, 10, 3), T).shape == (5, 10, 3)


def test_backproject_valid_and_pixels_agree_with_the_dense_map():
    from cokoslam.geometry.projection import backproject_pixels, backproject_valid

    K = np.array([[50.0, 0, 15.5], [0, 52.0, 11.0], [0, 0, 1]])
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 3.0, size=(24, 32)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.3] = 0
    dense = backproject(depth, K)
    np.testing.assert_array_equal(backproject_valid(depth, K), dense[depth > 0])
    keep = depth > 1.0
    np.testing.assert_array_equal(backproject_valid(depth, K, keep), dense[keep])
    v, u = np.nonzero(keep)
    np.testing.assert_array_equal(backproject_pixels(u, v, depth[v, u].astype(np.float64), K), dense[keep])
