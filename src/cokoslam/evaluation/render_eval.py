"""Rendering metrics of a run (definitions: `run_eval`'s docstring): the merged map at the merged
keyframes (render.train), at the dataset's held-out test views and at the non-keyframe frames, and
each agent's own submaps at their keyframes (render.agents_submaps, the baseline)."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from cokoslam.config.schema import CokoConfig
from cokoslam.datasets import MultiAgentDataset, RGBDDataset
from cokoslam.evaluation.image import depth_l1_cm, ms_ssim, ms_ssim_scales, psnr, ssim
from cokoslam.evaluation.lpips import lpips_alex, lpips_status
from cokoslam.evaluation.plots import RenderSample
from cokoslam.evaluation.run_folder import frame_indices, read_gaussian_ply, read_tum
from cokoslam.evaluation.run_metrics import RenderSection
from cokoslam.evaluation.trajectory import ate
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.se3 import invert
from cokoslam.rasterizer import RasterSettings
from cokoslam.rasterizer.pinhole import render_gaussians, settings_from
from cokoslam.transport.messages import SubmapMessage

DEFAULT_MAX_VIEWS = 60  # rendered views per evaluation set (merged map; agents' submaps)
RENDER_SAMPLES = 4  # merged-map views kept for plots/render_vs_gt.png

# {agent: (frame indices [K], T_merged_c [K, 4, 4])}, as pose_eval.merged_keyframes returns
Keyframes = dict[int, tuple[np.ndarray, np.ndarray]]


@dataclass(frozen=True)
class View:
    """One evaluation view: dataset frame `frame` of `agent`, camera-to-world pose in the map's frame."""

    agent: int
    frame: int
    T_wc: np.ndarray  # [4, 4]


def view_stride(n: int, max_views: int) -> int:
    """k such that every k-th of n views gives at most max_views views."""
    return max(1, math.ceil(n / max(1, max_views)))


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def _model_tensors(raw: dict[str, np.ndarray]) -> GaussianModel:
    return GaussianModel.from_raw({k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in raw.items()})


@torch.no_grad()
def _render_view(model: GaussianModel, seq: RGBDDataset, view: View, cfg: RasterSettings) -> tuple[dict[str, float], RenderSample]:
    """Render one view and score it against the dataset frame (PSNR, SSIM, MS-SSIM, LPIPS, depth L1)."""
    frame = seq[view.frame]
    viewmat = torch.as_tensor(invert(view.T_wc), dtype=torch.float32)
    out = render_gaussians(model.means, model.quats, model.scales, model.opacities, model.colors, seq.intrinsics, viewmat, cfg)
    gt = torch.as_tensor(frame.rgb, dtype=torch.float32) / 255.0
    rgb = out.rgb.clamp(0, 1)
    gt_depth = torch.as_tensor(frame.depth, dtype=torch.float32)
    scores = {
        "psnr": psnr(rgb, gt),
        "ssim": float(ssim(rgb, gt)),
        "ms_ssim": float(ms_ssim(rgb, gt)),
        "depth_l1_cm": depth_l1_cm(out.depth, gt_depth),
        "lpips": lpips_alex(rgb, gt) if lpips_status()[0] else math.nan,  # nan: no weights, summarised as null
    }
    sample = RenderSample(
        title=f"agent {view.agent} frame {view.frame}", render_rgb=rgb.numpy(), gt_rgb=gt.numpy(),
        render_depth=out.depth.numpy(), gt_depth=frame.depth,
    )
    return scores, sample


def _summarise(scores: list[dict[str, float]]) -> dict[str, float | None]:
    keys = ("psnr", "ssim", "ms_ssim", "depth_l1_cm")
    summary: dict[str, float | None] = {k: _mean([s[k] for s in scores]) for k in keys}
    summary["lpips"] = _mean([s["lpips"] for s in scores])
    return summary


def render_merged_map(
    raw: dict[str, np.ndarray], views: list[View], ds: MultiAgentDataset, cfg: RasterSettings,
    max_views: int = DEFAULT_MAX_VIEWS, progress: bool = True, sequences: dict[int, RGBDDataset] | None = None,
) -> tuple[dict, list[RenderSample]]:
    """render.train: the merged map at every k-th merged keyframe; also a few samples for the plot.
    `sequences` (default: the dataset's agents) holds the frames the views index, per agent."""
    sequences = ds.agents if sequences is None else sequences
    k = view_stride(len(views), max_views)
    chosen = views[::k]
    model = _model_tensors(raw)
    keep = {int(round(x)) for x in np.linspace(0, len(chosen) - 1, RENDER_SAMPLES)} if chosen else set()  # evenly spread
    scores, samples, per_agent = [], [], {}
    for i, view in enumerate(tqdm(chosen, desc="render merged map", unit="view", disable=not progress, dynamic_ncols=True)):
        s, sample = _render_view(model, sequences[view.agent], view, cfg)
        scores.append(s)
        per_agent.setdefault(view.agent, []).append(s)
        if i in keep:
            samples.append(sample)
    result = _summarise(scores)
    result.update({
        "views": len(chosen), "keyframes": len(views), "view_stride": k, "max_views": max_views,
        "gaussians": int(raw["means"].shape[0]),
        "per_agent": {str(a): {"psnr": _mean([x["psnr"] for x in s]), "views": len(s)} for a, s in sorted(per_agent.items())},
    })
    return result, samples


