"""Tracker and mapper on real rendered frames: mapping fits the keyframe, tracking recovers motion."""

import numpy as np
import torch

from cokoslam.agent.agent import mapper_params, render_config, tracker_params
from cokoslam.agent.mapper import CompactionParams, Keyframe, Mapper
from cokoslam.agent.tracker import Tracker
from cokoslam.config import load_config
from cokoslam.evaluation.image import psnr
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.se3 import invert, rotation_angle_deg


def keyframe(frame, T_wc):
    return Keyframe(frame.index, torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0, torch.as_tensor(frame.depth), T_wc)


def mapped_first_frame(seq, iterations=150, compaction=None):
    cfg = load_config("synthetic", ["dataset.resize=null", f"mapping.new_submap_iterations={iterations}"])
    mapper = Mapper(mapper_params(cfg), seq.intrinsics, render_config(cfg), compaction, seed=0)
    model = GaussianModel()
    kf = keyframe(seq[0], np.eye(4))
    stats = mapper.map(model, [kf], new_submap=True)
    return cfg, mapper, model, kf, stats


def test_mapping_fits_the_first_keyframe(tiny_seq):
    cfg, mapper, model, kf, stats = mapped_first_frame(tiny_seq)
    assert stats.seeded > 500 and len(model) > 300
    with torch.no_grad():
        out = mapper._render(model, kf)
    assert psnr(out.rgb, kf.rgb) > 24.0
    valid = kf.depth > 0
    assert float((out.depth - kf.depth).abs()[valid].mean()) < 0.05  # metres
    assert torch.isfinite(model.means).all()


def test_compaction_removes_gaussians(tiny_seq):
    _, _, plain, _, _ = mapped_first_frame(tiny_seq)
    _, _, compact, _, stats = mapped_first_frame(tiny_seq, compaction=CompactionParams(delta=5e-4, kappa=0.8, epsilon=0.005, start=0.7, end=0.95, phase="mapping"))
    assert stats.removed_by_compaction > 0
    assert len(compact) < len(plain)


def test_tracking_recovers_the_camera_motion(tiny_seq):
    cfg, _, model, _, _ = mapped_first_frame(tiny_seq)
    cfg = load_config("synthetic", ["dataset.resize=null", "tracking.iterations=80"])
    tracker = Tracker(tracker_params(cfg), tiny_seq.intrinsics, None, render_config(cfg))
    frame = tiny_seq[3]
    gt = tiny_seq.gt_poses[3]
    T_wc, _, _, iters = tracker.refine(model, np.eye(4), frame.rgb, frame.depth)  # start from frame 0's pose
    err_init = np.linalg.norm(gt[:3, 3])
    err = invert(gt) @ T_wc
    assert iters == 80
    assert np.linalg.norm(err[:3, 3]) < 0.5 * err_init and rotation_angle_deg(err[:3, :3]) < 1.0


def test_gauss_newton_tracking_recovers_a_perturbed_pose(tiny_seq):
    """Levenberg-Marquardt on the native normal equations (what the agent runs from its motion
    prediction), on every pixel of the 96x72 frame: from 0.95 cm / 0.31 deg off frame 4's true
    pose, measured 0.28 cm / 0.07 deg after 8 passes; bounds at about twice that. (From frame 0's
    pose, 6 cm away, GN creeps: it is a local method, the agent starts it from odometry.)"""
    from cokoslam.rasterizer.pose_gn import left_perturbation

    _, _, model, _, _ = mapped_first_frame(tiny_seq)
    cfg = load_config("synthetic", ["dataset.resize=null", "tracking.iterations=0", "tracking.gn_iterations=8", "tracking.gn_pixel_step=1"])
    tracker = Tracker(tracker_params(cfg), tiny_seq.intrinsics, None, render_config(cfg))
    frame, gt = tiny_seq[4], tiny_seq.gt_poses[4]
    start = gt @ left_perturbation(np.array([0.007, -0.005, 0.004, 0.004, -0.003, 0.002]))
    T_wc, initial, final, passes = tracker.refine_gauss_newton(model, start, frame.rgb, frame.depth)
    err = invert(gt) @ T_wc
    assert final < initial and passes <= 9
    assert np.linalg.norm(err[:3, 3]) < 0.006 and rotation_angle_deg(err[:3, :3]) < 0.15


