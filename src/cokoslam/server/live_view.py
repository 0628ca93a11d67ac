"""The server's side of the live view (cokoslam.live): the pipeline's state, in the merged frame,
after every registered submap and once more at the end.

`ServerPipeline` calls the observer (`pipeline.live`, None when the view is off): `submap_added`
at the end of `add_submap`, `finished` with the refined map in `finish`. Between pose-graph solves
the corrections are the latest solve's, carried along each agent's odometry to its newer submaps
(`ServerPipeline.latest_corrections`), so the view never makes the server solve more often.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from cokoslam.config.params import from_section
from cokoslam.config.schema import CokoConfig
from cokoslam.live import LiveRecorder, LiveSettings, ServerSnapshot, ensure_viewer

if TYPE_CHECKING:
    from cokoslam.server.pipeline import NodeId, ServerPipeline

log = logging.getLogger(__name__)

SH_C0 = 0.28209479177387814  # as gaussians/model.py: colour = 0.5 + SH_C0 * f_dc (that module imports torch)
MAP_SAMPLE_SEED = 0  # deterministic: the same map gives the same subset


def map_points(means: np.ndarray, f_dc: np.ndarray, log_scales: np.ndarray, cap: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Positions, colours (uint8) and radii (geometric mean of the scales) of at most `cap` Gaussians."""
    n = len(means)
    if n > cap:
        keep = np.sort(np.random.default_rng(MAP_SAMPLE_SEED).choice(n, cap, replace=False))
        means, f_dc, log_scales = means[keep], f_dc[keep], log_scales[keep]
    colors = np.clip(0.5 + SH_C0 * np.asarray(f_dc, np.float32), 0.0, 1.0)
    radii = np.exp(np.asarray(log_scales, np.float32).mean(axis=1))
    return np.asarray(means, np.float32), (255 * colors).astype(np.uint8), radii.astype(np.float32)


def _moved(points: np.ndarray, T: np.ndarray) -> np.ndarray:
    return points @ T[:3, :3].T.astype(points.dtype) + T[:3, 3].astype(points.dtype)


class ServerLiveView:
    """Turns the pipeline's state into `ServerSnapshot`s for a `LiveRecorder`."""

    def __init__(self, recorder: LiveRecorder, map_points_cap: int, min_opacity: float) -> None:
        self.recorder = recorder
        self.map_points_cap = map_points_cap
        self.logit_min = float(np.log(min_opacity / (1 - min_opacity))) if min_opacity > 0 else -np.inf  # as merge_submaps

    def submap_added(self, pipeline: ServerPipeline) -> None:
        """The coarse merged map (every merged submap moved by its correction, opacity as the merge
        keeps it), trajectories and loops after a submap went through the pipeline."""
        def log_it() -> None:
            corrections = pipeline.latest_corrections()
            parts = []
            for node, C in corrections.items():
                g = pipeline.submaps[node].gaussians
                keep = g["opacity_logits"] >= self.logit_min
                parts.append((_moved(g["means"][keep], C), g["f_dc"][keep], g["log_scales"][keep]))
            means, f_dc, log_scales = (np.concatenate([p[i] for p in parts]) if parts else np.zeros((0, 3), np.float32) for i in range(3))
            self.recorder.log_server(self._snapshot(pipeline, corrections, means, f_dc, log_scales))

        self.recorder.guard("the server's state", log_it)

    def finished(self, pipeline: ServerPipeline, gaussians: dict[str, np.ndarray], corrections: dict[NodeId, np.ndarray]) -> None:
        """The refined merged map (map.ply) with the final solve's trajectories and loops."""
        self.recorder.guard("the final map", lambda: self.recorder.log_server(
            self._snapshot(pipeline, corrections, gaussians["means"], gaussians["f_dc"], gaussians["log_scales"])))

    def _snapshot(self, pipeline: ServerPipeline, corrections: dict[NodeId, np.ndarray], means: np.ndarray, f_dc: np.ndarray,
                  log_scales: np.ndarray) -> ServerSnapshot:
        positions, colors, radii = map_points(means, f_dc, log_scales, self.map_points_cap)
        trajectories = {}
        for agent in sorted({a for a, _ in corrections}):
            _, poses = pipeline.merged_keyframe_poses(agent, corrections)
            trajectories[agent] = np.array([T[:3, 3] for T in poses], np.float32)
        anchors = {n: (C @ pipeline.submaps[n].anchor_pose)[:3, 3] for n, C in corrections.items()}
        accepted, rejected = [], []
        for rec in pipeline.loops:
            if rec.source in anchors and rec.target in anchors:  # both ends in the merged frame
                (accepted if rec.accepted else rejected).append(np.stack([anchors[rec.source], anchors[rec.target]]).astype(np.float32))
        n_accepted = sum(rec.accepted for rec in pipeline.loops)
        agents = sorted({a for a, _ in pipeline.submaps})
        return ServerSnapshot(len(pipeline.order), agents, positions, colors, radii, len(means), trajectories, accepted, rejected, n_accepted,
                              len(pipeline.loops) - n_accepted)

    def close(self) -> None:
        self.recorder.close()


def server_live_view(cfg: CokoConfig, out_dir: Path, recording_id: str) -> ServerLiveView | None:
    """The observer from the live section (None when live.enabled is false): RUN/<live.recording>,
    streamed to the viewer too when live.viewer asks for one (started here if none is up yet)."""
    if not cfg.live.enabled:
        return None
    settings = from_section(LiveSettings, cfg.live)
    url = ensure_viewer(settings)
    recorder = LiveRecorder(out_dir / settings.recording, recording_id, url, settings.thumbnail_width, blueprint=True)
    log.info("live view: recording %s (id %s)%s", recorder.path, recording_id, f", streaming to {url}" if url else "")
    return ServerLiveView(recorder, settings.map_points, cfg.merge.min_opacity)
