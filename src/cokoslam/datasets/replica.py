"""ReplicaMultiagent and AriaMultiagent (the paper's data), and our synthetic scenes in the same layout.

A scene folder holds one folder per agent (sorted non-hidden subfolders with `results/` and
`traj.txt`; agent i is the i-th):

    <agent>/results/frame%06d.jpg (or .png)   rgb
    <agent>/results/depth%06d.png             uint16, metres = value / depth_scale (6553.5)
    <agent>/traj.txt                          one row-major 4x4 camera-to-world per line, all agents
                                              in one shared world frame

Our synthetic generator (`coko synth`) also writes `manifest.json` with `"format": "coko-synth"`:
width, height, fx, fy, cx, cy, depth_scale, frames, agents [{id, folder, T_world_first}]. When it is
present, intrinsics, depth scale and the agent list come from it, and each agent's traj.txt must start
at its T_world_first.

Each agent's poses are re-expressed relative to its own first frame; where that first frame sits in
the world is kept in `gt_world_from_agent` for evaluation only.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np

from cokoslam.errors import DatasetError

from ._io import list_images, make_intrinsics, numeric_key, require_dir, require_file
from ._poses import read_matrix_lines
from .base import FileRGBDSequence, HeldOutViews, LoadOptions, MultiAgentDataset

logger = logging.getLogger(__name__)

MANIFEST = "manifest.json"
SYNTH_FORMAT = "coko-synth"
_POSE_TOLERANCE = 1e-4  # manifest T_world_first vs traj.txt's first row


def is_agent_folder(path: Path) -> bool:
    return path.is_dir() and (path / "results").is_dir() and (path / "traj.txt").is_file()


def agent_folders(scene: Path) -> list[Path]:
    """Sorted non-hidden subfolders that look like agents; the scene itself if it is one agent folder."""
    folders = sorted(p for p in scene.iterdir() if not p.name.startswith(".") and is_agent_folder(p))
    if not folders and is_agent_folder(scene):
        return [scene]
    return folders


def read_synth_manifest(scene: Path) -> dict | None:
    """The coko-synth manifest of `scene`, validated, or None when there is none (or it is not ours)."""
    path = scene / MANIFEST
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise DatasetError(f"{path}: invalid JSON at line {exc.lineno}: {exc.msg}") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise DatasetError(f"{path}: cannot read manifest ({exc})") from None
    if not isinstance(data, dict) or data.get("format") != SYNTH_FORMAT:
        return None
    missing = [k for k in ("width", "height", "fx", "fy", "cx", "cy", "depth_scale", "agents") if k not in data]
    if missing:
        raise DatasetError(f"{path}: missing keys {missing}")
    agents = data["agents"]
    if not isinstance(agents, list) or not agents:
        raise DatasetError(f"{path}: 'agents' must be a non-empty list")
    for entry in agents:
        if not isinstance(entry, dict) or not {"id", "folder"} <= entry.keys() or not isinstance(entry["id"], int):
            raise DatasetError(f"{path}: every agent needs an integer 'id' and a 'folder', got {entry!r}")
    ids = sorted(entry["id"] for entry in agents)
    if ids != list(range(len(agents))):
        raise DatasetError(f"{path}: agent ids must be 0..{len(agents) - 1}, got {ids}")
    scale = data["depth_scale"]
    if not isinstance(scale, (int, float)) or not scale > 0:
        raise DatasetError(f"{path}: depth_scale must be positive, got {scale!r}")
    return data


def _manifest_pose(value: object, path: Path, agent: int) -> np.ndarray:
    try:
        T = np.asarray(value, dtype=np.float64).reshape(4, 4)
    except (TypeError, ValueError):
        raise DatasetError(f"{path}: agent {agent}: T_world_first must be a 4x4 matrix") from None
    if not np.isfinite(T).all():
        raise DatasetError(f"{path}: agent {agent}: T_world_first has non-finite values")
    return T


def _paired_frames(results: Path) -> tuple[list[Path], list[Path]]:
    """frame%06d.{jpg,png} and depth%06d.png paired by frame number."""
    frames = list_images(results, (".jpg", ".jpeg", ".png"), "rgb", prefix="frame")
    depths = list_images(results, (".png",), "depth", prefix="depth")
    by_number: list[dict[int, Path]] = []
    for files in (frames, depths):
        numbered: dict[int, Path] = {}
        for p in files:
            number = numeric_key(p)[1]
            if number in numbered:
                raise DatasetError(f"{p}: frame number {number} appears twice ({numbered[number].name})")
            numbered[number] = p
        by_number.append(numbered)
    rgb_by, depth_by = by_number
    if rgb_by.keys() != depth_by.keys():
        missing_depth = sorted(rgb_by.keys() - depth_by.keys())
        if missing_depth:
            raise DatasetError(
                f"{results}: {len(frames)} rgb but {len(depths)} depth images "
                f"(no depth{missing_depth[0]:06d}.png for {rgb_by[missing_depth[0]].name})"
            )
        missing_rgb = sorted(depth_by.keys() - rgb_by.keys())
        raise DatasetError(
            f"{results}: {len(frames)} rgb but {len(depths)} depth images "
            f"(no frame{missing_rgb[0]:06d} for {depth_by[missing_rgb[0]].name})"
        )
    numbers = sorted(rgb_by)
    return [rgb_by[n] for n in numbers], [depth_by[n] for n in numbers]


class ReplicaMultiagent:
    """Loader of the ReplicaMultiagent layout (CP-SLAM data): 1200x680, fx=fy=600, depth / 6553.5."""

    kind = "replica_multiagent"
    width, height = 1200, 680
    fx, fy, cx, cy = 600.0, 600.0, 599.5, 339.5
    depth_scale = 6553.5

    @classmethod
    def load(cls, path: Path, options: LoadOptions = LoadOptions()) -> MultiAgentDataset:
        scene = require_dir(Path(path), "dataset folder")
        manifest = read_synth_manifest(scene)
        if manifest is not None:
            manifest_path = scene / MANIFEST
            entries = sorted(manifest["agents"], key=lambda e: e["id"])
            folders = [require_dir(scene / str(e["folder"]), f"agent {e['id']} folder") for e in entries]
            expected = [
                _manifest_pose(e["T_world_first"], manifest_path, e["id"]) if "T_world_first" in e else None
                for e in entries
            ]
            intrinsics = make_intrinsics(
                manifest["fx"], manifest["fy"], manifest["cx"], manifest["cy"],
                manifest["width"], manifest["height"], manifest_path,
            )
            depth_scale = float(manifest["depth_scale"])
            frames_expected = manifest.get("frames")
        else:
            folders = agent_folders(scene)
            if not folders:
                raise DatasetError(f"{scene}: no agent folders (subfolders with results/ and traj.txt)")
            expected = [None] * len(folders)
            intrinsics = make_intrinsics(cls.fx, cls.fy, cls.cx, cls.cy, cls.width, cls.height, scene)
            depth_scale = cls.depth_scale
            frames_expected = None

        agents: dict[int, FileRGBDSequence] = {}
        world: dict[int, np.ndarray] = {}
        scale_warned = False  # the agents share one depth scale: one warning about it per dataset
        for agent_id, folder in enumerate(folders):
            results = require_dir(folder / "results", "results folder")
            rgb_paths, depth_paths = _paired_frames(results)
            if isinstance(frames_expected, int) and len(rgb_paths) != frames_expected:
                raise DatasetError(
                    f"{results}: {len(rgb_paths)} frames but {scene / MANIFEST} says {frames_expected}"
                )
            traj_path = require_file(folder / "traj.txt", "trajectory")
            poses = read_matrix_lines(traj_path)  # [N, 4, 4] world c2w
            if len(poses) < len(rgb_paths):
                raise DatasetError(f"{traj_path}: {len(poses)} poses for {len(rgb_paths)} frames")
            if len(poses) > len(rgb_paths):
                # Known in the CP-SLAM data: traj.txt has more rows than frames; the first rows match.
                logger.info("%s: %d poses for %d frames, using the first %d", traj_path, len(poses),
                            len(rgb_paths), len(rgb_paths))
                poses = poses[: len(rgb_paths)]
            first = expected[agent_id]
            if first is not None and np.abs(first - poses[0]).max() > _POSE_TOLERANCE:
                raise DatasetError(
                    f"{traj_path}: first pose differs from agent {agent_id}'s T_world_first in {scene / MANIFEST}"
                )
            sequence = FileRGBDSequence(
                f"{scene.name}/{folder.name}", rgb_paths, depth_paths, depth_scale, intrinsics,
                world_poses=poses, options=options, warn_depth_scale=not scale_warned,
            )
            scale_warned = scale_warned or sequence.depth_scale_suspect
            agents[agent_id] = sequence
            assert sequence.world_from_first is not None
            world[agent_id] = sequence.world_from_first
        tests = _test_views(scene, manifest, depth_scale, intrinsics, options) if manifest is not None else {}
        return MultiAgentDataset(
            name=scene.name, agents=agents, gt_world_from_agent=world, kind=cls.kind, path=scene, test_views=tests or None
        )


def _test_views(scene: Path, manifest: dict, depth_scale: float, intrinsics, options: LoadOptions) -> dict[int, HeldOutViews]:
    """The held-out test views the manifest lists (agent entries with "test_folder"), at the run's resize."""
    out = {}
    manifest_path = scene / MANIFEST
    for entry in manifest["agents"]:
        if "test_folder" not in entry:
            continue
        agent = entry["id"]
        folder = require_dir(scene / str(entry["test_folder"]), f"agent {agent} test views folder")
        rgb_paths, depth_paths = _paired_frames(require_dir(folder / "results", "test views results folder"))
        traj_path = require_file(folder / "traj.txt", "test views trajectory")
        poses = read_matrix_lines(traj_path)
        sources = np.asarray(entry.get("test_source_frames", []), dtype=np.int64)
        if len(poses) != len(rgb_paths) or len(sources) != len(rgb_paths):
            raise DatasetError(f"{traj_path}: {len(poses)} poses and {len(sources)} test_source_frames in {manifest_path} "
                               f"for {len(rgb_paths)} test views")
        frames = FileRGBDSequence(f"{scene.name}/{folder.relative_to(scene)}", rgb_paths, depth_paths, depth_scale, intrinsics,
                                  world_poses=poses, options=LoadOptions(resize=options.resize), warn_depth_scale=False)
        out[agent] = HeldOutViews(frames, poses, sources)
    return out


class AriaMultiagent(ReplicaMultiagent):
    """AriaMultiagent: the same layout at 512x512, fx=fy=280, cx=cy=255.5, depth / 6553.5."""

    kind = "aria_multiagent"
    width, height = 512, 512
    fx, fy, cx, cy = 280.0, 280.0, 255.5, 255.5
    depth_scale = 6553.5
