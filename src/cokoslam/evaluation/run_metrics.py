"""The parts of a run's metrics.json as typed values (the keys: `run_eval`'s docstring, DESIGN §10).

Each part is a frozen dataclass with a `to_dict()` giving exactly the JSON layout (keys in their
order); `RunMetrics.to_dict()` is the whole file before `json_safe`, which `evaluate_run` applies
once when it writes metrics.json.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

METRICS_SCHEMA = 1


@dataclass(frozen=True)
class AgentEntry:
    """metrics.agents.<id>: what one agent sent (counts, bytes) and its own trajectory's ATE."""

    frames: int
    keyframes: int
    submaps: int
    gaussians_sent: int
    bytes_sent: int
    ate_rmse_cm: float | None
    bytes_by_kind: dict[str, int]
    fps: float | None
    link: dict | None  # the link model's counters from bytes.json, if any
    merged: bool

    def to_dict(self) -> dict[str, Any]:
        return {
            "frames": self.frames,
            "keyframes": self.keyframes,
            "submaps": self.submaps,
            "gaussians_sent": self.gaussians_sent,
            "bytes_sent": self.bytes_sent,
            "ate_rmse_cm": self.ate_rmse_cm,
            "mb_sent": self.bytes_sent / 1e6,
            "bytes_by_kind": self.bytes_by_kind,
            "fps": self.fps,
            "link": self.link,
            "merged": self.merged,
        }


@dataclass(frozen=True)
class KeyframeATE:
    """metrics.merge.keyframe_ate: merged keyframes of all merged agents against ground truth."""

    rmse_cm: float
    rmse_cm_unaligned: float
    keyframes: int
    per_agent_cm: dict[str, float]
    per_agent_unaligned_cm: dict[str, float]

    def to_dict(self) -> dict[str, Any]:
        return {
            "rmse_cm": self.rmse_cm,
            "rmse_cm_unaligned": self.rmse_cm_unaligned,
            "keyframes": self.keyframes,
            "per_agent_cm": self.per_agent_cm,
            "per_agent_unaligned_cm": self.per_agent_unaligned_cm,
        }


@dataclass(frozen=True)
class MergeSection:
    """metrics.merge: which agents merged, the loops, and the merge's pose errors."""

    merged_agents: list[int]
    unmerged_agents: list[int]
    reference_agent: int
    loops_proposed: int
    loops_accepted: int
    relative_pose_error: dict[str, dict[str, float]]  # agent -> relative_pose_error(...)
    keyframe_ate: KeyframeATE | None
    loops_rejected_by_reason: dict[str, int]
    gaussians: dict | None  # server.json's counts, as written

    def to_dict(self) -> dict[str, Any]:
        return {
            "merged_agents": self.merged_agents,
            "unmerged_agents": self.unmerged_agents,
            "reference_agent": self.reference_agent,
            "loops_proposed": self.loops_proposed,
            "loops_accepted": self.loops_accepted,
            "relative_pose_error": self.relative_pose_error,
            "keyframe_ate": None if self.keyframe_ate is None else self.keyframe_ate.to_dict(),
            "loops_rejected_by_reason": self.loops_rejected_by_reason,
            "gaussians": self.gaussians,
        }


@dataclass(frozen=True)
class RenderSection:
    """metrics.render: the image metrics of each view set (`render_eval.render_merged_map` and
    `render_agent_submaps` summaries; None where a set was not evaluated, with a note)."""

    train: dict | None
    held_out: dict | None
    non_keyframes: dict | None
    agents_submaps: dict
    ms_ssim_scales: int
    lpips_note: str

    def to_dict(self) -> dict[str, Any]:
        return {
            "train": self.train,
            "held_out": self.held_out,
            "non_keyframes": self.non_keyframes,
            "agents_submaps": self.agents_submaps,
            "ms_ssim_scales": self.ms_ssim_scales,
            "lpips_note": self.lpips_note,
        }


@dataclass(frozen=True)
class RunMetrics:
    """The whole of metrics.json. `timing_s` and `plots` are filled last (`dataclasses.replace`)."""

    run_id: str
    dataset: str
    dataset_kind: str | None
    dataset_path: str | None
    resize: list[int] | None
    mode: str
    keyframing: bool
    compaction: bool
    agents: dict[str, AgentEntry]
    bytes: dict  # {"magic_equivalent": ...}
    merge: MergeSection
    render: RenderSection
    notes: list[str]
    timing_s: dict | None = None
    plots: list[str] | None = None
    schema: int = METRICS_SCHEMA

    def to_dict(self) -> dict[str, Any]:
        return {
            "schema": self.schema,
            "run_id": self.run_id,
            "dataset": self.dataset,
            "dataset_kind": self.dataset_kind,
            "dataset_path": self.dataset_path,
            "resize": self.resize,
            "mode": self.mode,
            "keyframing": self.keyframing,
            "compaction": self.compaction,
            "agents": {k: a.to_dict() for k, a in self.agents.items()},
            "bytes": self.bytes,
            "merge": self.merge.to_dict(),
            "render": self.render.to_dict(),
            "timing_s": self.timing_s,
            "notes": list(self.notes),
            "plots": list(self.plots or []),
        }


def finite_or_none(value: float | None) -> float | None:
    return float(value) if value is not None and math.isfinite(value) else None


def json_safe(value: Any) -> Any:
    """NaN/inf -> null, numpy scalars -> Python (metrics.json must be strict JSON)."""
    if isinstance(value, dict):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if isinstance(value, np.ndarray):
        return json_safe(value.tolist())
    if isinstance(value, (np.integer,)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return finite_or_none(float(value))
    return value
