"""Versioned message types. Plain numpy payloads: the transport layer does not need torch.

Poses are camera-to-world 4x4 in the sending agent's own frame (its first frame is the origin).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from cokoslam.types import Intrinsics

SCHEMA_VERSION = 1
Kind = Literal["submap", "done", "ack", "poses", "heartbeat"]
Mode = Literal["rd", "cd", "pcd"]

GAUSSIAN_FIELDS = ("means", "quats", "log_scales", "opacity_logits", "f_dc")


@dataclass
class SubmapMessage:
    """A finished submap: Gaussians, keyframes and what the transmission mode adds.

    gaussians: raw parameters {means [N,3], quats [N,4] wxyz, log_scales [N,3], opacity_logits [N], f_dc [N,3]}
    keyframe_ids [K] int64, keyframe_poses [K,4,4] float64, keyframe_features [K,D] float32;
    the anchor (first keyframe) pose is keyframe_poses[0].
    depth_png: `cd` only, the anchor keyframe's depth as a 16-bit PNG (depth_scale units per metre).
    point_cloud [M,6] float32 xyz+rgb in the anchor camera frame: `pcd` only.
    """

    run_id: str
    agent_id: int
    submap_id: int
    mode: Mode
    intrinsics: Intrinsics
    gaussians: dict[str, np.ndarray]
    keyframe_ids: np.ndarray
    keyframe_poses: np.ndarray
    keyframe_features: np.ndarray
    depth_png: bytes | None = None
    depth_scale: float = 1000.0
    point_cloud: np.ndarray | None = None
    kind: Kind = field(default="submap", init=False)

    @property
    def n_gaussians(self) -> int:
        return int(self.gaussians["means"].shape[0])

    @property
    def anchor_pose(self) -> np.ndarray:
        return self.keyframe_poses[0]


@dataclass
class DoneMessage:
    """The agent has sent its last submap (n_submaps in total)."""

    run_id: str
    agent_id: int
    n_submaps: int
    frames: int
    kind: Kind = field(default="done", init=False)


@dataclass
class AckMessage:
    """The server stored submap `submap_id` of `agent_id` whose payload hash was `content_hash`."""

    run_id: str
    agent_id: int
    submap_id: int
    content_hash: str
    kind: Kind = field(default="ack", init=False)


@dataclass
class PoseCorrectionMessage:
    """Corrected anchor poses of an agent's submaps in the merged (first agent's) frame.

    `version` (>= 1) grows with every correction the server issues; the server resends a version
    until the agent's heartbeats report it (`HeartbeatMessage.poses_version`), and an agent applies
    only versions newer than the last one it applied."""

    run_id: str
    agent_id: int
    submap_ids: np.ndarray  # [S] int64
    poses: np.ndarray  # [S,4,4] float64
    merged: bool
    version: int = 1
    kind: Kind = field(default="poses", init=False)


@dataclass
class HeartbeatMessage:
    """The agent is alive; `poses_version` is the newest pose correction it applied (0: none yet),
    which acknowledges that correction to the server."""

    run_id: str
    agent_id: int
    sequence: int
    status: str = "mapping"
    poses_version: int = 0
    kind: Kind = field(default="heartbeat", init=False)


Message = SubmapMessage | DoneMessage | AckMessage | PoseCorrectionMessage | HeartbeatMessage
