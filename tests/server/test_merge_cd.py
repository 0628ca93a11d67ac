"""`cd` submaps at the server's merge: what a submap's finalisation dropped (the Gaussians the next
anchor sees, agent/submap.py `covisible_with`) must survive free-space carving and refinement.

The scene: a back wall at 4 m and a textured panel at 2 m in front of its centre. Submap 0 saw both
(its keyframes at x = -0.6 and +0.6 m also see the wall behind the panel's edges); submap 1's
anchor, at the origin, sees the panel and the wall around it. In `cd` mode submap 0 is sent without
the panel and without the wall around it, but keeps the wall behind the panel (hidden from the next
anchor). Rendered alone at its keyframes it then shows that wall where the panel is, 2 m behind the
real surface: as a carving or refinement target it says the panel is empty space.
"""

import dataclasses

import numpy as np
import torch

from cokoslam.agent.submap import DEPTH_PNG_SCALE, covisible_with, encode_depth_png
from cokoslam.evaluation.image import psnr
from cokoslam.gaussians.model import GaussianModel, rgb_to_sh
from cokoslam.geometry.se3 import make_pose
from cokoslam.rasterizer import RasterSettings
from cokoslam.server.clouds import anchor_surface
from cokoslam.server.merge import merge_submaps, transform_raw
from cokoslam.server.refine import RefineParams, carve_free_space, refine, refine_targets, target_psnr
from cokoslam.server.refine import _render as render_raw
from cokoslam.server.pipeline import cd_companions
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

INTR = Intrinsics(fx=50.0, fy=50.0, cx=31.5, cy=23.5, width=64, height=48)
CFG = RasterSettings()


def plane(x, y, z, step, rng, tint):
    u, v = np.meshgrid(np.arange(x[0], x[1], step), np.arange(y[0], y[1], step))
    pts = np.stack([u.ravel(), v.ravel(), z + rng.uniform(-0.01, 0.01, u.size)], 1)
    rgb = np.stack([0.5 + 0.4 * np.sin(5 * u.ravel() + tint), 0.5 + 0.4 * np.cos(6 * v.ravel()), np.full(u.size, 0.2 + 0.6 * (tint > 0))], 1)
    n = len(pts)
    return {"means": pts.astype(np.float32), "quats": np.tile(np.float32([1, 0, 0, 0]), (n, 1)),
            "log_scales": np.full((n, 3), np.log(0.6 * step), np.float32), "opacity_logits": np.full(n, 4.0, np.float32),
            "f_dc": rgb_to_sh(torch.from_numpy(rgb)).numpy().astype(np.float32)}


def cat(*raws):
    return {k: np.concatenate([r[k] for r in raws], 0) for k in raws[0]}


def message(submap, raw, poses, mode="cd", anchor_depth=None):
    k = len(poses)
    png = encode_depth_png(anchor_depth) if mode == "cd" and anchor_depth is not None else None
    return SubmapMessage(run_id="t", agent_id=0, submap_id=submap, mode=mode, intrinsics=INTR, gaussians=raw,
                         keyframe_ids=np.arange(k, dtype=np.int64) + 10 * submap, keyframe_poses=np.stack(poses).astype(np.float64),
                         keyframe_features=np.eye(k, 8, dtype=np.float32), depth_png=png, depth_scale=DEPTH_PNG_SCALE)


def scene(floater=False):
    """With `floater`, submap 1 also holds a patch 1 m from the camera that is not in the scene
    (Gaussians a submap fitted at its fringe): outside its anchor's image, but in front of the
    wall and panel seen from submap 0's keyframe at x = +0.6 m."""
    rng = np.random.default_rng(0)
    wall = plane((-4.0, 4.0), (-3.0, 3.0), 4.0, 0.08, rng, tint=-1.0)
    panel = plane((-0.7, 0.7), (-0.5, 0.5), 2.0, 0.04, rng, tint=1.0)
    full = cat(wall, panel)
    kf0 = [make_pose(np.eye(3), [x, 0.0, 0.0]) for x in (-0.6, 0.6)]
    anchor1 = make_pose(np.eye(3), [0.0, 0.0, 0.0])
    # The next anchor's observed depth: the full scene's render there (what its camera measures).
    p_full = {k: torch.from_numpy(v) for k, v in full.items()}
    depth1 = render_raw(p_full, INTR, torch.as_tensor(np.linalg.inv(anchor1), dtype=torch.float32), CFG).depth.numpy().astype(np.float64)
    model0 = GaussianModel.from_raw({k: torch.from_numpy(v) for k, v in full.items()})
    dropped = covisible_with(model0, INTR, anchor1, depth1, CFG).numpy()
    sent0 = {k: v[~dropped] for k, v in full.items()}
    is_panel = np.r_[np.zeros(len(wall["means"]), bool), np.ones(len(panel["means"]), bool)]
    sent1 = cat(full, plane((0.72, 1.02), (-0.3, 0.3), 1.0, 0.02, rng, tint=1.0)) if floater else full
    msgs = [message(0, sent0, kf0, anchor_depth=depth1), message(1, sent1, [anchor1], anchor_depth=depth1)]
    return msgs, full, is_panel, dropped, kf0


