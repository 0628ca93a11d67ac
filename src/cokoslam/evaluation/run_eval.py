"""Offline evaluation of a finished multi-agent run folder: `evaluate_run(RUN) -> metrics` (DESIGN §7, §10).

Reads what the run wrote (config.yaml, server.json, store/, agent_<id>/, trajectories/, map.ply) and
the dataset's ground truth, which nothing in the live path may read, and writes RUN/metrics.json,
RUN/plots/*.png and RUN/report.md. Metric definitions:

- agents.<id>.ate_rmse_cm: the agent's own trajectory (agent_<id>/trajectory.tum, every frame, its
  own frame) against its ground truth after one rigid alignment (Umeyama, no scale), RMSE in cm.
- merge.relative_pose_error.<id>: E = inv(T_gt) @ T_est with T_est = server.json agent_to_merged[id]
  and T_gt = dataset.relative_gt(reference, id); trans_cm = 100 |t(E)|, rot_deg = angle of R(E).
- merge.keyframe_ate: the server's corrected keyframe poses of all merged agents
  (trajectories/agent_<id>.tum) against ground truth expressed in the reference agent's GT frame,
  with one rigid alignment shared by all agents (and, for reference, without any alignment).
- render.train: map.ply rendered at merged keyframe poses (trajectories/*.tum), against the
  dataset's RGB and depth of that frame at the run's resize: mean over views of PSNR (dB), SSIM,
  MS-SSIM (`image.ms_ssim`, as many scales as fit) and depth L1 (cm, valid GT pixels, rendered
  expected depth). At most `max_views` views: every k-th keyframe (k in the json). LPIPS-AlexNet
  (`evaluation.lpips`) when its weights are installed, else null with the reason in
  render.lpips_note; it is never faked.
- render.held_out: the same metrics at the dataset's held-out test views (`HeldOutViews`: frames no
  agent saw, at ground-truth poses off the agents' paths, as AriaMultiagent's novel views) of every
  merged agent, the views drawn next to frames the run processed; their ground-truth poses are
  carried into the merged frame by the rigid alignment of the reference agent's merged keyframes
  to its ground truth (`_held_out_views`). Datasets without test views: null, with a note.
- render.non_keyframes: the same metrics at every frame of a merged agent that is not a keyframe
  (never mapped, but tracked against the same submaps), at its *tracked* pose moved into the merged
  frame by its submap's correction (`_non_keyframe_views`): not held out and not at an independent
  pose, so a weaker test than render.held_out; every k-th of them, at most `max_views`.
- render.agents_submaps: the baseline the merged map is compared to: each agent's own submaps
  (store/agent_<id>/*.coko) rendered at their own keyframes with the agent's own poses.
"""

from __future__ import annotations

import json
import logging
import math
import re
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from tqdm import tqdm

from cokoslam.agent.rendering import RenderConfig, render_gaussians
from cokoslam.config.loader import load_config
from cokoslam.config.schema import CokoConfig
from cokoslam.datasets import MultiAgentDataset, RGBDDataset, load_dataset
from cokoslam.errors import CokoError
from cokoslam.evaluation.image import depth_l1_cm, ms_ssim, ms_ssim_scales, psnr, ssim
from cokoslam.evaluation.lpips import lpips_alex, lpips_status
from cokoslam.evaluation.magic_bytes import magic_equivalent
from cokoslam.evaluation.plots import RenderSample
from cokoslam.evaluation.report import write_report
from cokoslam.evaluation.trajectory import ate
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.se3 import invert, quat_wxyz_to_rotmat, rotation_angle_deg, transform_points
from cokoslam.rasterizer import RasterSettings
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import WireError, decode

log = logging.getLogger(__name__)

METRICS_SCHEMA = 1
DEFAULT_MAX_VIEWS = 60  # rendered views per evaluation set (merged map; agents' submaps)
RENDER_SAMPLES = 4  # merged-map views kept for plots/render_vs_gt.png
_AGENT_DIR = re.compile(r"^agent_(\d+)$")


