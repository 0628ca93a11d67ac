"""`describe`: a short human-readable summary of a loaded dataset (`coko dataset info PATH`)."""

from __future__ import annotations

import numpy as np

from .base import MultiAgentDataset, RGBDDataset


def trajectory_length_m(poses: np.ndarray) -> float:
    """Sum of camera-centre steps of [F, 4, 4] camera-to-world poses, in metres."""
    if len(poses) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(poses[:, :3, 3], axis=0), axis=1).sum())


def _describe_agent(agent_id: int, agent: RGBDDataset) -> str:
    K = agent.intrinsics
    frame = agent[0]
    valid = frame.depth[frame.depth > 0]
    if valid.size:
        depth = f"depth {valid.min():.2f}-{valid.max():.2f} m on frame 0 ({100.0 * valid.size / frame.depth.size:.0f} % valid)"
    else:
        depth = "depth: no valid pixels on frame 0"
    if agent.gt_poses is None:
        gt = "GT poses: no"
    else:
        gt = f"GT poses: yes, trajectory {trajectory_length_m(agent.gt_poses):.2f} m"
    return (
        f"  agent {agent_id} ({agent.name}): {len(agent)} frames, {K.width}x{K.height}, "
        f"fx={K.fx:.2f} fy={K.fy:.2f} cx={K.cx:.2f} cy={K.cy:.2f}, {depth}, {gt}"
    )


def describe(ds: MultiAgentDataset) -> str:
    """Multi-line text: kind, path, then per agent frames, resolution, intrinsics, first-frame depth
    range, ground truth and trajectory length. Reads the first frame of every agent."""
    lines = [
        f"dataset: {ds.name} ({ds.kind or 'unknown kind'})",
        f"path: {ds.path}",
        f"agents: {len(ds.agents)}; ground-truth agent transforms: {'yes' if ds.gt_world_from_agent else 'no'}",
    ]
    lines += [_describe_agent(agent_id, ds.agents[agent_id]) for agent_id in sorted(ds.agents)]
    lines += [f"note: {note}" for note in ds.notes]
    return "\n".join(lines)