def render_agent_submaps(
    messages: dict[int, list[SubmapMessage]], ds: MultiAgentDataset, cfg: RasterSettings,
    max_views: int = DEFAULT_MAX_VIEWS, progress: bool = True, headline_agents: list[int] | None = None,
) -> dict:
    """render.agents_submaps: each submap at its own keyframes with the agent's own poses (the
    per-agent quality before merging), every k-th keyframe over all agents. Per agent, and as a
    headline over `headline_agents` (default all; the evaluation passes the merged agents, so that
    the headline compares with the merged map over the same agents)."""
    flat = [(a, m, j) for a in sorted(messages) for m, msg in enumerate(messages[a]) for j in range(len(msg.keyframe_ids))]
    k = view_stride(len(flat), max_views)
    chosen = flat[::k]
    scores: dict[int, list[dict[str, float]]] = {}
    models: dict[tuple[int, int], GaussianModel] = {}
    for a, m, j in tqdm(chosen, desc="render agents' submaps", unit="view", disable=not progress, dynamic_ncols=True):
        msg = messages[a][m]
        if (a, m) not in models:
            models.clear()  # one submap at a time: views are grouped by submap
            models[(a, m)] = _model_tensors(msg.gaussians)
        view = View(a, int(msg.keyframe_ids[j]), np.asarray(msg.keyframe_poses[j], dtype=np.float64))
        s, _ = _render_view(models[(a, m)], ds.agents[a], view, cfg)
        scores.setdefault(a, []).append(s)
    headline = sorted(scores) if headline_agents is None else [a for a in sorted(scores) if a in headline_agents]
    result = _summarise([s for a in headline for s in scores[a]])
    result.update({"agents": headline, "views": sum(len(scores[a]) for a in headline),
                   "keyframes": sum(1 for a, _, _ in flat if a in headline), "view_stride": k, "max_views": max_views})
    result["per_agent"] = {str(a): {**_summarise(s), "views": len(s)} for a, s in sorted(scores.items())}
    return result



def render_config(cfg: CokoConfig) -> RasterSettings:
    """The run's raster settings on this machine's CPU (evaluation renders CPU tensors; a run made
    with gsplat is evaluated with whichever CPU backend is available)."""
    settings = settings_from(cfg.raster)
    return settings if settings.backend in ("auto", "cpu", "torch") else replace(settings, backend="auto")



def held_out_views(keyframes_merged: Keyframes, ds: MultiAgentDataset, reference: int,
                    notes: list[str]) -> list[View]:
    """The dataset's test views of every merged agent (View.frame indexes its HeldOutViews.frames),
    at ground-truth poses in the merged frame: T_merged = inv(A) inv(W_ref) T_world, where W_ref is the
    reference agent's first frame in the GT world and A the rigid alignment (positions, no scale) of
    the reference agent's merged keyframes onto its ground truth. Only views drawn next to frames the
    run processed (source frame <= the agent's last processed frame) are kept."""
    if not ds.test_views:
        notes.append("the dataset has no held-out test views: render.held_out not evaluated")
        return []
    ref_seq = ds.agents.get(reference)
    if ds.gt_world_from_agent is None or ref_seq is None or ref_seq.gt_poses is None or reference not in keyframes_merged:
        notes.append("no ground truth or merged keyframes of the reference agent: render.held_out not evaluated")
        return []
    frames, poses = keyframes_merged[reference]
    if len(frames) >= 3:
        A = ate(poses, np.asarray(ref_seq.gt_poses)[frames]).alignment
    else:
        A = np.eye(4)
        notes.append(f"render.held_out: reference agent has {len(frames)} merged keyframes, test poses carried without alignment")
    to_merged = invert(A) @ invert(ds.gt_world_from_agent[reference])
    views = []
    for agent in sorted(keyframes_merged):
        tv = ds.test_views.get(agent)
        if tv is None:
            continue
        seq = ds.agents[agent]
        last = int(seq.source_indices[-1]) if hasattr(seq, "source_indices") else len(seq) - 1
        kept = [i for i in range(len(tv.frames)) if int(tv.source_frames[i]) <= last]
        if len(kept) < len(tv.frames):
            notes.append(f"agent {agent}: {len(kept)} of {len(tv.frames)} test views are next to frames the run processed")
        views += [View(agent, i, to_merged @ tv.world_poses[i]) for i in kept]
    return views


