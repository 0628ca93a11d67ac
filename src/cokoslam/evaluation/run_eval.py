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
  to its ground truth (`render_eval.held_out_views`). Datasets without test views: null, with a note.
- render.non_keyframes: the same metrics at every frame of a merged agent that is not a keyframe
  (never mapped, but tracked against the same submaps), at its *tracked* pose moved into the merged
  frame by its submap's correction (`render_eval.non_keyframe_views`): not held out and not at an independent
  pose, so a weaker test than render.held_out; every k-th of them, at most `max_views`.
- render.agents_submaps: the baseline the merged map is compared to: each agent's own submaps
  (store/agent_<id>/*.coko) rendered at their own keyframes with the agent's own poses.

Modules, by job: `run_folder` (readers, `RunFolderError`), `pose_eval` (ATE, relative pose error,
merged keyframes), `render_eval` (the view sets and their image metrics), `run_metrics` (the
metrics as typed values, `to_dict()` giving the JSON), and this one: `evaluate_run`, its steps, and
the plots. metrics.json is written once, at the end.
"""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from cokoslam.config.loader import load_config
from cokoslam.config.schema import CokoConfig
from cokoslam.datasets import MultiAgentDataset, RGBDDataset
from cokoslam.evaluation.magic_bytes import magic_equivalent
from cokoslam.evaluation.plots import RenderSample
from cokoslam.evaluation.pose_eval import (
    agent_ate_cm, evaluate_merge, gt_in_reference, keyframe_ate, merged_keyframes, relative_pose_error,
)
from cokoslam.evaluation.render_eval import (
    DEFAULT_MAX_VIEWS, RENDER_SAMPLES, View, evaluate_render, held_out_views, non_keyframe_views, render_agent_submaps,
    render_config, render_merged_map, view_stride,
)
from cokoslam.evaluation.report import write_report
from cokoslam.evaluation.run_folder import (
    RunFolderError, bytes_by_kind, frame_indices, load_run_dataset, read_gaussian_ply, read_json, read_server_json,
    read_store, read_tum, run_agent_ids,
)
from cokoslam.evaluation.run_metrics import METRICS_SCHEMA, AgentEntry, RunMetrics, json_safe
from cokoslam.rasterizer import RasterSettings
from cokoslam.transport.messages import SubmapMessage

log = logging.getLogger(__name__)

# The names other modules and tests import from here, under their old names.
_load_run_dataset = load_run_dataset
_merged_keyframes = merged_keyframes
_held_out_views = held_out_views
_non_keyframe_views = non_keyframe_views
_keyframe_ate = keyframe_ate
_gt_in_reference = gt_in_reference
_render_config = render_config
_json_safe = json_safe

__all__ = [
    "DEFAULT_MAX_VIEWS", "METRICS_SCHEMA", "RENDER_SAMPLES", "RunFolderError", "View", "evaluate_run", "frame_indices",
    "read_gaussian_ply", "read_server_json", "read_store", "read_tum", "relative_pose_error", "render_agent_submaps",
    "render_merged_map", "run_agent_ids", "view_stride",
]


@dataclass(frozen=True)
class _Run:
    """What every step reads: the run folder, its server.json and config, the dataset, the agents."""

    run_dir: Path
    server: dict
    cfg: CokoConfig
    ds: MultiAgentDataset
    render_cfg: RasterSettings
    reference: int
    merged: list[int]
    ids: list[int]  # every agent the run knows of
    unmerged: list[int]
    notes: list[str]  # filled by the steps, in order


def _open_run(run_dir: Path, dataset_path: Path | None) -> _Run:
    """Check the folder, read server.json and config.yaml, load the dataset as the run saw it."""
    run_dir = Path(run_dir)
    if not run_dir.is_dir():
        raise RunFolderError(f"{run_dir}: no such run folder")
    config_path = run_dir / "config.yaml"
    if not config_path.is_file():
        raise RunFolderError(f"{config_path}: missing (is this a finished run folder?)")
    server = read_server_json(run_dir)
    cfg = load_config(config_path)
    ds = load_run_dataset(cfg, None if dataset_path is None else Path(dataset_path), run_dir)
    merged = [int(a) for a in server["merged_agents"]]
    ids = run_agent_ids(run_dir, server)
    unmerged = sorted({int(a) for a in server.get("unmerged_agents", [])} | (set(ids) - set(merged)))
    notes: list[str] = []
    if ds.gt_world_from_agent is None:
        notes.append("the dataset has no ground-truth transforms between agents: no RPE, no merged ATE")
    return _Run(run_dir, server, cfg, ds, render_config(cfg), int(server["reference_agent"]), merged, ids, unmerged, notes)


def _agent_entry(
    run_dir: Path, agent: int, seq: RGBDDataset | None, messages: list[SubmapMessage], timings: dict, server: dict,
    merged: bool, notes: list[str],
) -> AgentEntry:
    """metrics.agents.<id>: counts from the agent's folder and the server's store (what the server
    received), bytes from bytes.json (or, without it, the stored submaps' sizes), ATE vs GT."""
    folder = run_dir / f"agent_{agent}"
    keyframes = read_json(folder / "keyframes.json", required=False)
    wire = read_json(folder / "bytes.json", required=False)
    kinds = bytes_by_kind(wire)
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
    return AgentEntry(
        frames=int(frames),
        keyframes=len(keyframes) if isinstance(keyframes, list) else sum(len(m.keyframe_ids) for m in messages),
        submaps=len(messages) if messages else len(own),
        gaussians_sent=sum(m.n_gaussians for m in messages) if messages else sum(int(s.get("gaussians", 0)) for s in own),
        bytes_sent=bytes_sent,
        ate_rmse_cm=agent_ate_cm(run_dir, agent, seq, notes),
        bytes_by_kind=kinds,
        fps=timings.get("fps"),
        link=(wire or {}).get("link"),
        merged=merged,
    )


def _evaluate_agents(run: _Run) -> tuple[dict[str, AgentEntry], dict[int, list[SubmapMessage]], dict[int, dict]]:
    """metrics.agents, with every agent's stored submaps and timings.json (for the later steps)."""
    agents: dict[str, AgentEntry] = {}
    messages: dict[int, list[SubmapMessage]] = {}
    timings: dict[int, dict] = {}
    for a in run.ids:
        if a not in run.ds.agents:
            run.notes.append(f"agent {a}: not in the dataset (it has agents {sorted(run.ds.agents)})")
        messages[a] = read_store(run.run_dir, a)
        timings[a] = read_json(run.run_dir / f"agent_{a}" / "timings.json", required=False) or {}
        agents[str(a)] = _agent_entry(run.run_dir, a, run.ds.agents.get(a), messages[a], timings[a], run.server, a in run.merged,
                                      run.notes)
    return agents, messages, timings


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
    run = _open_run(run_dir, dataset_path)
    run_dir, ds, cfg, server = run.run_dir, run.ds, run.cfg, run.server
    agents, messages, timings = _evaluate_agents(run)
    merge, keyframes_merged, gt_keyframes = evaluate_merge(run_dir, server, ds, run.reference, run.merged, run.unmerged, run.notes)
    render, samples, map_raw = evaluate_render(run_dir, ds, keyframes_merged, messages, run.merged, run.reference, run.render_cfg,
                                               max_views, progress, run.notes)
    metrics = RunMetrics(
        run_id=server.get("run_id", run_dir.name),
        dataset=ds.name,
        dataset_kind=ds.kind,
        dataset_path=str(ds.path) if ds.path is not None else None,
        resize=list(cfg.dataset.resize) if cfg.dataset.resize is not None else None,
        mode=str(server.get("mode") or cfg.agent.transmission),
        keyframing=cfg.keyframing.mode == "feature",
        compaction=bool(cfg.compaction.enabled),
        agents=agents,
        bytes={"magic_equivalent": magic_equivalent(run_dir, ds, messages)},  # MAGiC-SLAM's torch.save size of our submaps
        merge=merge,
        render=render,
        notes=run.notes,
    )
    written: list[str] = []
    if plots:
        draft = metrics.to_dict()  # the plots read it and may add notes to draft["notes"]
        written = _write_plots(run_dir, draft, keyframes_merged, gt_keyframes, server, samples,
                               {int(k): a.bytes_by_kind for k, a in agents.items()}, map_raw)
        metrics = replace(metrics, notes=draft["notes"])
    metrics = replace(metrics, timing_s=_timing(server, timings, time.perf_counter() - t0), plots=written)
    out = json_safe(metrics.to_dict())
    (run_dir / "metrics.json").write_text(json.dumps(out, indent=1))
    if report:
        write_report(out, run_dir)
    for note in metrics.notes:
        log.info("evaluation: %s", note)
    return out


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
        rows = read_json(path, required=False)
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
