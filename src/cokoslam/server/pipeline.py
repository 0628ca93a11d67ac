"""The server's incremental pipeline (DESIGN §2, §5): loops, registration, pose graph, merge, outputs.

Every submap that arrives (`add_submap`, a decoded SubmapMessage) is stored in memory, becomes a
pose-graph node, and is compared with every stored submap by keyframe descriptors; each proposed
pair is registered from the two submaps' clouds with no initial pose, accepted loops become loop
edges, and the pose graph is re-solved when a loop was accepted. `finish` solves once more, merges
the connected agents' submaps, refines the merged map briefly and writes the run's server outputs.

Frames and directions (the conventions every piece here relies on):
- Agent frame: an agent's own world, its first camera at the origin. A submap's Gaussians and its
  keyframe poses T_agent_keyframe (camera-to-agent-world) are in it; its anchor A = T_agent_anchor
  is the pose of its first keyframe.
- Merged frame: the reference agent's frame, the reference agent being the smallest agent id.
  Node pose M = T_merged_anchor (PoseGraph); the reference agent's first node is fixed at its own A.
- Loop edge (source S = the newly arrived submap, target T = the stored one it was matched with):
  `register(cloud_S, cloud_T)` returns T_target_source with p_anchorT = T_target_source p_anchorS
  (clouds are in their anchor camera frames, server/clouds.py), so the edge says
  M_S = M_T @ T_target_source, exactly what `LoopEdge(S, T, T_target_source, info)` means.
- Correction of submap s: C_s = M_s @ inv(A_s), agent-frame -> merged-frame. Merged keyframe pose:
  C_s @ T_agent_keyframe. agent_to_merged[a] = C of agent a's first submap (whose anchor is the
  agent's origin), i.e. the estimated T_merged_agentframe.
Unmerged agents (no chain of accepted loops to the reference agent) get no pose: their submaps are
left out of the map and their correction messages carry no poses (merged = False).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np

from cokoslam.config.params import from_section, schema_default, schema_defaults
from cokoslam.config.schema import MergeConfig, PoseGraphConfig, RegistrationConfig, ServerConfig
from cokoslam.gaussians.ply import write_ply
from cokoslam.geometry.trajectory_io import write_tum
from cokoslam.rasterizer import RasterSettings, resolve_device
from cokoslam.server.clouds import log_point_spacing, submap_colored_cloud, voxel_downsample
from cokoslam.server.keypoints import KeypointView, match_keypoints, submap_keypoints
from cokoslam.server.live_view import ServerLiveView
from cokoslam.server.loop_detection import SubmapDescriptors, detect_loops
from cokoslam.server.merge import merge_submaps
from cokoslam.server.pose_graph import LoopEdge, PoseGraph, PoseGraphResult
from cokoslam.server.refine import RefineParams, carve_free_space, refine, refine_targets
from cokoslam.server.registration import RegistrationCloudCache, RegistrationParams, register, register_from_guess
from cokoslam.transport.messages import PoseCorrectionMessage, SubmapMessage

log = logging.getLogger(__name__)

NodeId = tuple[int, int]  # (agent, submap)
SERVER_JSON_SCHEMA = 1
TIMING_KEYS = ("loop_detection", "registration", "pose_graph", "merge", "refine", "total")


@dataclass(frozen=True)
@schema_defaults(ServerConfig)
class LoopParams:
    """The server.* keys of loop detection (defaults: config/schema.py ServerConfig)."""

    loop_rule: Literal["percentile", "nearest"]
    loop_percentile: float
    loop_nearest_min_cos: float
    skip_adjacent: bool
    max_candidates_per_submap: int
    loop_rank: str


@dataclass(frozen=True)
@schema_defaults(PoseGraphConfig)
class PoseGraphParams:
    """The pose_graph.* keys (defaults: config/schema.py PoseGraphConfig), PoseGraph's arguments by name."""

    robust_kernel: str
    kernel_scale: float
    odometry_sigma_rot: float  # radians
    odometry_sigma_trans: float  # metres
    max_iterations: int
    loop_sigma_rot: float  # a floor on each loop's ICP covariance (server/pose_graph.py loop_information)
    loop_sigma_trans: float


