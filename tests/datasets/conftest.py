"""Fixture writers: tiny datasets in each on-disk layout, written with cv2 into tmp_path.

Each `make_*` fixture returns a function that writes one dataset and returns a `Written` record with
what was written (rgb in RGB order, raw uint16 depth, world camera-to-world poses) to compare with
what the loader reads back.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

SHARED_DATA = Path(__file__).resolve().parents[2].parent / "shared" / "data"


@pytest.fixture
def shared_dataset():
    """name -> path of ../shared/data/<name>, skipping the test when it is absent (a fresh clone)."""

    def find(name: str) -> Path:
        path = SHARED_DATA / name
        if not path.is_dir():
            pytest.skip(f"../shared/data not found: {path}")
        return path

    return find


@dataclass
class Written:
    root: Path
    rgb: np.ndarray  # [F, H, W, 3] uint8 RGB
    depth_raw: np.ndarray  # [F, H, W] uint16
    poses: np.ndarray | None  # [F, 4, 4] c2w in the file's world frame


def random_poses(rng: np.random.Generator, n: int, step: float = 0.3) -> np.ndarray:
    """[n, 4, 4] random rigid camera-to-world transforms."""
    poses = np.tile(np.eye(4), (n, 1, 1))
    poses[:, :3, :3] = Rotation.random(n, random_state=rng).as_matrix()
    poses[:, :3, 3] = rng.normal(scale=step * 3, size=(n, 3))
    return poses


def random_frames(rng: np.random.Generator, n: int, width: int, height: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """rgb [n, H, W, 3] uint8 and raw depth [n, H, W] uint16 for 0.5-4 m with ~10 % zeros (invalid)."""
    rgb = rng.integers(0, 256, size=(n, height, width, 3), dtype=np.uint8)
    metres = rng.uniform(0.5, 4.0, size=(n, height, width))
    raw = np.round(metres * scale).astype(np.uint16)
    raw[rng.random(raw.shape) < 0.1] = 0
    return rgb, raw


def write_rgb(path: Path, rgb: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))


def write_depth(path: Path, raw: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), raw)


def matrix_lines(poses: np.ndarray) -> str:
    return "".join(" ".join(f"{v:.17g}" for v in T.reshape(-1)) + "\n" for T in poses)


def quaternion_line(T: np.ndarray) -> str:
    """`tx ty tz qx qy qz qw` (TUM order, xyzw)."""
    q = Rotation.from_matrix(T[:3, :3]).as_quat()
    return " ".join(f"{v:.17g}" for v in (*T[:3, 3], *q))


def log_text(poses: np.ndarray) -> str:
    blocks = []
    for i, T in enumerate(poses):
        rows = "\n".join(" ".join(f"{v:.17g}" for v in row) for row in T)
        blocks.append(f"{i} {i} {i + 1}\n{rows}\n")
    return "".join(blocks)


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(1234)


@pytest.fixture
def make_poses(rng):
    """n -> [n, 4, 4] random rigid camera-to-world transforms."""
    return lambda n: random_poses(rng, n)


@pytest.fixture
def make_replica(tmp_path, rng):
    """Scene folder with agents in the ReplicaMultiagent layout; returns (scene, [Written per agent])."""

    def make(
        agents: int = 2,
        frames: int = 4,
        size: tuple[int, int] = (1200, 680),
        scale: float = 6553.5,
        extra_poses: int = 0,
        manifest: dict | None = None,
        rgb_ext: str = ".png",
        folder_names: list[str] | None = None,
        name: str = "scene",
    ) -> tuple[Path, list[Written]]:
        scene = tmp_path / name
        names = folder_names or [f"agent_{i}" for i in range(agents)]
        written = []
        for folder in names:
            rgb, raw = random_frames(rng, frames, *size, scale)
            poses = random_poses(rng, frames + extra_poses)
            for i in range(frames):
                write_rgb(scene / folder / "results" / f"frame{i:06d}{rgb_ext}", rgb[i])
                write_depth(scene / folder / "results" / f"depth{i:06d}.png", raw[i])
            (scene / folder / "traj.txt").write_text(matrix_lines(poses))
            written.append(Written(scene / folder, rgb, raw, poses[:frames]))
        if manifest is not None:
            data = {
                "format": "coko-synth", "width": size[0], "height": size[1], "depth_scale": scale,
                "frames": frames,
                "agents": [
                    {"id": i, "folder": folder, "T_world_first": w.poses[0].tolist()}
                    for i, (folder, w) in enumerate(zip(names, written))
                ],
                **manifest,
            }
            (scene / "manifest.json").write_text(json.dumps(data))
        return scene, written

    return make


@pytest.fixture
def make_image_folder(tmp_path, rng):
    """A folder with rgb and depth sub-folders (names and extensions chosen by the caller)."""

    def make(
        frames: int = 4,
        size: tuple[int, int] = (32, 24),
        scale: float = 1000.0,
        rgb_dir: str = "rgb",
        depth_dir: str = "depth",
        rgb_name: str = "{:05d}.png",
        depth_name: str = "{:05d}.png",
        name: str = "seq",
    ) -> Written:
        root = tmp_path / name
        rgb, raw = random_frames(rng, frames, *size, scale)
        for i in range(frames):
            write_rgb(root / rgb_dir / rgb_name.format(i), rgb[i])
            write_depth(root / depth_dir / depth_name.format(i), raw[i])
        return Written(root, rgb, raw, None)

    return make


@pytest.fixture
def make_icl(make_image_folder, rng):
    """ICL-NUIM / Open3D layout: color/*.png, depth/*.png (mm), trajectory.log, intrinsics.json (Open3D)."""

    def make(frames: int = 5, size: tuple[int, int] = (32, 24), rgb_dir: str = "color", name: str = "icl") -> Written:
        w = make_image_folder(frames=frames, size=size, rgb_dir=rgb_dir, name=name)
        w.poses = random_poses(rng, frames)
        (w.root / "trajectory.log").write_text(log_text(w.poses))
        K = [20.0, 0, 0, 0, 21.0, 0, 15.5, 11.5, 1]  # column-major, Open3D style
        (w.root / "intrinsics.json").write_text(json.dumps({"width": size[0], "height": size[1], "intrinsic_matrix": K}))
        return w

    return make


@pytest.fixture
def make_pose_txt(make_image_folder, rng):
    """slambook layout: color/1.png.., depth/1.pgm.., pose.txt (tx ty tz qx qy qz qw)."""

    def make(frames: int = 4, name: str = "slam") -> Written:
        w = make_image_folder(frames=frames, rgb_dir="color", rgb_name="{}.png", depth_name="{}.pgm", name=name)
        # 1-based names as in slambook; rename so that 10 sorts after 9
        for sub, ext in (("color", ".png"), ("depth", ".pgm")):
            for i in reversed(range(frames)):
                (w.root / sub / f"{i}{ext}").rename(w.root / sub / f"{i + 1}{ext}")
        w.poses = random_poses(rng, frames)
        (w.root / "pose.txt").write_text("".join(quaternion_line(T) + "\n" for T in w.poses))
        return w

    return make


@pytest.fixture
def make_folder(make_image_folder):
    """Plain user folder: rgb/, depth/, intrinsics.json (flat keys), no poses."""

    def make(frames: int = 4, intrinsics: dict | None = None, name: str = "mine") -> Written:
        w = make_image_folder(frames=frames, name=name)
        data = intrinsics if intrinsics is not None else {"fx": 30.0, "fy": 31.0, "cx": 15.5, "cy": 11.5}
        (w.root / "intrinsics.json").write_text(json.dumps(data))
        return w

    return make


def tum_motion(t: np.ndarray) -> np.ndarray:
    """[len(t), 4, 4] c2w of a smooth motion: constant velocity and constant angular velocity about one
    axis, so that lerp + slerp between samples reproduces it exactly."""
    t = np.asarray(t, float) - 100.0
    T = np.tile(np.eye(4), (len(t), 1, 1))
    axis = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])
    T[:, :3, :3] = (Rotation.from_rotvec(np.outer(0.4 * t, axis)) * Rotation.from_euler("xyz", [0.2, -0.1, 1.0])).as_matrix()
    T[:, :3, 3] = np.array([1.0, 2.0, 0.5]) + np.outer(t, [0.3, -0.1, 0.05])
    return T


@pytest.fixture
def make_tum(tmp_path, rng):
    """TUM layout: rgb.txt, depth.txt, groundtruth.txt; returns (Written, rgb timestamps [F])."""

    def make(
        frames: int = 6,
        size: tuple[int, int] = (32, 24),
        gt_start: float = 99.0,
        gt_end: float = 110.0,
        with_gt: bool = True,
        name: str = "rgbd_dataset_freiburg1_test",
    ) -> tuple[Written, np.ndarray]:
        root = tmp_path / name
        rgb, raw = random_frames(rng, frames, *size, 5000.0)
        stamps = 100.0 + np.arange(frames) / 30.0 + rng.uniform(-0.002, 0.002, frames)
        depth_stamps = stamps + 0.004
        rgb_lines = ["# color images", "# file: 'test.bag'", "# timestamp filename"]
        depth_lines = ["# depth maps", "# file: 'test.bag'", "# timestamp filename"]
        for i in range(frames):
            write_rgb(root / "rgb" / f"{stamps[i]:.6f}.png", rgb[i])
            write_depth(root / "depth" / f"{depth_stamps[i]:.6f}.png", raw[i])
            rgb_lines.append(f"{stamps[i]:.6f} rgb/{stamps[i]:.6f}.png")
            depth_lines.append(f"{depth_stamps[i]:.6f} depth/{depth_stamps[i]:.6f}.png")
        # A depth image far from every rgb image must not be associated.
        write_depth(root / "depth" / "150.000000.png", raw[0])
        depth_lines.append("150.000000 depth/150.000000.png")
        (root / "rgb.txt").write_text("\n".join(rgb_lines) + "\n")
        (root / "depth.txt").write_text("\n".join(depth_lines) + "\n")
        if with_gt:
            gt_t = np.round(np.arange(gt_start, gt_end, 0.01), 4)
            lines = ["# ground truth trajectory", "# timestamp tx ty tz qx qy qz qw"]
            lines += [f"{t:.4f} {quaternion_line(T)}" for t, T in zip(gt_t, tum_motion(gt_t))]
            (root / "groundtruth.txt").write_text("\n".join(lines) + "\n")
        return Written(root, rgb, raw, tum_motion(stamps)), stamps

    return make
