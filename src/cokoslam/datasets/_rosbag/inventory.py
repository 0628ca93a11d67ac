"""What a bag holds, from one scan: topics with counts, encodings and message times, the TF edges,
the first CameraInfo of each topic; and the table `coko dataset info` prints."""

from __future__ import annotations

import struct
from dataclasses import dataclass, field

import cv2
import numpy as np

from cokoslam.errors import DatasetError

from .bag import Bag, header_stamp_ns
from .decode import CAMERA_INFO, COLOR_ENCODINGS, COMPRESSED, DEPTH_ENCODINGS, HEADER_TYPES, IMAGE, ODOMETRY, POSE, TF, pose_matrix, stamp_ns


@dataclass
class Stream:
    """One topic: what its first message says and, for header-carrying types, every message's times."""

    topic: str
    msgtype: str
    count: int
    receive_ns: np.ndarray | None = None  # [N] int64, the key a message is read back by
    stamp_ns: np.ndarray | None = None  # [N] int64 header stamps (receive time where the stamp is 0)
    encoding: str | None = None  # Image.encoding or CompressedImage.format
    width: int | None = None
    height: int | None = None
    poses: np.ndarray | None = None  # [N, 4, 4] PoseStamped / Odometry

    @property
    def role(self) -> str:
        """rgb, depth, unsupported (an image of another encoding), or the message kind."""
        if self.msgtype == IMAGE:
            return "rgb" if self.encoding in COLOR_ENCODINGS else "depth" if self.encoding in DEPTH_ENCODINGS else "unsupported"
        if self.msgtype == COMPRESSED:
            fmt = (self.encoding or "").lower()
            if "compresseddepth" in fmt:
                return "depth"
            prefix = fmt.split(";")[0].strip() if ";" in fmt else ""
            if any(k in fmt for k in ("jpeg", "jpg", "png")) and prefix in ("", *COLOR_ENCODINGS):
                return "rgb"
            return "unsupported"
        return {CAMERA_INFO: "camera_info", POSE: "pose", ODOMETRY: "odometry", TF: "tf"}.get(self.msgtype, "other")

    def rate_hz(self) -> float | None:
        if self.stamp_ns is None or len(self.stamp_ns) < 2:
            return None
        span = (int(self.stamp_ns.max()) - int(self.stamp_ns.min())) * 1e-9
        return (len(self.stamp_ns) - 1) / span if span > 0 else None


@dataclass
class Inventory:
    """What a bag holds: topics with counts, encodings and times; the TF edges; its CameraInfo."""

    bag: Bag
    version: str  # "ROS 1" / "ROS 2"
    streams: dict[str, Stream]
    tf: dict[tuple[str, str], list[tuple[int, np.ndarray]]] = field(default_factory=dict)  # (parent, child) -> [(ns, T)]
    tf_static: dict[tuple[str, str], np.ndarray] = field(default_factory=dict)
    camera_info: dict[str, object] = field(default_factory=dict)  # topic -> first CameraInfo message

    def of_role(self, role: str) -> list[str]:
        return sorted(t for t, s in self.streams.items() if s.role == role)


def scan(bag: Bag) -> Inventory:
    """Read the bag once: per header-carrying message its times (images are not deserialised, except
    the first of each topic), every pose, TF transform, and the first CameraInfo of each topic."""
    reader = bag.reader()
    ros2 = bag.ros2
    streams = {
        topic: Stream(topic, info.msgtype or "?", int(info.msgcount)) for topic, info in reader.topics.items()
    }
    wanted = [t for t, s in streams.items() if s.msgtype in (*HEADER_TYPES, TF)]
    times: dict[str, list[tuple[int, int]]] = {t: [] for t in wanted}
    poses: dict[str, list[np.ndarray]] = {t: [] for t in wanted}
    inv = Inventory(bag, "ROS 2" if ros2 else "ROS 1", streams)
    for topic, msgtype, ns, raw in bag.iterate(wanted):
        stream = streams[topic]
        if msgtype == TF:
            msg = bag.deserialize(raw, msgtype, topic)
            for tr in msg.transforms:
                edge = (tr.header.frame_id.lstrip("/"), tr.child_frame_id.lstrip("/"))
                T = pose_matrix(tr.transform.translation, tr.transform.rotation)
                if topic.endswith("tf_static"):
                    inv.tf_static[edge] = T
                else:
                    inv.tf.setdefault(edge, []).append((stamp_ns(tr.header) or ns, T))
            continue
        try:
            stamp = header_stamp_ns(raw, ros2)
        except struct.error:
            raise DatasetError(f"{bag.path}: {topic}: message of {len(raw)} bytes is too short for a {msgtype}") from None
        times[topic].append((ns, stamp or ns))
        first = len(times[topic]) == 1
        if msgtype in (IMAGE, COMPRESSED) and first:
            msg = bag.deserialize(raw, msgtype, topic)
            if msgtype == IMAGE:
                stream.encoding, stream.width, stream.height = msg.encoding, int(msg.width), int(msg.height)
            else:
                stream.encoding = msg.format
                data = np.asarray(msg.data, dtype=np.uint8)
                if stream.role == "depth":
                    data = data[12:] if data[12:16].tobytes() == b"\x89PNG" else data
                image = cv2.imdecode(data, cv2.IMREAD_UNCHANGED)
                if image is not None:
                    stream.height, stream.width = image.shape[:2]
        elif msgtype == CAMERA_INFO and first:
            inv.camera_info[topic] = bag.deserialize(raw, msgtype, topic)
        elif msgtype in (POSE, ODOMETRY):
            msg = bag.deserialize(raw, msgtype, topic)
            pose = msg.pose if msgtype == POSE else msg.pose.pose
            poses[topic].append(pose_matrix(pose.position, pose.orientation))
    for topic, pairs in times.items():
        if pairs:
            arr = np.array(pairs, dtype=np.int64)
            streams[topic].receive_ns, streams[topic].stamp_ns = arr[:, 0], arr[:, 1]
        if poses[topic]:
            streams[topic].poses = np.stack(poses[topic])
    return inv


def format_inventory(inv: Inventory) -> str:
    """A table of the bag's topics: type, count, rate, encoding, size, and what the loader takes them for."""
    lines = [f"bag: {inv.bag.path} ({inv.version}), {len(inv.streams)} topics"]
    width = max([len(t) for t in inv.streams] + [5])
    lines.append(f"  {'topic':<{width}}  {'type':<30} {'count':>6} {'rate':>9}  {'encoding':<26} {'size':<9} role")
    for topic in sorted(inv.streams):
        s = inv.streams[topic]
        rate = s.rate_hz()
        size = f"{s.width}x{s.height}" if s.width else ""
        lines.append(f"  {topic:<{width}}  {s.msgtype:<30} {s.count:>6} {'' if rate is None else f'{rate:.1f} Hz':>9}  "
                     f"{s.encoding or '':<26} {size:<9} {s.role}")
    edges = sorted(set(inv.tf) | set(inv.tf_static))
    if edges:
        lines.append("  TF frames (parent -> child): " + ", ".join(
            f"{p} -> {c}" + (" (static)" if (p, c) in inv.tf_static else f" ({len(inv.tf[(p, c)])})") for p, c in edges))
    return "\n".join(lines)
