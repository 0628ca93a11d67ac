"""Image keypoints of a submap's rendered keyframes, for registration's coarse pose (our addition).

The paper's coarse registration is FPFH + RANSAC on the submaps' point clouds. In rooms that is
ambiguous: walls and floor fit each other in many wrong ways, and wrong poses reach more geometric
inliers than the true one (measured on the demo scene of seed 1: FPFH RANSAC put all 12
inter-agent proposals 1.35-6.65 m off; BENCHMARKS.md). What tells the right pose from those is
appearance, and the server has it: every mode sends the submap's Gaussians and its keyframe
poses, so the server renders the submap at up to `views` of its keyframes (the same keyframes
as the `rd` cloud), detects SIFT keypoints (OpenCV) on each render where the submap is confident
(alpha >= min_alpha), and lifts them to 3D with the rendered depth into the anchor camera frame.
Two submaps' keypoints are matched view pair by view pair with Lowe's ratio test (pooled over a
submap's views, a point seen in two keyframes would be its own second-nearest neighbour and fail
the test); `registration.register` then runs RANSAC on these 3D-3D matches.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.rasterizer import RasterSettings
from cokoslam.server.clouds import rendered_view, submap_model, view_indices
from cokoslam.transport.messages import SubmapMessage


@dataclass(frozen=True)
class KeypointView:
    """The keypoints of one rendered keyframe: points [n, 3] float64 in the submap's anchor camera
    frame and their SIFT descriptors [n, 128] uint8 (OpenCV's are integers 0-255 held as float32:
    kept as bytes, a quarter of the memory, since the server keeps every submap's keypoints)."""

    points: np.ndarray
    descriptors: np.ndarray


def submap_keypoints(msg: SubmapMessage, render_cfg: RasterSettings, min_alpha: float, views: int,
                     max_features: int = 1000) -> list[KeypointView]:
    """SIFT keypoints of the submap rendered at up to `views` of its keyframes (spread evenly, the
    anchor first), each with the rendered depth (the expected depth, as the `rd` cloud) at its pixel."""
    if msg.n_gaussians == 0:
        return []
    model = submap_model(msg)
    sift = cv2.SIFT_create(nfeatures=max_features)
    inv_anchor = invert(msg.anchor_pose)
    out = []
    for i in view_indices(len(msg.keyframe_poses), views):
        T_wc = msg.keyframe_poses[i]
        depth, rgb = rendered_view(msg, render_cfg, min_alpha, T_wc, model, normalize=True, normalize_depth=False)
        gray = cv2.cvtColor(np.round(rgb * 255).astype(np.uint8), cv2.COLOR_RGB2GRAY)
        found, descriptors = sift.detectAndCompute(gray, (depth > 0).astype(np.uint8) * 255)
        if descriptors is None or not found:
            continue
        uv = np.array([k.pt for k in found], dtype=np.float64)
        u = np.clip(np.round(uv[:, 0]).astype(int), 0, depth.shape[1] - 1)
        v = np.clip(np.round(uv[:, 1]).astype(int), 0, depth.shape[0] - 1)
        z = depth[v, u]
        ok = z > 0
        if not ok.any():
            continue
        # Backproject at the sub-pixel keypoint location, with the depth of its pixel.
        K = msg.intrinsics.K
        pts = np.stack([(uv[ok, 0] - K[0, 2]) / K[0, 0] * z[ok], (uv[ok, 1] - K[1, 2]) / K[1, 1] * z[ok], z[ok]], axis=1)
        out.append(KeypointView(transform_points(pts, inv_anchor @ T_wc), descriptors[ok].clip(0, 255).astype(np.uint8)))
    return out


def match_keypoints(source: list[KeypointView], target: list[KeypointView], ratio: float) -> tuple[np.ndarray, np.ndarray]:
    """Matched 3D points (source [m, 3], target [m, 3]), each in its own anchor frame: for every pair
    of a source and a target view, the source keypoints whose nearest target descriptor is closer
    than `ratio` x the second nearest."""
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    src_pts, tgt_pts = [], []
    for s in source:
        for t in target:
            if len(s.descriptors) < 2 or len(t.descriptors) < 2:
                continue
            found = matcher.knnMatch(s.descriptors.astype(np.float32), t.descriptors.astype(np.float32), k=2)
            pairs = [m for m in found if len(m) == 2 and m[0].distance < ratio * m[1].distance]
            if pairs:
                src_pts.append(s.points[[m[0].queryIdx for m in pairs]])
                tgt_pts.append(t.points[[m[0].trainIdx for m in pairs]])
    if not src_pts:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.concatenate(src_pts), np.concatenate(tgt_pts)
