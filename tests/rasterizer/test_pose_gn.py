"""The tracking kernel's Gauss-Newton normal equations (rasterizer/pose_gn.py, cpp/cokoslam/raster/pose_gn.cpp).

Native kernel vs its pure-torch twin (forward-mode autograd through the reference compositor) on
random scenes, float64 and float32; g against a central finite difference of the robust cost;
and one Gauss-Newton step that moves a perturbed camera back towards the true pose.
"""

from __future__ import annotations

import numpy as np
import pytest
import torch

from cokoslam.rasterizer import Camera, RasterSettings, render
from cokoslam.rasterizer.pose_gn import (
    PoseGNWeights,
    left_perturbation,
    pose_normal_equations,
    pose_normal_equations_reference,
)


def _identity_camera(scene) -> Camera:  # noqa: ANN001
    cam = scene.camera
    return Camera(torch.eye(4, dtype=scene.means.dtype), cam.fx, cam.fy, cam.cx, cam.cy, cam.width, cam.height)


def _targets(scene, settings, seed: int):  # noqa: ANN001, ANN202
    """Ground truth = the scene's own render, perturbed (noise, some invalid depth)."""
    g = torch.Generator().manual_seed(seed)
    out = render(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, _identity_camera(scene), settings)
    rgb = (out.rgb + 0.05 * torch.randn(out.rgb.shape, generator=g, dtype=out.rgb.dtype)).clamp(0, 1)
    depth = out.depth + 0.05 * torch.randn(out.depth.shape, generator=g, dtype=out.depth.dtype)
    depth = torch.where(torch.rand(depth.shape, generator=g, dtype=depth.dtype) < 0.1, torch.zeros_like(depth), depth.clamp_min(0))
    return rgb.detach(), depth.detach()


def _args(scene, settings, rgb, depth, weights):  # noqa: ANN001, ANN202
    return (scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, _identity_camera(scene), settings, rgb, depth, weights)


WEIGHTS = [
    PoseGNWeights(),
    PoseGNWeights(w_color=0.6, huber_color=0.5, huber_depth=0.01, depth_outlier=0.08, alpha_power=0.0, color_needs_depth=True),
    PoseGNWeights(w_color=0.9, alpha_power=1.0, pixel_step=2),
]


@pytest.mark.parametrize("weights", WEIGHTS)
@pytest.mark.parametrize("seed", [0, 1])
def test_native_matches_reference_float64(make_scene, weights, seed):
    scene = make_scene(150, 40, 30, seed=seed, dtype=torch.float64, posed=False)
    settings = RasterSettings(tile_size=8)
    rgb, depth = _targets(scene, settings, seed)
    # Evaluate away from the optimum: shift the scene a little.
    scene = scene._replace(means=scene.means + torch.tensor([0.01, -0.005, 0.02], dtype=torch.float64))
    nat = pose_normal_equations(*_args(scene, settings, rgb, depth, weights))
    ref = pose_normal_equations_reference(*_args(scene, settings, rgb, depth, weights))
    assert nat.count == ref.count
    scale = np.abs(ref.H).max()
    np.testing.assert_allclose(nat.H, ref.H, rtol=1e-9, atol=1e-9 * scale)
    np.testing.assert_allclose(nat.g, ref.g, rtol=1e-9, atol=1e-9 * np.abs(ref.g).max())
    assert nat.cost == pytest.approx(ref.cost, rel=1e-10)
    np.testing.assert_allclose(nat.H, nat.H.T)


def test_native_float32_close_to_float64(make_scene):
    scene64 = make_scene(300, 64, 48, seed=3, dtype=torch.float64, posed=False)
    settings = RasterSettings()
    rgb, depth = _targets(scene64, settings, 3)
    scene64 = scene64._replace(means=scene64.means + torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64))
    scene32 = scene64._replace(**{k: getattr(scene64, k).float() for k in ("means", "quats", "scales", "opacities", "colors")})
    a = pose_normal_equations(*_args(scene64, settings, rgb, depth, PoseGNWeights()))
    b = pose_normal_equations(*_args(scene32, settings, rgb.float(), depth.float(), PoseGNWeights()))
    np.testing.assert_allclose(b.H, a.H, rtol=2e-3, atol=2e-4 * np.abs(a.H).max())
    np.testing.assert_allclose(b.g, a.g, rtol=2e-3, atol=2e-4 * np.abs(a.g).max())