@dataclass(frozen=True)
@schema_defaults(RegistrationConfig, MergeConfig)
class ServerParams:
    """Everything the pipeline needs: the parts above, and registration.* / merge.* keys of the same
    names (defaults: config/schema.py); `registration_method` is registration.method,
    `merge_min_opacity` merge.min_opacity and `carve_margin_m` merge.carve_margin."""

    loop: LoopParams
    registration: RegistrationParams  # already scaled by the scene scale
    pose_graph: PoseGraphParams
    refine: RefineParams
    merge_min_opacity: float
    rd_min_alpha: float
    rd_views: int  # rd: keyframe renders fused into a submap's cloud (1 = the anchor view only, the paper)
    rd_normalize_depth: bool  # rd: divide rendered depth by alpha (see server/clouds.py for why not by default)
    color_check: bool  # colour check in registration where clouds have colours (rd, pcd)
    carve_relative_margin: float
    carve_dedupe: bool
    registration_method: str = schema_default(RegistrationConfig, "method")  # "global" | "icp_from_odometry" (the magic baseline)
    carve_margin_m: float = schema_default(MergeConfig, "carve_margin")  # merge: free-space carving margin (0 = off)
    cd_companions: bool = True  # merge: a cd submap's targets rendered with its agent's next submap (refine.refine_targets)
    cd_companion_rule: str = "whole"  # whole | surface | mask (refine.refine_targets)
    cd_companion_relative_pose: bool = True


def server_params(cfg, refine_iterations: int | None = None, rd_views: int | None = None) -> ServerParams:
    """The factory: the only place that reads the config sections of the server.

    `refine_iterations` / `rd_views` override merge.refine_iterations / registration.rd_views
    (tests and benchmarks use small values)."""
    r, m = cfg.registration, cfg.merge
    reg = from_section(RegistrationParams, r, seed=cfg.seed).scaled(r.scene_scale)
    iterations = m.refine_iterations if refine_iterations is None else refine_iterations
    ref = RefineParams(iterations=iterations, lr_means=m.refine_lr_means, lr_colors=m.refine_lr_colors, prune_opacity=m.prune_opacity,
                       lr_opacity=m.refine_lr_opacities, lr_scales=m.refine_lr_scales, min_passes=m.refine_min_passes,
                       coarse_fraction=m.refine_coarse_fraction, seed=cfg.seed,
                       device=resolve_device(m.device, cfg.raster.backend, key="merge.device"))
    params = ServerParams(from_section(LoopParams, cfg.server), reg, from_section(PoseGraphParams, cfg.pose_graph), ref, m.min_opacity,
                          r.rd_min_alpha, r.rd_views if rd_views is None else rd_views, r.rd_normalize_depth, r.color_check,
                          m.carve_relative_margin, m.carve_dedupe, registration_method=r.method, carve_margin_m=m.carve_margin)
    return params


def cd_companions(msgs: list[SubmapMessage]) -> dict[NodeId, list[NodeId]]:
    """{cd submap: [the next submap of its agent]}, which holds what the first dropped (rasterizer/visibility.py)."""
    nodes = {(m.agent_id, m.submap_id) for m in msgs}
    return {(m.agent_id, m.submap_id): [(m.agent_id, m.submap_id + 1)] for m in msgs
            if m.mode == "cd" and (m.agent_id, m.submap_id + 1) in nodes}


@dataclass
class LoopRecord:
    """One proposed loop and what became of it (a row of server.json's "loops")."""

    source: NodeId
    target: NodeId
    score: float
    accepted: bool
    reason: str
    fitness: float | None = None
    inlier_rmse: float | None = None
    robust_weight: float | None = None  # from the latest pose-graph solve (accepted loops only)
    seconds: float = 0.0
    color_agreement: float | None = None
    T_target_source: np.ndarray | None = field(default=None, repr=False)  # p_anchorT = T p_anchorS (also kept when rejected, for diagnosis)
    coarse: str | None = None  # "keypoints" or "fpfh": where registration's coarse pose came from
    keypoint_inliers: int | None = None
    relative_fitness: float | None = None  # keypoint poses: ICP fitness / the overlap the pose implies
    information: np.ndarray | None = field(default=None, repr=False)  # [6, 6] registration's, as the LoopEdge gets it (accepted only)

    def to_json(self) -> dict:
        def num(x: float | None) -> float | None:
            return None if x is None or not np.isfinite(x) else round(float(x), 6)

        return {
            "source": list(self.source), "target": list(self.target), "score": round(float(self.score), 6),
            "accepted": self.accepted, "reason": self.reason, "fitness": num(self.fitness), "inlier_rmse": num(self.inlier_rmse),
            "robust_weight": num(self.robust_weight), "seconds": round(self.seconds, 4), "color_agreement": num(self.color_agreement),
            "T_target_source": None if self.T_target_source is None else _mat(self.T_target_source),
            "coarse": self.coarse, "keypoint_inliers": self.keypoint_inliers, "relative_fitness": num(self.relative_fitness),
            "information": None if self.information is None else _mat(self.information),
        }


