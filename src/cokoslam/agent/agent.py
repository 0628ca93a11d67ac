"""The Agent: tracks every frame, selects keyframes, maps submaps, and emits finished submaps.

Per frame: descriptor (cached) -> pose (odometry + photometric refinement against the current
submap; the first frame is the origin) -> keyframe decision -> on a new submap, finalise the old
one and hand its message to `emit` -> map the keyframe. `finish()` finalises the last submap.
Nothing here reads ground truth.

With `overlap_mapping` the mapping jobs (map a keyframe, finalise a submap) run in order on a
thread beside tracking (`MappingThread`), as MonoGS and Photo-SLAM overlap them. Frames after
keyframe k are then tracked against a copy of the submap as it was after keyframe k-1 was mapped
(after keyframe k when there is no earlier one), so tracking waits only when the mapping falls a
whole keyframe behind, and the results do not depend on timing. A new submap's first frames are
tracked against the previous submap's copy, which lies in the same agent frame. Without it
(the default) every keyframe is mapped before the next frame is tracked.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
import torch

from cokoslam.agent.keyframer import Keyframer
from cokoslam.agent.mapper import CompactionParams, Keyframe, Mapper, MapperParams
from cokoslam.agent.mapping_thread import MappingThread
from cokoslam.agent.odometry import RGBDOdometry
from cokoslam.agent.submap import Submap, finalize_submap
from cokoslam.agent.tracker import Tracker, TrackerParams
from cokoslam.config.params import from_section
from cokoslam.config.schema import CokoConfig
from cokoslam.gaussians.model import GaussianModel, LearningRates
from cokoslam.rasterizer import RasterSettings, resolve_device
from cokoslam.rasterizer.pinhole import settings_from
from cokoslam.transport.messages import SubmapMessage
from cokoslam.types import Intrinsics, RGBDFrame

log = logging.getLogger(__name__)


@dataclass
class FrameRecord:
    frame_index: int
    T_wc: np.ndarray
    decision: str
    submap_id: int
    init_source: str
    distance_to_keyframes: float
    distance_to_anchor: float


@dataclass
class AgentState:
    """What a checkpoint records at a submap boundary (the fields `checkpoint_from_agent` reads),
    captured when the boundary is reached: with overlapped mapping the old submap is finished
    later, while the agent has moved on."""

    run_id: str
    agent_id: int
    records: list[FrameRecord]
    poses: list[np.ndarray]
    n_submaps: int


@dataclass
class StageTimer:
    seconds: dict[str, float] = field(default_factory=lambda: defaultdict(float))
    calls: dict[str, int] = field(default_factory=lambda: defaultdict(int))

    def add(self, stage: str, dt: float) -> None:
        self.seconds[stage] += dt
        self.calls[stage] += 1

    def as_dict(self) -> dict[str, dict[str, float]]:
        return {k: {"seconds": round(v, 4), "calls": self.calls[k]} for k, v in self.seconds.items()}


class Agent:
    def __init__(
        self,
        agent_id: int,
        run_id: str,
        intrinsics: Intrinsics,
        tracker: Tracker,
        mapper: Mapper,
        keyframer: Keyframer,
        descriptor: Callable[[np.ndarray, tuple[int, int]], np.ndarray],
        mode: str,
        render_cfg: RasterSettings,
        emit: Callable[[SubmapMessage], None],
        needs_every_descriptor: bool,
        dtype: torch.dtype = torch.float32,
        device: torch.device | str = "cpu",
        overlap_mapping: bool = False,
    ) -> None:
        self.agent_id = agent_id
        self.run_id = run_id
        self.intr = intrinsics
        self.tracker = tracker
        self.mapper = mapper
        self.keyframer = keyframer
        self.descriptor = descriptor
        self.mode = mode
        self.render_cfg = render_cfg
        self.emit = emit
        self.needs_every_descriptor = needs_every_descriptor
        self.dtype = dtype
        self.device = torch.device(device)  # of the submap's Gaussians and the keyframe images (tracker and mapper follow them)
        self.poses: list[np.ndarray] = []
        self.records: list[FrameRecord] = []
        self.submap: Submap | None = None
        self.n_submaps = 0
        self.timer = StageTimer()
        self._prev_frame: RGBDFrame | None = None
        # Checkpoint hooks (`cokoslam.agent.checkpoint`): called after each finished submap is emitted,
        # and the saved anchor pose that `resume_at` makes the next processed frame use.
        self.on_submap_finished: Callable[[Agent | AgentState], None] | None = None
        self._resume_pose: np.ndarray | None = None
        # Overlapped mapping: the thread, the copies of the submap after each mapped keyframe (by
        # frame index) and (ticket, frame index) of the copy the next frames are tracked against.
        self._mapping = MappingThread(f"agent{agent_id}-mapping") if overlap_mapping else None
        self._mapped_copies: dict[int, GaussianModel] = {}
        self._copies_lock = threading.Lock()  # the mapping thread adds copies, the tracking thread drops them
        self._tracking_copy: tuple[int, int] | None = None
        self._last_mapped: tuple[int, int] | None = None

    def _timed(self, stage: str, fn, *args, **kwargs):
        t0 = time.perf_counter()
        out = fn(*args, **kwargs)
        self.timer.add(stage, time.perf_counter() - t0)
        return out

    def process(self, frame: RGBDFrame) -> FrameRecord:
        key = (self.agent_id, frame.index)
        feature = self._timed("descriptor", self.descriptor, frame.rgb, key=key) if self.needs_every_descriptor else None
        init_source = "origin"
        if self._resume_pose is not None:  # the first frame after a restart: its pose was saved
            T_wc, init_source, self._resume_pose = self._resume_pose, "checkpoint", None
        elif self._prev_frame is None:
            T_wc = np.eye(4)
        else:
            res = self._timed("tracking", self.tracker.track, self._model_for_tracking(), self.poses, self._prev_frame, frame)
            T_wc, init_source = res.T_wc, res.init_source
        self.poses.append(T_wc)
        decision = self.keyframer.decide(frame.index, feature)
        if decision.decision != "skip" and feature is None:
            feature = self._timed("descriptor", self.descriptor, frame.rgb, key=key)
        finished: Submap | None = None  # overlapped: the submap to finish once the new one is started
        if decision.decision == "new_submap":
            if self.submap is not None and self._mapping is None:
                self._timed("finalize", self._finalize, self.submap, T_wc, frame.depth)
                if self.on_submap_finished is not None:
                    self.on_submap_finished(self)
            elif self.submap is not None:
                finished = self.submap
                state = AgentState(self.run_id, self.agent_id, list(self.records), list(self.poses), self.n_submaps)
            self.submap = Submap(self.n_submaps, GaussianModel(dtype=self.dtype, device=self.device))
            self.n_submaps += 1
        if decision.decision != "skip":
            kf = Keyframe(
                frame.index,
                torch.as_tensor(frame.rgb, dtype=self.dtype, device=self.device) / 255.0,
                torch.as_tensor(frame.depth, dtype=self.dtype, device=self.device),
                T_wc,
                feature,
            )
            if self._mapping is None:
                self.submap.keyframes.append(kf)
                self._timed("mapping", self.mapper.map, self.submap.model, self.submap.keyframes, decision.decision == "new_submap")
            else:
                self._submit_mapping(self.submap, kf, decision.decision == "new_submap")
        if finished is not None:  # overlapped: the old submap is finished after the new one's first keyframe is mapped
            self._submit_finalize(finished, T_wc, frame.depth, state)
        self.keyframer.accept(frame.index, feature, decision.decision)
        self._prev_frame = frame
        record = FrameRecord(frame.index, T_wc, decision.decision, self.submap.submap_id, init_source, decision.distance_to_keyframes, decision.distance_to_anchor)
        self.records.append(record)
        return record

    def _finalize(self, submap: Submap, next_anchor_pose: np.ndarray | None, next_anchor_depth: np.ndarray | None = None) -> None:
        before = len(submap.model)
        stats = self.mapper.compact_submap(submap.model, submap.keyframes)
        if stats.iterations:
            log.info("agent %d submap %d: compaction kept %d of %d Gaussians (%d steps over %d keyframes)", self.agent_id,
                     submap.submap_id, stats.gaussians, before, stats.iterations, len(submap.keyframes))
        msg = finalize_submap(submap, self.mode, self.run_id, self.agent_id, self.intr, self.render_cfg, next_anchor_pose,
                               next_anchor_depth)
        self.emit(msg)

    # ----- overlapped mapping -----------------------------------------------------------------
    def _model_for_tracking(self) -> GaussianModel:
        """The submap itself, or (overlapped) the copy made after the keyframe before the last one."""
        if self._mapping is None:
            return self.submap.model
        ticket, frame_index = self._tracking_copy
        t0 = time.perf_counter()
        self._mapping.wait(ticket)
        self.timer.add("waiting_for_mapping", time.perf_counter() - t0)
        with self._copies_lock:
            return self._mapped_copies[frame_index]

    def _submit_mapping(self, submap: Submap, kf: Keyframe, new_submap: bool) -> None:
        def job() -> None:
            submap.keyframes.append(kf)
            self._timed("mapping", self.mapper.map, submap.model, submap.keyframes, new_submap)
            copy = GaussianModel.from_raw(submap.model.params)  # cloned
            with self._copies_lock:
                self._mapped_copies[kf.frame_index] = copy

        ticket = self._mapping.submit(job)
        self._tracking_copy = self._last_mapped if self._last_mapped is not None else (ticket, kf.frame_index)
        self._last_mapped = (ticket, kf.frame_index)
        with self._copies_lock:  # drop the copies no frame will be tracked against
            for index in [i for i in self._mapped_copies if i < self._tracking_copy[1]]:
                del self._mapped_copies[index]

    def _submit_finalize(self, submap: Submap, next_anchor_pose: np.ndarray | None, next_anchor_depth: np.ndarray | None,
                         state: AgentState | None) -> None:
        def job() -> None:
            self._timed("finalize", self._finalize, submap, next_anchor_pose, next_anchor_depth)
            if state is not None and self.on_submap_finished is not None:
                self.on_submap_finished(state)

        self._mapping.submit(job)

    def resume_at(self, poses: list[np.ndarray], records: list[FrameRecord], next_submap_id: int, anchor_pose: np.ndarray) -> None:
        """Continue a killed run from a checkpoint: the frames before the checkpointed one are
        restored as they were, and the next `process` call (that frame) starts submap
        `next_submap_id` at `anchor_pose` (a fresh keyframer starts a new submap on its first frame)."""
        if self.records or self.submap is not None:
            raise RuntimeError("resume_at needs a freshly built agent")
        self.poses = [np.asarray(T, dtype=np.float64) for T in poses]
        self.records = list(records)
        self.n_submaps = next_submap_id
        self._resume_pose = np.asarray(anchor_pose, dtype=np.float64)

    def finish(self) -> None:
        """Finalise and emit the last submap (overlapped: after every queued job, then the thread stops)."""
        if self._mapping is not None:
            if self.submap is not None:  # an overlapped submap always has its first keyframe queued
                self._submit_finalize(self.submap, None, None, None)
            self._mapping.close()
            self._mapped_copies.clear()
        elif self.submap is not None and self.submap.keyframes:
            self._timed("finalize", self._finalize, self.submap, None)


def tracker_params(cfg: CokoConfig) -> TrackerParams:
    return from_section(TrackerParams, cfg.tracking)


def mapper_params(cfg: CokoConfig) -> MapperParams:
    m = cfg.mapping
    lr = LearningRates(means=m.lr_means, quats=m.lr_quats, log_scales=m.lr_scales, opacity_logits=m.lr_opacities, f_dc=m.lr_colors)
    return from_section(MapperParams, m, lr=lr)


def compaction_params(cfg: CokoConfig) -> CompactionParams | None:
    """None when compaction.enabled is false."""
    return from_section(CompactionParams, cfg.compaction) if cfg.compaction.enabled else None


def render_config(cfg: CokoConfig) -> RasterSettings:
    return settings_from(cfg.raster)


def build_agent(cfg: CokoConfig, agent_id: int, run_id: str, intrinsics: Intrinsics, emit: Callable[[SubmapMessage], None], descriptor=None) -> Agent:
    """The factory: the only place that reads the config for an agent."""
    from cokoslam.features.descriptors import CALIBRATED_THRESHOLDS, build_descriptor  # heavy: lazy

    rcfg = render_config(cfg)
    device = resolve_device(cfg.agent.device, rcfg.backend, key="agent.device")
    if device.type == "cuda" and rcfg.backend == "gsplat":
        # The same renderer for CUDA tensors (resolve_device checked gsplat imports), and the
        # Gauss-Newton tracking pass, which runs on CPU copies, can render them natively.
        rcfg = dataclasses.replace(rcfg, backend="auto")
    log.info("agent %d: tracking and mapping on %s", agent_id, device)
    t = cfg.tracking
    odometry = None
    if t.odometry == "open3d":
        odometry = RGBDOdometry(intrinsics.K, t.odometry_method, tuple(t.odometry_iterations), t.odometry_depth_max, t.odometry_max_translation,
                                min_step=t.odometry_min_step)
    second_odometry = None
    if t.odometry == "open3d" and t.second_odometry_method != "none":
        second_odometry = RGBDOdometry(intrinsics.K, t.second_odometry_method, tuple(t.odometry_iterations), t.odometry_depth_max, t.odometry_max_translation,
                                       min_step=t.odometry_min_step)
    tracker = Tracker(tracker_params(cfg), intrinsics, odometry, rcfg, second_odometry)
    mapper = Mapper(mapper_params(cfg), intrinsics, rcfg, compaction_params(cfg), seed=cfg.seed + 1000 * agent_id)
    k = cfg.keyframing
    alpha, beta = CALIBRATED_THRESHOLDS[k.descriptor]
    alpha = alpha if k.threshold is None else k.threshold
    beta = beta if k.new_submap_threshold is None else k.new_submap_threshold
    keyframer = Keyframer(k.mode, alpha, beta, k.min_keyframes_per_submap, k.max_keyframes_per_submap, k.every_n, k.new_submap_every)
    if descriptor is None:
        descriptor = build_descriptor(k.descriptor, precision=k.descriptor_precision)
    return Agent(agent_id, run_id, intrinsics, tracker, mapper, keyframer, descriptor, cfg.agent.transmission, rcfg, emit,
                 needs_every_descriptor=(k.mode == "feature"), device=device, overlap_mapping=cfg.agent.overlap_mapping)