def test_native_threads_agree(make_scene):
    scene = make_scene(400, 64, 48, seed=4, dtype=torch.float32, posed=False)
    rgb, depth = _targets(scene, RasterSettings(), 4)
    one = pose_normal_equations(*_args(scene, RasterSettings(num_threads=1), rgb, depth, PoseGNWeights()))
    two = pose_normal_equations(*_args(scene, RasterSettings(num_threads=2), rgb, depth, PoseGNWeights()))
    np.testing.assert_array_equal(one.H, two.H)
    np.testing.assert_array_equal(one.g, two.g)


def _cost_at(scene, settings, rgb, depth, weights, xi: np.ndarray, frozen_w):  # noqa: ANN001, ANN202
    """0.5 * sum W r^2 with the IRLS weights W frozen at xi = 0 (its gradient at 0 is g), renderer
    with conics fixed: the twin's compositor at means moved by the exact rigid step."""
    from cokoslam.rasterizer._reference import _bin_tiles, _composite, _project

    cam = _identity_camera(scene)
    with torch.no_grad():
        means2d0, conics, depths0, radii = _project(scene.means, scene.quats, scene.scales, cam, settings.eps2d)
        offs, gauss = _bin_tiles(means2d0, depths0, radii, cam.width, cam.height, settings.tile_size)
        T = torch.as_tensor(left_perturbation(xi), dtype=scene.means.dtype)
        X = scene.means @ T[:3, :3].T + T[:3, 3]
        m2 = torch.stack([cam.fx * X[:, 0] / X[:, 2] + cam.cx, cam.fy * X[:, 1] / X[:, 2] + cam.cy], -1)
        m2 = torch.where((radii > 0)[:, None], m2, means2d0)
        out_rgb, out_depth, _ = _composite(m2, conics, scene.opacities, scene.colors, X[:, 2], radii, offs, gauss, cam.width, cam.height, settings)
    Wc, Wd = frozen_w
    return 0.5 * float((Wc * (out_rgb - rgb) ** 2).sum() + (Wd * (out_depth - depth) ** 2).sum())


def test_gradient_matches_finite_difference(make_scene):
    scene = make_scene(150, 40, 30, seed=5, dtype=torch.float64, posed=False)
    settings = RasterSettings(tile_size=8)
    rgb, depth = _targets(scene, settings, 5)
    scene = scene._replace(means=scene.means + torch.tensor([0.02, 0.01, -0.01], dtype=torch.float64))
    # Quadratic weights everywhere (huber above every residual, no alpha weight) so W is constant.
    weights = PoseGNWeights(w_color=0.7, huber_color=10.0, huber_depth=10.0, alpha_power=0.0)
    nat = pose_normal_equations(*_args(scene, settings, rgb, depth, weights))
    out = render(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, _identity_camera(scene), settings)
    covered = (out.alpha > 0).to(torch.float64)
    Wc = covered[..., None] * 0.7 / 10.0
    Wd = covered * (depth > 0) * 0.3 / 10.0
    eps = 1e-6
    fd = np.zeros(6)
    for k in range(6):
        e = np.zeros(6)
        e[k] = eps
        fd[k] = (_cost_at(scene, settings, rgb, depth, weights, e, (Wc, Wd)) - _cost_at(scene, settings, rgb, depth, weights, -e, (Wc, Wd))) / (2 * eps)
    np.testing.assert_allclose(nat.g, fd, rtol=1e-5, atol=1e-7 * np.abs(fd).max())


def test_one_step_moves_towards_the_true_pose(make_scene):
    """Render the scene, move the camera by a few millimetres, and one damped GN step from there
    recovers most of the offset (the conic approximation costs little at this size)."""
    scene = make_scene(600, 80, 60, seed=6, dtype=torch.float64, posed=False)
    settings = RasterSettings()
    cam = _identity_camera(scene)
    out = render(scene.means, scene.quats, scene.scales, scene.opacities, scene.colors, cam, settings)
    rgb, depth = out.rgb.detach(), out.depth.detach()
    xi_true = np.array([0.004, -0.003, 0.002, 0.002, -0.001, 0.0015])
    T = torch.as_tensor(left_perturbation(xi_true), dtype=torch.float64)
    moved = scene._replace(means=scene.means @ T[:3, :3].T + T[:3, 3])
    ne = pose_normal_equations(*_args(moved, settings, rgb, depth, PoseGNWeights(huber_color=1.0, huber_depth=1.0)))
    step = np.linalg.solve(ne.H + 1e-9 * np.eye(6), -ne.g)
    # The step undoes xi_true to first order: left_perturbation(step) @ T ~ identity.
    residual = left_perturbation(step) @ left_perturbation(xi_true)
    before = np.linalg.norm(xi_true[:3])
    after = np.linalg.norm(residual[:3, 3])
    assert after < 0.3 * before
