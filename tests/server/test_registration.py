"""Registration with no initial guess on a real depth frame, moved by a large unknown transform."""

from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from cokoslam.geometry.se3 import rotation_angle_deg
from cokoslam.server.registration import RegistrationParams, register, register_from_guess

SHARED = Path(__file__).resolve().parents[2].parent / "shared" / "data"


def backproject(depth, fx, fy, cx, cy):
    v, u = np.nonzero(depth > 0)
    z = depth[v, u]
    return np.stack([(u - cx) / fx * z, (v - cy) / fy * z, z], 1)


def room_cloud(rng):
    """A synthetic corner of a room with boxes: planes at different orientations give FPFH structure."""
    pts = []
    for _ in range(3000):
        pts.append([rng.uniform(0, 3), rng.uniform(0, 3), 0.0])  # floor
        pts.append([0.0, rng.uniform(0, 3), rng.uniform(0, 2.5)])  # wall x=0
        pts.append([rng.uniform(0, 3), 0.0, rng.uniform(0, 2.5)])  # wall y=0
    for cx, cy, s in [(1.0, 1.2, 0.5), (2.0, 0.6, 0.3), (0.6, 2.2, 0.4)]:
        for _ in range(800):
            face = rng.integers(0, 5)
            a, b = rng.uniform(-s / 2, s / 2, 2)
            p = {0: [a, b, s], 1: [s / 2, a, b + s / 2], 2: [-s / 2, a, b + s / 2], 3: [a, s / 2, b + s / 2], 4: [a, -s / 2, b + s / 2]}[face]
            pts.append([cx + p[0], cy + p[1], p[2]])
    return np.array(pts)


def big_transform():
    T = np.eye(4)
    T[:3, :3] = Rotation.from_euler("zyx", [120, 10, -5], degrees=True).as_matrix()
    T[:3, 3] = [2.0, -1.0, 0.5]
    return T


def test_recovers_large_transform_on_synthetic_room():
    rng = np.random.default_rng(0)
    target = room_cloud(rng)
    T_true = big_transform()
    source = (target - T_true[:3, 3]) @ T_true[:3, :3]  # p_target = T p_source
    source += rng.normal(scale=0.002, size=source.shape)
    # ~5 cm point spacing: the metric parameters scaled x3 from the Replica reference.
    res = register(source, target, RegistrationParams(ransac_iterations=20000).scaled(3.0))
    assert res.accepted, res.reason
    err = np.linalg.inv(T_true) @ res.T_target_source
    assert np.linalg.norm(err[:3, 3]) < 0.02 and rotation_angle_deg(err[:3, :3]) < 1.0
    assert np.all(np.linalg.eigvalsh(res.information) > 0)


def test_rejects_unrelated_clouds():
    rng = np.random.default_rng(1)
    target = room_cloud(rng)
    noise = rng.uniform(-2, 2, size=(6000, 3))
    res = register(noise, target, RegistrationParams(ransac_iterations=20000).scaled(3.0))
    assert not res.accepted


def test_too_few_points():
    res = register(np.zeros((10, 3)), np.zeros((10, 3)))
    assert not res.accepted and "too few" in res.reason


@pytest.mark.shared_data
def test_icl_frames_register_without_initial_pose():
    root = SHARED / "icl_livingroom1_micro"
    if not root.is_dir():
        pytest.skip("../shared/data/icl_livingroom1_micro not found: real-data registration test skipped")
    from cokoslam.datasets import load_dataset

    seq = load_dataset("icl", root, resize=(320, 240)).agents[0]
    K = seq.intrinsics
    a, b = seq[0], seq[20]
    src = backproject(b.depth, K.fx, K.fy, K.cx, K.cy)
    tgt = backproject(a.depth, K.fx, K.fy, K.cx, K.cy)
    # Hide the true relative pose behind a large extra rotation of the source cloud.
    T_hide = big_transform()
    src_hidden = src @ T_hide[:3, :3].T + T_hide[:3, 3]
    res = register(src_hidden, tgt, RegistrationParams(ransac_iterations=50000, icp_distance=0.02))
    assert res.accepted, res.reason
    T_est = res.T_target_source @ T_hide  # maps b's camera frame into a's
    T_gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses[20]
    err = np.linalg.inv(T_gt) @ T_est
    assert np.linalg.norm(err[:3, 3]) < 0.03 and rotation_angle_deg(err[:3, :3]) < 2.0


