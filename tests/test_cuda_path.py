"""The GPU path (agent.device / merge.device = cuda, gsplat rendering): a tiny agent run end to end
and a short merge refinement on CUDA. Needs an NVIDIA GPU and `pip install coko-slam[cuda]`."""

import numpy as np
import pytest
import torch

from cokoslam.rasterizer._backend import _cuda_missing

_MISSING = _cuda_missing()
pytestmark = [pytest.mark.cuda, pytest.mark.skipif(_MISSING is not None, reason=f"needs CUDA and gsplat: {_MISSING}")]


def test_agent_runs_on_cuda(tiny_scene, tmp_path):
    from cokoslam.agent.run import load_configured_dataset, run_agent
    from cokoslam.config import load_config
    from cokoslam.evaluation.agent_eval import trajectory_ate_cm
    from cokoslam.transport.wire import decode

    cfg = load_config("synthetic", [f"dataset.path={tiny_scene}", "dataset.resize=null", "agents=[0]", "dataset.frame_limit=24",
                                    "mapping.new_submap_iterations=120", "agent.transmission=cd", "agent.device=cuda"])
    seq = load_configured_dataset(cfg).agents[0]
    result, agent, writer = run_agent(cfg, seq, 0, tmp_path / "run", "t", progress=False)
    assert agent.device.type == "cuda" and agent.submap.model.device.type == "cuda"
    assert agent.submap.keyframes[-1].rgb.is_cuda and agent.submap.model.means.is_cuda
    poses = np.stack(agent.poses)
    assert poses.shape == (24, 4, 4) and np.isfinite(poses).all()
    assert np.isfinite(np.loadtxt(result.folder / "trajectory.tum")).all()
    assert trajectory_ate_cm(agent.poses, seq) < 5.0
    assert writer.messages
    for msg in writer.messages:  # the wire holds CPU arrays
        assert all(isinstance(v, np.ndarray) and v.dtype == np.float32 for v in msg.gaussians.values())
        assert msg.depth_png is not None
    for f in sorted((result.folder / "submaps").glob("submap_*.coko")):
        decode(f.read_bytes())


def test_gauss_newton_tracking_on_a_cuda_submap(tiny_seq):
    """The native Gauss-Newton pass gets CPU copies of a CUDA submap; the photometric steps run on CUDA."""
    from cokoslam.agent.agent import mapper_params, render_config, tracker_params
    from cokoslam.agent.mapper import Keyframe, Mapper
    from cokoslam.agent.tracker import Tracker
    from cokoslam.config import load_config
    from cokoslam.gaussians.model import GaussianModel
    from cokoslam.geometry.se3 import invert, rotation_angle_deg
    from cokoslam.rasterizer.pose_gn import left_perturbation

    device = torch.device("cuda", torch.cuda.current_device())
    cfg = load_config("synthetic", ["dataset.resize=null", "mapping.new_submap_iterations=150", "tracking.iterations=20", "tracking.gn_iterations=8"])
    mapper = Mapper(mapper_params(cfg), tiny_seq.intrinsics, render_config(cfg), None, seed=0)
    model = GaussianModel(device=device)
    f0 = tiny_seq[0]
    kf = Keyframe(0, torch.as_tensor(f0.rgb, dtype=torch.float32, device=device) / 255.0,
                  torch.as_tensor(f0.depth, dtype=torch.float32, device=device), np.eye(4))
    mapper.map(model, [kf], new_submap=True)
    assert model.means.is_cuda and len(model) > 300
    tracker = Tracker(tracker_params(cfg), tiny_seq.intrinsics, None, render_config(cfg))
    frame, gt = tiny_seq[4], tiny_seq.gt_poses[4]
    start = gt @ left_perturbation(np.array([0.007, -0.005, 0.004, 0.004, -0.003, 0.002]))
    T_gn, initial, final, passes = tracker.refine_gauss_newton(model, start, frame.rgb, frame.depth)
    assert final < initial and passes >= 2
    T_wc, _, _, iters = tracker.refine(model, T_gn, frame.rgb, frame.depth)
    err = invert(gt) @ T_wc
    assert iters > 0 and np.isfinite(T_wc).all()
    assert np.linalg.norm(err[:3, 3]) < 0.01 and rotation_angle_deg(err[:3, :3]) < 0.3


def _wall_submaps():
    """Two overlapping submaps of a textured wall at z = 3 (as in tests/server/test_merge.py)."""
    from cokoslam.gaussians.model import rgb_to_sh
    from cokoslam.geometry.se3 import make_pose
    from cokoslam.transport.messages import SubmapMessage
    from cokoslam.types import Intrinsics

    rng = np.random.default_rng(3)
    intr = Intrinsics(fx=60.0, fy=60.0, cx=31.5, cy=23.5, width=64, height=48)
    u, v = np.meshgrid(np.linspace(-1.6, 1.6, 48), np.linspace(-1.2, 1.2, 36))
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
        msgs.append(SubmapMessage(run_id="t", agent_id=0, submap_id=s, mode="rd", intrinsics=intr, gaussians=raw,
                                  keyframe_ids=np.arange(2, dtype=np.int64) + 10 * s, keyframe_poses=np.stack(poses).astype(np.float64),
                                  keyframe_features=np.eye(2, 8, dtype=np.float32)))
    return msgs, rng


def test_merge_refinement_on_cuda():
    from cokoslam.config import load_config
    from cokoslam.rasterizer import RasterSettings
    from cokoslam.server.merge import merge_submaps
    from cokoslam.server.refine import RefineParams, carve_free_space, refine, refine_targets
    from cokoslam.server.pipeline import server_params

    assert server_params(load_config("synthetic", ["merge.device=cuda"])).refine.device.type == "cuda"
    device = torch.device("cuda", torch.cuda.current_device())
    msgs, rng = _wall_submaps()
    merged = merge_submaps(msgs, {(0, s): m.anchor_pose for s, m in enumerate(msgs)}, 0.005)
    cfg = RasterSettings()  # auto: gsplat for the CUDA tensors
    views = refine_targets(msgs, merged.corrections, cfg, target_min_alpha=0.9, device=device)
    assert len(views) == 4 and all(v.rgb.is_cuda and v.mask.any() for v in views)
    keep = carve_free_space(merged.gaussians, merged.source, merged.included, views, 0.05, 0.02)
    assert keep.dtype == bool and keep.shape == (len(merged.source),)
    spoiled = {k: v.copy() for k, v in merged.gaussians.items()}
    spoiled["f_dc"] += rng.normal(scale=0.5, size=spoiled["f_dc"].shape).astype(np.float32)
    res = refine(spoiled, views, RefineParams(iterations=40, lr_means=1e-3, lr_colors=0.02, prune_opacity=0.005, eval_views=4, device=device), cfg)
    assert res.psnr_after >= res.psnr_before + 1.0, (res.psnr_before, res.psnr_after)
    for k, v in res.gaussians.items():  # written to disk as CPU arrays
        assert isinstance(v, np.ndarray) and v.dtype == np.float32 and np.isfinite(v).all(), k