def truth_psnr(raw, full, poses):
    """The model against the full scene's renders (the 'camera images') at `poses`."""
    p, q = ({k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in r.items()} for r in (raw, full))
    vals = []
    for T in poses:
        vm = torch.as_tensor(np.linalg.inv(T), dtype=torch.float32)
        vals.append(psnr(render_raw(p, INTR, vm, CFG).rgb, render_raw(q, INTR, vm, CFG).rgb))
    return float(np.mean(vals))


def test_covisible_removal_drops_the_panel_but_keeps_the_wall_behind_it():
    msgs, full, is_panel, dropped, _ = scene()
    assert dropped[is_panel].all()  # the whole panel is on the next anchor's surface
    behind = ~is_panel & (np.abs(full["means"][:, 0]) < 0.5) & (np.abs(full["means"][:, 1]) < 0.35)
    assert not dropped[behind].any()  # hidden from the next anchor: kept in submap 0
    assert cd_companions(msgs) == {(0, 0): [(0, 1)]}
    rd = [message(m.submap_id, m.gaussians, list(m.keyframe_poses), mode="rd") for m in msgs]
    assert cd_companions(rd) == {}


def test_cd_merge_keeps_what_the_next_submap_holds():
    msgs, full, is_panel, _, kf0 = scene()
    poses = {(0, m.submap_id): m.anchor_pose for m in msgs}
    merged = merge_submaps(msgs, poses, 0.005)
    g, source = merged.gaussians, merged.source
    panel_of_1 = (source == 1) & np.r_[np.zeros(int((source == 0).sum()), bool), is_panel]

    # Before: submap 0's targets alone show the wall at 4 m where the panel is, so carving drops
    # every Gaussian of submap 1's panel as "floating in front of a surface submap 0 saw".
    alone = refine_targets(msgs, merged.corrections, CFG, 0.9)
    keep = carve_free_space(g, source, merged.included, alone, 0.05, 0.02)
    assert not keep[panel_of_1].any()
    carved = {k: v[keep] for k, v in g.items()}
    assert truth_psnr(carved, full, kf0) < 15.0  # measured 11.7 dB (40.2 dB before carving)

    # Fix: submap 0's targets rendered with submap 1 (same agent frame): the panel stays, and the
    # refined map matches the scene at submap 0's keyframes.
    views = refine_targets(msgs, merged.corrections, CFG, 0.9, companions=cd_companions(msgs), companion_rule="whole")
    keep = carve_free_space(g, source, merged.included, views, 0.05, 0.02)
    assert keep[panel_of_1].all()
    kept = {k: v[keep] for k, v in g.items()}
    assert target_psnr(kept, views, CFG) > 50.0  # measured: exact (the merged map is the targets' union)
    res = refine(kept, views, RefineParams(iterations=20, lr_means=1e-4, lr_colors=5e-3, prune_opacity=0.005, eval_views=0), CFG)
    assert truth_psnr(res.gaussians, full, kf0) > 38.0  # measured 39.96 dB (submap 0's own targets, carving off: 37.3)



