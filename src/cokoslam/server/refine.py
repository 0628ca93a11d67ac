"""The brief refinement of the merged map (DESIGN §5, paper §3.3), and free-space carving before it.

Refine: a few hundred steps on colours and positions (opacities too if asked: lr_opacity > 0).
The server has no camera images (unless the user enables sending them), so the targets are each
submap's own renders: its own Gaussians at its own keyframe poses in its agent frame, computed
once. One keyframe per step, every keyframe once per pass in a random order, so that a few hundred
steps cover all views evenly. The merged model is rendered at the same keyframe's corrected pose
C @ T_agent_keyframe (server/merge.py) and compared with L1 colour + L1 depth on the pixels the
submap itself covers (target alpha >= target_min_alpha): elsewhere the target is just black
background, and other submaps' Gaussians there are right, not wrong. Why refine at all:
concatenated submaps overlap, and each submap's Gaussians were fitted only to its own keyframes, so
outside them they occlude the others (measured on the demo scene: one agent's own submaps merged in
its own frame drop from 33.4 to 27.6 dB PSNR at its keyframes; 300 steps bring the two-agent map
back to 31.8 dB). To keep a CPU step cheap, each view renders only the merged Gaussians inside its
(widened) frustum, chosen once.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch
from tqdm import tqdm

from cokoslam.gaussians.model import PARAM_NAMES, fused_adam, rgb_to_sh, sh_to_rgb
from cokoslam.geometry.projection import project
from cokoslam.geometry.se3 import invert, transform_points
from cokoslam.rasterizer import RasterSettings
from cokoslam.rasterizer.pinhole import render_gaussians
from cokoslam.server.clouds import anchor_surface
from cokoslam.server.merge import NodeId, transform_raw
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics

log = logging.getLogger(__name__)


# ----------------------------------------------------------------------------------------------
# refinement
# ----------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class RefineParams:
    iterations: int
    lr_means: float
    lr_colors: float
    prune_opacity: float
    lambda_depth: float = 1.0
    target_min_alpha: float = 0.9
    lr_opacity: float = 0.0  # 0 = opacities fixed (the paper refines colour and position only)
    lr_scales: float = 0.0  # 0 = scales fixed (log-scales otherwise)
    min_passes: float = 0.0  # at least this many passes over the views: iterations grow with the map (0 = iterations as given)
    coarse_fraction: float = 0.0  # the first this fraction of the steps at half resolution (half_resolution)
    frustum_margin: float = 0.1  # metres of slack around each view's frustum when pre-selecting Gaussians
    eval_views: int = 16  # views for the before/after PSNR against the targets (0 = skip)
    seed: int = 0
    device: torch.device | str = "cpu"  # where the refinement runs (merge.device); the views must be there too (refine_targets)


@dataclass
class RefineView:
    """One target: a submap's own render at one of its keyframes, and the corrected pose to render the map at."""

    node: NodeId
    frame_index: int
    intrinsics: Intrinsics
    viewmat: torch.Tensor  # [4, 4] world-to-camera in the merged frame (inverse of C @ T_agent_keyframe)
    rgb: torch.Tensor  # [H, W, 3]
    depth: torch.Tensor  # [H, W] expected depth sum w z (as the rasterizer returns it)
    mask: torch.Tensor  # [H, W] bool: target alpha >= target_min_alpha
    subset: torch.Tensor | None = None  # [M] int64 indices of merged Gaussians in the widened frustum


