"""Run agents over a dataset in this process and write their outputs (the single-agent harness).

Run folder (per agent):  agent_<id>/submaps/submap_<k>.coko  (the encoded wire messages),
agent_<id>/trajectory.tum (estimated camera-to-world of every frame, agent frame, TUM xyzw),
agent_<id>/keyframes.json, agent_<id>/timings.json; plus config.yaml at the top.
"""

from __future__ import annotations

import json
import logging
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TextIO

import numpy as np
from tqdm import tqdm

from cokoslam.agent.agent import Agent, build_agent
from cokoslam.agent.checkpoint import Checkpoint, checkpoint_from_agent, save_checkpoint
from cokoslam.config.params import from_section
from cokoslam.config.schema import CokoConfig
from cokoslam.datasets.base import RGBDDataset
from cokoslam.fileio import write_atomic
from cokoslam.geometry.trajectory_io import write_tum
from cokoslam.live import LiveRecorder, LiveSettings, viewer_is_up, viewer_url
from cokoslam.progress import LineReporter, format_duration, is_terminal, rate_and_eta
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import encode, split_sizes

log = logging.getLogger(__name__)


@dataclass
class AgentRunResult:
    agent_id: int
    frames: int
    keyframes: int
    submaps: int
    gaussians_sent: int
    bytes_sent: int
    seconds: float
    folder: Path


class SubmapWriter:
    """Encodes each finished submap with the real wire encoder (signed with `secret` when given) and
    stores it; counts the bytes. The stored bytes are the ones the agent sends and re-sends."""

    def __init__(self, folder: Path, precision: str, secret: bytes | None = None, gaussian_codec: str = "float") -> None:
        self.folder = folder
        self.precision = precision
        self.secret = secret
        self.gaussian_codec = gaussian_codec
        self.bytes = {"payload": 0, "framing": 0}
        self.gaussians = 0
        self.messages: list[SubmapMessage] = []
        folder.mkdir(parents=True, exist_ok=True)

    def __call__(self, msg: SubmapMessage) -> bytes:
        """Encode and store `msg`; returns its bytes."""
        data = encode(msg, self.precision, self.secret, gaussian_codec=self.gaussian_codec)
        framing, payload = split_sizes(data)
        self.bytes["framing"] += framing
        self.bytes["payload"] += payload
        self.gaussians += msg.n_gaussians
        self.messages.append(msg)
        write_atomic(self.folder / f"submap_{msg.submap_id:04d}.coko", data)
        log.info("agent %d: submap %d, %d Gaussians, %d keyframes, %.2f MB", msg.agent_id, msg.submap_id, msg.n_gaussians, len(msg.keyframe_ids), len(data) / 1e6)
        return data


def write_status(path: Path, status: dict) -> None:
    """A small JSON progress file other processes poll (the launcher's progress bars)."""
    write_atomic(path, json.dumps(status).encode(), durable=False)


def agent_line(st: dict) -> str:
    """One progress line from a status dict (the fields `run_agent` writes to status.json); the
    launcher prints the same line from the agents' status files."""
    frame, frames = st.get("frame", 0), st.get("frames", 0)
    fps, eta = st.get("fps"), st.get("eta_s")
    if st.get("done"):  # after the last submap was finished and sent
        return (f"done, {frame - st.get('first_frame', 0)} frames, {st.get('keyframes', 0)} keyframes, {st.get('submaps', 0)} submaps "
                f"({st.get('submaps_sent', 0)} sent), {'?' if fps is None else f'{fps:.2f}'} frame/s in {format_duration(st.get('seconds'))}")
    pct = f" ({100 * frame // frames}%)" if frames else ""
    return (f"frame {frame}/{frames}{pct}, {st.get('keyframes', 0)} keyframes, {st.get('submaps', 0)} submaps "
            f"({st.get('submaps_sent', 0)} sent), {st.get('gaussians', 0)} G, "
            f"{'?' if fps is None else f'{fps:.2f}'} frame/s, {format_duration(st.get('seconds'))}, ETA {format_duration(eta)}")


