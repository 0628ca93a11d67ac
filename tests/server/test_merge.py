"""Coarse merge (positions and orientations moved by each submap's correction) and refinement."""

import dataclasses

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from cokoslam.gaussians.model import rgb_to_sh
from cokoslam.geometry.se3 import invert, make_pose, quat_wxyz_to_rotmat
from cokoslam.rasterizer import RasterSettings
from cokoslam.server.merge import merge_submaps, submap_correction, transform_raw
from cokoslam.server.refine import RefineParams, gather_rows, half_resolution, refine, refine_targets, target_psnr
from cokoslam.server.refine import _render as render_raw
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

INTR = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)


def pose(euler_deg, t):
    return make_pose(Rotation.from_euler("zyx", euler_deg, degrees=True).as_matrix(), np.asarray(t, float))


def random_raw(n, rng, center=(0, 0, 3), spread=1.0, opacity_logit=3.0):
    return {
        "means": (np.asarray(center) + spread * rng.normal(size=(n, 3))).astype(np.float32),
        "quats": rng.normal(size=(n, 4)).astype(np.float32) * 2.0,  # unnormalised on purpose
        "log_scales": np.log(rng.uniform(0.02, 0.2, size=(n, 3))).astype(np.float32),
        "opacity_logits": np.full(n, opacity_logit, np.float32),
        "f_dc": rgb_to_sh(torch.from_numpy(rng.uniform(0, 1, size=(n, 3)))).numpy().astype(np.float32),
    }


def message(agent, submap, raw, poses):
    k = len(poses)
    return SubmapMessage(run_id="t", agent_id=agent, submap_id=submap, mode="rd", intrinsics=INTR, gaussians=raw,
                         keyframe_ids=np.arange(k, dtype=np.int64) + 10 * submap, keyframe_poses=np.stack(poses).astype(np.float64),
                         keyframe_features=np.eye(k, 8, dtype=np.float32))


def test_merge_moves_samples_of_each_gaussian_like_the_transform():
    """A Gaussian is the distribution of mu + R(q) diag(s) z: the merged Gaussian must produce C x for the same z."""
    rng = np.random.default_rng(1)
    raw = random_raw(20, rng)
    A = pose([30, -10, 5], [0.5, 0.2, -0.1])  # the submap's anchor in its agent frame
    M = pose([160, 5, -20], [4.0, -3.0, 1.0])  # its anchor in the merged frame
    C = submap_correction(M, A)
    np.testing.assert_allclose(C @ A, M, atol=1e-12)
    moved = transform_raw(raw, C)
    z = rng.normal(size=(200, 3))
    for i in range(len(raw["means"])):
        s = np.exp(raw["log_scales"][i].astype(np.float64))
        x = raw["means"][i] + (quat_wxyz_to_rotmat(raw["quats"][i]) @ (s * z).T).T
        expected = x @ C[:3, :3].T + C[:3, 3]
        got = moved["means"][i] + (quat_wxyz_to_rotmat(moved["quats"][i]) @ (np.exp(moved["log_scales"][i]) * z).T).T
        np.testing.assert_allclose(got, expected, atol=1e-4)
    np.testing.assert_allclose(np.linalg.norm(moved["quats"], axis=1), np.linalg.norm(raw["quats"], axis=1), rtol=1e-5)
    for k in ("log_scales", "opacity_logits", "f_dc"):
        np.testing.assert_array_equal(moved[k], raw[k])


def test_merge_excludes_unmerged_submaps_and_low_opacity():
    rng = np.random.default_rng(2)
    a0, a1 = random_raw(30, rng), random_raw(40, rng)
    a1["opacity_logits"][:5] = -8.0  # opacity ~3e-4
    unmerged = random_raw(25, rng)
    msgs = [message(0, 0, a0, [np.eye(4)]), message(1, 0, a1, [np.eye(4)]), message(2, 0, unmerged, [np.eye(4)])]
    X = pose([90, 0, 0], [1, 2, 3])
    res = merge_submaps(msgs, {(0, 0): np.eye(4), (1, 0): X}, min_opacity=0.005)
    assert res.included == [(0, 0), (1, 0)] and res.excluded == [(2, 0)]
    assert res.dropped_low_opacity == 5 and len(res.gaussians["means"]) == 30 + 35 == len(res.source)
    np.testing.assert_allclose(res.gaussians["means"][30:], a1["means"][5:] @ X[:3, :3].T + X[:3, 3], atol=1e-5)
    np.testing.assert_array_equal(res.source, [0] * 30 + [1] * 35)


