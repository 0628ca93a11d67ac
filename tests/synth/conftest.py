"""Shared synthetic datasets for the tests in this folder, generated once per session and read
back from disk the way a loader would (cv2 for the images, numpy.loadtxt for the poses)."""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from cokoslam.synth import generate_dataset


@dataclass
class OnDisk:
    root: Path
    manifest: dict
    K: np.ndarray  # [3, 3]
    poses: list[np.ndarray]  # per agent [F, 4, 4] camera-to-world, read from traj.txt

    def depth(self, agent: int, i: int) -> np.ndarray:  # [H, W] metres, 0 = invalid
        png = cv2.imread(str(self.root / f"agent_{agent}/results/depth{i:06d}.png"), cv2.IMREAD_UNCHANGED)
        assert png is not None and png.dtype == np.uint16
        return png.astype(np.float64) / 6553.5

    def rgb(self, agent: int, i: int) -> np.ndarray:  # [H, W, 3] uint8 RGB
        bgr = cv2.imread(str(self.root / f"agent_{agent}/results/frame{i:06d}.jpg"), cv2.IMREAD_COLOR)
        assert bgr is not None
        return bgr[:, :, ::-1]


def read(root: Path) -> OnDisk:
    manifest = json.loads((root / "manifest.json").read_text())
    K = np.array([[manifest["fx"], 0, manifest["cx"]], [0, manifest["fy"], manifest["cy"]], [0, 0, 1.0]])
    poses = [np.loadtxt(root / a["folder"] / "traj.txt").reshape(-1, 4, 4) for a in manifest["agents"]]
    return OnDisk(root, manifest, K, poses)


@pytest.fixture(scope="session")
def small(tmp_path_factory) -> OnDisk:
    """2 agents x 40 frames at 96x72."""
    root = tmp_path_factory.mktemp("synth") / "small"
    generate_dataset(root, agents=2, frames=40, width=96, height=72, seed=0, progress=False)
    return read(root)


@pytest.fixture(scope="session")
def full_size(tmp_path_factory) -> OnDisk:
    """2 agents x 6 frames at the default 320x240."""
    root = tmp_path_factory.mktemp("synth") / "full"
    generate_dataset(root, agents=2, frames=6, seed=0, progress=False)
    return read(root)


@pytest.fixture(scope="session")
def read_dataset():
    """The reader above, for tests that generate their own dataset."""
    return read
