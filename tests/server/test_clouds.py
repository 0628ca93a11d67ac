"""Registration clouds per transmission mode, checked against the back-projected ground-truth depth."""

import numpy as np
import pytest
import torch

from cokoslam.agent.submap import encode_depth_png
from cokoslam.datasets import load_dataset
from cokoslam.gaussians.model import rgb_to_sh
from cokoslam.geometry.projection import backproject_valid
from cokoslam.rasterizer import RasterSettings
from cokoslam.server.clouds import rendered_depth, rendered_view, submap_cloud, submap_colored_cloud, view_indices
from cokoslam.synth import generate_dataset
from cokoslam.transport.messages import SubmapMessage


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("clouds") / "scene"
    generate_dataset(root, agents=1, frames=8, width=96, height=72, seed=0, progress=False)
    return load_dataset("auto", root).agents[0]


def gaussians_from_frames(seq, frames, stride=1):
    """One small opaque Gaussian per pixel of each frame's GT depth, placed with the GT pose."""
    K = seq.intrinsics
    parts = []
    for f in frames:
        fr = seq[f]
        depth = fr.depth.copy()
        mask = np.zeros_like(depth, bool)
        mask[::stride, ::stride] = True
        depth[~mask] = 0
        cam = backproject_valid(depth, K.K)
        T = seq.gt_poses[f]
        world = cam @ T[:3, :3].T + T[:3, 3]
        rgb = fr.rgb[depth > 0].astype(np.float64) / 255.0
        scale = 0.3 * stride * cam[:, 2] / K.fx  # small: wider splats let nearer neighbours bias the depth
        parts.append((world, rgb, scale))
    world = np.concatenate([p[0] for p in parts])
    rgb = np.concatenate([p[1] for p in parts])
    scale = np.concatenate([p[2] for p in parts])
    n = len(world)
    return {
        "means": world.astype(np.float32),
        "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        "log_scales": np.log(np.repeat(scale[:, None], 3, 1)).astype(np.float32),
        "opacity_logits": np.full(n, 4.6, np.float32),  # opacity 0.99
        "f_dc": rgb_to_sh(torch.from_numpy(rgb)).numpy().astype(np.float32),
    }


def message(seq, mode, frames=(0,), gaussians=None, **extra):
    fr = seq[frames[0]]
    return SubmapMessage(
        run_id="t", agent_id=0, submap_id=0, mode=mode, intrinsics=seq.intrinsics,
        gaussians=gaussians if gaussians is not None else gaussians_from_frames(seq, frames),
        keyframe_ids=np.array(frames, np.int64), keyframe_poses=np.stack([seq.gt_poses[f] for f in frames]),
        keyframe_features=np.eye(len(frames), 4, dtype=np.float32), **extra,
    )


def test_rd_cloud_matches_gt_depth(seq):
    msg = message(seq, "rd")
    gt = seq[0].depth
    for normalize in (True, False):
        d, rgb = rendered_view(msg, RasterSettings(), 0.9, normalize=normalize)
        both = (d > 0) & (gt > 0)
        assert both.sum() > 0.8 * (gt > 0).sum()  # the alpha mask keeps most of the image
        rel = np.abs(d[both] - gt[both]) / gt[both]
        assert np.median(rel) < 0.015 and np.percentile(rel, 90) < 0.04, (normalize, np.median(rel))
        colour_err = np.abs(rgb[both] - seq[0].rgb[both] / 255.0).mean()
        assert colour_err < 0.08
    # The cloud is that depth back-projected in the anchor camera frame (= the agent frame here).
    pts = submap_cloud(msg, min_alpha=0.9)
    np.testing.assert_allclose(pts, backproject_valid(rendered_view(msg, RasterSettings(), 0.9)[0], seq.intrinsics.K))
    assert np.median(np.abs(pts[:, 2] - gt[rendered_view(msg, RasterSettings(), 0.9)[0] > 0]) / pts[:, 2]) < 0.015


def test_alpha_mask_drops_uncovered_pixels(seq):
    g = gaussians_from_frames(seq, [0])
    keep = g["means"][:, 0] < np.median(g["means"][:, 0])  # only half the scene has Gaussians
    msg = message(seq, "rd", gaussians={k: v[keep] for k, v in g.items()})
    d = rendered_depth(msg, RasterSettings(), 0.9)
    full = rendered_depth(message(seq, "rd"), RasterSettings(), 0.9)
    assert 0.2 * (full > 0).sum() < (d > 0).sum() < 0.8 * (full > 0).sum()


