"""Pose metrics of a run (definitions: `run_eval`'s docstring): each agent's own ATE, the relative
pose error of the merge transforms, the merged keyframes and their ATE against ground truth."""

from __future__ import annotations

from collections import Counter
from pathlib import Path

import numpy as np

from cokoslam.datasets import MultiAgentDataset, RGBDDataset
from cokoslam.evaluation.run_folder import as_pose, frame_indices, read_tum
from cokoslam.evaluation.run_metrics import KeyframeATE, MergeSection
from cokoslam.evaluation.trajectory import ate
from cokoslam.geometry.se3 import invert, rotation_angle_deg, transform_points

# {agent: (frame indices [K], T_merged_c [K, 4, 4])}
Keyframes = dict[int, tuple[np.ndarray, np.ndarray]]


def relative_pose_error(estimated: np.ndarray, ground_truth: np.ndarray) -> dict[str, float]:
    """Error of an estimated rigid transform against ground truth: E = inv(gt) @ est,
    {"trans_cm": 100 |t(E)|, "rot_deg": angle of R(E)}."""
    E = invert(ground_truth) @ estimated
    return {"trans_cm": float(100.0 * np.linalg.norm(E[:3, 3])), "rot_deg": rotation_angle_deg(E[:3, :3])}


def agent_ate_cm(run_dir: Path, agent: int, seq: RGBDDataset | None, notes: list[str]) -> float | None:
    """ATE RMSE [cm] of agent_<id>/trajectory.tum against the agent's ground truth (None without either)."""
    path = run_dir / f"agent_{agent}" / "trajectory.tum"
    if seq is None or seq.gt_poses is None:
        return None
    if not path.is_file():
        notes.append(f"agent {agent}: no trajectory.tum, ATE not computed")
        return None
    ts, poses = read_tum(path)
    idx = frame_indices(ts, seq)
    ok = idx >= 0
    if not ok.any():
        notes.append(f"agent {agent}: trajectory.tum timestamps match no dataset frame")
        return None
    if not ok.all():
        notes.append(f"agent {agent}: {int((~ok).sum())} trajectory rows match no dataset frame (ignored)")
    return ate(poses[ok], np.asarray(seq.gt_poses)[idx[ok]]).rmse_cm


def gt_in_reference(ds: MultiAgentDataset, reference: int, agent: int) -> np.ndarray | None:
    """[4, 4] T_ref<-agent from ground truth, or None when the dataset has none."""
    if ds.gt_world_from_agent is None or agent not in ds.agents or reference not in ds.agents:
        return None
    return ds.relative_gt(reference, agent)


def merged_keyframes(run_dir: Path, merged: list[int], ds: MultiAgentDataset, notes: list[str]) -> Keyframes:
    """{agent: (frame indices [K], T_merged_c [K, 4, 4])} from trajectories/agent_<id>.tum."""
    out = {}
    for agent in merged:
        path = run_dir / "trajectories" / f"agent_{agent}.tum"
        if not path.is_file():
            notes.append(f"agent {agent}: merged but no {path.relative_to(run_dir)}")
            continue
        if agent not in ds.agents:
            notes.append(f"agent {agent}: not in the dataset")
            continue
        ts, poses = read_tum(path)
        frames = np.rint(ts).astype(int)
        ok = (frames >= 0) & (frames < len(ds.agents[agent]))
        if not ok.all():
            notes.append(f"agent {agent}: {int((~ok).sum())} keyframes outside the dataset (ignored)")
        out[agent] = (frames[ok], poses[ok])
    return out


def keyframe_ate(keyframes: Keyframes, ds: MultiAgentDataset, reference: int) -> tuple[KeyframeATE | None, dict[int, np.ndarray]]:
    """Merged-frame keyframe ATE of all merged agents with one shared rigid alignment (plus the
    unaligned error: the merged frame is the reference agent's frame, so GT needs no alignment in
    principle). Also returns the GT keyframe poses in the reference frame, per agent, for plots."""
    est, truth, owner, gt_poses = [], [], [], {}
    for agent, (frames, poses) in keyframes.items():
        T_ref_a = gt_in_reference(ds, reference, agent)
        seq_gt = ds.agents[agent].gt_poses
        if T_ref_a is None or seq_gt is None or len(frames) == 0:
            continue
        gt_poses[agent] = T_ref_a @ np.asarray(seq_gt)[frames]
        est.append(poses)
        truth.append(gt_poses[agent])
        owner.extend([agent] * len(frames))
    if not est:
        return None, gt_poses
    E, G, owner_arr = np.concatenate(est), np.concatenate(truth), np.asarray(owner)
    aligned = ate(E, G)
    err = np.linalg.norm(transform_points(E[:, :3, 3], aligned.alignment) - G[:, :3, 3], axis=1)
    err_raw = np.linalg.norm(E[:, :3, 3] - G[:, :3, 3], axis=1)
    rms = lambda e, a: float(100.0 * np.sqrt(np.mean(e[owner_arr == a] ** 2)))  # noqa: E731
    present = [a for a in keyframes if (owner_arr == a).any()]
    result = KeyframeATE(
        rmse_cm=aligned.rmse_cm,
        rmse_cm_unaligned=ate(E, G, align=False).rmse_cm,
        keyframes=aligned.n,
        per_agent_cm={str(a): rms(err, a) for a in present},
        per_agent_unaligned_cm={str(a): rms(err_raw, a) for a in present},
    )
    return result, gt_poses


def merge_relative_pose_errors(run_dir: Path, server: dict, ds: MultiAgentDataset, reference: int, merged: list[int],
                               notes: list[str]) -> dict[str, dict[str, float]]:
    """merge.relative_pose_error: server.json's agent_to_merged of every merged agent but the
    reference against ground truth (nothing without ground-truth transforms)."""
    to_merged = {int(k): as_pose(v, f"{run_dir / 'server.json'}: agent_to_merged[{k}]") for k, v in server["agent_to_merged"].items()}
    rpe: dict[str, dict[str, float]] = {}
    for a in merged:
        if a == reference or ds.gt_world_from_agent is None or a not in ds.agents or reference not in ds.agents:
            continue
        if a not in to_merged:
            notes.append(f"agent {a}: merged but no agent_to_merged entry in server.json")
            continue
        rpe[str(a)] = relative_pose_error(to_merged[a], ds.relative_gt(reference, a))
    return rpe


def evaluate_merge(run_dir: Path, server: dict, ds: MultiAgentDataset, reference: int, merged: list[int], unmerged: list[int],
                   notes: list[str]) -> tuple[MergeSection, Keyframes, dict[int, np.ndarray]]:
    """metrics.merge, with the merged keyframes (for the render views) and their GT poses in the
    reference frame (for the plots)."""
    rpe = merge_relative_pose_errors(run_dir, server, ds, reference, merged, notes)
    keyframes = merged_keyframes(run_dir, merged, ds, notes)
    kf_ate, gt_keyframes = keyframe_ate(keyframes, ds, reference)
    loops = server.get("loops") or []
    section = MergeSection(
        merged_agents=merged,
        unmerged_agents=unmerged,
        reference_agent=reference,
        loops_proposed=int(server.get("loops_proposed", len(server.get("loops", [])))),
        loops_accepted=int(server.get("loops_accepted", sum(bool(l.get("accepted")) for l in server.get("loops", [])))),
        relative_pose_error=rpe,
        keyframe_ate=kf_ate,
        loops_rejected_by_reason=dict(Counter(str(l.get("reason")) for l in loops if not l.get("accepted"))),
        gaussians=server.get("gaussians"),
    )
    return section, keyframes, gt_keyframes