def non_keyframe_views(run_dir: Path, keyframes_merged: Keyframes, ds: MultiAgentDataset,
                        notes: list[str]) -> list[View]:
    """Every frame of a merged agent that is not a keyframe (never mapped, but tracked against the
    same submaps), at its tracked pose (agent_<id>/trajectory.tum) moved into the merged frame by the
    correction of the submap it was tracked in (that of the keyframe before it: C = T_merged_kf
    inv(T_agent_kf)). Not held-out views: `held_out_views` are."""
    views = []
    for agent, (kf_frames, kf_poses) in keyframes_merged.items():
        path = run_dir / f"agent_{agent}" / "trajectory.tum"
        if not path.is_file() or agent not in ds.agents or len(kf_frames) == 0:
            notes.append(f"agent {agent}: no {path.relative_to(run_dir)}: no non-keyframe views")
            continue
        ts, poses = read_tum(path)
        tracked = {int(i): T for i, T in zip(frame_indices(ts, ds.agents[agent]), poses) if i >= 0}
        order = np.argsort(kf_frames)
        kf, kf_merged = kf_frames[order], kf_poses[order]
        keyframe_set = set(kf.tolist())
        for frame, T_agent in sorted(tracked.items()):
            if frame in keyframe_set or frame < kf[0]:
                continue
            k = int(np.searchsorted(kf, frame, side="right")) - 1
            if int(kf[k]) not in tracked:
                continue
            correction = kf_merged[k] @ invert(tracked[int(kf[k])])
            views.append(View(agent, frame, correction @ T_agent))
    return views




def _lpips_note() -> str:
    available, source = lpips_status()
    return f"LPIPS-AlexNet v0.1, weights from {source}" if available else f"LPIPS not computed ({source}); reported as null"


def evaluate_render(
    run_dir: Path, ds: MultiAgentDataset, keyframes_merged: Keyframes, messages: dict[int, list[SubmapMessage]],
    merged: list[int], reference: int, cfg: RasterSettings, max_views: int, progress: bool, notes: list[str],
) -> tuple[RenderSection, list[RenderSample], dict[str, np.ndarray] | None]:
    """metrics.render, with the render samples and the map (read once: train, held-out, non-keyframe
    views and the plots) for the plots."""
    views = [View(a, int(f), T) for a, (frames, poses) in keyframes_merged.items() for f, T in zip(frames, poses)]
    map_path = run_dir / "map.ply"
    map_raw = read_gaussian_ply(map_path) if map_path.is_file() else None
    samples: list[RenderSample] = []
    train = None
    if map_raw is None:
        notes.append("no map.ply: render.train not evaluated")
    elif not views:
        notes.append("no merged keyframes (trajectories/*.tum): render.train not evaluated")
    else:
        train, samples = render_merged_map(map_raw, views, ds, cfg, max_views, progress)
        if train["view_stride"] > 1:
            notes.append(f"render.train: {train['views']} of {len(views)} merged keyframes (1 in {train['view_stride']})")
    held_out = None
    test_views = held_out_views(keyframes_merged, ds, reference, notes) if map_raw is not None else []
    if test_views:
        held_out, _ = render_merged_map(map_raw, test_views, ds, cfg, max_views, progress,
                                        sequences={a: tv.frames for a, tv in (ds.test_views or {}).items()})
        held_out["test_views"] = held_out.pop("keyframes")
    non_keyframes = None
    other_views = non_keyframe_views(run_dir, keyframes_merged, ds, notes) if map_raw is not None else []
    if other_views:
        non_keyframes, _ = render_merged_map(map_raw, other_views, ds, cfg, max_views, progress)
        non_keyframes["frames"] = non_keyframes.pop("keyframes")
    baseline = render_agent_submaps({a: m for a, m in messages.items() if m and a in ds.agents}, ds, cfg, max_views, progress,
                                    headline_agents=merged)
    first = next(iter(ds.agents.values()))
    section = RenderSection(
        train=train, held_out=held_out, non_keyframes=non_keyframes, agents_submaps=baseline,
        ms_ssim_scales=ms_ssim_scales(first.intrinsics.height, first.intrinsics.width), lpips_note=_lpips_note(),
    )
    return section, samples, map_raw