def _torch_params(raw: dict[str, np.ndarray], device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
    """float32 tensor copies on `device` (never views: the optimiser updates them in place)."""
    return {k: torch.tensor(np.asarray(v), dtype=torch.float32, device=device) for k, v in raw.items()}


class _GatherRows(torch.autograd.Function):
    """x[index] for unique row indices, with a backward that copies the gradient rows into zeros.

    Autograd's own backward of x[index] is an accumulating index_put (it must allow repeated
    indices), ~10x slower on CPU; a frustum subset never repeats a row."""

    @staticmethod
    def forward(ctx, x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(index)
        ctx.rows = x.shape[0]
        return x.index_select(0, index)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        (index,) = ctx.saved_tensors
        return grad.new_zeros((ctx.rows, *grad.shape[1:])).index_copy_(0, index, grad), None


def gather_rows(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """x[index] (index: unique row indices, int64), differentiable w.r.t. x."""
    return _GatherRows.apply(x, index)


def _render(p: dict[str, torch.Tensor], intr: Intrinsics, viewmat: torch.Tensor, cfg: RasterSettings, subset: torch.Tensor | None = None):
    if subset is not None:
        p = {k: gather_rows(v, subset) for k, v in p.items()}
    return render_gaussians(p["means"], p["quats"], torch.exp(p["log_scales"]), torch.sigmoid(p["opacity_logits"]), sh_to_rgb(p["f_dc"]),
                            intr, viewmat, cfg)


@torch.no_grad()
def refine_targets(
    submaps: list[SubmapMessage],
    corrections: dict[NodeId, np.ndarray],
    render_cfg: RasterSettings,
    target_min_alpha: float,
    progress: bool = False,
    device: torch.device | str = "cpu",
    companions: dict[NodeId, list[NodeId]] | None = None,
    companion_rule: str = "whole",
    companion_relative_pose: bool = True,
) -> list[RefineView]:
    """Each included submap's own renders at its keyframes (agent frame), computed once, on `device`.

    `companions[node]`: other submaps *of the same agent* (the same agent frame)
    whose Gaussians are rendered together with the node's own for its targets. A `cd` submap was
    sent without the Gaussians the next submap's anchor sees (they live in that next submap), so
    alone it renders holes, or the surfaces behind them, at its own keyframes; `cd_companions`
    gives each `cd` submap its successor (see BENCHMARKS.md, "cd mode"). `companion_rule`: "whole"
    (the default) renders the whole companion; "surface" only its Gaussians on the surface its
    anchor observed (`anchor_surface`: the region the node dropped, by the agent's own rule); "mask"
    the whole companion, but leaves out of the target the pixels that owe more than half of their
    alpha to the companion. Measured at the protocol, none of the three brings the merged map within 2 dB of
    `rd` at the keyframes: a `cd` server does not have the node's own fit of what it dropped
    (BENCHMARKS.md, "cd at the protocol"). With `companion_relative_pose` the companion is drawn
    where the merge puts it relative to the node (their pose-graph corrections can differ)."""
    if companion_rule not in ("whole", "surface", "mask"):
        raise ValueError(f"refine_targets: companion_rule must be 'whole', 'surface' or 'mask', got {companion_rule!r}")
    views = []
    todo = [m for m in submaps if (m.agent_id, m.submap_id) in corrections]
    by_node = {(m.agent_id, m.submap_id): m for m in submaps}
    bar = tqdm(total=sum(len(m.keyframe_ids) for m in todo), desc="refine targets", unit="view", disable=not progress, dynamic_ncols=True)
    for msg in todo:
        node = (msg.agent_id, msg.submap_id)
        raw = msg.gaussians
        extra = [by_node[c] for c in (companions or {}).get(node, []) if c in by_node]
        if any(c.agent_id != msg.agent_id for c in extra):
            raise ValueError(f"refine_targets: companions of {node} must be submaps of agent {msg.agent_id} (same agent frame)")
        own = msg.n_gaussians
        C = corrections[node]
        if extra:
            parts = [raw]
            for c in extra:
                part = c.gaussians
                if companion_rule == "surface" and c.mode == "cd":
                    keep = anchor_surface(c, render_cfg)
                    part = {k: np.asarray(c.gaussians[k])[keep] for k in PARAM_NAMES}
                # Where the merge puts the companion relative to this submap: the pose graph may
                # correct two submaps of one agent differently (intra-agent loops), and a target
                # that draws the companion where the merged map does not have it is blurred there.
                C_c = corrections.get((c.agent_id, c.submap_id))
                if companion_relative_pose and C_c is not None:
                    part = transform_raw(part, invert(C) @ C_c)
                parts.append(part)
            raw = {k: np.concatenate([np.asarray(part[k], np.float32) for part in parts], 0) for k in PARAM_NAMES}
        p = _torch_params(raw, device)
        share_p = None
        if extra and companion_rule == "mask":
            # The same Gaussians, white where they are a companion's and black where the node's own:
            # the red channel of their render is the companion's share of each pixel's alpha.
            n = p["means"].shape[0]
            white = torch.zeros(n, 3, device=device)
            white[own:] = 1.0
            share_p = dict(p, f_dc=rgb_to_sh(white))
            black_cfg = dataclasses.replace(render_cfg, background=(0.0, 0.0, 0.0))
        for frame_index, T_wc in zip(msg.keyframe_ids.tolist(), msg.keyframe_poses):
            vm = torch.as_tensor(invert(T_wc), dtype=torch.float32, device=device)
            out = _render(p, msg.intrinsics, vm, render_cfg)
            mask = out.alpha >= target_min_alpha
            if share_p is not None:  # pixels the companion draws are its own views' to fit, not this view's
                mask &= _render(share_p, msg.intrinsics, vm, black_cfg).rgb[..., 0] <= 0.5 * out.alpha
            viewmat = torch.as_tensor(invert(C @ T_wc), dtype=torch.float32, device=device)
            views.append(RefineView(node, int(frame_index), msg.intrinsics, viewmat, out.rgb.clone(), out.depth.clone(), mask))
            bar.update()
    bar.close()
    return views


def frustum_subset(means: np.ndarray, max_scale: np.ndarray, view: RefineView, margin: float) -> torch.Tensor:
    """Indices of Gaussians whose centre, widened by 3 sigma + margin, may land in the view's image (on the view's device)."""
    cam = transform_points(means, view.viewmat.double().cpu().numpy())
    z = cam[:, 2]
    r = 3.0 * max_scale + margin
    zc = np.maximum(z, 1e-3)
    K = view.intrinsics
    u = K.fx * cam[:, 0] / zc + K.cx
    v = K.fy * cam[:, 1] / zc + K.cy
    ru, rv = K.fx * r / zc, K.fy * r / zc
    ok = (z + r > 0.01) & (u + ru >= -0.5) & (u - ru <= K.width - 0.5) & (v + rv >= -0.5) & (v - rv <= K.height - 0.5)
    ok |= np.abs(z) <= r  # straddling the camera plane: the footprint test above is meaningless, keep them
    return torch.from_numpy(np.flatnonzero(ok)).to(view.viewmat.device)


def carve_free_space(gaussians: dict[str, np.ndarray], source: np.ndarray, included: list[NodeId], views: list[RefineView],
                     margin_m: float, relative_margin: float, dedupe_later: bool = False) -> np.ndarray:
    """[N] bool keep-mask: drop Gaussians of other submaps that float in space a submap saw as empty.

    Why: a submap's Gaussians are fitted only to its own keyframes; seen from another submap's
    keyframes, the ones at its fringes (half-constrained, often large) sit in front of surfaces
    that submap observed, and concatenating the submaps makes them cover good Gaussians (the demo's
    merged coarse map is 9 dB below the submaps alone). Each view's own render (alpha
    >= target_min_alpha) says where its surface is; a Gaussian of another submap whose whole 1-sigma
    extent lies more than max(margin_m, relative_margin * depth) in front of it, at a masked pixel,
    contradicts that observation and is removed. Measured on the demo (benchmarks/bm_server.py on its
    store): 4.5k of 92.6k Gaussians removed, refined merged PSNR 32.47 -> 32.71 dB.

    With `dedupe_later`, Gaussians of *later* submaps (in `included` order) that reach the surface
    an earlier submap observed (not only those in front of it) are removed too: both submaps then
    stop drawing the same surface twice, which blurs it (measured on the demo's agent 0, its own
    poses: its submaps' keyframes 36 dB alone, 28.1 dB concatenated, 30.2 dB after this), but it
    removes 60 % of the map and the refined map ends lower (30.88 dB), so it is off by default.
    """
    means = gaussians["means"].astype(np.float64)
    sigma = np.exp(gaussians["log_scales"].astype(np.float64)).max(1)
    keep = np.ones(len(means), dtype=bool)
    node_index = {n: i for i, n in enumerate(included)}
    for view in views:
        own = node_index.get(view.node)
        K = view.intrinsics
        uv, z = project(transform_points(means, view.viewmat.double().cpu().numpy()), K.K)
        in_front = z > 1e-3
        pix = np.full((len(z), 2), -1, dtype=np.int64)  # nearest pixel centre; -1 = behind the camera
        pix[in_front] = np.floor(uv[in_front] + 0.5).astype(np.int64)
        u, v = pix[:, 0], pix[:, 1]
        others = (source > own) if dedupe_later else (source != own)
        inside = in_front & (u >= 0) & (u < K.width) & (v >= 0) & (v < K.height) & others
        idx = np.flatnonzero(inside)
        if idx.size == 0:
            continue
        mask = view.mask.cpu().numpy()[v[idx], u[idx]]
        surface = view.depth.double().cpu().numpy()[v[idx], u[idx]]
        margin = np.maximum(margin_m, relative_margin * surface)
        if dedupe_later:
            floating = mask & (z[idx] - sigma[idx] < surface + margin)
        else:
            floating = mask & (z[idx] + sigma[idx] < surface - margin)
        keep[idx[floating]] = False
    return keep


def half_resolution(view: RefineView) -> RefineView:
    """The view at half resolution (an odd last row or column dropped): targets averaged over 2x2
    blocks, a block in the mask only when its four pixels are, the intrinsics of the half-size camera."""
    h, w = (s // 2 for s in view.mask.shape)

    def blocks(x: torch.Tensor) -> torch.Tensor:  # [2h, 2w, ...] -> [h, 2, w, 2, ...]
        return x[: 2 * h, : 2 * w].reshape(h, 2, w, 2, *x.shape[2:])

    intrinsics = dataclasses.replace(view.intrinsics, width=2 * w, height=2 * h).scaled(w, h)
    return dataclasses.replace(view, intrinsics=intrinsics, rgb=blocks(view.rgb).mean((1, 3)), depth=blocks(view.depth).mean((1, 3)),
                               mask=blocks(view.mask).all(3).all(1))


def view_loss(p: dict[str, torch.Tensor], view: RefineView, render_cfg: RasterSettings, lambda_depth: float) -> torch.Tensor:
    out = _render(p, view.intrinsics, view.viewmat, render_cfg, view.subset)
    m = view.mask
    n = m.sum().clamp_min(1)
    color = ((out.rgb - view.rgb).abs().sum(-1) * m).sum() / (3 * n)
    depth = ((out.depth - view.depth).abs() * m).sum() / n
    return color + lambda_depth * depth


@torch.no_grad()
def target_psnr(raw: dict[str, np.ndarray], views: list[RefineView], render_cfg: RasterSettings) -> float:
    """Mean PSNR of the model against the targets on the targets' masks (the refinement's own objective)."""
    if not views:
        return float("nan")
    p = _torch_params(raw, views[0].viewmat.device)
    vals = []
    for v in views:
        out = _render(p, v.intrinsics, v.viewmat, render_cfg)
        m = v.mask
        if not bool(m.any()):
            continue
        mse = float(((out.rgb.clamp(0, 1) - v.rgb.clamp(0, 1)) ** 2)[m].mean())
        vals.append(float("inf") if mse == 0 else -10.0 * np.log10(mse))
    return float(np.mean(vals)) if vals else float("nan")


@dataclass
class RefineResult:
    gaussians: dict[str, np.ndarray]
    iterations: int
    pruned: int
    psnr_before: float | None
    psnr_after: float | None
    final_loss: float
    seconds: float
    eval_views: list[RefineView] = field(default_factory=list, repr=False)


def refine(
    gaussians: dict[str, np.ndarray],
    views: list[RefineView],
    params: RefineParams,
    render_cfg: RasterSettings,
    progress: bool = False,
) -> RefineResult:
    """Optimise colours (f_dc) and positions (and opacities / log-scales if their lr > 0) against the submap
    renders; prune opacity < prune_opacity at the end. The input arrays are not modified."""
    t0 = time.perf_counter()
    rng = np.random.default_rng(params.seed)
    eval_views = []
    if params.eval_views > 0 and views:
        idx = np.unique(np.linspace(0, len(views) - 1, min(params.eval_views, len(views))).round().astype(int))
        eval_views = [views[i] for i in idx]
    before = target_psnr(gaussians, eval_views, render_cfg) if eval_views else None

    p = _torch_params(gaussians, params.device)
    n = len(p["means"])
    last = float("nan")
    iterations = max(params.iterations, math.ceil(params.min_passes * len(views))) if params.iterations > 0 else 0
    if iterations > 0 and views and n > 0:
        means_np = gaussians["means"].astype(np.float64)
        max_scale = np.exp(gaussians["log_scales"].astype(np.float64)).max(1)
        for v in views:
            v.subset = frustum_subset(means_np, max_scale, v, params.frustum_margin)
        groups = [{"params": [p["means"]], "lr": params.lr_means}, {"params": [p["f_dc"]], "lr": params.lr_colors}]
        if params.lr_opacity > 0:
            groups.append({"params": [p["opacity_logits"]], "lr": params.lr_opacity})
        if params.lr_scales > 0:
            groups.append({"params": [p["log_scales"]], "lr": params.lr_scales})
        for g in groups:
            g["params"][0].requires_grad_(True)
        opt = fused_adam(groups, p["means"].device)
        bar = tqdm(range(iterations), desc="refine", unit="it", disable=not progress, dynamic_ncols=True)
        # Coarse to fine (off by default): the first steps at half resolution, the rest at full. On the
        # demo's map a half-size step still cost ~80 % of a full one (BENCHMARKS.md, bm_refine.py).
        coarse_steps = round(params.coarse_fraction * iterations)
        coarse = [half_resolution(v) for v in views] if coarse_steps > 0 else []
        order: list[int] = []
        for it in bar:
            if not order:  # one keyframe per step, every view once per pass (random order): even coverage
                order = rng.permutation(len(views)).tolist()
            v = (coarse if it < coarse_steps else views)[order.pop()]
            if v.subset is not None and len(v.subset) == 0:
                continue
            loss = view_loss(p, v, render_cfg, params.lambda_depth)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            last = float(loss.detach())
            if it % 20 == 0:
                bar.set_postfix(loss=f"{last:.4f}")
        for v in views:
            v.subset = None
    out = {k: t.detach().cpu().numpy().astype(np.float32).copy() for k, t in p.items()}
    logit_min = float(np.log(params.prune_opacity / (1 - params.prune_opacity))) if params.prune_opacity > 0 else -np.inf
    keep = out["opacity_logits"] >= logit_min
    pruned = int((~keep).sum())
    out = {k: v[keep] for k, v in out.items()}
    after = target_psnr(out, eval_views, render_cfg) if eval_views else None
    log.info("refine: %d iterations over %d views, loss %.4f, target PSNR %s -> %s dB, pruned %d", iterations, len(views), last,
             "n/a" if before is None else f"{before:.2f}", "n/a" if after is None else f"{after:.2f}", pruned)
    return RefineResult(out, iterations, pruned, before, after, last, time.perf_counter() - t0, eval_views)
