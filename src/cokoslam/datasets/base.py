"""The dataset contract: what every loader returns, and the one file-backed implementation they share.

- `RGBDDataset` (Protocol): one camera's sequence: `name`, `intrinsics` (after resize), `len()`,
  `ds[i] -> RGBDFrame` (lazy: files are read on access), `gt_poses` [F, 4, 4] camera-to-world
  relative to the sequence's first frame (gt_poses[0] == I) or None, `timestamps` [F] or None.
- `FileRGBDSequence`: lists of rgb/depth files + depth scale + intrinsics + optional poses, with the
  load options (resize, stride, frame_limit) applied.
- `MultiAgentDataset`: agents 0..n-1 and, for evaluation only, where each agent's first frame sits in
  the common ground-truth world.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics, RGBDFrame

from ._io import read_depth_raw, read_rgb

logger = logging.getLogger(__name__)

# Median valid depth of the first frame outside this range (metres) suggests a wrong depth scale.
PLAUSIBLE_MEDIAN_DEPTH_M = (0.05, 20.0)
COMMON_DEPTH_SCALES = (1000.0, 5000.0, 6553.5, 10000.0, 1.0)

Resize = tuple[int, int] | list[int] | float | str | None


@runtime_checkable
class RGBDDataset(Protocol):
    """One RGB-D sequence (one agent). Frames are read lazily, one file pair per `__getitem__`."""

    name: str
    intrinsics: Intrinsics  # after resize
    gt_poses: np.ndarray | None  # [F, 4, 4] float64 c2w relative to frame 0 (gt_poses[0] == I); evaluation only
    timestamps: np.ndarray | None  # [F] float64 seconds

    def __len__(self) -> int: ...

    def __getitem__(self, index: int) -> RGBDFrame: ...


@dataclass(frozen=True)
class LoadOptions:
    """Options every loader applies, in this order: stride (every k-th frame), frame_limit (the first
    F frames after stride), resize (a target `(width, height)`, a `"WxH"` string, or a factor in (0, 1])."""

    resize: Resize = None
    stride: int = 1
    frame_limit: int | None = None

    def __post_init__(self) -> None:
        if isinstance(self.stride, bool) or not isinstance(self.stride, int) or self.stride < 1:
            raise ValueError(f"stride must be an integer >= 1, got {self.stride!r}")
        if self.frame_limit is not None and (
            isinstance(self.frame_limit, bool) or not isinstance(self.frame_limit, int) or self.frame_limit < 1
        ):
            raise ValueError(f"frame_limit must be None or an integer >= 1, got {self.frame_limit!r}")
        if self.resize is not None:
            _parse_resize(self.resize)  # fail early on a malformed value

    def target_size(self, width: int, height: int) -> tuple[int, int]:
        """(width, height) after resize of a `width` x `height` image; only downscaling is allowed."""
        if self.resize is None:
            return width, height
        spec = _parse_resize(self.resize)
        if isinstance(spec, float):
            target = (max(1, round(width * spec)), max(1, round(height * spec)))
        else:
            target = spec
        if target[0] > width or target[1] > height:
            raise ValueError(f"resize only downscales: {target[0]}x{target[1]} is larger than {width}x{height}")
        return target


def _parse_resize(value: Resize) -> tuple[int, int] | float:
    if isinstance(value, str):
        parts = value.lower().split("x")
        if len(parts) != 2 or not all(p.strip().isdigit() for p in parts):
            raise ValueError(f"resize must look like '320x240', got {value!r}")
        value = (int(parts[0]), int(parts[1]))
    if isinstance(value, list):  # from YAML
        value = tuple(value)
    if isinstance(value, tuple):
        if len(value) != 2 or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in value):
            raise ValueError(f"resize must be (width, height) with positive integers, got {value!r}")
        return value
    if isinstance(value, (int, float)) and not isinstance(value, bool) and 0.0 < float(value) <= 1.0:
        return float(value)
    raise ValueError(f"resize must be (width, height), 'WxH' or a factor in (0, 1], got {value!r}")


class FileRGBDSequence:
    """An RGB-D sequence stored as one rgb and one depth image file per frame.

    rgb_paths, depth_paths: the full sequence, paired by position (stride/frame_limit applied here).
    depth_scale: metres = stored uint16 value / depth_scale; 0 stays invalid.
    intrinsics: of the images as stored (before resize).
    world_poses: [N, 4, 4] camera-to-world in the file's own world frame, or None. They are exposed
        as `gt_poses` relative to the first kept frame; `world_from_first` keeps that frame's pose.
    timestamps: [N] seconds, or None.
    warn_depth_scale: warn when the first frame's median depth is implausible (a loader of several
        sequences sharing one depth scale warns for the first suspect one only); the finding is kept
        in `depth_scale_suspect` either way.
    """

    def __init__(
        self,
        name: str,
        rgb_paths: list[Path],
        depth_paths: list[Path],
        depth_scale: float,
        intrinsics: Intrinsics,
        *,
        world_poses: np.ndarray | None = None,
        timestamps: np.ndarray | None = None,
        options: LoadOptions = LoadOptions(),
        warn_depth_scale: bool = True,
    ) -> None:
        if not rgb_paths:
            raise DatasetError(f"{name}: no frames")
        if len(rgb_paths) != len(depth_paths):
            raise DatasetError(
                f"{depth_paths[0].parent if depth_paths else name}: {len(rgb_paths)} rgb images but "
                f"{len(depth_paths)} depth images"
            )
        if not (np.isfinite(depth_scale) and depth_scale > 0):
            raise ValueError(f"depth_scale must be positive, got {depth_scale}")
        if world_poses is not None and world_poses.shape != (len(rgb_paths), 4, 4):
            raise ValueError(f"world_poses must be [{len(rgb_paths)}, 4, 4], got {world_poses.shape}")
        if timestamps is not None and len(timestamps) != len(rgb_paths):
            raise ValueError(f"timestamps must have {len(rgb_paths)} entries, got {len(timestamps)}")

        keep = np.arange(0, len(rgb_paths), options.stride)[: options.frame_limit]  # [F] source indices
        self.name = name
        self.source_indices = keep
        self.depth_scale = float(depth_scale)
        self.native_intrinsics = intrinsics
        width, height = options.target_size(intrinsics.width, intrinsics.height)
        self.intrinsics = intrinsics if (width, height) == (intrinsics.width, intrinsics.height) else (
            intrinsics.scaled(width, height)
        )
        self._rgb_paths = [rgb_paths[i] for i in keep]
        self._depth_paths = [depth_paths[i] for i in keep]

        self.world_from_first: np.ndarray | None = None  # [4, 4]; evaluation only
        self.gt_poses: np.ndarray | None = None  # [F, 4, 4]
        if world_poses is not None:
            kept = np.asarray(world_poses, dtype=np.float64)[keep]
            self.world_from_first = kept[0].copy()
            relative = invert(kept[0]) @ kept
            relative[0] = np.eye(4)  # exactly, not up to round-off
            self.gt_poses = _read_only(relative)
            self.world_from_first.setflags(write=False)
        self.timestamps = None if timestamps is None else _read_only(np.asarray(timestamps, np.float64)[keep])

        self.depth_scale_suspect = self._check_first_frame(warn_depth_scale)

    def __len__(self) -> int:
        return len(self._rgb_paths)

    def __iter__(self) -> Iterator[RGBDFrame]:
        return (self[i] for i in range(len(self)))

    def __getitem__(self, index: int) -> RGBDFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        index %= len(self)
        rgb, depth = self._read_native(index)
        if (self.intrinsics.width, self.intrinsics.height) != (rgb.shape[1], rgb.shape[0]):
            size = (self.intrinsics.width, self.intrinsics.height)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            # Nearest keeps every depth a measured one: averaging across an edge would invent
            # surfaces floating between foreground and background. The _EXACT variant samples at
            # pixel centres, the convention Intrinsics.scaled assumes.
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)
        return RGBDFrame(
            index=index,
            rgb=rgb,
            depth=depth,
            intrinsics=self.intrinsics,
            gt_pose=None if self.gt_poses is None else self.gt_poses[index].copy(),
            timestamp=None if self.timestamps is None else float(self.timestamps[index]),
        )

    def rgb_path(self, index: int) -> Path:
        return self._rgb_paths[index]

    def depth_path(self, index: int) -> Path:
        return self._depth_paths[index]

    def _read_native(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """rgb [H, W, 3] uint8 and depth [H, W] float32 metres at the stored size, sizes checked."""
        rgb_path, depth_path = self._rgb_paths[index], self._depth_paths[index]
        rgb = read_rgb(rgb_path)
        raw = read_depth_raw(depth_path)
        if rgb.shape[:2] != raw.shape:
            raise DatasetError(
                f"{depth_path}: depth is {raw.shape[1]}x{raw.shape[0]} but rgb {rgb_path.name} is "
                f"{rgb.shape[1]}x{rgb.shape[0]}"
            )
        native = self.native_intrinsics
        if (rgb.shape[1], rgb.shape[0]) != (native.width, native.height):
            raise DatasetError(
                f"{rgb_path}: image is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for "
                f"{native.width}x{native.height}"
            )
        return rgb, raw.astype(np.float32) / np.float32(self.depth_scale)

    def _check_first_frame(self, warn_depth_scale: bool) -> bool:
        """Read frame 0 once at load time: bad files fail early, and a wrong depth scale is flagged.
        Returns True when the median depth is implausible (warned about if `warn_depth_scale`)."""
        _, depth = self._read_native(0)
        valid = depth[depth > 0]
        if valid.size == 0:
            logger.warning("%s: first depth image has no valid pixels", self._depth_paths[0])
            return False
        median = float(np.median(valid))
        low, high = PLAUSIBLE_MEDIAN_DEPTH_M
        if low <= median <= high:
            return False
        if not warn_depth_scale:
            return True
        raw_median = median * self.depth_scale
        plausible = [s for s in COMMON_DEPTH_SCALES if low <= raw_median / s <= high]
        suggestion = min(plausible, key=lambda s: abs(np.log(raw_median / s / 2.0))) if plausible else raw_median / 2.0
        logger.warning(
            "%s: median depth of the first frame is %.3g m with depth_scale %g; is the scale wrong? "
            "depth_scale=%g would give %.3g m",
            self._depth_paths[0], median, self.depth_scale, suggestion, raw_median / suggestion,
        )
        return True


def _read_only(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array


@dataclass(frozen=True)
class HeldOutViews:
    """One agent's test views (AriaMultiagent's novel views; `coko synth` writes them): frames never
    given to the agent, at ground-truth poses off its path. EVALUATION ONLY.

    frames: the test images (the dataset's resize applied; no stride or frame limit).
    world_poses: [T, 4, 4] camera-to-world in the dataset's ground-truth world frame.
    source_frames: [T] index (before stride) of the path frame each view was drawn next to, so an
        evaluation of a run that used only part of the path can keep the views of that part.
    """

    frames: RGBDDataset
    world_poses: np.ndarray
    source_frames: np.ndarray

    def __post_init__(self) -> None:
        if self.world_poses.shape != (len(self.frames), 4, 4) or self.source_frames.shape != (len(self.frames),):
            raise ValueError(f"held-out views: {len(self.frames)} frames, poses {self.world_poses.shape}, "
                             f"source frames {self.source_frames.shape}")


@dataclass(frozen=True)
class MultiAgentDataset:
    """Agents 0..n-1 (sorted folder order) of one scene, each an `RGBDDataset` in its own frame.

    gt_world_from_agent[i]: [4, 4] pose of agent i's first frame in the common ground-truth world.
    EVALUATION ONLY: nothing in the live path (agents, server, registration, merge) may read it;
    agents start without any knowledge of each other's poses.
    """

    name: str
    agents: dict[int, RGBDDataset]
    gt_world_from_agent: dict[int, np.ndarray] | None = None
    kind: str = ""
    path: Path | None = None
    notes: tuple[str, ...] = ()  # loader remarks that `describe` prints (e.g. dropped frames)
    test_views: dict[int, HeldOutViews] | None = None  # per agent, where the dataset has them (evaluation only)

    def __post_init__(self) -> None:
        if sorted(self.agents) != list(range(len(self.agents))):
            raise ValueError(f"agent ids must be 0..n-1, got {sorted(self.agents)}")
        if self.gt_world_from_agent is not None and sorted(self.gt_world_from_agent) != sorted(self.agents):
            raise ValueError("gt_world_from_agent must have one transform per agent")
        if self.test_views is not None and not set(self.test_views) <= set(self.agents):
            raise ValueError(f"test views of unknown agents {sorted(set(self.test_views) - set(self.agents))}")

    def relative_gt(self, agent_a: int, agent_b: int) -> np.ndarray:
        """[4, 4] T_a<-b: maps points in agent b's first-frame frame to agent a's (evaluation only)."""
        if self.gt_world_from_agent is None:
            raise DatasetError(f"{self.path or self.name}: no ground-truth transforms between agents")
        for agent in (agent_a, agent_b):
            if agent not in self.gt_world_from_agent:
                raise ValueError(f"no agent {agent} in {self.name} (agents {sorted(self.agents)})")
        return invert(self.gt_world_from_agent[agent_a]) @ self.gt_world_from_agent[agent_b]


def single_agent(kind: str, path: Path, sequence: FileRGBDSequence, notes: tuple[str, ...] = ()) -> MultiAgentDataset:
    """A one-sequence dataset as a one-agent MultiAgentDataset (agent 0 is the sequence's own frame)."""
    world = None if sequence.world_from_first is None else {0: sequence.world_from_first}
    return MultiAgentDataset(
        name=sequence.name, agents={0: sequence}, gt_world_from_agent=world, kind=kind, path=path,
        notes=notes,
    )


def split_into_agents(ds: MultiAgentDataset, parts: int, overlap: float) -> MultiAgentDataset:
    """One recorded sequence as `parts` agents on consecutive, overlapping stretches of it.

    The parts have equal length, the first starting at the first frame and the last ending at the
    last, with about `overlap` of each part shared with the next, so consecutive agents see the same places. Each part starts at its own origin (its
    first frame), exactly as separate agents would: nothing tells the server where they are
    relative to each other; the ground-truth transforms are kept for evaluation only.
    """
    if parts == 1:
        return ds
    if len(ds.agents) != 1:
        raise DatasetError(f"{ds.path or ds.name}: split_agents needs a single-sequence dataset, it has {len(ds.agents)} agents")
    if not 0.0 <= overlap < 1.0:
        raise ValueError(f"split_overlap must be in [0, 1), got {overlap}")
    seq = ds.agents[0]
    if not isinstance(seq, FileRGBDSequence):
        raise DatasetError(f"{ds.path or ds.name}: cannot split a {type(seq).__name__}")
    n = len(seq)
    length = int(round(n / (parts - (parts - 1) * overlap)))
    step = (n - length) / (parts - 1)  # equal parts, the last one ending at the last frame
    if step < 1 or length < 2:
        raise DatasetError(f"{ds.path or ds.name}: {n} frames are too few for {parts} agents with overlap {overlap}")
    world = None if seq.gt_poses is None else seq.world_from_first @ seq.gt_poses  # [F, 4, 4] file world frame
    size = (seq.intrinsics.width, seq.intrinsics.height)
    agents, world_from_agent = {}, {}
    for k in range(parts):
        lo = int(round(k * step))
        hi = lo + length
        part = FileRGBDSequence(
            f"{seq.name}[{lo}:{hi}]",
            [seq.rgb_path(i) for i in range(lo, hi)],
            [seq.depth_path(i) for i in range(lo, hi)],
            seq.depth_scale,
            seq.native_intrinsics,
            world_poses=None if world is None else world[lo:hi],
            timestamps=None if seq.timestamps is None else seq.timestamps[lo:hi],
            options=LoadOptions(resize=size if size != (seq.native_intrinsics.width, seq.native_intrinsics.height) else None),
        )
        agents[k] = part
        if part.world_from_first is not None:
            world_from_agent[k] = part.world_from_first
    notes = (*ds.notes, f"split into {parts} agents ({overlap:.0%} overlap): " + ", ".join(a.name for a in agents.values()))
    return MultiAgentDataset(name=f"{ds.name} split {parts}", agents=agents, gt_world_from_agent=world_from_agent or None,
                             kind=ds.kind, path=ds.path, notes=notes)