class RunFolderError(CokoError):
    """A run folder lacks a file the evaluation needs, or one of its files is malformed."""


# ----------------------------------------------------------------------------------------------
# readers
# ----------------------------------------------------------------------------------------------
def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """A TUM trajectory `t tx ty tz qx qy qz qw` (xyzw on disk) -> timestamps [N], poses [N, 4, 4]."""
    try:
        rows = np.loadtxt(path, comments="#", ndmin=2, dtype=np.float64)
    except (OSError, ValueError) as exc:
        raise RunFolderError(f"{path}: not a readable TUM trajectory ({exc})") from exc
    if rows.size == 0:
        return np.zeros(0), np.zeros((0, 4, 4))
    if rows.shape[1] != 8:
        raise RunFolderError(f"{path}: a TUM trajectory has 8 columns, found {rows.shape[1]}")
    poses = np.tile(np.eye(4), (len(rows), 1, 1))
    poses[:, :3, 3] = rows[:, 1:4]
    poses[:, :3, :3] = quat_wxyz_to_rotmat(rows[:, [7, 4, 5, 6]])
    return rows[:, 0], poses


def read_gaussian_ply(path: Path) -> dict[str, np.ndarray]:
    """Raw Gaussian parameters of an Inria-layout 3DGS PLY (gaussians.ply.read_ply), with a
    one-line RunFolderError naming the file when it is unreadable or holds non-finite values."""
    from cokoslam.gaussians.ply import read_ply

    try:
        raw = read_ply(path)
    except (OSError, KeyError, ValueError) as exc:
        raise RunFolderError(f"{path}: not a readable Gaussian PLY ({exc})") from exc
    for name, array in raw.items():
        if not np.isfinite(array).all():
            raise RunFolderError(f"{path}: non-finite values in {name}")
    return raw


def _read_json(path: Path, required: bool = True) -> Any:
    if not path.is_file():
        if required:
            raise RunFolderError(f"{path}: missing (is this a finished run folder?)")
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path}: not valid JSON ({exc})") from exc


def read_server_json(run_dir: Path) -> dict:
    """server.json, with the keys evaluation cannot do without checked (one clear error otherwise)."""
    path = run_dir / "server.json"
    server = _read_json(path)
    if not isinstance(server, dict):
        raise RunFolderError(f"{path}: expected a JSON object")
    for key in ("reference_agent", "merged_agents", "agent_to_merged"):
        if key not in server:
            raise RunFolderError(f"{path}: missing key '{key}'")
    return server


def _as_pose(value: Any, where: str) -> np.ndarray:
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise RunFolderError(f"{where}: expected a finite 4x4 matrix")
    return T


def run_agent_ids(run_dir: Path, server: dict) -> list[int]:
    """Every agent the run knows of: agent folders, store folders, merged and unmerged agents."""
    ids = {int(a) for a in server.get("merged_agents", [])} | {int(a) for a in server.get("unmerged_agents", [])}
    for parent in (run_dir, run_dir / "store"):
        if parent.is_dir():
            ids |= {int(m.group(1)) for p in parent.iterdir() if p.is_dir() and (m := _AGENT_DIR.match(p.name))}
    return sorted(ids)


def read_store(run_dir: Path, agent: int) -> list[SubmapMessage]:
    """The submaps the server received from `agent`, decoded with the wire decoder, in submap order."""
    folder = run_dir / "store" / f"agent_{agent}"
    if not folder.is_dir():
        return []
    messages = []
    for path in sorted(folder.glob("submap_*.coko")):
        try:
            msg = decode(path.read_bytes())
        except WireError as exc:
            raise RunFolderError(f"{path}: not a valid submap message ({exc})") from exc
        if not isinstance(msg, SubmapMessage):
            raise RunFolderError(f"{path}: holds a '{msg.kind}' message, expected a submap")
        messages.append(msg)
    return sorted(messages, key=lambda m: m.submap_id)