def scene_submaps(rng, corrections):
    """Two overlapping submaps of one surface (a textured wall at z = 3) seen from nearby cameras."""
    u, v = np.meshgrid(np.linspace(-1.6, 1.6, 48), np.linspace(-1.2, 1.2, 36))
    # Depths jittered: on an exact plane facing the camera every Gaussian ties in the depth sort, and
    # float rounding after a rigid motion would change the compositing order.
    wall = np.stack([u.ravel(), v.ravel(), 3.0 + rng.uniform(-0.02, 0.02, u.size)], 1)
    color = np.stack([0.5 + 0.4 * np.sin(3 * u.ravel()), 0.5 + 0.4 * np.cos(4 * v.ravel()), 0.5 + 0.3 * np.sin(2 * (u + v).ravel())], 1)
    msgs = []
    for s, shift in enumerate((-0.3, 0.3)):
        keep = np.abs(wall[:, 0] - shift) < 1.3
        n = int(keep.sum())
        raw = {"means": wall[keep].astype(np.float32), "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
               "log_scales": np.full((n, 3), np.log(0.05), np.float32), "opacity_logits": np.full(n, 3.0, np.float32),
               "f_dc": rgb_to_sh(torch.from_numpy(color[keep])).numpy().astype(np.float32)}
        poses = [make_pose(np.eye(3), [shift + dx, 0.0, 0.0]) for dx in (-0.1, 0.1)]
        msgs.append(message(0, s, raw, poses))
    return msgs


def test_refine_does_not_lower_psnr_against_its_targets_and_keeps_inputs():
    rng = np.random.default_rng(3)
    msgs = scene_submaps(rng, None)
    poses = {(0, s): m.anchor_pose for s, m in enumerate(msgs)}
    merged = merge_submaps(msgs, poses, 0.005)
    cfg = RasterSettings()
    views = refine_targets(msgs, merged.corrections, cfg, target_min_alpha=0.9)
    assert len(views) == 4 and all(v.mask.any() for v in views)
    # Spoil the merged colours: the refinement must bring them back toward the submaps' renders.
    spoiled = {k: v.copy() for k, v in merged.gaussians.items()}
    spoiled["f_dc"] += rng.normal(scale=0.5, size=spoiled["f_dc"].shape).astype(np.float32)
    spoiled["means"] += rng.normal(scale=0.01, size=spoiled["means"].shape).astype(np.float32)
    kept = {k: v.copy() for k, v in spoiled.items()}
    spoiled["opacity_logits"][:3] = -7.0  # below the prune threshold
    kept["opacity_logits"][:3] = -7.0
    res = refine(spoiled, views, RefineParams(iterations=40, lr_means=1e-3, lr_colors=0.02, prune_opacity=0.005, eval_views=4), cfg)
    assert res.psnr_after >= res.psnr_before + 1.0, (res.psnr_before, res.psnr_after)
    assert res.pruned == 3 and len(res.gaussians["means"]) == len(spoiled["means"]) - 3
    for k in spoiled:  # the input arrays are not modified in place
        np.testing.assert_array_equal(spoiled[k], kept[k])
    assert target_psnr(res.gaussians, views, cfg) > target_psnr(spoiled, views, cfg)


