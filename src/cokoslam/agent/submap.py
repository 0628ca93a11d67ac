"""A submap under construction and its finalisation into a wire message (DESIGN §4, §6).

Transmission modes:
  rd  - Gaussians + keyframe poses + keyframe features only (the server renders depth itself);
  cd  - also the anchor keyframe's depth as a lossless 16-bit PNG, and the Gaussians the next
        submap's first keyframe sees (on its observed depth, `covisible_with`) are dropped: that
        region is mapped again there. The paper's rule drops every Gaussian visible from that
        keyframe; ours keeps those hidden behind its observed surface (the next submap never
        maps them). Either way a cd submap alone is not a picture of what its keyframes saw: the
        server renders its merge targets together with the next submap of the agent, which holds
        what was dropped (server/pipeline.py `cd_companions`; BENCHMARKS.md, "cd mode");
  pcd - also the anchor keyframe's coloured point cloud (the MAGiC-SLAM baseline).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from cokoslam.agent.mapper import Keyframe
from cokoslam.gaussians.model import GaussianModel
from cokoslam.geometry.projection import backproject_valid
from cokoslam.rasterizer import RasterSettings
# The cd rule lives beside the rasterizer so that the server applies the same one (re-exported here).
from cokoslam.rasterizer.visibility import COVISIBLE_MARGIN_M, covisible_with, visible_from  # noqa: F401
from cokoslam.transport.messages import Mode, SubmapMessage
from cokoslam.types import Intrinsics

DEPTH_PNG_SCALE = 5000.0  # uint16 units per metre: 0.2 mm steps, 13.1 m range


@dataclass
class Submap:
    submap_id: int
    model: GaussianModel
    keyframes: list[Keyframe] = field(default_factory=list)

    @property
    def anchor(self) -> Keyframe:
        return self.keyframes[0]

    @property
    def anchor_pose(self) -> np.ndarray:  # [4, 4]
        return self.anchor.T_wc


def encode_depth_png(depth: np.ndarray, scale: float = DEPTH_PNG_SCALE) -> bytes:
    """Depth [H, W] metres -> 16-bit PNG bytes (0 = invalid; clipped to the uint16 range)."""
    raw = np.clip(np.round(depth * scale), 0, 65535).astype(np.uint16)
    ok, buf = cv2.imencode(".png", raw, [cv2.IMWRITE_PNG_COMPRESSION, 6])
    if not ok:
        raise RuntimeError("PNG encoding of the anchor depth failed")
    return buf.tobytes()


def anchor_point_cloud(kf: Keyframe, intr: Intrinsics) -> np.ndarray:
    """[M, 6] float32: xyz in the anchor camera frame and rgb in [0, 1] of every valid depth pixel."""
    depth = kf.depth.cpu().numpy()
    v, u = np.nonzero(depth > 0)
    xyz = backproject_valid(depth, intr.K)
    rgb = kf.rgb.cpu().numpy()[v, u]
    return np.concatenate([xyz, rgb], 1).astype(np.float32)


def finalize_submap(
    submap: Submap,
    mode: Mode,
    run_id: str,
    agent_id: int,
    intr: Intrinsics,
    render_cfg: RasterSettings,
    next_anchor_pose: np.ndarray | None = None,
    next_anchor_depth: np.ndarray | None = None,
) -> SubmapMessage:
    """The wire message of a finished submap in transmission mode `mode` (cd: without the Gaussians
    the next anchor sees, `covisible_with` when its depth is given, else `visible_from`)."""
    if not submap.keyframes:
        raise ValueError(f"submap {submap.submap_id} has no keyframes")
    model = submap.model
    if mode == "cd" and next_anchor_pose is not None and len(model):
        # The next submap maps this region again, and registration uses the camera depth, not
        # renders of these Gaussians: drop what the next anchor sees (keep the copy in memory intact).
        if next_anchor_depth is not None:
            keep = ~covisible_with(model, intr, next_anchor_pose, next_anchor_depth, render_cfg)
        else:
            keep = ~visible_from(model, intr, next_anchor_pose, render_cfg)
        model = GaussianModel.from_raw({k: v[keep] for k, v in model.raw().items()})
    raw = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in model.raw().items()}
    features = [kf.feature for kf in submap.keyframes]
    if any(f is None for f in features):
        raise ValueError(f"submap {submap.submap_id}: every keyframe needs a feature vector")
    return SubmapMessage(
        run_id=run_id,
        agent_id=agent_id,
        submap_id=submap.submap_id,
        mode=mode,
        intrinsics=intr,
        gaussians=raw,
        keyframe_ids=np.array([kf.frame_index for kf in submap.keyframes], dtype=np.int64),
        keyframe_poses=np.stack([kf.T_wc for kf in submap.keyframes]).astype(np.float64),
        keyframe_features=np.stack(features).astype(np.float32),
        depth_png=encode_depth_png(submap.anchor.depth.cpu().numpy()) if mode == "cd" else None,
        depth_scale=DEPTH_PNG_SCALE,
        point_cloud=anchor_point_cloud(submap.anchor, intr) if mode == "pcd" else None,
    )