@pytest.mark.shared_data
def test_polish_refines_a_pose_the_coarse_parameters_leave_off():
    """Registration parameters 4x too coarse for the cloud (as the demo's x8 for clouds fitting ~x3.7):
    the tuned stages stop ~1 cm off; the polish stages reach what parameters fitting the cloud give."""
    root = SHARED / "icl_livingroom1_micro"
    if not root.is_dir():
        pytest.skip("../shared/data/icl_livingroom1_micro not found: real-data registration test skipped")
    from dataclasses import replace

    from cokoslam.datasets import load_dataset

    seq = load_dataset("icl", root, resize=(320, 240)).agents[0]
    K = seq.intrinsics
    src = backproject(seq[20].depth, K.fx, K.fy, K.cx, K.cy)
    tgt = backproject(seq[0].depth, K.fx, K.fy, K.cx, K.cy)
    T_gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses[20]
    off = np.eye(4)
    off[:3, :3] = Rotation.from_euler("xyz", [1.5, -1, 1], degrees=True).as_matrix()
    off[:3, 3] = [0.03, -0.02, 0.02]
    coarse = RegistrationParams(icp_distance=0.02).scaled(4.0)
    errors = {}
    for iterations in (0, 30):
        res = register_from_guess(src, tgt, T_gt @ off, replace(coarse, polish_iterations=iterations))
        assert res.accepted, res.reason
        err = np.linalg.inv(T_gt) @ res.T_target_source
        errors[iterations] = np.linalg.norm(err[:3, 3])
        assert np.all(np.linalg.eigvalsh(res.information) > 0)
    # Measured: 0.97 cm without the polish, 0.46 cm with it (0.46 cm with parameters at scale 1).
    assert errors[0] > 0.008 and errors[30] < 0.006, errors


def test_colour_check_accepts_matching_and_rejects_mismatched_colours():
    rng = np.random.default_rng(2)
    target = room_cloud(rng)
    colors = np.stack([0.5 + 0.4 * np.sin(2.0 * target[:, 0]), 0.5 + 0.4 * np.sin(1.5 * target[:, 1]), 0.5 + 0.4 * np.cos(3.0 * target[:, 2])], 1)
    T_true = big_transform()
    source = (target - T_true[:3, 3]) @ T_true[:3, :3]
    p = RegistrationParams(ransac_iterations=20000).scaled(3.0)
    ok = register(source, target, p, colors, colors)
    assert ok.accepted, ok.reason
    assert ok.color_agreement is not None and ok.color_agreement > 0.9
    # The same geometry with colours that do not belong to it: the geometry alone would pass.
    wrong = register(source, target, p, colors, rng.permutation(colors))
    assert not wrong.accepted and "colour agreement" in wrong.reason
    assert register(source, target, p).color_agreement is None
    # Points without colour (NaN, as in cd clouds) are left out of the check, not counted as mismatches...
    partial = colors.copy()
    partial[rng.random(len(partial)) < 0.5] = np.nan
    half = register(source, target, p, colors, partial)
    assert half.accepted and half.color_agreement > 0.9, half.reason
    wrong_half = register(source, target, p, colors, np.where(np.isnan(partial), np.nan, rng.permutation(colors)))
    assert not wrong_half.accepted and "colour agreement" in wrong_half.reason
    # ...and with (almost) none coloured the check cannot run: rejected, not waved through.
    bare = register(source, target, p, colors, np.full_like(colors, np.nan))
    assert not bare.accepted and "too few coloured correspondences" in bare.reason and bare.color_agreement is None


def test_inlier_rmse_check_rejects_converged_icp_on_unrelated_dense_clouds():
    # Two unrelated clouds dense enough that ICP always finds neighbours: ICP from a guess (the magic
    # baseline's loop between submaps that do not overlap) converges with a fitness that passes, but
    # its inliers sit at random within the ICP distance (RMSE ~0.74 d, chance level 0.71-0.77 d).
    # The old absolute bound (0.01 m x scale, above the ICP distance) accepted this loop.
    rng = np.random.default_rng(3)
    a, b = rng.uniform(0, 1, (60000, 3)), rng.uniform(0, 1, (60000, 3))
    p = RegistrationParams().scaled(3.0)
    res = register_from_guess(a, b, np.eye(4), p)
    assert res.fitness > p.min_fitness  # fitness alone would accept it
    assert res.inlier_rmse > 0.69 * p.icp_distance
    assert not res.accepted and res.reason.startswith("inlier RMSE"), res.reason


def test_inlier_rmse_check_keeps_right_registrations_well_inside():
    rng = np.random.default_rng(0)
    target = room_cloud(rng)
    T_true = big_transform()
    source = (target - T_true[:3, 3]) @ T_true[:3, :3] + rng.normal(scale=0.002, size=target.shape)
    p = RegistrationParams().scaled(3.0)
    res = register_from_guess(source, target, T_true, p)
    assert res.accepted, res.reason
    assert res.inlier_rmse < 0.5 * p.max_inlier_rmse_ratio * p.icp_distance