def frame_indices(timestamps: np.ndarray, seq: RGBDDataset) -> np.ndarray:
    """Dataset frame index of each trajectory row [N] (-1: no match).

    Rows carry the dataset's timestamps when it has them (written with 6 decimals), else the frame
    index; whichever reading matches more rows wins."""
    n = len(seq)
    rounded = np.rint(timestamps)
    by_index = np.where((np.abs(timestamps - rounded) < 1e-6) & (rounded >= 0) & (rounded < n), rounded, -1).astype(int)
    if seq.timestamps is None or len(timestamps) == 0:
        return by_index
    ref = np.asarray(seq.timestamps, dtype=np.float64)
    order = np.argsort(ref)
    pos = np.clip(np.searchsorted(ref[order], timestamps), 1, max(n - 1, 1))
    left, right = order[pos - 1], order[np.minimum(pos, n - 1)]
    nearest = np.where(np.abs(ref[left] - timestamps) <= np.abs(ref[right] - timestamps), left, right)
    by_time = np.where(np.abs(ref[nearest] - timestamps) <= 1e-4, nearest, -1).astype(int)
    return by_time if (by_time >= 0).sum() >= (by_index >= 0).sum() else by_index


# ----------------------------------------------------------------------------------------------
# metrics
# ----------------------------------------------------------------------------------------------
def relative_pose_error(estimated: np.ndarray, ground_truth: np.ndarray) -> dict[str, float]:
    """Error of an estimated rigid transform against ground truth: E = inv(gt) @ est,
    {"trans_cm": 100 |t(E)|, "rot_deg": angle of R(E)}."""
    E = invert(ground_truth) @ estimated
    return {"trans_cm": float(100.0 * np.linalg.norm(E[:3, 3])), "rot_deg": rotation_angle_deg(E[:3, :3])}


@dataclass(frozen=True)
class View:
    """One evaluation view: dataset frame `frame` of `agent`, camera-to-world pose in the map's frame."""

    agent: int
    frame: int
    T_wc: np.ndarray  # [4, 4]


def view_stride(n: int, max_views: int) -> int:
    """k such that every k-th of n views gives at most max_views views."""
    return max(1, math.ceil(n / max(1, max_views)))


def _finite_or_none(value: float) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def _mean(values: list[float]) -> float | None:
    finite = [v for v in values if math.isfinite(v)]
    return float(np.mean(finite)) if finite else None


def _model_tensors(raw: dict[str, np.ndarray]) -> GaussianModel:
    return GaussianModel.from_raw({k: torch.from_numpy(np.ascontiguousarray(v, dtype=np.float32)) for k, v in raw.items()})


@torch.no_grad()
def _render_view(model: GaussianModel, seq: RGBDDataset, view: View, cfg: RenderConfig) -> tuple[dict[str, float], RenderSample]:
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
    raw: dict[str, np.ndarray], views: list[View], ds: MultiAgentDataset, cfg: RenderConfig,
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
    messages: dict[int, list[SubmapMessage]], ds: MultiAgentDataset, cfg: RenderConfig,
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


# ----------------------------------------------------------------------------------------------
# the run
# ----------------------------------------------------------------------------------------------
def _render_config(cfg: CokoConfig) -> RenderConfig:
    """The run's raster settings on this machine's CPU (evaluation renders CPU tensors; a run made
    with gsplat is evaluated with whichever CPU backend is available)."""
    r = cfg.raster
    backend = r.backend if r.backend in ("auto", "cpu", "torch") else "auto"
    return RenderConfig(backend=backend, settings=RasterSettings(tile_size=r.tile_size, num_threads=r.num_threads, eps2d=r.eps2d))


