"""What an agent needs to continue after it was killed (`coko agent --resume`).

Agent folder:

    agent_<i>/checkpoint.json   rewritten atomically at every submap boundary (and once after the
                                last submap): the position of the first frame of the new submap,
                                the poses and frame records before it, that frame's pose (the new
                                submap's anchor) and the next submap id
    agent_<i>/acked.jsonl       one line per acknowledged message {kind, submap, hash}, appended and
                                fsync'd when the ack arrives

On `--resume` the agent re-queues every stored submap (agent_<i>/submaps, written before the
checkpoint) whose (id, hash) is not in acked.jsonl, and continues from the checkpointed frame with
a fresh submap anchored at the checkpointed pose. The work since the last finished submap is
redone: those frames are tracked and mapped again (tracking needs the previous frame and the last
two poses; re-processing the checkpointed frame with its saved pose restores both). The server
deduplicates whatever was sent twice.

A kill between a submap's file being written and the checkpoint that follows it (a few
milliseconds) leaves that submap to be redone; the redone version replaces the agent's copy, and
if the server already stored the first version it keeps that one (the agent logs the conflict).
"""

from __future__ import annotations

import json
import logging
import math
import os
import threading
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from cokoslam.agent.agent import FrameRecord
from cokoslam.fileio import _fsync_dir, write_atomic

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.json"
ACKED = "acked.jsonl"
CHECKPOINT_SCHEMA = 1


class CheckpointError(ValueError):
    """A checkpoint that cannot be used to resume (missing, unreadable, or from another run)."""


@dataclass
class Checkpoint:
    run_id: str
    agent_id: int
    frames: int  # length of the sequence, to refuse a checkpoint of another dataset
    first_frame: int  # position in the sequence where processing continues (== frames when finished)
    next_submap_id: int
    records: list[FrameRecord]  # the frames before first_frame, with their camera-to-world poses
    anchor_pose: np.ndarray | None  # pose of frame first_frame (the next submap's anchor); None when finished

    @property
    def poses(self) -> np.ndarray:  # [first_frame, 4, 4]
        return np.asarray([r.T_wc for r in self.records], dtype=np.float64).reshape(-1, 4, 4)

    @property
    def finished(self) -> bool:
        return self.first_frame >= self.frames


def _num(x: float) -> float | None:
    return None if math.isnan(x) else float(x)


def checkpoint_from_agent(agent, frames: int) -> Checkpoint:
    """The agent's state at a submap boundary: its last pose is the new submap's anchor (not yet
    recorded), or, after `finish()`, every frame is recorded and there is no anchor."""
    first = len(agent.records)
    anchor = agent.poses[first] if len(agent.poses) > first else None
    return Checkpoint(agent.run_id, agent.agent_id, frames, first, agent.n_submaps, list(agent.records),
                      None if anchor is None else np.asarray(anchor))


def save_checkpoint(folder: Path, ckpt: Checkpoint) -> None:
    """Write agent_<i>/checkpoint.json atomically (floats as JSON numbers round-trip exactly)."""
    doc = {
        "schema": CHECKPOINT_SCHEMA, "run_id": ckpt.run_id, "agent_id": ckpt.agent_id, "frames": ckpt.frames,
        "first_frame": ckpt.first_frame, "next_submap_id": ckpt.next_submap_id,
        "anchor_pose": None if ckpt.anchor_pose is None else ckpt.anchor_pose.tolist(),
        "poses": ckpt.poses.tolist(),
        "records": [[r.frame_index, r.decision, r.submap_id, r.init_source, _num(r.distance_to_keyframes), _num(r.distance_to_anchor)]
                    for r in ckpt.records],
    }
    write_atomic(folder / CHECKPOINT, json.dumps(doc, separators=(",", ":")).encode())


def load_checkpoint(folder: Path, run_id: str, agent_id: int, frames: int) -> Checkpoint | None:
    """The agent's checkpoint, None if there is none; CheckpointError if it is unusable."""
    path = folder / CHECKPOINT
    if not path.exists():
        return None
    try:
        doc = json.loads(path.read_text(encoding="utf-8"))
        poses = np.asarray(doc["poses"], dtype=np.float64).reshape(-1, 4, 4)
        if len(poses) != len(doc["records"]):
            raise ValueError(f"{len(poses)} poses for {len(doc['records'])} records")
        ckpt = Checkpoint(
            doc["run_id"], int(doc["agent_id"]), int(doc["frames"]), int(doc["first_frame"]), int(doc["next_submap_id"]),
            [FrameRecord(int(f), T, str(d), int(s), str(i), math.nan if a is None else float(a), math.nan if b is None else float(b))
             for T, (f, d, s, i, a, b) in zip(poses, doc["records"])],
            None if doc["anchor_pose"] is None else np.asarray(doc["anchor_pose"], dtype=np.float64).reshape(4, 4),
        )
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CheckpointError(f"{path}: unreadable checkpoint ({exc})") from None
    if doc.get("schema") != CHECKPOINT_SCHEMA:
        raise CheckpointError(f"{path}: checkpoint schema {doc.get('schema')!r}, expected {CHECKPOINT_SCHEMA}")
    if (ckpt.run_id, ckpt.agent_id, ckpt.frames) != (run_id, agent_id, frames):
        raise CheckpointError(f"{path}: checkpoint of run {ckpt.run_id!r} agent {ckpt.agent_id} ({ckpt.frames} frames), "
                              f"not of run {run_id!r} agent {agent_id} ({frames} frames)")
    if len(ckpt.records) != ckpt.first_frame or (ckpt.anchor_pose is None) != ckpt.finished:
        raise CheckpointError(f"{path}: inconsistent checkpoint ({len(ckpt.records)} records, "
                              f"first frame {ckpt.first_frame} of {ckpt.frames})")
    return ckpt


class AckLog:
    """agent_<i>/acked.jsonl: what the server acknowledged, durable before the agent forgets it.
    Thread-safe (acks arrive on Zenoh threads)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._lock = threading.Lock()

    def record(self, kind: str, submap_id: int, content_hash: str) -> None:
        line = json.dumps({"kind": kind, "submap": submap_id, "hash": content_hash}, separators=(",", ":")) + "\n"
        with self._lock:
            new_file = not self.path.exists()
            with open(self.path, "a", encoding="utf-8") as f:
                f.write(line)
                f.flush()
                os.fsync(f.fileno())
            if new_file:
                _fsync_dir(self.path.parent)

    def acked(self) -> set[tuple[str, int, str]]:
        """(kind, submap id, hash) of every recorded ack; a line cut by a crash is skipped."""
        out: set[tuple[str, int, str]] = set()
        if not self.path.exists():
            return out
        for line in self.path.read_text(encoding="utf-8", errors="replace").splitlines():
            try:
                rec = json.loads(line)
                out.add((str(rec["kind"]), int(rec["submap"]), str(rec["hash"])))
            except (ValueError, KeyError, TypeError):
                log.warning("%s: skipping an unreadable line (cut by a crash?)", self.path)
        return out

    def reset(self) -> None:
        """A fresh (not resumed) run starts with an empty log."""
        self.path.unlink(missing_ok=True)