def test_refine_targets_use_corrected_poses():
    """The merged model rendered at a corrected keyframe pose reproduces the submap's own render."""
    rng = np.random.default_rng(4)
    msgs = scene_submaps(rng, None)[:1]
    X = pose([40, 10, -5], [2.0, -1.0, 0.5])
    merged = merge_submaps(msgs, {(0, 0): X @ msgs[0].anchor_pose}, 0.005)
    views = refine_targets(msgs, merged.corrections, RasterSettings(), 0.5)
    assert target_psnr(merged.gaussians, views, RasterSettings()) > 40.0
    np.testing.assert_allclose(invert(views[0].viewmat.double().numpy()), X @ msgs[0].keyframe_poses[0], atol=1e-5)


def merged_scene_views(rng):
    """The scene's submaps merged at their own anchors, and their refinement targets."""
    msgs = scene_submaps(rng, None)
    merged = merge_submaps(msgs, {(0, s): m.anchor_pose for s, m in enumerate(msgs)}, 0.005)
    return merged, refine_targets(msgs, merged.corrections, RasterSettings(), target_min_alpha=0.9)


def test_refine_budget_grows_with_the_views_and_scales_move_only_when_asked():
    merged, views = merged_scene_views(np.random.default_rng(5))
    g = {k: v.copy() for k, v in merged.gaussians.items()}
    g["f_dc"] += 0.3
    base = dict(lr_means=1e-3, lr_colors=0.02, prune_opacity=0.0, eval_views=0)
    assert refine(g, views, RefineParams(iterations=3, min_passes=2.5, **base), RasterSettings()).iterations == 10  # ceil(2.5 x 4 views)
    assert refine(g, views, RefineParams(iterations=12, min_passes=2.5, **base), RasterSettings()).iterations == 12
    assert refine(g, views, RefineParams(iterations=0, min_passes=2.5, **base), RasterSettings()).iterations == 0  # 0 = off
    fixed = refine(g, views, RefineParams(iterations=8, **base), RasterSettings()).gaussians
    moved = refine(g, views, RefineParams(iterations=8, lr_scales=0.01, **base), RasterSettings()).gaussians
    np.testing.assert_array_equal(fixed["log_scales"], g["log_scales"])
    assert np.abs(moved["log_scales"] - g["log_scales"]).max() > 1e-3


def test_gather_rows_matches_indexing_with_float64_gradients():
    """The refinement's frustum gather: the same values and gradients as x[index] (rows never
    gathered get zero), checked in float64 by finite differences too."""
    g = torch.Generator().manual_seed(3)
    x = torch.randn(50, 3, dtype=torch.float64, generator=g, requires_grad=True)
    index = torch.randperm(50, generator=g)[:17].sort().values
    w = torch.randn(17, 3, dtype=torch.float64, generator=g)
    (grad_ref,) = torch.autograd.grad((x[index] * w).sum(), x)
    y = gather_rows(x, index)
    (grad,) = torch.autograd.grad((y * w).sum(), x)
    assert torch.equal(y, x[index])
    assert torch.equal(grad, grad_ref)
    assert torch.count_nonzero(grad.abs().sum(1)) == 17
    assert torch.autograd.gradcheck(lambda t: gather_rows(t, index), (x,))
    x1 = torch.randn(8, dtype=torch.float64, requires_grad=True)  # one-dimensional rows (opacity logits)
    assert torch.autograd.gradcheck(lambda t: gather_rows(t, torch.tensor([6, 1, 3])), (x1,))


def test_refine_with_nothing_to_do():
    res = refine({k: v[:0] for k, v in random_raw(1, np.random.default_rng(0)).items()}, [], RefineParams(5, 1e-3, 1e-2, 0.005), RasterSettings())
    assert res.pruned == 0 and len(res.gaussians["means"]) == 0 and res.psnr_before is None


@pytest.mark.parametrize("n", [0, 3])
def test_merge_of_nothing(n):
    rng = np.random.default_rng(5)
    msgs = [message(0, 0, random_raw(n, rng), [np.eye(4)])]
    res = merge_submaps(msgs, {}, 0.005)
    assert len(res.gaussians["means"]) == 0 and res.excluded == [(0, 0)]


