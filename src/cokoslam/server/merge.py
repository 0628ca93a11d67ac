"""Coarse merge of submaps into one Gaussian map (DESIGN §5, paper §3.3); its refinement is server/refine.py.

Frames. A submap's Gaussians and keyframe poses are in its agent's own frame. The pose graph gives
each merged submap's anchor pose in the merged frame, M = T_merged_anchor; with A = T_agent_anchor
the submap's correction is

    C = M @ inv(A)        (maps agent-frame points of this submap into the merged frame)

Merge: means' = R_C means + t_C, quats' = q_C ⊗ quats (the Gaussian's rotation becomes R_C R; the
Hamilton product on wxyz quaternions, not the xyzw mix-up of the authors' code), scales, opacity
and colour unchanged. Submaps without a merged pose (agents not connected to the reference agent)
are excluded and reported.
"""

from __future__ import annotations

import logging
import time
from dataclasses import dataclass

import numpy as np
import torch
from tqdm import tqdm

from cokoslam.gaussians.model import PARAM_NAMES
from cokoslam.geometry.se3 import invert, rotmat_to_quat_wxyz
from cokoslam.geometry.torch_ops import quat_multiply
from cokoslam.transport.messages import SubmapMessage

log = logging.getLogger(__name__)

NodeId = tuple[int, int]  # (agent, submap)


# ----------------------------------------------------------------------------------------------
# coarse merge
# ----------------------------------------------------------------------------------------------
def submap_correction(T_merged_anchor: np.ndarray, T_agent_anchor: np.ndarray) -> np.ndarray:
    """C = T_merged_anchor @ inv(T_agent_anchor): agent-frame points of the submap -> merged frame."""
    return np.asarray(T_merged_anchor, np.float64) @ invert(np.asarray(T_agent_anchor, np.float64))


def transform_raw(raw: dict[str, np.ndarray], C: np.ndarray) -> dict[str, np.ndarray]:
    """Raw Gaussian parameters moved by the rigid transform C (float32 out, float64 inside)."""
    R, t = C[:3, :3], C[:3, 3]
    q_C = rotmat_to_quat_wxyz(R)
    means = np.asarray(raw["means"], np.float64) @ R.T + t
    quats = quat_multiply(torch.from_numpy(q_C[None]), torch.from_numpy(np.asarray(raw["quats"], np.float64))).numpy()  # unit q_C: norms kept
    out = {k: np.array(v, dtype=np.float32) for k, v in raw.items()}
    out["means"] = means.astype(np.float32)
    out["quats"] = quats.astype(np.float32)
    return out


@dataclass
class MergeResult:
    gaussians: dict[str, np.ndarray]  # raw parameters in the merged frame
    source: np.ndarray  # [N] int: index into `included` of the submap each Gaussian came from
    included: list[NodeId]
    excluded: list[NodeId]  # submaps of unmerged agents
    corrections: dict[NodeId, np.ndarray]  # C per included submap
    dropped_low_opacity: int
    seconds: float


def merge_submaps(
    submaps: list[SubmapMessage],
    merged_anchor_poses: dict[NodeId, np.ndarray],
    min_opacity: float,
    progress: bool = False,
) -> MergeResult:
    """Move each submap with a merged pose by its correction, concatenate, drop opacity < min_opacity."""
    t0 = time.perf_counter()
    parts, sources, included, excluded, corrections = [], [], [], [], {}
    dropped = 0
    logit_min = float(np.log(min_opacity / (1 - min_opacity))) if min_opacity > 0 else -np.inf
    for msg in tqdm(submaps, desc="merge", unit="submap", disable=not progress, dynamic_ncols=True):
        node = (msg.agent_id, msg.submap_id)
        if node not in merged_anchor_poses:
            excluded.append(node)
            continue
        C = submap_correction(merged_anchor_poses[node], msg.anchor_pose)
        moved = transform_raw(msg.gaussians, C)
        keep = moved["opacity_logits"] >= logit_min
        dropped += int((~keep).sum())
        parts.append({k: v[keep] for k, v in moved.items()})
        sources.append(np.full(int(keep.sum()), len(included), dtype=np.int64))
        included.append(node)
        corrections[node] = C
    if parts:
        gaussians = {k: np.concatenate([p[k] for p in parts], 0) for k in PARAM_NAMES}
        source = np.concatenate(sources)
    else:
        gaussians = {k: np.zeros((0, 3) if k in ("means", "log_scales", "f_dc") else (0, 4) if k == "quats" else (0,), np.float32) for k in PARAM_NAMES}
        source = np.zeros(0, np.int64)
    if excluded:
        log.info("merge: excluded %d submaps of unmerged agents: %s", len(excluded), excluded)
    log.info("merge: %d submaps, %d Gaussians (%d dropped below opacity %.3g)", len(included), len(source), dropped, min_opacity)
    return MergeResult(gaussians, source, included, excluded, corrections, dropped, time.perf_counter() - t0)


