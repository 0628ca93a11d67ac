"""Ground-truth camera poses of a bag: a PoseStamped or Odometry topic, or a TF chain down to a
frame, interpolated at the frames' stamps."""

from __future__ import annotations

import numpy as np

from cokoslam.errors import DatasetError

from .._poses import interpolate_poses
from .inventory import Inventory


def _tf_chain(inv: Inventory, child: str, parent: str | None) -> list[tuple[str, str]]:
    """Edges (parent, child) from `parent` (default: the root of the tree) down to `child`."""
    edges = set(inv.tf) | set(inv.tf_static)
    parent_of = {c: p for p, c in edges}
    if child not in parent_of:
        frames = sorted({f for e in edges for f in e})
        raise DatasetError(f"{inv.bag.path}: TF frame {child!r} not found (frames: {', '.join(frames) or 'none: no /tf'})")
    chain, frame = [], child
    while frame in parent_of and frame != parent:
        chain.append((parent_of[frame], frame))
        frame = parent_of[frame]
        if len(chain) > len(edges):
            raise DatasetError(f"{inv.bag.path}: TF tree has a cycle through {child!r}")
    if parent is not None and frame != parent:
        raise DatasetError(f"{inv.bag.path}: TF frame {child!r} is not below {parent!r} (its root is {frame!r})")
    return chain[::-1]


def ground_truth(inv: Inventory, topic: str | None, frame: str | None, parent: str | None, query_ns: np.ndarray,
                 max_dt: float) -> tuple[np.ndarray, np.ndarray, str]:
    """Camera-to-world poses at `query_ns` [F] -> (poses [F, 4, 4], covered [F] bool, description)."""
    query = query_ns * 1e-9
    if frame is not None:
        tf_topic = topic or "/tf"
        if tf_topic not in inv.streams and not inv.tf_static:
            raise DatasetError(f"{inv.bag.path}: gt_frame {frame!r} given but no TF topic {tf_topic} in the bag")
        chain = _tf_chain(inv, frame.lstrip("/"), None if parent is None else parent.lstrip("/"))
        out = np.tile(np.eye(4), (len(query), 1, 1))
        covered = np.ones(len(query), dtype=bool)
        for edge in chain:
            if edge in inv.tf:
                samples = sorted(inv.tf[edge], key=lambda s: s[0])
                stamps = np.array([s[0] for s in samples], dtype=np.float64) * 1e-9
                poses, ok = interpolate_poses(stamps, np.stack([s[1] for s in samples]), query, max_dt)
                out, covered = out @ poses, covered & ok
            else:
                out = out @ inv.tf_static[edge]
        return out, covered, f"TF {chain[0][0]} -> {frame.lstrip('/')} ({len(chain)} links)"
    assert topic is not None
    stream = inv.streams.get(topic)
    if stream is None:
        candidates = inv.of_role("pose") + inv.of_role("odometry") + inv.of_role("tf")
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} not in the bag (candidates: {', '.join(candidates) or 'none'})")
    if stream.role == "tf":
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} is TF; name the camera's frame with gt_frame")
    if stream.role not in ("pose", "odometry") or stream.poses is None:
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} is a {stream.msgtype}, not a PoseStamped or Odometry with messages")
    poses, covered = interpolate_poses(stream.stamp_ns * 1e-9, stream.poses, query, max_dt)
    return poses, covered, f"{stream.msgtype.split('/')[-1]} {topic}"