def test_free_space_carving_drops_only_other_submaps_gaussians_in_front_of_an_observed_surface():
    import torch

    from cokoslam.server.refine import RefineView, carve_free_space
    from cokoslam.types import Intrinsics

    intr = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
    # Submap (0, 0)'s keyframe at the origin looking down +z saw a wall at 2 m over the whole image.
    view = RefineView((0, 0), 0, intr, torch.eye(4), torch.zeros(48, 64, 3), torch.full((48, 64), 2.0), torch.ones(48, 64, dtype=torch.bool))
    means = np.array([[0, 0, 1.0], [0, 0, 2.0], [0, 0, 3.0], [0, 0, 1.0], [5.0, 0, 1.0], [0, 0, 1.96]], np.float32)
    source = np.array([1, 1, 1, 0, 1, 1])  # index into included: (0, 0) is 0, (0, 1) is 1
    g = {"means": means, "log_scales": np.full((6, 3), np.log(0.01), np.float32)}
    keep = carve_free_space(g, source, [(0, 0), (0, 1)], [view], margin_m=0.05, relative_margin=0.02)
    # In front of the wall (other submap): dropped. On it, behind it, the view's own, outside the image,
    # and within the margin (1.96 + 0.01 > 2 - 0.05): kept.
    assert keep.tolist() == [False, True, True, True, True, True]
    dedupe = carve_free_space(g, source, [(0, 0), (0, 1)], [view], margin_m=0.05, relative_margin=0.02, dedupe_later=True)
    assert dedupe.tolist() == [False, False, True, True, True, False]  # the later submap's copy of the wall goes too


def test_half_resolution_view_is_the_half_size_camera_with_block_averaged_targets():
    """A coarse refinement view: rendering the map with its intrinsics gives about the 2x2 average of
    the full-size render (the camera is the same, pixel centres included), and a block is in the
    mask only when its four pixels are."""
    rng = np.random.default_rng(6)
    msgs = scene_submaps(rng, None)[:1]
    merged = merge_submaps(msgs, {(0, 0): msgs[0].anchor_pose}, 0.005)
    view = refine_targets(msgs, merged.corrections, RasterSettings(), 0.5)[0]
    view.mask[3, 5] = False  # block (1, 2)
    half = half_resolution(view)
    assert (half.intrinsics.width, half.intrinsics.height) == (INTR.width // 2, INTR.height // 2)
    assert half.rgb.shape == (INTR.height // 2, INTR.width // 2, 3) and half.depth.shape == half.mask.shape
    assert not half.mask[1, 2] and half.mask.sum() == view.mask.reshape(24, 2, 32, 2).all(3).all(1).sum()
    torch.testing.assert_close(half.rgb[4, 7], view.rgb[8:10, 14:16].mean((0, 1)))
    p = {k: torch.from_numpy(v) for k, v in merged.gaussians.items()}
    rendered = render_raw(p, half.intrinsics, half.viewmat, RasterSettings())
    both = half.mask & (rendered.alpha > 0.99)
    assert both.float().mean() > 0.5
    error = (rendered.rgb - half.rgb).abs().mean(-1)[both].mean().item()
    shifted = dataclasses.replace(half.intrinsics, cx=half.intrinsics.cx + 0.5, cy=half.intrinsics.cy + 0.5)  # the wrong pixel centres
    error_shifted = (render_raw(p, shifted, half.viewmat, RasterSettings()).rgb - half.rgb).abs().mean(-1)[both].mean().item()
    assert error < 0.02 and error < 0.5 * error_shifted, (error, error_shifted)  # measured 0.009 and 0.039


def test_refine_with_coarse_steps_still_fits_the_targets():
    rng = np.random.default_rng(7)
    merged, views = merged_scene_views(rng)
    spoiled = {k: v.copy() for k, v in merged.gaussians.items()}
    spoiled["f_dc"] += rng.normal(scale=0.5, size=spoiled["f_dc"].shape).astype(np.float32)
    res = refine(spoiled, views, RefineParams(iterations=40, lr_means=1e-3, lr_colors=0.02, prune_opacity=0.0, eval_views=4,
                                              coarse_fraction=0.5), RasterSettings())
    assert res.psnr_after >= res.psnr_before + 1.0, (res.psnr_before, res.psnr_after)
