"""The agent's own submaps at its held-out test views: the pose chain from the ground-truth world
into the agent's (estimated) frame, and coverage told apart from fit."""

import dataclasses
from types import SimpleNamespace

import numpy as np
import torch

from cokoslam.datasets import load_dataset
from cokoslam.evaluation.agent_eval import agent_held_out_views, submap_held_out_metrics
from cokoslam.gaussians.model import rgb_to_sh
from cokoslam.geometry.projection import backproject_pixels
from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.rasterizer import RasterSettings


def _submap_of_view(rgb: np.ndarray, depth: np.ndarray, T_wc: np.ndarray, K: np.ndarray, intrinsics, rows: slice):
    """A 'submap' of one view: a Gaussian at every valid pixel of `rows`, back-projected with pose T_wc."""
    h, w = depth.shape
    v, u = np.mgrid[0:h, 0:w]
    keep = np.zeros((h, w), bool)
    keep[rows] = True
    keep &= depth > 0
    z = depth[keep].astype(np.float64)
    points = transform_points(backproject_pixels(u[keep], v[keep], z, K), T_wc)
    scale = 0.4 * z / K[0, 0]  # under a pixel's footprint
    n = len(points)
    gaussians = {
        "means": points.astype(np.float32),
        "quats": np.tile(np.array([1, 0, 0, 0], np.float32), (n, 1)),
        "log_scales": np.log(np.repeat(scale[:, None], 3, 1)).astype(np.float32),
        "opacity_logits": np.full(n, 5.0, np.float32),
        "f_dc": rgb_to_sh(torch.as_tensor(rgb[keep] / 255.0, dtype=torch.float32)).numpy(),
    }
    return SimpleNamespace(gaussians=gaussians, intrinsics=intrinsics, keyframe_poses=T_wc[None])


def _metrics(tiny_scene, B: np.ndarray, rows: slice = slice(None), wrong_world: bool = False):
    """Test view 0 rendered by a map made from its own images, through agent_held_out_views, with
    the estimate (and the map) in the ground truth's frame moved by B, as an agent's frame is its own."""
    ds = load_dataset("auto", tiny_scene)
    seq, tv = ds.agents[0], ds.test_views[0]
    W = ds.gt_world_from_agent[0]
    poses = [B @ T for T in np.asarray(seq.gt_poses)]
    view = tv.frames[0]
    T_view = B @ invert(W) @ tv.world_poses[0]  # the test view in the estimate's frame
    submap = _submap_of_view(view.rgb, view.depth, T_view, seq.intrinsics.K, seq.intrinsics, rows)
    if wrong_world:  # the agent's first frame in the world forgotten
        ds = dataclasses.replace(ds, gt_world_from_agent={a: np.eye(4) for a in ds.agents})
    views = agent_held_out_views(poses, ds, 0)
    assert [v.frame for v in views] == list(range(len(tv.frames)))  # all next to a frame of the whole path
    return submap_held_out_metrics([submap], views[:1], tv.frames, RasterSettings(num_threads=1))


def test_a_map_made_from_a_test_view_renders_it_back_through_the_pose_chain(tiny_scene):
    m = _metrics(tiny_scene, np.eye(4))
    # Measured 27.1 dB: not higher, since the Gaussians blur (a 0.4 px sigma plus the low-pass filter).
    assert m.views == 1 and m.coverage > 0.99 and m.psnr > 25.0 and abs(m.covered_psnr - m.psnr) < 0.01
    # The estimate's frame rotated and moved: the alignment carries the view to the same place.
    c, s = np.cos(0.4), np.sin(0.4)
    B = np.array([[c, -s, 0, 0.3], [s, c, 0, -0.2], [0, 0, 1, 0.1], [0, 0, 0, 1.0]])
    moved = _metrics(tiny_scene, B)
    assert abs(moved.psnr - m.psnr) < 0.05 and abs(moved.depth_l1_cm - m.depth_l1_cm) < 0.5
    # Without the agent's first frame in the world the view lands elsewhere.
    assert _metrics(tiny_scene, np.eye(4), wrong_world=True).psnr < m.psnr - 10.0  # measured 9.5 dB


def test_coverage_is_told_apart_from_fit(tiny_scene):
    m = _metrics(tiny_scene, np.eye(4))
    top = _metrics(tiny_scene, np.eye(4), rows=slice(0, 36))  # the upper half of the 72 rows mapped
    # Measured: coverage 0.50, covered 27.2 against 27.1 dB, whole images 13.4 dB.
    assert 0.45 < top.coverage < 0.55 and top.covered_psnr > m.covered_psnr - 0.5 and top.psnr < m.psnr - 10.0
