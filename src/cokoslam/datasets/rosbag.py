"""ROS bags as RGB-D datasets, read with the pure-Python `rosbags` library.

    path          a ROS 1 `.bag`, a ROS 2 bag folder (metadata.yaml + .db3 or .mcap), a lone `.mcap`
                  or `.db3`, or a folder of such bags (agents in name order); `bags=[...]` names the
                  bags inside `path` instead
    colour        sensor_msgs/Image rgb8, bgr8, rgba8, bgra8, mono8; sensor_msgs/CompressedImage JPEG/PNG
    depth         sensor_msgs/Image 16UC1 (millimetres, or raw / depth_scale=) or 32FC1 (metres);
                  CompressedImage `compressedDepth` (a 12-byte header, then a PNG)
    intrinsics    K of the first sensor_msgs/CameraInfo beside the colour topic, or fx=, fy=, cx=, cy=
                  (images are not undistorted)
    ground truth  optional, camera-to-world of the camera (the optical frame: x right, y down, z forward):
                  gt_topic= a geometry_msgs/PoseStamped or nav_msgs/Odometry topic, or gt_frame= a TF
                  child frame (tf2_msgs/TFMessage on /tf and /tf_static, the chain from gt_parent_frame,
                  default the root of the frame's tree)

Topics: with rgb_topic/depth_topic unset, every colour and depth topic is found by message type and
encoding. Raw topics win over their `/compressed` and `/compressedDepth` twins, colour over mono8,
and a depth topic named `aligned...` over the others of its namespace (realsense-ros records both
`depth/image_rect_raw` and `aligned_depth_to_color/image_raw`). One colour and one depth topic left
make one agent; otherwise topics are grouped by their first name component (`/robot1/...`), one
agent per namespace, each needing exactly one of each. Anything else is a DatasetError naming the
candidates. Each topic option takes one name (the same for every bag, or resolved in each agent's
namespace when it has no leading `/`, for gt_topic) or a list with one name per agent.

Association: by header stamp (the bag's receive time where a header stamp is 0), nearest first,
each rgb and depth message used once, within `max_dt` seconds (0.02), as TUM's associate.py; the
ground truth is interpolated at the rgb stamps (linear / slerp) when a sample lies within
`pose_max_dt` (0.05 s), and frames without one are dropped with a note.

Reading: loading scans the bag once, keeping per message only its receive time and header stamp
(decoded from the message's first bytes, without deserialising the image). A frame is read on
access by its receive time through the reader's own index, so memory stays bounded by one chunk
of the bag whatever its length.

This module is the loader (`load`, the registry's entry) and the kind's public names; the parts,
by job, live in `datasets/_rosbag/`: `bag` (finding bags, one bag opened lazily), `decode` (message
types; Image, CompressedImage, compressedDepth, poses), `inventory` (one scan of a bag, `coko
dataset info`'s table), `topics` (choosing the topics), `ground_truth` (PoseStamped, Odometry, TF
chains), `sequence` (the lazy per-agent sequence).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from cokoslam.errors import DatasetError
from cokoslam.types import Intrinsics

from ._io import make_intrinsics
from .base import LoadOptions, MultiAgentDataset
from .tum import associate
from ._rosbag.bag import BAG_SUFFIXES, Bag, bag_paths, bags_in, header_stamp_ns, is_bag
from ._rosbag.decode import (
    CAMERA_INFO, COLOR_ENCODINGS, COMPRESSED, DEPTH_ENCODINGS, DEPTH_SCALE, HEADER_TYPES, IMAGE, ODOMETRY, POSE, TF,
    decode_depth, decode_rgb,
)
from ._rosbag.ground_truth import ground_truth
from ._rosbag.inventory import Inventory, Stream, format_inventory, scan
from ._rosbag.sequence import BagRGBDSequence
from ._rosbag.topics import TopicOption, choose_camera_info, choose_streams, namespace, per_agent, require_topic

logger = logging.getLogger(__name__)

__all__ = [
    "BAG_SUFFIXES", "CAMERA_INFO", "COLOR_ENCODINGS", "COMPRESSED", "DEPTH_ENCODINGS", "DEPTH_SCALE", "HEADER_TYPES", "IMAGE",
    "ODOMETRY", "OPTIONS", "POSE", "TF", "Bag", "BagRGBDSequence", "Inventory", "Stream", "TopicOption", "bags_in",
    "choose_camera_info", "choose_streams", "decode_depth", "decode_rgb", "format_inventory", "ground_truth",
    "header_stamp_ns", "is_bag", "load", "namespace", "scan", "scan_bags",
]

# Loader options only this kind takes (the registry rejects them for other kinds; max_dt and
# pose_max_dt mean the same for tum).
OPTIONS = ("rgb_topic", "depth_topic", "camera_info_topic", "gt_topic", "gt_frame", "gt_parent_frame", "bags")


def _intrinsics(inv: Inventory, rgb: str, info_topic: str | None, camera: tuple | None) -> tuple[Intrinsics, str]:
    stream = inv.streams[rgb]
    path = inv.bag.path
    if stream.width is None or stream.height is None:
        raise DatasetError(f"{path}: {rgb}: cannot decode its first image to find its size")
    if camera is not None:
        return make_intrinsics(*camera, stream.width, stream.height, path), "given fx, fy, cx, cy"
    if info_topic is None:
        info_topic = choose_camera_info(inv, rgb)
        if info_topic is None:
            have = inv.of_role("camera_info")
            raise DatasetError(f"{path}: no CameraInfo beside {rgb} (CameraInfo topics: {', '.join(have) or 'none'}); "
                               "name one with camera_info_topic or give fx, fy, cx, cy")
    require_topic(inv, info_topic, ("camera_info",), "camera_info_topic")
    msg = inv.camera_info.get(info_topic)
    if msg is None:
        raise DatasetError(f"{path}: camera_info_topic {info_topic} has no messages")
    K = np.asarray(msg.k if hasattr(msg, "k") else msg.K, dtype=np.float64).reshape(3, 3)
    if (int(msg.width), int(msg.height)) not in ((0, 0), (stream.width, stream.height)):
        raise DatasetError(f"{path}: {info_topic} is for {msg.width}x{msg.height} images but {rgb} is {stream.width}x{stream.height}")
    return make_intrinsics(K[0, 0], K[1, 1], K[0, 2], K[1, 2], stream.width, stream.height, path), f"CameraInfo {info_topic}"


def _resolve(name: str | None, ns: str) -> str | None:
    """A topic name without a leading slash is taken inside the agent's namespace."""
    if name is None or name.startswith("/"):
        return name
    return f"{ns.rstrip('/')}/{name}"