def _mat(T: np.ndarray) -> list[list[float]]:
    return [[float(x) for x in row] for row in np.asarray(T)]


def _unit_rows(a: np.ndarray) -> np.ndarray:
    a = np.asarray(a, np.float64)
    return a / np.maximum(np.linalg.norm(a, axis=1, keepdims=True), 1e-12)


class ServerPipeline:
    """The server's state and work, fed with decoded submaps; thread-safe (one lock)."""

    def __init__(self, cfg_or_params, out_dir: Path, render_cfg: RasterSettings | None = None, progress: bool = True) -> None:
        """`cfg_or_params`: a CokoConfig (read once, by `server_params`) or ready ServerParams."""
        if isinstance(cfg_or_params, ServerParams):
            params = cfg_or_params
        else:
            params = server_params(cfg_or_params)
            if render_cfg is None:
                from cokoslam.rasterizer.pinhole import settings_from

                render_cfg = settings_from(cfg_or_params.raster)
        self.p = params
        self.out_dir = Path(out_dir)
        self.render_cfg = RasterSettings() if render_cfg is None else render_cfg
        self.progress = progress
        self.graph = PoseGraph(**asdict(params.pose_graph))  # the pose_graph.* keys are its arguments, by name
        self.submaps: dict[NodeId, SubmapMessage] = {}
        self.order: list[NodeId] = []  # arrival order
        self.descriptors: dict[NodeId, SubmapDescriptors] = {}
        self.clouds: dict[NodeId, tuple[np.ndarray, np.ndarray | None]] = {}  # points, colours
        self.registration_clouds = RegistrationCloudCache()  # clouds() with their thinned levels, for loops to come
        self.keypoints: dict[NodeId, list[KeypointView]] = {}
        self.loops: list[LoopRecord] = []
        self.timing = {k: 0.0 for k in TIMING_KEYS}
        self.run_id: str | None = None
        self.mode: str | None = None
        self._result: PoseGraphResult | None = None
        self._dirty = True
        self._lock = threading.RLock()
        self.live: ServerLiveView | None = None  # the live view's observer (server/live_view.py), None when it is off

    @classmethod
    def from_config(cls, cfg, out_dir: Path, render_cfg: RasterSettings | None = None, progress: bool = True, **overrides) -> "ServerPipeline":
        """Build from a CokoConfig; `overrides` go to `server_params` (refine_iterations, rd_views)."""
        if render_cfg is None:
            from cokoslam.rasterizer.pinhole import settings_from

            render_cfg = settings_from(cfg.raster)
        return cls(server_params(cfg, **overrides), out_dir, render_cfg, progress)

    # ----- incremental part ---------------------------------------------------------------------
    @property
    def reference_agent(self) -> int | None:
        return min((a for a, _ in self.submaps), default=None)

    def cloud(self, node: NodeId) -> tuple[np.ndarray, np.ndarray | None]:
        """The registration cloud (points, colours or None) of a stored submap in its anchor camera
        frame, computed once and kept at the finest ICP resolution (a quarter of the coarse voxel)."""
        if node not in self.clouds:
            msg = self.submaps[node]
            pts, cols = submap_colored_cloud(msg, self.render_cfg, self.p.rd_min_alpha, self.p.rd_views, self.p.rd_normalize_depth)
            if not self.clouds and len(pts):
                log_point_spacing(pts, msg.intrinsics.fx, self.p.registration.voxel_size)
            self.clouds[node] = voxel_downsample(pts, cols if self.p.color_check else None, self.p.registration.voxel_size / 4)
        return self.clouds[node]

    def keypoint_matches(self, source: NodeId, target: NodeId) -> tuple[np.ndarray, np.ndarray]:
        """Matched 3D keypoints of two stored submaps' rendered keyframes (server/keypoints.py), each
        submap's keypoints computed once, from the same up to rd_views keyframes as an rd cloud."""
        for node in (source, target):
            if node not in self.keypoints:
                self.keypoints[node] = submap_keypoints(self.submaps[node], self.render_cfg, self.p.rd_min_alpha, self.p.rd_views)
        return match_keypoints(self.keypoints[source], self.keypoints[target], self.p.registration.keypoint_ratio)

    def add_submap(self, msg: SubmapMessage) -> list[LoopRecord]:
        """Store a submap, find and register its loop candidates, re-solve if a loop was accepted.

        Returns the records of the loops proposed for this submap (accepted or not)."""
        with self._lock:
            node = (msg.agent_id, msg.submap_id)
            if node in self.submaps:
                log.warning("submap %s received again: ignored (the store deduplicates by content)", node)
                return []
            if self.run_id is None:
                self.run_id, self.mode = msg.run_id, msg.mode
            elif msg.run_id != self.run_id or msg.mode != self.mode:
                log.warning("submap %s: run %r mode %s differs from the first submap's run %r mode %s", node, msg.run_id, msg.mode,
                            self.run_id, self.mode)
            stored = [self.descriptors[n] for n in self.order]
            self.submaps[node] = msg
            self.order.append(node)
            self.descriptors[node] = SubmapDescriptors(msg.agent_id, msg.submap_id, _unit_rows(msg.keyframe_features))
            self.graph.add_submap(msg.agent_id, msg.submap_id, msg.anchor_pose)
            self._dirty = True

            t0 = time.perf_counter()
            lp = self.p.loop
            cands = detect_loops(self.descriptors[node], stored, lp.loop_rule, lp.loop_percentile, lp.loop_nearest_min_cos, lp.skip_adjacent,
                                 lp.max_candidates_per_submap, lp.loop_rank)
            self.timing["loop_detection"] += time.perf_counter() - t0
            log.info("submap %s: %d Gaussians, %d keyframes, %d loop candidates %s", node, msg.n_gaussians, len(msg.keyframe_ids),
                     len(cands), [c.target for c in cands])

            records = []
            for c in cands:
                records.append(self._register(c.source, c.target, c.score))
            self.loops.extend(records)
            if any(r.accepted for r in records):
                self.solve()
            if self.live is not None:
                self.live.submap_added(self)
            return records

    def _register(self, source: NodeId, target: NodeId, score: float) -> LoopRecord:
        t0 = time.perf_counter()
        log.info("loop proposed %s -> %s (score %.4f)", source, target, score)
        try:
            cs, ct = (self.registration_clouds.get(n, lambda n=n: self.cloud(n)) for n in (source, target))
        except ValueError as exc:
            seconds = time.perf_counter() - t0
            self.timing["registration"] += seconds
            log.warning("loop %s -> %s rejected: no cloud (%s)", source, target, exc)
            return LoopRecord(source, target, score, False, f"no cloud: {exc}", seconds=seconds)
        if self.p.registration_method == "icp_from_odometry":
            # The guess assumes both anchors are in one frame: true within an agent (its odometry), arbitrary between agents.
            guess = np.linalg.inv(self.submaps[target].anchor_pose) @ self.submaps[source].anchor_pose
            res = register_from_guess(cs, ct, guess, self.p.registration)
        else:
            matches = self.keypoint_matches(source, target) if self.p.registration.keypoints else None
            res = register(cs, ct, self.p.registration, keypoint_matches=matches)
        seconds = time.perf_counter() - t0
        self.timing["registration"] += seconds
        rec = LoopRecord(source, target, score, res.accepted, res.reason, res.fitness, res.inlier_rmse, None, seconds, res.color_agreement,
                         res.T_target_source, res.coarse, res.keypoint_inliers, res.relative_fitness, res.information if res.accepted else None)
        colour = "n/a" if res.color_agreement is None else f"{res.color_agreement:.2f}"
        if res.accepted:
            self.graph.add_loop(LoopEdge(source, target, res.T_target_source, res.information))
            self._dirty = True
            log.info("loop %s -> %s accepted: fitness %.3f, RMSE %.4f, %d correspondences, colour agreement %s, %.1f s", source, target,
                     res.fitness, res.inlier_rmse, res.n_correspondences, colour, seconds)
        else:
            log.info("loop %s -> %s rejected: %s (fitness %.3f, RANSAC fitness %.3f, colour agreement %s, %.1f s)", source, target,
                     res.reason, res.fitness, res.ransac_fitness, colour, seconds)
        return rec

    def solve(self) -> PoseGraphResult:
        """Solve the pose graph (cached until a submap or loop is added)."""
        with self._lock:
            if self._result is not None and not self._dirty:
                return self._result
            t0 = time.perf_counter()
            res = self.graph.solve(self.reference_agent)
            self.timing["pose_graph"] += time.perf_counter() - t0
            for rec in self.loops:
                if rec.accepted:
                    rec.robust_weight = res.loop_weights.get((rec.source, rec.target))
            self._result, self._dirty = res, False
            low = [(r.source, r.target, round(r.robust_weight, 3)) for r in self.loops if r.accepted and r.robust_weight is not None
                   and r.robust_weight < 0.5]
            log.info("pose graph: %d nodes, %d loops used, merged agents %s, unmerged %s%s", len(res.poses), res.loops_used,
                     res.merged_agents, res.unmerged_agents, f", down-weighted loops {low}" if low else "")
            return res

    def latest_corrections(self) -> dict[NodeId, np.ndarray]:
        """C of every submap the latest solve put in the merged frame, without solving again (the live
        view): a submap that arrived since takes the correction of its agent's previous submap (its
        odometry); before any solve the reference agent's submaps are in the merged frame as they are."""
        from cokoslam.server.merge import submap_correction

        with self._lock:
            solved = {} if self._result is None else self._result.poses
            out: dict[NodeId, np.ndarray] = {}
            latest: dict[int, np.ndarray] = {}  # agent -> the correction of its latest submap so far
            if self._result is None and self.reference_agent is not None:
                latest[self.reference_agent] = np.eye(4)
            for node in sorted(self.submaps):
                if node in solved:
                    latest[node[0]] = submap_correction(solved[node], self.submaps[node].anchor_pose)
                if node[0] in latest:
                    out[node] = latest[node[0]]
            return out

    def corrections(self) -> dict[NodeId, np.ndarray]:
        """C = T_merged_anchor @ inv(T_agent_anchor) of every merged submap."""
        from cokoslam.server.merge import submap_correction

        res = self.solve()
        return {n: submap_correction(M, self.submaps[n].anchor_pose) for n, M in res.poses.items()}

    def pose_corrections(self, agent_id: int) -> PoseCorrectionMessage:
        """Corrected anchor poses of `agent_id`'s submaps in the merged frame (none when unmerged)."""
        with self._lock:
            res = self.solve()
            merged = agent_id in res.merged_agents
            subs = sorted(s for a, s in self.submaps if a == agent_id) if merged else []  # unmerged: no poses
            poses = np.stack([res.poses[(agent_id, s)] for s in subs]).astype(np.float64) if subs else np.zeros((0, 4, 4), np.float64)
            return PoseCorrectionMessage(self.run_id or "", agent_id, np.array(subs, dtype=np.int64), poses, merged)

    # ----- final part ---------------------------------------------------------------------------
    def finish(self) -> dict:
        """Final solve, merge, refine, write map_coarse.ply, map.ply, trajectories/, server.json."""
        with self._lock:
            self.out_dir.mkdir(parents=True, exist_ok=True)
            res = self.solve()
            msgs, p = [self.submaps[n] for n in sorted(self.submaps)], self.p
            merged = merge_submaps(msgs, res.poses, p.merge_min_opacity, progress=self.progress)
            self.timing["merge"] = merged.seconds
            g = merged.gaussians

            t0 = time.perf_counter()
            views = refine_targets(msgs, merged.corrections, self.render_cfg, p.refine.target_min_alpha, progress=self.progress,
                                   device=p.refine.device, companions=cd_companions(msgs) if p.cd_companions else None,
                                   companion_rule=p.cd_companion_rule, companion_relative_pose=p.cd_companion_relative_pose)
            carved = 0
            if p.carve_margin_m > 0:
                keep = carve_free_space(g, merged.source, merged.included, views, p.carve_margin_m, p.carve_relative_margin, p.carve_dedupe)
                carved = int((~keep).sum())
                g = {k: v[keep] for k, v in g.items()}
                log.info("merge: carved %d Gaussians floating in space other submaps saw as empty", carved)
            write_ply(self.out_dir / "map_coarse.ply", g["means"], g["quats"], g["log_scales"], g["opacity_logits"], g["f_dc"])
            refined = refine(g, views, self.p.refine, self.render_cfg, progress=self.progress)
            self.timing["refine"] = time.perf_counter() - t0
            r = refined.gaussians
            write_ply(self.out_dir / "map.ply", r["means"], r["quats"], r["log_scales"], r["opacity_logits"], r["f_dc"])
            if self.live is not None:
                self.live.finished(self, r, merged.corrections)

            traj_dir = self.out_dir / "trajectories"
            traj_dir.mkdir(exist_ok=True)
            for agent in res.merged_agents:
                frames, poses = self.merged_keyframe_poses(agent, merged.corrections)
                write_tum(traj_dir / f"agent_{agent}.tum", [float(f) for f in frames], poses)

            self.timing["total"] = sum(self.timing[k] for k in TIMING_KEYS if k != "total")
            summary = self._summary(res, merged.corrections, sum(m.n_gaussians for m in msgs), len(merged.source), len(r["means"]))
            summary["refine"] = {"iterations": refined.iterations, "views": len(views), "pruned": refined.pruned,
                                 "target_psnr_before": refined.psnr_before, "target_psnr_after": refined.psnr_after}
            (self.out_dir / "server.json").write_text(json.dumps(summary, indent=1))
            log.info("server finished: merged %s, unmerged %s, %d -> %d Gaussians, %.1f s", res.merged_agents, res.unmerged_agents,
                     len(merged.source), len(r["means"]), self.timing["total"])
            return summary

    def merged_keyframe_poses(self, agent: int, corrections: dict[NodeId, np.ndarray]) -> tuple[list[int], list[np.ndarray]]:
        """Frame indices and merged-frame poses C_s @ T_agent_keyframe of an agent's keyframes, by frame."""
        rows = []
        for (a, s), msg in self.submaps.items():
            if a != agent or (a, s) not in corrections:
                continue
            C = corrections[(a, s)]
            rows += [(int(f), C @ T) for f, T in zip(msg.keyframe_ids.tolist(), msg.keyframe_poses)]
        rows.sort(key=lambda r: r[0])
        return [f for f, _ in rows], [T for _, T in rows]

    def _summary(self, res: PoseGraphResult, corrections: dict[NodeId, np.ndarray], received: int, coarse: int, refined: int) -> dict:
        agent_to_merged = {}
        for agent in res.merged_agents:
            first = min(s for a, s in self.submaps if a == agent)
            agent_to_merged[str(agent)] = _mat(corrections[(agent, first)])
        submaps = []
        for node in sorted(self.submaps):
            msg = self.submaps[node]
            submaps.append({"agent": node[0], "submap": node[1], "gaussians": msg.n_gaussians, "keyframe_ids": msg.keyframe_ids.tolist(),
                            "anchor_pose_agent": _mat(msg.anchor_pose),
                            "anchor_pose_merged": _mat(res.poses[node]) if node in res.poses else None})
        return {
            "schema": SERVER_JSON_SCHEMA,
            "run_id": self.run_id or "",
            "mode": self.mode,
            "reference_agent": self.reference_agent,
            "merged_agents": list(res.merged_agents),
            "unmerged_agents": list(res.unmerged_agents),
            "loops": [r.to_json() for r in self.loops],
            "loops_proposed": len(self.loops),
            "loops_accepted": sum(r.accepted for r in self.loops),
            "agent_to_merged": agent_to_merged,
            "submaps": submaps,
            "gaussians": {"received": received, "coarse": coarse, "refined": refined},
            "timing_s": {k: round(self.timing[k], 4) for k in TIMING_KEYS},
        }
