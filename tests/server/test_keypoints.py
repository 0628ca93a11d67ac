"""Keypoint coarse registration: SIFT on rendered keyframes of two submaps, RANSAC on the 3D matches."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.datasets import load_dataset
from cokoslam.geometry.se3 import invert, rotation_angle_deg, transform_points
from cokoslam.rasterizer import RasterSettings
from cokoslam.server.keypoints import match_keypoints, submap_keypoints
from cokoslam.server.registration import RegistrationParams, keypoint_coarse_pose, register
from cokoslam.synth import generate_dataset
from tests.server.test_clouds import message
from tests.server.test_registration import big_transform, room_cloud


@pytest.fixture(scope="module")
def seq(tmp_path_factory):
    root = tmp_path_factory.mktemp("keypoints") / "scene"
    generate_dataset(root, agents=1, frames=24, width=160, height=120, seed=0, progress=False)
    return load_dataset("auto", root).agents[0]


def moved(msg, G):
    """The same submap as another agent would hold it: its agent frame moved by G (p_new = G p_old)."""
    g = dict(msg.gaussians)
    g["means"] = transform_points(g["means"].astype(np.float64), G).astype(np.float32)
    return msg.__class__(**{**msg.__dict__, "gaussians": g, "keyframe_poses": np.stack([G @ T for T in msg.keyframe_poses]),
                            "agent_id": 1})


def test_rendered_keypoints_of_two_agents_give_the_relative_anchor_pose(seq):
    a = message(seq, "rd", frames=(0, 4, 8))
    G = big_transform()
    b = moved(message(seq, "rd", frames=(6, 10, 14)), G)
    cfg = RasterSettings()
    ka, kb = submap_keypoints(a, cfg, 0.9, views=3), submap_keypoints(b, cfg, 0.9, views=3)
    assert len(ka) == 3 and len(kb) == 3 and all(len(v.points) > 20 for v in ka + kb)
    src, tgt = match_keypoints(kb, ka, ratio=0.8)
    T, inliers = keypoint_coarse_pose(src, tgt, RegistrationParams(keypoint_distance=0.05))
    T_true = invert(a.anchor_pose) @ invert(G) @ b.anchor_pose  # p_anchorA = T p_anchorB (b's poses are in its moved frame)
    err = invert(T_true) @ T
    assert inliers >= 50, inliers
    assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 1.0
    # Each keypoint lies on the submap's surface: in the anchor frame, at the GT depth of the anchor view.
    pts = ka[0].points
    K = seq.intrinsics
    u = np.round(K.fx * pts[:, 0] / pts[:, 2] + K.cx).astype(int)
    v = np.round(K.fy * pts[:, 1] / pts[:, 2] + K.cy).astype(int)
    gt = seq[0].depth[v.clip(0, K.height - 1), u.clip(0, K.width - 1)]
    # measured 1.4 %: keypoints sit on texture and depth edges, where the expected depth of an
    # unfitted submap (opacity 0.99, no alpha division) mixes neighbours
    assert np.median(np.abs(pts[:, 2] - gt) / gt) < 0.03


def test_keypoint_ransac_recovers_a_pose_among_outliers_and_finds_none_in_noise():
    rng = np.random.default_rng(0)
    T_true = big_transform()
    src = rng.uniform(-3, 3, size=(300, 3))
    tgt = transform_points(src, T_true) + rng.normal(scale=0.005, size=src.shape)
    wrong = rng.random(300) < 0.7  # 70 % wrong matches
    tgt[wrong] = rng.uniform(-3, 3, size=(int(wrong.sum()), 3))
    p = RegistrationParams(keypoint_distance=0.05)
    T, inliers = keypoint_coarse_pose(src, tgt, p)
    err = invert(T_true) @ T
    assert inliers == int((~wrong).sum())
    assert np.linalg.norm(err[:3, 3]) < 0.005 and rotation_angle_deg(err[:3, :3]) < 0.2
    _, noise_inliers = keypoint_coarse_pose(src, rng.uniform(-3, 3, size=(300, 3)), p)
    assert noise_inliers < p.min_keypoint_inliers
    assert keypoint_coarse_pose(src[:2], tgt[:2], p)[1] == 0


def partial_overlap():
    """Target: a room corner. Source: a third of it (moved by a known transform) and as many points
    of a structure the target does not have, so ICP at the true pose matches ~1/3 of the source."""
    rng = np.random.default_rng(2)
    target = room_cloud(rng)
    shared = target[target[:, 0] < 1.0]
    other = np.column_stack([rng.uniform(4, 6, 2 * len(shared)), rng.uniform(0, 3, 2 * len(shared)), rng.uniform(0, 2.5, 2 * len(shared))])
    other[: len(shared), 0] = 4.0  # a wall and a volume of clutter beyond the target's extent
    T_true = big_transform()
    source = transform_points(np.concatenate([shared, other]), invert(T_true)) + rng.normal(scale=0.002, size=(3 * len(shared), 3))
    return source, target, T_true, rng


def test_keypoint_pose_is_accepted_on_the_overlap_it_implies_where_absolute_fitness_rejects():
    source, target, T_true, rng = partial_overlap()
    p = RegistrationParams(ransac_iterations=20000).scaled(3.0)
    pick = rng.choice(len(source) // 3, 60, replace=False)  # right matches, in the shared part
    matches = (source[pick], transform_points(source[pick], T_true))
    res = register(source, target, p, keypoint_matches=matches)
    err = invert(T_true) @ res.T_target_source
    assert res.coarse == "keypoints" and res.keypoint_inliers == 60
    assert res.fitness < p.min_fitness  # the shared part only
    assert res.accepted, res.reason
    assert res.relative_fitness > 0.9 and np.linalg.norm(err[:3, 3]) < 0.02 and rotation_angle_deg(err[:3, :3]) < 1.0
    # With the paper's test (absolute fitness), the same pose is rejected.
    at_truth = register(source, target, p, keypoint_matches=None)
    assert not at_truth.accepted and at_truth.coarse == "fpfh"


def test_too_few_keypoint_inliers_fall_back_to_fpfh():
    rng = np.random.default_rng(3)
    target = room_cloud(rng)
    T_true = big_transform()
    source = transform_points(target, invert(T_true)) + rng.normal(scale=0.002, size=target.shape)
    bad = (rng.uniform(-3, 3, (100, 3)), rng.uniform(-3, 3, (100, 3)))
    res = register(source, target, RegistrationParams(ransac_iterations=20000).scaled(3.0), keypoint_matches=bad)
    err = invert(T_true) @ res.T_target_source
    assert res.coarse == "fpfh" and res.keypoint_inliers < 20
    assert res.accepted, res.reason
    assert np.linalg.norm(err[:3, 3]) < 0.02


def test_without_the_fpfh_fallback_too_few_keypoint_inliers_reject_the_pair():
    rng = np.random.default_rng(3)
    target = room_cloud(rng)
    source = transform_points(target, invert(big_transform())) + rng.normal(scale=0.002, size=target.shape)
    bad = (rng.uniform(-3, 3, (100, 3)), rng.uniform(-3, 3, (100, 3)))
    res = register(source, target, RegistrationParams(ransac_iterations=20000, fpfh_fallback=False).scaled(3.0), keypoint_matches=bad)
    assert not res.accepted and res.coarse == "keypoints" and res.keypoint_inliers < 20
    assert "no FPFH fallback" in res.reason
