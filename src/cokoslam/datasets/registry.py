"""The dataset registry: a plain dict from kind to loader, `load_dataset`, and `detect_kind`.

Every loader has the signature `load(path: Path, options: LoadOptions, **kind_specific_kwargs) ->
MultiAgentDataset`; single-sequence datasets come back as one agent (id 0).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from cokoslam.errors import DatasetError

from . import folder, icl, pose_txt, rosbag, tum
from ._io import find_intrinsics_file, image_size, list_images, require_dir
from .base import LoadOptions, MultiAgentDataset, Resize, split_into_agents
from .replica import AriaMultiagent, ReplicaMultiagent, agent_folders, read_synth_manifest

Loader = Callable[..., MultiAgentDataset]

DATASETS: dict[str, Loader] = {
    "replica_multiagent": ReplicaMultiagent.load,
    "aria_multiagent": AriaMultiagent.load,
    "tum": tum.load,
    "icl": icl.load,
    "pose_txt": pose_txt.load,
    "folder": folder.load,
    "rosbag": rosbag.load,
}


def known_kinds() -> str:
    return ", ".join(["auto", *DATASETS])


def load_dataset(
    kind: str,
    path: str | Path,
    *,
    resize: Resize = None,
    stride: int = 1,
    frame_limit: int | None = None,
    split_agents: int = 1,
    split_overlap: float = 0.3,
    **kwargs: object,
) -> MultiAgentDataset:
    """Load the dataset at `path` as `kind` ("auto": `detect_kind`). `resize` is (width, height), "WxH"
    or a factor in (0, 1]; `stride` keeps every k-th frame; `frame_limit` the first F after stride;
    `split_agents` > 1 makes a single sequence that many overlapping agents (`split_into_agents`).
    Other keyword arguments go to the loader (e.g. depth_scale=, fx=, fy=, cx=, cy=, max_dt=; the
    rosbag kind's topic options, `rosbag.OPTIONS`, are an error for any other kind)."""
    options = LoadOptions(resize=resize, stride=stride, frame_limit=frame_limit)
    path = Path(path)
    if kind == "auto":
        kind = detect_kind(path)
    loader = DATASETS.get(kind)
    if loader is None:
        raise DatasetError(f"{path}: unknown dataset kind {kind!r} (known kinds: {known_kinds()})")
    only_rosbag = sorted(k for k in kwargs if k in rosbag.OPTIONS)
    if only_rosbag and kind != "rosbag":
        raise DatasetError(f"{path}: {', '.join(only_rosbag)} apply to ROS bags only, but this is a {kind} dataset")
    ds = loader(path, options, **kwargs)
    return split_into_agents(ds, split_agents, split_overlap) if split_agents > 1 else ds


def detect_kind(path: str | Path) -> str:
    """Recognise a layout by its files, most specific first. A scene whose first frame is 512x512 is
    taken as AriaMultiagent (its layout is otherwise identical to ReplicaMultiagent's). A ROS bag
    (.bag, .mcap, .db3, a folder with metadata.yaml) or a folder holding only bags is `rosbag`."""
    if rosbag.is_bag(Path(path)):
        return "rosbag"
    root = require_dir(Path(path), "dataset folder")
    if read_synth_manifest(root) is not None:
        return "replica_multiagent"
    agents = agent_folders(root)
    if agents:
        first = list_images(agents[0] / "results", (".jpg", ".jpeg", ".png"), "rgb", prefix="frame")[0]
        size = image_size(first)
        aria = (AriaMultiagent.width, AriaMultiagent.height)
        return AriaMultiagent.kind if size == aria else ReplicaMultiagent.kind
    if (root / "rgb.txt").is_file() and (root / "depth.txt").is_file():
        return "tum"
    has_depth = (root / "depth").is_dir()
    if has_depth and (root / "pose.txt").is_file() and any((root / d).is_dir() for d in pose_txt.RGB_FOLDERS):
        return "pose_txt"
    if has_depth and any((root / d).is_dir() for d in icl.RGB_FOLDERS) and any(
        p.is_file() for p in root.glob("*.log")
    ):
        return "icl"
    if has_depth and (root / "rgb").is_dir() and find_intrinsics_file(root) is not None:
        return "folder"
    if rosbag.bags_in(root):
        return "rosbag"
    entries = sorted(p.name + ("/" if p.is_dir() else "") for p in root.iterdir() if not p.name.startswith("."))
    shown = ", ".join(entries[:8]) + (", ..." if len(entries) > 8 else "") if entries else "nothing"
    raise DatasetError(
        f"{root}: unrecognised dataset layout (contains {shown}); pass a kind (one of {', '.join(DATASETS)})"
    )


__all__ = ["DATASETS", "detect_kind", "known_kinds", "load_dataset"]
