"""Reading a finished run folder (DESIGN §10): server.json, store/, agent_<id>/, trajectories/*.tum,
map.ply, and the run's dataset from config.yaml; one error, `RunFolderError`, naming the file."""

from __future__ import annotations

import json
import re
from pathlib import Path
from typing import Any

import numpy as np

from cokoslam.config.schema import CokoConfig
from cokoslam.datasets import MultiAgentDataset, RGBDDataset, load_dataset
from cokoslam.errors import CokoError
from cokoslam.geometry import trajectory_io
from cokoslam.transport.messages import SubmapMessage
from cokoslam.transport.wire import WireError, decode

_AGENT_DIR = re.compile(r"^agent_(\d+)$")


class RunFolderError(CokoError):
    """A run folder lacks a file the evaluation needs, or one of its files is malformed."""


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """`geometry.trajectory_io.read_tum` (timestamps [N], poses [N, 4, 4]) with a RunFolderError."""
    try:
        return trajectory_io.read_tum(path)
    except ValueError as exc:
        raise RunFolderError(str(exc)) from exc


def read_gaussian_ply(path: Path) -> dict[str, np.ndarray]:
    """Raw Gaussian parameters of an Inria-layout 3DGS PLY (gaussians.ply.read_ply), with a
    one-line RunFolderError naming the file when it is unreadable or holds non-finite values."""
    from cokoslam.gaussians.ply import read_ply

    try:
        raw = read_ply(path)
    except (OSError, KeyError, ValueError) as exc:
        raise RunFolderError(f"{path}: not a readable Gaussian PLY ({exc})") from exc
    for name, array in raw.items():
        if not np.isfinite(array).all():
            raise RunFolderError(f"{path}: non-finite values in {name}")
    return raw


def read_json(path: Path, required: bool = True) -> Any:
    """A JSON file of the run; None when it is absent and not `required`."""
    if not path.is_file():
        if required:
            raise RunFolderError(f"{path}: missing (is this a finished run folder?)")
        return None
    try:
        return json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise RunFolderError(f"{path}: not valid JSON ({exc})") from exc


def read_server_json(run_dir: Path) -> dict:
    """server.json, with the keys evaluation cannot do without checked (one clear error otherwise)."""
    path = run_dir / "server.json"
    server = read_json(path)
    if not isinstance(server, dict):
        raise RunFolderError(f"{path}: expected a JSON object")
    for key in ("reference_agent", "merged_agents", "agent_to_merged"):
        if key not in server:
            raise RunFolderError(f"{path}: missing key '{key}'")
    return server


def as_pose(value: Any, where: str) -> np.ndarray:
    """A [4, 4] float64 pose from JSON, checked finite and of the right shape."""
    T = np.asarray(value, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise RunFolderError(f"{where}: expected a finite 4x4 matrix")
    return T


def run_agent_ids(run_dir: Path, server: dict) -> list[int]:
    """Every agent the run knows of: agent folders, store folders, merged and unmerged agents."""
    ids = {int(a) for a in server.get("merged_agents", [])} | {int(a) for a in server.get("unmerged_agents", [])}
    for parent in (run_dir, run_dir / "store"):
        if parent.is_dir():
            ids |= {int(m.group(1)) for p in parent.iterdir() if p.is_dir() and (m := _AGENT_DIR.match(p.name))}
    return sorted(ids)


def read_store(run_dir: Path, agent: int) -> list[SubmapMessage]:
    """The submaps the server received from `agent`, decoded with the wire decoder, in submap order."""
    folder = run_dir / "store" / f"agent_{agent}"
    if not folder.is_dir():
        return []
    messages = []
    for path in sorted(folder.glob("submap_*.coko")):
        try:
            msg = decode(path.read_bytes())
        except WireError as exc:
            raise RunFolderError(f"{path}: not a valid submap message ({exc})") from exc
        if not isinstance(msg, SubmapMessage):
            raise RunFolderError(f"{path}: holds a '{msg.kind}' message, expected a submap")
        messages.append(msg)
    return sorted(messages, key=lambda m: m.submap_id)


def bytes_by_kind(report: dict | None) -> dict[str, int]:
    """Bytes on the wire per message kind of an agent's bytes.json (payload + framing); the remainder
    of `total` (resends or anything not itemised) as "other", so that the kinds add up to bytes_sent."""
    if not report:
        return {}
    kinds = {k: int(v.get("payload", 0)) + int(v.get("framing", 0)) for k, v in report.items() if isinstance(v, dict) and k != "link"}
    total = int(report.get("total", sum(kinds.values())))
    if total > sum(kinds.values()):
        kinds["other"] = total - sum(kinds.values())
    return kinds


def frame_indices(timestamps: np.ndarray, seq: RGBDDataset) -> np.ndarray:
    """Dataset frame index of each trajectory row [N] (-1: no match).

    Rows carry the dataset's timestamps when it has them (written with 6 decimals), else the frame
    index; whichever reading matches more rows wins."""
    n = len(seq)
    rounded = np.rint(timestamps)
    by_index = np.where((np.abs(timestamps - rounded) < 1e-6) & (rounded >= 0) & (rounded < n), rounded, -1).astype(int)
    if seq.timestamps is None or len(timestamps) == 0:
        return by_index
    ref = np.asarray(seq.timestamps, dtype=np.float64)
    order = np.argsort(ref)
    pos = np.clip(np.searchsorted(ref[order], timestamps), 1, max(n - 1, 1))
    left, right = order[pos - 1], order[np.minimum(pos, n - 1)]
    nearest = np.where(np.abs(ref[left] - timestamps) <= np.abs(ref[right] - timestamps), left, right)
    by_time = np.where(np.abs(ref[nearest] - timestamps) <= 1e-4, nearest, -1).astype(int)
    return by_time if (by_time >= 0).sum() >= (by_index >= 0).sum() else by_index


def load_run_dataset(cfg: CokoConfig, dataset_path: Path | None, run_dir: Path) -> MultiAgentDataset:
    """The run's dataset with the run's resize, stride and frame limit (frame indices refer to them)."""
    path = dataset_path if dataset_path is not None else cfg.dataset.path
    if path is None:
        raise RunFolderError(f"{run_dir / 'config.yaml'}: dataset.path is not set; pass the dataset path (--dataset)")
    kwargs = cfg.dataset.loader_kwargs()
    return load_dataset(cfg.dataset.kind, Path(path), resize=cfg.dataset.resize, stride=cfg.dataset.stride,
                        frame_limit=cfg.dataset.frame_limit, split_agents=cfg.dataset.split_agents,
                        split_overlap=cfg.dataset.split_overlap, **kwargs)