def scan_bags(path: Path, bags: Sequence[str] | None = None) -> list[Inventory]:
    """The `Inventory` of each bag at `path` (one bag, a folder of bags, or `bags` inside it)."""
    return [scan(Bag(p)) for p in bag_paths(Path(path), bags)]


def load(
    path: Path,
    options: LoadOptions = LoadOptions(),
    *,
    rgb_topic: TopicOption = None,
    depth_topic: TopicOption = None,
    camera_info_topic: TopicOption = None,
    gt_topic: TopicOption = None,
    gt_frame: TopicOption = None,
    gt_parent_frame: str | None = None,
    max_dt: float = 0.02,
    pose_max_dt: float = 0.05,
    bags: Sequence[str] | None = None,
    depth_scale: float | None = None,
    fx: float | None = None,
    fy: float | None = None,
    cx: float | None = None,
    cy: float | None = None,
    inventories: list[Inventory] | None = None,
) -> MultiAgentDataset:
    """Every agent of the bag(s) at `path` (the options: see the module docstring). `inventories`:
    `scan_bags(path, bags)` already made (the CLI prints them first), else the bags are scanned here."""
    path = Path(path)
    if not (max_dt > 0 and pose_max_dt > 0):
        raise ValueError(f"max_dt and pose_max_dt must be positive, got {max_dt}, {pose_max_dt}")
    scale = DEPTH_SCALE if depth_scale is None else float(depth_scale)
    if not (np.isfinite(scale) and scale > 0):
        raise ValueError(f"depth_scale must be positive, got {depth_scale}")
    given = [v is not None for v in (fx, fy, cx, cy)]
    if any(given) and not all(given):
        raise ValueError("give all of fx, fy, cx, cy or none of them")
    camera = (fx, fy, cx, cy) if all(given) else None

    if inventories is None:
        inventories = scan_bags(path, bags)
    plans = [(inv, rgb, depth) for inv in inventories for rgb, depth in choose_streams(inv, rgb_topic, depth_topic)]
    n = len(plans)
    infos = per_agent(camera_info_topic, n, "camera_info_topic", path)
    gts, frames = per_agent(gt_topic, n, "gt_topic", path), per_agent(gt_frame, n, "gt_frame", path)

    agents, world, notes, dropped_notes = {}, {}, [], []
    for agent_id, ((inv, rgb, depth), info, gt, frame) in enumerate(zip(plans, infos, gts, frames)):
        seq, text, dropped = _agent(agent_id, inv, rgb, depth, info, _resolve(gt, namespace(rgb)), frame,
                                    gt_parent_frame, camera, scale, max_dt, pose_max_dt, options)
        agents[agent_id] = seq
        notes.append(text)
        dropped_notes += dropped
        if seq.world_from_first is not None:
            world[agent_id] = seq.world_from_first
    name = path.stem if len(inventories) == 1 else path.name
    return MultiAgentDataset(name=name, agents=agents, gt_world_from_agent=world if len(world) == len(agents) else None,
                             kind="rosbag", path=path, notes=(*notes, *dropped_notes))