def test_cd_cloud_is_the_backprojected_png_depth_coloured_where_the_submap_renders_confidently(seq):
    gt = seq[0].depth
    g = gaussians_from_frames(seq, [0])
    keep = g["means"][:, 0] < np.median(g["means"][:, 0])  # a cd submap has holes (what the next anchor sees went)
    msg = message(seq, "cd", depth_png=encode_depth_png(gt, 5000.0), depth_scale=5000.0, gaussians={k: v[keep] for k, v in g.items()})
    pts, colours = submap_colored_cloud(msg, min_alpha=0.9)
    ref = backproject_valid(gt, seq.intrinsics.K)
    assert pts.shape == ref.shape  # every camera-depth point, covered by the render or not
    assert np.abs(pts - ref).max() < 1.5 / 5000.0 * 2  # PNG quantisation (0.2 mm steps), x/y scale with z
    # Colours (for the registration's colour check) are the submap's render where it covers the pixel, NaN elsewhere.
    covered = (rendered_view(msg, RasterSettings(), 0.9)[0] > 0)[gt > 0]
    assert colours.shape == pts.shape and 0.2 < covered.mean() < 0.8
    assert np.isfinite(colours[covered]).all() and np.isnan(colours[~covered]).all()
    assert np.abs(colours[covered] - seq[0].rgb[gt > 0][covered] / 255.0).mean() < 0.08
    # A cd submap without Gaussians: the whole PNG, no colours.
    bare = message(seq, "cd", depth_png=encode_depth_png(gt, 5000.0), depth_scale=5000.0, gaussians={k: v[:0] for k, v in msg.gaussians.items()})
    assert submap_colored_cloud(bare)[1] is None and len(submap_cloud(bare)) == (gt > 0).sum()


def test_pcd_cloud_is_the_transmitted_cloud(seq):
    from cokoslam.agent.mapper import Keyframe
    from cokoslam.agent.submap import anchor_point_cloud

    fr = seq[0]
    kf = Keyframe(0, torch.from_numpy(fr.rgb / 255.0).float(), torch.from_numpy(fr.depth), seq.gt_poses[0])
    pc = anchor_point_cloud(kf, seq.intrinsics)
    msg = message(seq, "pcd", point_cloud=pc)
    pts, cols = submap_colored_cloud(msg)
    np.testing.assert_allclose(pts, backproject_valid(fr.depth, seq.intrinsics.K), atol=1e-5)
    np.testing.assert_allclose(cols, pc[:, 3:6], atol=1e-6)


def test_multiview_rd_cloud_is_in_the_anchor_frame(seq):
    frames = [0, 3, 7]
    msg = message(seq, "rd", frames=frames)
    one = submap_cloud(msg, views=1)
    many = submap_cloud(msg, views=3)
    assert len(many) > 2 * len(one)
    # Every fused point, moved to the agent frame with the anchor pose, lies on the GT surface of
    # one of the keyframes: projected into that keyframe it has that keyframe's GT depth.
    A = seq.gt_poses[0]
    world = many @ A[:3, :3].T + A[:3, 3]
    K = seq.intrinsics
    best = np.full(len(world), np.inf)
    for f in frames:
        V = np.linalg.inv(seq.gt_poses[f])
        cam = world @ V[:3, :3].T + V[:3, 3]
        z = np.maximum(cam[:, 2], 1e-6)
        u = np.round(K.fx * cam[:, 0] / z + K.cx).astype(int)
        v = np.round(K.fy * cam[:, 1] / z + K.cy).astype(int)
        inside = (cam[:, 2] > 0) & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height)
        gt = np.zeros(len(world))
        gt[inside] = seq[f].depth[v[inside], u[inside]]
        ok = inside & (gt > 0)
        best[ok] = np.minimum(best[ok], np.abs(z[ok] - gt[ok]) / gt[ok])
    assert np.median(best) < 0.015 and np.percentile(best, 90) < 0.04
    assert view_indices(10, 4) == [0, 3, 6, 9] and view_indices(1, 8) == [0] and view_indices(5, 1) == [0]


def test_missing_mode_data_is_a_clear_error(seq):
    with pytest.raises(ValueError, match="depth PNG"):
        submap_cloud(message(seq, "cd"))
    with pytest.raises(ValueError, match="point cloud"):
        submap_cloud(message(seq, "pcd"))
    empty = {k: v[:0] for k, v in gaussians_from_frames(seq, [0], stride=8).items()}
    with pytest.raises(ValueError, match="no Gaussians"):
        submap_cloud(message(seq, "rd", gaussians=empty))
    with pytest.raises(ValueError, match="the intrinsics say"):
        submap_cloud(message(seq, "cd", depth_png=encode_depth_png(seq[0].depth[:10]), depth_scale=5000.0))