def _load_run_dataset(cfg: CokoConfig, dataset_path: Path | None, run_dir: Path) -> MultiAgentDataset:
    """The run's dataset with the run's resize, stride and frame limit (frame indices refer to them)."""
    path = dataset_path if dataset_path is not None else cfg.dataset.path
    if path is None:
        raise RunFolderError(f"{run_dir / 'config.yaml'}: dataset.path is not set; pass the dataset path (--dataset)")
    kwargs = cfg.dataset.loader_kwargs()
    return load_dataset(cfg.dataset.kind, Path(path), resize=cfg.dataset.resize, stride=cfg.dataset.stride,
                        frame_limit=cfg.dataset.frame_limit, split_agents=cfg.dataset.split_agents,
                        split_overlap=cfg.dataset.split_overlap, **kwargs)


def _bytes_by_kind(report: dict | None) -> dict[str, int]:
    """Bytes on the wire per message kind (payload + framing); the remainder of `total` (resends or
    anything not itemised) as "other", so that the kinds add up to bytes_sent."""
    if not report:
        return {}
    kinds = {k: int(v.get("payload", 0)) + int(v.get("framing", 0)) for k, v in report.items() if isinstance(v, dict) and k != "link"}
    total = int(report.get("total", sum(kinds.values())))
    if total > sum(kinds.values()):
        kinds["other"] = total - sum(kinds.values())
    return kinds


def _agent_ate_cm(run_dir: Path, agent: int, seq: RGBDDataset | None, notes: list[str]) -> float | None:
    path = run_dir / f"agent_{agent}" / "trajectory.tum"
    if seq is None or seq.gt_poses is None:
        return None
    if not path.is_file():
        notes.append(f"agent {agent}: no trajectory.tum, ATE not computed")
        return None
    ts, poses = read_tum(path)
    idx = frame_indices(ts, seq)
    ok = idx >= 0
    if not ok.any():
        notes.append(f"agent {agent}: trajectory.tum timestamps match no dataset frame")
        return None
    if not ok.all():
        notes.append(f"agent {agent}: {int((~ok).sum())} trajectory rows match no dataset frame (ignored)")
    return ate(poses[ok], np.asarray(seq.gt_poses)[idx[ok]]).rmse_cm


def _gt_in_reference(ds: MultiAgentDataset, reference: int, agent: int) -> np.ndarray | None:
    """[4, 4] T_ref<-agent from ground truth, or None when the dataset has none."""
    if ds.gt_world_from_agent is None or agent not in ds.agents or reference not in ds.agents:
        return None
    return ds.relative_gt(reference, agent)


def _merged_keyframes(run_dir: Path, merged: list[int], ds: MultiAgentDataset, notes: list[str]) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """{agent: (frame indices [K], T_merged_c [K, 4, 4])} from trajectories/agent_<id>.tum."""
    out = {}
    for agent in merged:
        path = run_dir / "trajectories" / f"agent_{agent}.tum"
        if not path.is_file():
            notes.append(f"agent {agent}: merged but no {path.relative_to(run_dir)}")
            continue
        if agent not in ds.agents:
            notes.append(f"agent {agent}: not in the dataset")
            continue
        ts, poses = read_tum(path)
        frames = np.rint(ts).astype(int)
        ok = (frames >= 0) & (frames < len(ds.agents[agent]))
        if not ok.all():
            notes.append(f"agent {agent}: {int((~ok).sum())} keyframes outside the dataset (ignored)")
        out[agent] = (frames[ok], poses[ok])
    return out