def test_initial_pose_selection_prefers_the_candidate_the_map_explains(tiny_seq):
    # An odometry result that slid 12 cm sideways (as point-to-plane does along a wall) must lose to
    # the motion model, and a pose that looks away from the map must not win by rendering nothing.
    cfg, _, model, _, _ = mapped_first_frame(tiny_seq)
    tracker = Tracker(tracker_params(cfg), tiny_seq.intrinsics, None, render_config(cfg))
    frame = tiny_seq[2]
    gt = tiny_seq.gt_poses[2]
    slid = gt.copy()
    slid[:3, 3] += slid[:3, :3] @ np.array([0.12, 0.0, 0.0])
    away = gt.copy()
    away[:3, :3] = gt[:3, :3] @ np.array([[-1.0, 0, 0], [0, 1, 0], [0, 0, -1]])  # turned around: empty map
    for candidates in ([(slid, "odometry"), (gt, "constant_velocity")], [(away, "odometry"), (gt, "constant_velocity")]):
        T, source = tracker.select_initial_pose(model, candidates, frame.rgb, frame.depth)
        assert source == "constant_velocity" and np.allclose(T, gt)
    # The residual itself: the true pose explains the frame better than the slid one.
    (r_gt, cover_gt), (r_slid, _) = tracker.score_pose(model, gt, frame.rgb, frame.depth), tracker.score_pose(model, slid, frame.rgb, frame.depth)
    assert r_gt < r_slid and cover_gt > 0.5


def test_finalize_renders_the_configured_views_per_step(tiny_seq):
    """compaction.finalize_keyframes_per_iteration: 1 view a step over the submap's keyframes, all
    sampled alike; null: mapping.keyframes_per_iteration (2 in the synthetic config)."""
    from cokoslam.agent.agent import compaction_params

    cfg, mapper, model, kf0, _ = mapped_first_frame(tiny_seq, iterations=20)
    keyframes = [kf0, keyframe(tiny_seq[2], tiny_seq.gt_poses[2]), keyframe(tiny_seq[4], tiny_seq.gt_poses[4])]
    for per_step, expected in (("1", 1), ("null", 2)):
        c = load_config("synthetic", ["dataset.resize=null", "compaction.finalize_iterations=6",
                                      f"compaction.finalize_keyframes_per_iteration={per_step}"])
        mapper.compaction = compaction_params(c)
        seen: list[int] = []
        render = mapper._render
        mapper._render = lambda m, k: (seen.append(k.frame_index), render(m, k))[1]
        stats = mapper.compact_submap(GaussianModel.from_raw(model.params), keyframes)
        mapper._render = render
        assert stats.iterations == 6 and len(seen) == 6 * expected
        assert all(len(set(seen[i:i + expected])) == expected for i in range(0, len(seen), expected))  # distinct views in a step


def test_keyframe_seeds_the_configured_fraction_of_unexplained_pixels(tiny_seq):
    """mapping.keyframe_seed_fraction: every unexplained pixel on an image edge and a random fraction
    of the others (1.0: all of them, the reference), with larger initial scales where the seeds are sparser."""
    import dataclasses

    cfg, mapper, model, kf0, _ = mapped_first_frame(tiny_seq, iterations=20)
    kf = keyframe(tiny_seq[4], tiny_seq.gt_poses[4])
    full = mapper.keyframe_pixels(model, kf)
    assert len(full) > 200  # frame 4 sees area frame 0 did not
    on_edge = mapper._edge_mask(mapper._gray(kf))[full]
    assert 0 < on_edge.sum() < 0.5 * len(full)

    def sparse_mapper(edges):
        p = dataclasses.replace(mapper.p, keyframe_seed_fraction=0.25, keyframe_seed_edges=edges)
        return Mapper(p, tiny_seq.intrinsics, mapper.render_cfg, None, seed=0)

    uniform = sparse_mapper(False).keyframe_pixels(model, kf)
    assert len(uniform) == round(0.25 * len(full))
    with_edges = sparse_mapper(True).keyframe_pixels(model, kf)
    assert len(with_edges) == on_edge.sum() + round(0.25 * (~on_edge).sum())
    assert np.isin(full[on_edge], with_edges).all()
    for pixels in (uniform, with_edges):
        assert np.isin(pixels, full).all() and len(np.unique(pixels)) == len(pixels)
    grown = {}
    for name, pixels in (("full", full), ("uniform", uniform)):
        g = GaussianModel.from_raw(model.params)
        n0 = len(g)
        assert mapper.seed(g, kf, pixels) == len(pixels)
        grown[name] = g.scales[n0:].detach().median()
    assert grown["uniform"] > 1.4 * grown["full"]  # 3-NN spacing of a quarter of the points: about 2x