def _perturbed(T, cm, deg, seed):
    r = np.random.default_rng(seed)
    axis, direction = r.normal(size=3), r.normal(size=3)
    P = np.eye(4)
    P[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix()
    P[:3, 3] = cm / 100 * direction / np.linalg.norm(direction)
    return P @ T


@pytest.mark.shared_data
def test_icl_misaligned_icp_is_rejected_by_the_inlier_rmse_check():
    root = SHARED / "icl_livingroom1_micro"
    if not root.is_dir():
        pytest.skip("../shared/data/icl_livingroom1_micro not found: real-data registration test skipped")
    from cokoslam.datasets import load_dataset

    seq = load_dataset("icl", root, resize=(320, 240)).agents[0]
    K = seq.intrinsics
    src = backproject(seq[60].depth, K.fx, K.fy, K.cx, K.cy)
    tgt = backproject(seq[0].depth, K.fx, K.fy, K.cx, K.cy)
    T_gt = np.linalg.inv(seq.gt_poses[0]) @ seq.gt_poses[60]
    # ICP distance 4x the 5 mm fine voxel: right registrations give RMSE 0.23-0.27 d here, so the
    # bound is lowered to 0.35 (the default 0.65 is for clouds as coarse as d, like the demo's).
    p = RegistrationParams(icp_distance=0.02, max_inlier_rmse_ratio=0.35)
    good = register_from_guess(src, tgt, _perturbed(T_gt, 20, 10, 1), p)
    assert good.accepted, good.reason
    # From 40 cm / 20 deg off, ICP converges 67 cm away with fitness 0.352 (passes 0.35) and RMSE
    # 0.44 d; the old bound (max_inlier_rmse = 0.02 = d) accepted it.
    bad = register_from_guess(src, tgt, _perturbed(T_gt, 40, 20, 2), p)
    err = np.linalg.inv(T_gt) @ bad.T_target_source
    assert np.linalg.norm(err[:3, 3]) > 0.3
    assert not bad.accepted and "inlier RMSE" in bad.reason, bad.reason


def test_registration_clouds_keep_their_levels_and_give_the_fresh_result():
    """A RegistrationCloud registers as its arrays do, on first use and again with its kept levels
    (the server's case: one submap in several loops), also against a cloud without colours; the
    cache keeps only its most recent entries. Open3D's ICP and information sums are threaded, so
    their order, and the last bits, vary from call to call: the float results are compared to 1e-12."""
    from cokoslam.server.registration import RegistrationCloud, RegistrationCloudCache

    rng = np.random.default_rng(3)
    target = room_cloud(rng)
    colors = np.stack([0.5 + 0.4 * np.sin(2.0 * target[:, 0]), 0.5 + 0.4 * np.sin(1.5 * target[:, 1]), 0.5 + 0.4 * np.cos(3.0 * target[:, 2])], 1)
    T_true = big_transform()
    source = (target - T_true[:3, 3]) @ T_true[:3, :3] + rng.normal(scale=0.002, size=target.shape)
    p = RegistrationParams(ransac_iterations=20000).scaled(3.0)
    fresh = register(source, target, p, colors, colors)
    assert fresh.accepted and fresh.color_agreement is not None, fresh.reason
    src, tgt = RegistrationCloud(source, colors), RegistrationCloud(target, colors)
    for _ in range(2):  # first use builds the levels, the second reuses them
        kept = register(src, tgt, p)
        assert np.abs(kept.T_target_source - fresh.T_target_source).max() < 1e-12
        assert (kept.fitness, kept.color_agreement, kept.n_correspondences) == (fresh.fitness, fresh.color_agreement, fresh.n_correspondences)
        assert kept.inlier_rmse == pytest.approx(fresh.inlier_rmse, rel=1e-12)
        assert np.abs(kept.information - fresh.information).max() <= 1e-12 * np.abs(fresh.information).max()
    # Each cloud in the other role (a submap is the source of one loop and the target of another):
    # the target's levels need normals, the source's do not.
    back = register(tgt, src, p)
    assert np.abs(back.T_target_source - register(target, source, p, colors, colors).T_target_source).max() < 1e-12
    # The kept coloured target against an uncoloured source: no colour check, as with arrays.
    bare = register(RegistrationCloud(source), tgt, p)
    assert bare.color_agreement is None
    assert np.abs(bare.T_target_source - register(source, target, p).T_target_source).max() < 1e-12
    with pytest.raises(ValueError, match="source colours given beside a RegistrationCloud"):
        register(src, tgt, p, colors, None)
    # A kept level is Open3D's downsampling and normals of the cloud, computed once.
    import open3d as o3d

    level = tgt.level(p.voxel_size / 4, p.normal_radius)
    assert level is tgt.level(p.voxel_size / 4, p.normal_radius)
    direct = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(target)).voxel_down_sample(p.voxel_size / 4)
    direct.estimate_normals(o3d.geometry.KDTreeSearchParamHybrid(radius=p.normal_radius, max_nn=30))
    assert np.array_equal(np.asarray(level.points), np.asarray(direct.points))
    assert np.array_equal(np.asarray(level.normals), np.asarray(direct.normals))
    assert not tgt.level(p.voxel_size / 4).has_normals()  # a source's level: no normals
    cache = RegistrationCloudCache(max_entries=2)
    built = []

    def make(key):
        built.append(key)
        return source, None

    for key in ("a", "b", "a", "c", "b"):
        cache.get(key, lambda key=key: make(key))
    assert built == ["a", "b", "c", "b"]  # "b" was the least recently used when "c" came