def _held_out_views(keyframes_merged: dict[int, tuple[np.ndarray, np.ndarray]], ds: MultiAgentDataset, reference: int,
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


def _non_keyframe_views(run_dir: Path, keyframes_merged: dict[int, tuple[np.ndarray, np.ndarray]], ds: MultiAgentDataset,
                        notes: list[str]) -> list[View]:
    """Every frame of a merged agent that is not a keyframe (never mapped, but tracked against the
    same submaps), at its tracked pose (agent_<id>/trajectory.tum) moved into the merged frame by the
    correction of the submap it was tracked in (that of the keyframe before it: C = T_merged_kf
    inv(T_agent_kf)). Not held-out views: `_held_out_views` are."""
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


def _keyframe_ate(
    keyframes: dict[int, tuple[np.ndarray, np.ndarray]], ds: MultiAgentDataset, reference: int
) -> tuple[dict | None, dict[int, np.ndarray]]:
    """Merged-frame keyframe ATE of all merged agents with one shared rigid alignment (plus the
    unaligned error: the merged frame is the reference agent's frame, so GT needs no alignment in
    principle). Also returns the GT keyframe poses in the reference frame, per agent, for plots."""
    est, truth, owner, gt_poses = [], [], [], {}
    for agent, (frames, poses) in keyframes.items():
        T_ref_a = _gt_in_reference(ds, reference, agent)
        seq_gt = ds.agents[agent].gt_poses
        if T_ref_a is None or seq_gt is None or len(frames) == 0:
            continue
        gt_poses[agent] = T_ref_a @ np.asarray(seq_gt)[frames]
        est.append(poses)
        truth.append(gt_poses[agent])
        owner.extend([agent] * len(frames))
    if not est:
        return None, gt_poses
    E, G, owner_arr = np.concatenate(est), np.concatenate(truth), np.asarray(owner)
    aligned = ate(E, G)
    T = aligned.alignment
    err = np.linalg.norm(transform_points(E[:, :3, 3], T) - G[:, :3, 3], axis=1)
    err_raw = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    rms = lambda e, a: float(100.0 * np.sqrt(np.mean(e[owner_arr == a] ** 2)))  # noqa: E731
    present = [a for a in keyframes if (owner_arr == a).any()]
    result = {
        "rmse_cm": aligned.rmse_cm,
        "rmse_cm_unaligned": ate(E, G, align=False).rmse_cm,
        "keyframes": aligned.n,
        "per_agent_cm": {str(a): rms(err, a) for a in present},
        "per_agent_unaligned_cm": {str(a): rms(err_raw, a) for a in present},
    }
    return result, gt_poses


def _timing(server: dict, agent_timings: dict[int, dict], eval_seconds: float) -> dict:
    """timing_s. total: the run's wall time, as the launcher measured it (server.json
    timing_s.wall); without it, the longest process (agents run concurrently with the server):
    max of every agent's total_s and the server's timing_s.total (its summed stage times)."""
    server_t = server.get("timing_s") or {}
    agent_totals = {str(a): float(t["total_s"]) for a, t in agent_timings.items() if isinstance(t.get("total_s"), (int, float))}
    stages: dict[str, float] = {}
    for t in agent_timings.values():
        for name, stage in (t.get("stages") or {}).items():
            if isinstance(stage, dict) and isinstance(stage.get("seconds"), (int, float)):
                stages[name] = stages.get(name, 0.0) + float(stage["seconds"])
    wall = server_t.get("wall")
    if isinstance(wall, (int, float)):
        total, source = float(wall), "wall"
    else:
        candidates = list(agent_totals.values())
        if isinstance(server_t.get("total"), (int, float)):
            candidates.append(float(server_t["total"]))
        total, source = (float(max(candidates)) if candidates else 0.0), "longest process"
    return {
        "total": total,
        "total_source": source,
        "agents": agent_totals,
        "agent_stages_summed": {k: round(v, 3) for k, v in sorted(stages.items())},
        "server": server_t,
        "evaluation": round(eval_seconds, 3),
    }


def _json_safe(value: Any) -> Any:
    """NaN/inf -> null, numpy scalars -> Python (metrics.json must be strict JSON)."""
    if isinstance(value, dict):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return _finite_or_none(float(value))
    return value


def _agent_entry(
    run_dir: Path, agent: int, seq: RGBDDataset | None, messages: list[SubmapMessage], timings: dict, server: dict,
    notes: list[str],
) -> dict:
    """metrics.agents.<id>: counts from the agent's folder and the server's store (what the server
    received), bytes from bytes.json (or, without it, the stored submaps' sizes), ATE vs GT."""
    folder = run_dir / f"agent_{agent}"
    keyframes = _read_json(folder / "keyframes.json", required=False)
    wire = _read_json(folder / "bytes.json", required=False)
    kinds = _bytes_by_kind(wire)
    if wire is not None:
        bytes_sent = int(wire.get("total", sum(kinds.values())))
    else:
        store = run_dir / "store" / f"agent_{agent}"
        bytes_sent = sum(p.stat().st_size for p in store.glob("submap_*.coko")) if store.is_dir() else 0
        kinds = {"submap": bytes_sent}
        notes.append(f"agent {agent}: no bytes.json; bytes_sent = size of the stored submaps")
    frames = timings.get("frames")
    if not isinstance(frames, int):
        frames = len(read_tum(folder / "trajectory.tum")[0]) if (folder / "trajectory.tum").is_file() else 0
    own = [s for s in server.get("submaps") or [] if int(s.get("agent", -1)) == agent]
    return {
        "frames": int(frames),
        "keyframes": len(keyframes) if isinstance(keyframes, list) else sum(len(m.keyframe_ids) for m in messages),
        "submaps": len(messages) if messages else len(own),
        "gaussians_sent": sum(m.n_gaussians for m in messages) if messages else sum(int(s.get("gaussians", 0)) for s in own),
        "bytes_sent": bytes_sent,
        "ate_rmse_cm": _agent_ate_cm(run_dir, agent, seq, notes),
        "mb_sent": bytes_sent / 1e6,
        "bytes_by_kind": kinds,
        "fps": timings.get("fps"),
        "link": (wire or {}).get("link"),
    }


def evaluate_run(
    run_dir: Path,
    dataset_path: Path | None = None,
    progress: bool = True,
    *,
    max_views: int = DEFAULT_MAX_VIEWS,
    plots: bool = True,
    report: bool = True,
) -> dict:
    """Evaluate a finished run folder against its dataset's ground truth.

    Writes RUN/metrics.json (DESIGN §10 keys plus extras, see the module docstring), and unless
    turned off RUN/plots/*.png and RUN/report.md. `dataset_path` overrides the config's
    dataset.path (the run's resize, stride and frame limit still apply). Returns the metrics.
    Raises RunFolderError naming the file when config.yaml or server.json is missing or malformed.
    """
    t0 = time.perf_counter()
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: no such run folder")
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        raise RunFolderError(f"{config_path}: missing (is this a finished run folder?)")
    server = read_server_json(run_dir)
    cfg = load_config(config_path)
    ds = _load_run_dataset(cfg, None if dataset_path is None else Path(dataset_path), run_dir)
    render_cfg = _render_config(cfg)
    notes: list[str] = []

    reference = int(server["reference_agent"])
    merged = [int(a) for a in server["merged_agents"]]
    ids = run_agent_ids(run_dir, server)
    unmerged = sorted({int(a) for a in server.get("unmerged_agents", [])} | (set(ids) - set(merged)))
    has_gt = ds.gt_world_from_agent is not None
    if not has_gt:
        notes.append("the dataset has no ground-truth transforms between agents: no RPE, no merged ATE")

    # ---- per agent ---------------------------------------------------------------------------
    agents: dict[str, dict] = {}
    messages: dict[int, list[SubmapMessage]] = {}
    timings: dict[int, dict] = {}
    bytes_kind: dict[int, dict[str, int]] = {}
    for a in ids:
        if a not in ds.agents:
            notes.append(f"agent {a}: not in the dataset (it has agents {sorted(ds.agents)})")
        messages[a] = read_store(run_dir, a)
        timings[a] = _read_json(run_dir / f"agent_{a}" / "timings.json", required=False) or {}
        agents[str(a)] = _agent_entry(run_dir, a, ds.agents.get(a), messages[a], timings[a], server, notes)
        agents[str(a)]["merged"] = a in merged
        bytes_kind[a] = agents[str(a)]["bytes_by_kind"]

    # ---- merge -------------------------------------------------------------------------------
    to_merged = {int(k): _as_pose(v, f"{run_dir / 'server.json'}: agent_to_merged[{k}]") for k, v in server["agent_to_merged"].items()}
    rpe: dict[str, dict[str, float]] = {}
    for a in merged:
        if a == reference or not has_gt or a not in ds.agents or reference not in ds.agents:
            continue
        if a not in to_merged:
            notes.append(f"agent {a}: merged but no agent_to_merged entry in server.json")
            continue
        rpe[str(a)] = relative_pose_error(to_merged[a], ds.relative_gt(reference, a))
    keyframes_merged = _merged_keyframes(run_dir, merged, ds, notes)
    keyframe_ate, gt_keyframes = _keyframe_ate(keyframes_merged, ds, reference)
    merge = {
        "merged_agents": merged,
        "unmerged_agents": unmerged,
        "reference_agent": reference,
        "loops_proposed": int(server.get("loops_proposed", len(server.get("loops", [])))),
        "loops_accepted": int(server.get("loops_accepted", sum(bool(l.get("accepted")) for l in server.get("loops", [])))),
        "relative_pose_error": rpe,
        "keyframe_ate": keyframe_ate,
        "loops_rejected_by_reason": dict(Counter(str(l.get("reason")) for l in server.get("loops") or [] if not l.get("accepted"))),
        "gaussians": server.get("gaussians"),
    }

    # ---- rendering ---------------------------------------------------------------------------
    views = [View(a, int(f), T) for a, (frames, poses) in keyframes_merged.items() for f, T in zip(frames, poses)]
    map_path = run_dir / "map.ply"
    map_raw = read_gaussian_ply(map_path) if map_path.is_file() else None  # read once: train, novel, plots
    samples: list[RenderSample] = []
    train = None
    if map_raw is None:
        notes.append("no map.ply: render.train not evaluated")
    elif not views:
        notes.append("no merged keyframes (trajectories/*.tum): render.train not evaluated")
    else:
        train, samples = render_merged_map(map_raw, views, ds, render_cfg, max_views, progress)
        if train["view_stride"] > 1:
            notes.append(f"render.train: {train['views']} of {len(views)} merged keyframes (1 in {train['view_stride']})")
    held_out = None
    held_out_views = _held_out_views(keyframes_merged, ds, reference, notes) if map_raw is not None else []
    if held_out_views:
        held_out, _ = render_merged_map(map_raw, held_out_views, ds, render_cfg, max_views, progress,
                                        sequences={a: tv.frames for a, tv in (ds.test_views or {}).items()})
        held_out["test_views"] = held_out.pop("keyframes")
    non_keyframes = None
    non_keyframe_views = _non_keyframe_views(run_dir, keyframes_merged, ds, notes) if map_raw is not None else []
    if non_keyframe_views:
        non_keyframes, _ = render_merged_map(map_raw, non_keyframe_views, ds, render_cfg, max_views, progress)
        non_keyframes["frames"] = non_keyframes.pop("keyframes")
    baseline = render_agent_submaps({a: m for a, m in messages.items() if m and a in ds.agents}, ds, render_cfg, max_views, progress,
                                    headline_agents=merged)
    first = next(iter(ds.agents.values()))
    render = {
        "train": train,
        "held_out": held_out,
        "non_keyframes": non_keyframes,
        "agents_submaps": baseline,
        "ms_ssim_scales": ms_ssim_scales(first.intrinsics.height, first.intrinsics.width),
        "lpips_note": (f"LPIPS-AlexNet v0.1, weights from {lpips_status()[1]}" if lpips_status()[0]
                       else f"LPIPS not computed ({lpips_status()[1]}); reported as null"),
    }

    metrics = {
        "schema": METRICS_SCHEMA,
        "run_id": server.get("run_id", run_dir.name),
        "dataset": ds.name,
        "dataset_kind": ds.kind,
        "dataset_path": str(ds.path) if ds.path is not None else None,
        "resize": list(cfg.dataset.resize) if cfg.dataset.resize is not None else None,
        "mode": str(server.get("mode") or cfg.agent.transmission),
        "keyframing": cfg.keyframing.mode == "feature",
        "compaction": bool(cfg.compaction.enabled),
        "agents": agents,
        "bytes": {"magic_equivalent": magic_equivalent(run_dir, ds, messages)},  # MAGiC-SLAM's torch.save size of our submaps
        "merge": merge,
        "render": render,
        "timing_s": _timing(server, timings, time.perf_counter() - t0),
        "notes": notes,
        "plots": [],
    }
    if plots:
        metrics["plots"] = _write_plots(run_dir, metrics, keyframes_merged, gt_keyframes, server, samples, bytes_kind, map_raw)
    metrics["timing_s"]["evaluation"] = round(time.perf_counter() - t0, 3)
    metrics = _json_safe(metrics)
    (run_dir / "metrics.json").write_text(json.dumps(metrics, indent=1))
    if report:
        write_report(metrics, run_dir)
    for note in notes:
        log.info("evaluation: %s", note)
    return metrics


def _loop_edges(server: dict) -> list[tuple[np.ndarray, np.ndarray]]:
    """Anchor positions (merged frame) of the two submaps of every accepted loop."""
    anchors = {}
    for s in server.get("submaps") or []:
        if s.get("anchor_pose_merged") is not None:
            anchors[(int(s["agent"]), int(s["submap"]))] = np.asarray(s["anchor_pose_merged"], dtype=np.float64)[:3, 3]
    edges = []
    for loop in server.get("loops") or []:
        if not loop.get("accepted"):
            continue
        a, b = tuple(int(v) for v in loop["source"]), tuple(int(v) for v in loop["target"])
        if a in anchors and b in anchors:
            edges.append((anchors[a], anchors[b]))
    return edges


def _write_plots(
    run_dir: Path, metrics: dict, keyframes: dict[int, tuple[np.ndarray, np.ndarray]], gt: dict[int, np.ndarray],
    server: dict, samples: list[RenderSample], bytes_kind: dict[int, dict[str, int]], map_raw: dict[str, np.ndarray] | None = None,
) -> list[str]:
    from cokoslam.evaluation import plots

    folder = run_dir / "plots"
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    if keyframes:
        # keyframes are trajectories/*.tum, the server's poses in the merged frame, the frame map.ply is written in.
        estimated = {a: poses[:, :3, 3] for a, (_, poses) in keyframes.items()}
        truth = {a: T[:, :3, 3] for a, T in gt.items()}
        background = plots.MapPoints.from_raw(map_raw) if map_raw is not None else None
        title = (f"{metrics['dataset']}: merged keyframes (solid) and ground truth (dashed)\nframe of agent "
                 f"{metrics['merge']['reference_agent']}" + (", over the merged map (top view)" if background is not None else ""))
        written.append(plots.trajectories_topview(folder / "trajectories_topview.png", estimated, truth, _loop_edges(server), title,
                                                  background=background))
    timelines = {}
    for key in metrics["agents"]:
        path = run_dir / f"agent_{key}" / "keyframes.json"
        rows = _read_json(path, required=False)
        if not isinstance(rows, list):
            continue
        try:
            timelines[int(key)] = [(int(r["frame"]), int(r["submap"]), str(r["decision"])) for r in rows]
        except (KeyError, TypeError, ValueError):  # a plot is not worth failing the evaluation over
            metrics["notes"].append(f"{path.relative_to(run_dir)}: entries without frame/submap/decision, agent left out of the timeline")
    if timelines:
        frames = {int(k): int(a["frames"]) for k, a in metrics["agents"].items()}
        written.append(plots.keyframe_timeline(folder / "keyframe_timeline.png", timelines, frames))
    if samples:
        written.append(plots.render_vs_gt(folder / "render_vs_gt.png", samples))
    if any(bytes_kind.values()):
        written.append(plots.bytes_per_agent(folder / "bytes_per_agent.png", bytes_kind))
    return [str(p.relative_to(run_dir)) for p in written]