def agent_live_recorder(cfg: CokoConfig, folder: Path, run_id: str, agent_id: int) -> LiveRecorder | None:
    """The agent's live view (None when live.enabled is false): its keyframe thumbnails in
    agent_<id>/<live.recording>, recording id = the run id (as the server's), and in the viewer
    when one is already up (an agent never starts one)."""
    if not cfg.live.enabled:
        return None
    settings = from_section(LiveSettings, cfg.live)
    url = None
    if settings.viewer != "none":
        if viewer_is_up(settings.port):
            url = viewer_url(settings.port)
        else:
            log.warning("agent %d: live view: no Rerun viewer at %s; thumbnails go to the file only", agent_id, viewer_url(settings.port))
    return LiveRecorder(folder / settings.recording, run_id, url, settings.thumbnail_width)


def run_agent(
    cfg: CokoConfig,
    seq: RGBDDataset,
    agent_id: int,
    out_dir: Path,
    run_id: str,
    progress: bool = True,
    descriptor=None,
    send: Callable[[bytes], None] | None = None,
    status_path: Path | None = None,
    checkpoint: bool = False,
    resume_from: Checkpoint | None = None,
    progress_stream: TextIO | None = None,
    secret: bytes | None = None,
) -> tuple[AgentRunResult, Agent, SubmapWriter]:
    """Run one agent over its whole sequence and write its folder under `out_dir`.
    Over 80 lines: set-up, the frame loop with its checkpoints and progress, and the folder's files
    are one run's lifetime, read in order.

    Every finished submap is encoded once (signed with `secret` when given), stored in
    agent_<id>/submaps (the agent's own copy) and, when `send` is given, those same bytes are
    handed to it (the network link). `status_path` gets a progress JSON every frame.
    `checkpoint=True` writes agent_<id>/checkpoint.json after every finished submap (after its copy
    is stored and it is handed to `send`); `resume_from` continues from such a checkpoint (the
    frames from its first frame on are processed again, see `cokoslam.agent.checkpoint`).
    `progress` goes to `progress_stream` (default stderr): a bar on a terminal, else a line at most
    every `cokoslam.progress.LINE_INTERVAL_S` seconds (`agent_line`) and a final one.
    """
    folder = out_dir / f"agent_{agent_id}"
    writer = SubmapWriter(folder / "submaps", cfg.transport.precision, secret, cfg.transport.gaussian_codec)

    def emit(msg: SubmapMessage) -> None:
        data = writer(msg)
        if send is not None:
            send(data)

    agent = build_agent(cfg, agent_id, run_id, seq.intrinsics, emit, descriptor=descriptor)
    live = agent_live_recorder(cfg, folder, run_id, agent_id)
    if checkpoint:
        agent.on_submap_finished = lambda a: save_checkpoint(folder, checkpoint_from_agent(a, len(seq)))
    start = 0
    if resume_from is not None:
        start = resume_from.first_frame
        records = list(resume_from.records)
        if resume_from.finished:  # killed after the last submap: nothing left to map
            agent.poses, agent.records, agent.n_submaps = list(resume_from.poses), records, resume_from.next_submap_id
        else:
            agent.resume_at(list(resume_from.poses), records, resume_from.next_submap_id, resume_from.anchor_pose)
        log.info("agent %d: resuming at frame %d of %d with submap %d", agent_id, start, len(seq), resume_from.next_submap_id)
    t0 = time.perf_counter()
    stream = progress_stream if progress_stream is not None else sys.stderr
    lines = LineReporter(stream) if progress and not is_terminal(stream) else None
    key = f"agent {agent_id}"
    bar = tqdm(range(start, len(seq)), desc=key, unit="frame", disable=not progress or lines is not None, dynamic_ncols=True,
               initial=start, total=len(seq), file=stream)
    keyframes = sum(r.decision != "skip" for r in agent.records)
    st: dict = {}
    for i in bar:
        frame = seq[i]
        rec = agent.process(frame)
        keyframes += rec.decision != "skip"
        if live is not None and rec.decision != "skip":
            live.log_keyframe(agent_id, rec.frame_index, frame.rgb)
        bar.set_postfix(submap=rec.submap_id, kf=keyframes, G=len(agent.submap.model))
        seconds = time.perf_counter() - t0
        # The rate over the frames after the first one: the first pays for warm-up (a new submap's
        # full optimisation, first-call costs) and would skew the ETA for a long while.
        if i == start:
            t_first = seconds
        fps, eta = rate_and_eta(i - start, len(seq) - start - 1, seconds - t_first)
        st = {"agent": agent_id, "frame": i + 1, "frames": len(seq), "first_frame": start, "keyframes": keyframes,
              "submap": rec.submap_id, "submaps": agent.n_submaps, "submaps_sent": len(writer.messages),
              "gaussians": len(agent.submap.model), "seconds": round(seconds, 2),
              "fps": None if fps is None else round(fps, 3), "eta_s": None if eta is None else round(eta, 1)}
        if status_path is not None:
            write_status(status_path, st)
        if lines is not None:
            lines.report(key, lambda: agent_line(st))
    agent.finish()
    if live is not None:
        live.close()
    if checkpoint:  # a kill from here on only re-sends what is unacked
        save_checkpoint(folder, checkpoint_from_agent(agent, len(seq)))
    seconds = time.perf_counter() - t0
    fps, _ = rate_and_eta(len(seq) - start, len(seq) - start, seconds)
    st = {**st, "frame": len(seq), "frames": len(seq), "first_frame": start, "keyframes": keyframes, "submaps": agent.n_submaps,
          "submaps_sent": len(writer.messages), "seconds": round(seconds, 2), "fps": None if fps is None else round(fps, 3),
          "eta_s": 0.0, "done": True}
    if status_path is not None:
        write_status(status_path, st)
    if lines is not None:
        lines.report(key, agent_line(st), final=True)

    timestamps = [float(seq.timestamps[i]) if seq.timestamps is not None else float(i) for i in range(len(seq))]
    write_tum(folder / "trajectory.tum", timestamps, agent.poses)
    keyframes = [
        {"frame": r.frame_index, "submap": r.submap_id, "decision": r.decision, "init": r.init_source,
         "distance_to_keyframes": None if np.isnan(r.distance_to_keyframes) else round(r.distance_to_keyframes, 5),
         "distance_to_anchor": None if np.isnan(r.distance_to_anchor) else round(r.distance_to_anchor, 5)}
        for r in agent.records if r.decision != "skip"
    ]
    (folder / "keyframes.json").write_text(json.dumps(keyframes, indent=1))
    timings = {"total_s": round(seconds, 3), "frames": len(seq), "fps": round(len(seq) / seconds, 3), "stages": agent.timer.as_dict()}
    (folder / "timings.json").write_text(json.dumps(timings, indent=1))
    result = AgentRunResult(agent_id, len(seq), len(keyframes), agent.n_submaps, writer.gaussians, writer.bytes["payload"] + writer.bytes["framing"], seconds, folder)
    return result, agent, writer


def load_configured_dataset(cfg: CokoConfig):
    """The dataset the config names (dataset.path must be set; the CLI's --dataset sets it)."""
    from cokoslam.datasets import load_dataset

    if cfg.dataset.path is None:
        raise ValueError("no dataset: pass --dataset PATH or set dataset.path in the config")
    kwargs = cfg.dataset.loader_kwargs()
    return load_dataset(cfg.dataset.kind, cfg.dataset.path, resize=cfg.dataset.resize, stride=cfg.dataset.stride,
                        frame_limit=cfg.dataset.frame_limit, split_agents=cfg.dataset.split_agents,
                        split_overlap=cfg.dataset.split_overlap, **kwargs)