def _agent(agent_id: int, inv: Inventory, rgb: str, depth: str, info: str | None, gt: str | None, frame: str | None,
           gt_parent: str | None, camera: tuple | None, scale: float, max_dt: float, pose_max_dt: float,
           options: LoadOptions) -> tuple[BagRGBDSequence, str, list[str]]:
    """One agent: associate, find intrinsics and ground truth -> (sequence, summary line, drop notes)."""
    bag = inv.bag.path
    r, d = inv.streams[rgb], inv.streams[depth]
    if r.stamp_ns is None or d.stamp_ns is None:
        raise DatasetError(f"{bag}: {rgb if r.stamp_ns is None else depth} has no messages")
    pairs = associate(r.stamp_ns * 1e-9, d.stamp_ns * 1e-9, max_dt)
    if not pairs:
        raise DatasetError(f"{bag}: no {depth} message within {max_dt} s of any {rgb} message "
                           f"(rgb {r.stamp_ns.min() * 1e-9:.3f}-{r.stamp_ns.max() * 1e-9:.3f} s, "
                           f"depth {d.stamp_ns.min() * 1e-9:.3f}-{d.stamp_ns.max() * 1e-9:.3f} s); raise max_dt?")
    i, j = np.array(pairs).T
    keys = np.stack([r.receive_ns[i], r.stamp_ns[i], d.receive_ns[j], d.stamp_ns[j]], axis=1)  # [N, 4]
    worst = float(np.abs(r.stamp_ns[i] - d.stamp_ns[j]).max()) * 1e-6
    label = f"agent {agent_id} ({bag.name} {namespace(rgb)})"
    text = (f"{label}: rgb {rgb} + depth {depth}: {len(pairs)} pairs within {max_dt} s (max |dt| {worst:.1f} ms), "
            f"{len(r.stamp_ns) - len(pairs)} rgb and {len(d.stamp_ns) - len(pairs)} depth unpaired")
    intrinsics, source = _intrinsics(inv, rgb, info, camera)
    text += f"; intrinsics from {source}"
    poses, dropped_notes = None, []
    if gt is not None or frame is not None:
        poses, covered, what = ground_truth(inv, gt, frame, gt_parent, keys[:, 1], pose_max_dt)
        if not covered.any():
            raise DatasetError(f"{bag}: ground truth {what}: no pose within {pose_max_dt} s of any frame of {rgb}")
        text += f"; GT {what}"
        dropped = int((~covered).sum())
        if dropped:
            message = f"{label}: {dropped} of {len(keys)} frames dropped: no ground-truth pose within {pose_max_dt} s"
            logger.warning("%s: %s", bag, message)
            dropped_notes.append(message)
            keys, poses = keys[covered], poses[covered]
    else:
        candidates = inv.of_role("pose") + inv.of_role("odometry") + (["TF (gt_frame=...)"] if inv.tf else [])
        text += "; GT none" + (f" (candidates: {', '.join(candidates)}; set gt_topic or gt_frame)" if candidates else "")
    ns = namespace(rgb)
    name = bag.stem if ns == "/" else f"{bag.stem}{ns.replace('/', ':')}"
    seq = BagRGBDSequence(name, inv.bag, (rgb, depth), (r.msgtype, d.msgtype), keys, intrinsics, scale,
                          world_poses=poses, options=options)
    _check_first_frame(seq)
    return seq, text, dropped_notes


def _check_first_frame(seq: BagRGBDSequence) -> None:
    """Read frame 0 at load time: undecodable messages fail early, an implausible depth scale warns."""
    _, depth = seq.read_native(0)
    valid = depth[depth > 0]
    if valid.size == 0:
        logger.warning("%s: %s: first depth image has no valid pixels", seq.bag.path, seq.topics[1])
        return
    median = float(np.median(valid))
    if not 0.05 <= median <= 20.0:
        logger.warning("%s: %s: median depth of the first frame is %.3g m with depth_scale %g; is the scale wrong?",
                       seq.bag.path, seq.topics[1], median, seq.depth_scale)