def test_cd_targets_take_only_the_surface_the_next_anchor_observed():
    """A companion lends only what its anchor observed (the region the cd submap dropped): with the
    whole next submap as a target, the floater it holds is in submap 0's targets too, survives
    carving and stays in the refined map; with its anchor surface it is carved as floating in front
    of what submap 0 saw."""
    msgs, full, is_panel, _, kf0 = scene(floater=True)
    n_full = len(full["means"])
    surface = anchor_surface(msgs[1], CFG)
    assert surface[:n_full][is_panel].all()  # the panel it maps again for submap 0
    assert not surface[n_full:].any()  # not the floater, outside its anchor's image
    poses = {(0, m.submap_id): m.anchor_pose for m in msgs}
    merged = merge_submaps(msgs, poses, 0.005)
    g, source = merged.gaussians, merged.source
    floater = np.r_[np.zeros(int((source == 0).sum()) + n_full, bool), np.ones(len(msgs[1].gaussians["means"]) - n_full, bool)]
    results = {}
    for rule in ("whole", "surface"):
        views = refine_targets(msgs, merged.corrections, CFG, 0.9, companions=cd_companions(msgs), companion_rule=rule)
        keep = carve_free_space(g, source, merged.included, views, 0.05, 0.02)
        kept = {k: v[keep] for k, v in g.items()}
        res = refine(kept, views, RefineParams(iterations=20, lr_means=1e-4, lr_colors=5e-3, prune_opacity=0.005, eval_views=0), CFG)
        results[rule] = (int(keep[floater].sum()), truth_psnr(res.gaussians, full, kf0))
    n_floater = int(floater.sum())
    assert results["whole"][0] > 0.8 * n_floater  # whole next submap: the floater is part of the target (measured 441 of 480)
    assert results["surface"][0] == 0  # anchor surface: carved
    assert results["whole"][1] < 30.0, results  # measured 27.1 dB against the scene at submap 0's keyframes
    assert results["surface"][1] > 39.0, results  # measured 41.3 dB


def test_cd_targets_draw_the_companion_where_the_merge_puts_it():
    """The pose graph may correct two submaps of one agent differently (here submap 1 drifted 5 cm
    and its loop moves it back): the companion in submap 0's targets must be moved by the relative
    correction, else the targets draw the panel 5 cm from where the merged map has it."""
    msgs, full, is_panel, _, kf0 = scene()
    drift = make_pose(np.eye(3), [0.05, 0.0, 0.0])
    m1 = msgs[1]
    drifted = message(1, transform_raw(m1.gaussians, drift), [drift @ m1.anchor_pose], anchor_depth=None)
    drifted = dataclasses.replace(drifted, depth_png=m1.depth_png)
    msgs = [msgs[0], drifted]
    poses = {(0, 0): msgs[0].anchor_pose, (0, 1): m1.anchor_pose}  # the corrected (true) anchors
    merged = merge_submaps(msgs, poses, 0.005)
    g = merged.gaussians
    scores = {}
    for relative in (False, True):
        views = refine_targets(msgs, merged.corrections, CFG, 0.9, companions=cd_companions(msgs), companion_relative_pose=relative)
        scores[relative] = target_psnr(g, views[:len(kf0)], CFG)  # the merged map against submap 0's targets
    assert scores[True] > 50.0, scores  # measured: exact (the merged map is the targets' union)
    assert scores[False] < 30.0, scores


def test_cd_mask_rule_leaves_the_companions_pixels_to_its_own_views():
    msgs, full, is_panel, _, kf0 = scene()
    poses = {(0, m.submap_id): m.anchor_pose for m in msgs}
    merged = merge_submaps(msgs, poses, 0.005)
    whole = refine_targets(msgs, merged.corrections, CFG, 0.9, companions=cd_companions(msgs), companion_rule="whole")
    masked = refine_targets(msgs, merged.corrections, CFG, 0.9, companions=cd_companions(msgs), companion_rule="mask")
    panel = {k: v[is_panel] for k, v in full.items()}  # where the panel (the companion's) is drawn at kf0
    p = {k: torch.from_numpy(v) for k, v in panel.items()}
    for w, m, T in zip(whole, masked, kf0):
        drawn = render_raw(p, INTR, torch.as_tensor(np.linalg.inv(T), dtype=torch.float32), CFG).alpha > 0.9
        assert w.mask[drawn].all() and not m.mask[drawn].any()  # the whole rule keeps them, the mask rule drops them
        assert not (m.mask & ~w.mask).any()  # the mask rule only removes pixels (also where both draw the wall)
    assert len(masked) == len(whole)
