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
"""

from __future__ import annotations

import logging
import struct
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cokoslam.errors import DatasetError
from cokoslam.geometry.se3 import invert
from cokoslam.types import Intrinsics, RGBDFrame

from ._io import make_intrinsics, require_dir
from ._poses import interpolate_poses
from .base import LoadOptions, MultiAgentDataset
from .tum import associate

logger = logging.getLogger(__name__)

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CAMERA_INFO = "sensor_msgs/msg/CameraInfo"
POSE = "geometry_msgs/msg/PoseStamped"
ODOMETRY = "nav_msgs/msg/Odometry"
TF = "tf2_msgs/msg/TFMessage"
HEADER_TYPES = (IMAGE, COMPRESSED, CAMERA_INFO, POSE, ODOMETRY)
COLOR_ENCODINGS = ("rgb8", "bgr8", "rgba8", "bgra8", "mono8")
DEPTH_ENCODINGS = ("16UC1", "32FC1")
DEPTH_SCALE = 1000.0  # 16UC1: millimetres
BAG_SUFFIXES = (".bag", ".mcap", ".db3")
# Loader options only this kind takes (the registry rejects them for other kinds; max_dt and
# pose_max_dt mean the same for tum).
OPTIONS = ("rgb_topic", "depth_topic", "camera_info_topic", "gt_topic", "gt_frame", "gt_parent_frame", "bags")

TopicOption = str | Sequence[str] | None


# --------------------------------------------------------------------------------------------------
# Finding bags


def is_bag(path: Path) -> bool:
    """A ROS 1 .bag, a lone .mcap/.db3, or a ROS 2 bag folder (metadata.yaml)."""
    if path.is_file():
        return path.suffix in BAG_SUFFIXES
    return path.is_dir() and (path / "metadata.yaml").is_file()


def bags_in(folder: Path) -> list[Path]:
    """The bags directly inside `folder`, in name order (empty when it holds none)."""
    if not folder.is_dir() or (folder / "metadata.yaml").is_file():
        return []
    return sorted(p for p in folder.iterdir() if not p.name.startswith(".") and is_bag(p))


def _bag_paths(path: Path, bags: Sequence[str] | None) -> list[Path]:
    if bags is not None:
        if isinstance(bags, str) or not bags:
            raise ValueError(f"bags must be a non-empty list of bag names, got {bags!r}")
        require_dir(path, "folder of bags")
        paths = [path / b for b in bags]
        for p in paths:
            if not p.exists():
                raise DatasetError(f"{p}: bag not found")
            if not is_bag(p):
                raise DatasetError(f"{p}: not a bag (.bag, .mcap, .db3, or a folder with metadata.yaml)")
        return paths
    if not path.exists():
        raise DatasetError(f"{path}: bag not found")
    if is_bag(path):
        return [path]
    found = bags_in(path)
    if not found:
        raise DatasetError(f"{path}: not a bag and no bags inside (.bag, .mcap, .db3, or a folder with metadata.yaml)")
    return found


# --------------------------------------------------------------------------------------------------
# One bag, opened lazily


def _one_line(exc: BaseException) -> str:
    text = " ".join(str(exc).split()) or type(exc).__name__
    return text[:300]


class Bag:
    """One bag file or folder. The `rosbags` reader opens on first use and stays open; it is not
    pickled (a copy in another process opens its own)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self._reader = None

    def __getstate__(self) -> dict:
        return {"path": self.path, "_reader": None}

    def reader(self):
        if self._reader is None:
            from rosbags.highlevel import AnyReader
            from rosbags.typesys import Stores, get_typestore

            try:
                reader = AnyReader([self.path], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
                reader.open()
            except Exception as exc:  # rosbags raises many types for a damaged file; all mean the same here
                raise DatasetError(f"{self.path}: cannot read bag (truncated or corrupt?): {_one_line(exc)}") from None
            self._reader = reader
        return self._reader

    @property
    def ros2(self) -> bool:
        return bool(self.reader().is2)

    def close(self) -> None:
        if self._reader is not None:
            self._reader.close()
            self._reader = None

    def connections(self, topic: str) -> list:
        return [c for c in self.reader().connections if c.topic == topic]

    def iterate(self, topics: Sequence[str]) -> Iterator[tuple[str, str, int, bytes]]:
        """(topic, msgtype, receive time ns, raw bytes) of every message on `topics`, in time order."""
        conns = [c for c in self.reader().connections if c.topic in set(topics)]
        if not conns:
            return
        try:
            for conn, ns, raw in self.reader().messages(connections=conns):
                yield conn.topic, conn.msgtype, ns, raw
        except DatasetError:
            raise
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot read bag (truncated or corrupt?): {_one_line(exc)}") from None

    def read(self, topic: str, ns: int, stamp_ns: int) -> bytes:
        """The raw message of `topic` received at `ns` (the one with header stamp `stamp_ns` when
        several share that receive time)."""
        conns = self.connections(topic)
        found = None
        try:
            for _, _, raw in self.reader().messages(connections=conns, start=ns, stop=ns + 1):
                if found is None or header_stamp_ns(raw, self.ros2) == stamp_ns:
                    found = raw
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot read {topic} at t={ns * 1e-9:.6f} s: {_one_line(exc)}") from None
        if found is None:
            raise DatasetError(f"{self.path}: no message on {topic} at t={ns * 1e-9:.6f} s (bag changed since loading?)")
        return found

    def deserialize(self, raw: bytes, msgtype: str, topic: str):
        try:
            return self.reader().deserialize(raw, msgtype)
        except Exception as exc:
            raise DatasetError(f"{self.path}: cannot decode a {msgtype} on {topic}: {_one_line(exc)}") from None


def header_stamp_ns(raw: bytes, ros2: bool) -> int:
    """The header stamp of a serialised message that starts with std_msgs/Header, in ns. ROS 1: uint32
    seq, uint32 sec, uint32 nsec (little-endian); ROS 2 CDR: a 4-byte encapsulation header (its second
    byte 1 = little-endian), int32 sec, uint32 nanosec."""
    if ros2:
        sec, nsec = struct.unpack_from("<iI" if raw[1] == 1 else ">iI", raw, 4)
    else:
        sec, nsec = struct.unpack_from("<II", raw, 4)
    return sec * 1_000_000_000 + nsec


# --------------------------------------------------------------------------------------------------
# Message decoding


def _image_array(msg, topic: str, bag: Path) -> np.ndarray:
    """sensor_msgs/Image -> [H, W] or [H, W, C] array of its encoding's dtype, row padding removed."""
    encoding = msg.encoding
    dtype, channels = {
        "rgb8": (np.uint8, 3), "bgr8": (np.uint8, 3), "rgba8": (np.uint8, 4), "bgra8": (np.uint8, 4),
        "mono8": (np.uint8, 1), "16UC1": (np.uint16, 1), "32FC1": (np.float32, 1),
    }.get(encoding, (None, 0))
    if dtype is None:
        raise DatasetError(f"{bag}: {topic}: unsupported image encoding {encoding!r} "
                           f"(supported: {', '.join(COLOR_ENCODINGS + DEPTH_ENCODINGS)})")
    dtype = np.dtype(dtype).newbyteorder(">" if msg.is_bigendian else "<")
    row = msg.width * channels * dtype.itemsize
    data = np.asarray(msg.data, dtype=np.uint8)
    if msg.step < row or data.size < msg.step * msg.height:
        raise DatasetError(f"{bag}: {topic}: {msg.width}x{msg.height} {encoding} image with step {msg.step} "
                           f"has {data.size} bytes")
    rows = data[: msg.step * msg.height].reshape(msg.height, msg.step)[:, :row]
    image = np.ascontiguousarray(rows).view(dtype).reshape(msg.height, msg.width, channels)
    return image[..., 0].astype(dtype.newbyteorder("=")) if channels == 1 else image


def _check_jpeg(data: np.ndarray, topic: str, bag: Path) -> None:
    if data[:2].tobytes() == b"\xff\xd8" and b"\xff\xd9" not in data[-64:].tobytes():
        raise DatasetError(f"{bag}: {topic}: truncated JPEG (no end-of-image marker)")


def decode_rgb(msg, msgtype: str, topic: str, bag: Path) -> np.ndarray:
    """[H, W, 3] uint8 RGB from an Image or CompressedImage message."""
    if msgtype == COMPRESSED:
        data = np.asarray(msg.data, dtype=np.uint8)
        _check_jpeg(data, topic, bag)
        image = cv2.imdecode(data, cv2.IMREAD_COLOR)
        if image is None:
            raise DatasetError(f"{bag}: {topic}: undecodable compressed image (format {msg.format!r})")
        return cv2.cvtColor(image, cv2.COLOR_BGR2RGB)
    image = _image_array(msg, topic, bag)
    if msg.encoding not in COLOR_ENCODINGS:
        raise DatasetError(f"{bag}: {topic}: unsupported colour encoding {msg.encoding!r} (supported: {', '.join(COLOR_ENCODINGS)})")
    if msg.encoding == "mono8":
        return np.repeat(image[..., None], 3, axis=2)
    if msg.encoding.startswith("bgr"):
        image = image[..., 2::-1]
    return np.ascontiguousarray(image[..., :3])


def _compressed_depth(data: np.ndarray, fmt: str, topic: str, bag: Path) -> np.ndarray:
    """compressedDepth: a 12-byte header (int32 format, float32 depthQuantA, depthQuantB), then a
    16-bit PNG: raw 16UC1 values, or for 32FC1 quantised inverse depth d = A / (v - B) (0: invalid)."""
    png = b"\x89PNG"
    offset = 12 if data[12:16].tobytes() == png else 0 if data[:4].tobytes() == png else -1
    if offset < 0:
        raise DatasetError(f"{bag}: {topic}: compressedDepth without a PNG (format {fmt!r}; only PNG is supported)")
    image = cv2.imdecode(data[offset:], cv2.IMREAD_UNCHANGED)
    if image is None or image.ndim != 2 or image.dtype != np.uint16:
        raise DatasetError(f"{bag}: {topic}: undecodable compressedDepth PNG (format {fmt!r})")
    if fmt.split(";")[0].strip() != "32FC1":
        return image
    if offset != 12:
        raise DatasetError(f"{bag}: {topic}: 32FC1 compressedDepth without its quantisation header")
    quant_a, quant_b = struct.unpack_from("<ff", data.tobytes(), 4)
    values = image.astype(np.float32)
    with np.errstate(divide="ignore"):
        depth = np.where(values > 0, quant_a / (values - quant_b), 0.0).astype(np.float32)
    return depth


def decode_depth(msg, msgtype: str, topic: str, bag: Path, depth_scale: float) -> np.ndarray:
    """[H, W] float32 metres (0 where invalid) from an Image (16UC1 / depth_scale, 32FC1 metres) or a
    compressedDepth CompressedImage."""
    if msgtype == COMPRESSED:
        fmt = msg.format
        if "compresseddepth" not in fmt.lower():
            raise DatasetError(f"{bag}: {topic}: unsupported depth format {fmt!r} (expected compressedDepth)")
        raw = _compressed_depth(np.asarray(msg.data, dtype=np.uint8), fmt, topic, bag)
    else:
        if msg.encoding not in DEPTH_ENCODINGS:
            raise DatasetError(f"{bag}: {topic}: unsupported depth encoding {msg.encoding!r} (supported: 16UC1, 32FC1)")
        raw = _image_array(msg, topic, bag)
    if raw.dtype == np.uint16:
        return raw.astype(np.float32) / np.float32(depth_scale)
    depth = raw.astype(np.float32)
    depth[~np.isfinite(depth) | (depth < 0)] = 0.0
    return depth


def _pose_matrix(position, orientation) -> np.ndarray:
    T = np.eye(4)
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = (position.x, position.y, position.z)
    return T


def _stamp(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


# --------------------------------------------------------------------------------------------------
# Inventory: one scan of a bag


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
                T = _pose_matrix(tr.transform.translation, tr.transform.rotation)
                if topic.endswith("tf_static"):
                    inv.tf_static[edge] = T
                else:
                    inv.tf.setdefault(edge, []).append((_stamp(tr.header) or ns, T))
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
            poses[topic].append(_pose_matrix(pose.position, pose.orientation))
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


# --------------------------------------------------------------------------------------------------
# Choosing topics


def namespace(topic: str) -> str:
    """The first name component: /robot1 of /robot1/camera/image_raw ("/" for a one-component name)."""
    parts = topic.strip("/").split("/")
    return "/" + parts[0] if len(parts) > 1 else "/"


def _prefer(topics: list[str], inv: Inventory, role: str) -> list[str]:
    """Drop compressed twins of raw topics, mono8 beside colour, and non-aligned depth beside aligned."""
    kept = [t for t in topics if not any(t == o + "/compressed" or t == o + "/compressedDepth" for o in topics)]
    by_ns: dict[str, list[str]] = {}
    for t in kept:
        by_ns.setdefault(namespace(t), []).append(t)
    out = []
    for group in by_ns.values():
        if role == "rgb":
            colour = [t for t in group if inv.streams[t].encoding != "mono8"]
            group = colour or group
        else:
            aligned = [t for t in group if "aligned" in t]
            group = aligned if len(aligned) == 1 else group
        out += group
    return sorted(out)


def _per_agent(value: TopicOption, n: int, what: str, bag: Path) -> list[str | None]:
    if value is None or isinstance(value, str):
        return [value] * n
    names = list(value)
    if len(names) != n:
        raise DatasetError(f"{bag}: {what} lists {len(names)} names for {n} agents")
    return names


def _require_topic(inv: Inventory, topic: str, roles: tuple[str, ...], what: str) -> str:
    stream = inv.streams.get(topic)
    if stream is None:
        have = [t for r in roles for t in inv.of_role(r)] or sorted(inv.streams)
        raise DatasetError(f"{inv.bag.path}: {what} {topic} not in the bag (candidates: {', '.join(have) or 'none'})")
    if stream.role not in roles:
        if stream.role == "unsupported":
            raise DatasetError(f"{inv.bag.path}: {topic}: unsupported encoding {stream.encoding!r} for {what} "
                               f"(colour: {', '.join(COLOR_ENCODINGS)}, JPEG/PNG; depth: 16UC1, 32FC1, compressedDepth)")
        raise DatasetError(f"{inv.bag.path}: {what} {topic} is a {stream.msgtype} ({stream.role}), not {' or '.join(roles)}")
    return topic


def _missing(inv: Inventory, role: str, where: str) -> DatasetError:
    images = [t for t in inv.streams if inv.streams[t].msgtype in (IMAGE, COMPRESSED)]
    unsupported = [f"{t} ({inv.streams[t].encoding})" for t in inv.of_role("unsupported")]
    word = "colour" if role == "rgb" else "depth"
    extra = f"; unsupported encodings: {', '.join(unsupported)}" if unsupported else ""
    return DatasetError(f"{inv.bag.path}: no {word} image topic{where} (image topics: {', '.join(sorted(images)) or 'none'}"
                        f"{extra}); name one with {role}_topic")


def choose_streams(inv: Inventory, rgb_topic: TopicOption, depth_topic: TopicOption) -> list[tuple[str, str]]:
    """(rgb topic, depth topic) per agent of this bag."""
    bag = inv.bag.path
    if rgb_topic is not None:
        rgbs = [_require_topic(inv, t, ("rgb",), "rgb_topic") for t in ([rgb_topic] if isinstance(rgb_topic, str) else rgb_topic)]
        depths = _per_agent(depth_topic, len(rgbs), "depth_topic", bag)
        pairs = []
        for rgb, depth in zip(rgbs, depths):
            if depth is None:
                found = _prefer([t for t in inv.of_role("depth") if namespace(t) == namespace(rgb)], inv, "depth")
                if len(found) != 1:
                    if not found:
                        raise _missing(inv, "depth", f" in {namespace(rgb)}")
                    raise DatasetError(f"{bag}: ambiguous depth topics in {namespace(rgb)}: {', '.join(found)}; name one with depth_topic")
                depth = found[0]
            pairs.append((rgb, _require_topic(inv, depth, ("depth",), "depth_topic")))
        return pairs
    if depth_topic is not None:
        raise DatasetError(f"{bag}: depth_topic given without rgb_topic; name both")
    rgbs, depths = _prefer(inv.of_role("rgb"), inv, "rgb"), _prefer(inv.of_role("depth"), inv, "depth")
    if not rgbs:
        raise _missing(inv, "rgb", "")
    if not depths:
        raise _missing(inv, "depth", "")
    if len(rgbs) == 1 and len(depths) == 1:
        return [(rgbs[0], depths[0])]
    pairs = []
    for ns in sorted({namespace(t) for t in rgbs + depths}):
        r = [t for t in rgbs if namespace(t) == ns]
        d = [t for t in depths if namespace(t) == ns]
        for found, role in ((r, "rgb"), (d, "depth")):
            if len(found) > 1:
                word = "colour" if role == "rgb" else "depth"
                raise DatasetError(f"{bag}: ambiguous {word} topics in {ns}: {', '.join(found)}; name one with {role}_topic")
            if not found:
                raise _missing(inv, role, f" in {ns}")
        pairs.append((r[0], d[0]))
    return pairs


def choose_camera_info(inv: Inventory, rgb: str) -> str | None:
    """The CameraInfo topic whose folder is the deepest prefix of the colour topic, or None."""
    best, depth = None, -1
    rgb_parts = rgb.strip("/").split("/")
    for topic in inv.of_role("camera_info"):
        folder = topic.strip("/").split("/")[:-1]
        if rgb_parts[: len(folder)] == folder and len(folder) > depth:
            best, depth = topic, len(folder)
    return best


# --------------------------------------------------------------------------------------------------
# Ground truth


def _tf_chain(inv: Inventory, child: str, parent: str | None) -> list[tuple[str, str]]:
    """Edges (parent, child) from `parent` (default: the root of the tree) down to `child`."""
    edges = set(inv.tf) | set(inv.tf_static)
    parent_of = {c: p for p, c in edges}
    if child not in parent_of:
        frames = sorted({f for e in edges for f in e})
        raise DatasetError(f"{inv.bag.path}: TF frame {child!r} not found (frames: {', '.join(frames) or 'none: no /tf'})")
    chain, frame = [], child
    while frame in parent_of and frame != parent:
        chain.append((parent_of[frame], frame))
        frame = parent_of[frame]
        if len(chain) > len(edges):
            raise DatasetError(f"{inv.bag.path}: TF tree has a cycle through {child!r}")
    if parent is not None and frame != parent:
        raise DatasetError(f"{inv.bag.path}: TF frame {child!r} is not below {parent!r} (its root is {frame!r})")
    return chain[::-1]


def ground_truth(inv: Inventory, topic: str | None, frame: str | None, parent: str | None, query_ns: np.ndarray,
                 max_dt: float) -> tuple[np.ndarray, np.ndarray, str]:
    """Camera-to-world poses at `query_ns` [F] -> (poses [F, 4, 4], covered [F] bool, description)."""
    query = query_ns * 1e-9
    if frame is not None:
        tf_topic = topic or "/tf"
        if tf_topic not in inv.streams and not inv.tf_static:
            raise DatasetError(f"{inv.bag.path}: gt_frame {frame!r} given but no TF topic {tf_topic} in the bag")
        chain = _tf_chain(inv, frame.lstrip("/"), None if parent is None else parent.lstrip("/"))
        out = np.tile(np.eye(4), (len(query), 1, 1))
        covered = np.ones(len(query), dtype=bool)
        for edge in chain:
            if edge in inv.tf:
                samples = sorted(inv.tf[edge], key=lambda s: s[0])
                stamps = np.array([s[0] for s in samples], dtype=np.float64) * 1e-9
                poses, ok = interpolate_poses(stamps, np.stack([s[1] for s in samples]), query, max_dt)
                out, covered = out @ poses, covered & ok
            else:
                out = out @ inv.tf_static[edge]
        return out, covered, f"TF {chain[0][0]} -> {frame.lstrip('/')} ({len(chain)} links)"
    assert topic is not None
    stream = inv.streams.get(topic)
    if stream is None:
        candidates = inv.of_role("pose") + inv.of_role("odometry") + inv.of_role("tf")
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} not in the bag (candidates: {', '.join(candidates) or 'none'})")
    if stream.role == "tf":
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} is TF; name the camera's frame with gt_frame")
    if stream.role not in ("pose", "odometry") or stream.poses is None:
        raise DatasetError(f"{inv.bag.path}: gt_topic {topic} is a {stream.msgtype}, not a PoseStamped or Odometry with messages")
    poses, covered = interpolate_poses(stream.stamp_ns * 1e-9, stream.poses, query, max_dt)
    return poses, covered, f"{stream.msgtype.split('/')[-1]} {topic}"


# --------------------------------------------------------------------------------------------------
# The sequence


class BagRGBDSequence:
    """One agent of a bag: associated (rgb, depth) messages, read and decoded on access.

    Same attributes as `FileRGBDSequence`: name, intrinsics (after resize), native_intrinsics,
    gt_poses [F, 4, 4] relative to frame 0 (or None), world_from_first, timestamps [F] (rgb stamps, s).
    """

    def __init__(self, name: str, bag: Bag, topics: tuple[str, str], msgtypes: tuple[str, str],
                 keys: np.ndarray, intrinsics: Intrinsics, depth_scale: float, *,
                 world_poses: np.ndarray | None, options: LoadOptions) -> None:
        # keys [N, 4] int64: rgb receive ns, rgb stamp ns, depth receive ns, depth stamp ns
        keep = np.arange(0, len(keys), options.stride)[: options.frame_limit]
        self.name = name
        self.bag = bag
        self.topics, self.msgtypes = topics, msgtypes
        self.source_indices = keep
        self._keys = keys[keep]
        self.depth_scale = float(depth_scale)
        self.native_intrinsics = intrinsics
        width, height = options.target_size(intrinsics.width, intrinsics.height)
        self.intrinsics = intrinsics if (width, height) == (intrinsics.width, intrinsics.height) else intrinsics.scaled(width, height)
        self.timestamps = self._keys[:, 1] * 1e-9
        self.timestamps.setflags(write=False)
        self.world_from_first: np.ndarray | None = None
        self.gt_poses: np.ndarray | None = None
        if world_poses is not None:
            kept = np.asarray(world_poses, dtype=np.float64)[keep]
            self.world_from_first = kept[0].copy()
            relative = invert(kept[0]) @ kept
            relative[0] = np.eye(4)
            relative.setflags(write=False)
            self.world_from_first.setflags(write=False)
            self.gt_poses = relative

    def __len__(self) -> int:
        return len(self._keys)

    def __iter__(self) -> Iterator[RGBDFrame]:
        return (self[i] for i in range(len(self)))

    def __getitem__(self, index: int) -> RGBDFrame:
        if not -len(self) <= index < len(self):
            raise IndexError(f"frame {index} out of range for {len(self)} frames")
        index %= len(self)
        rgb, depth = self.read_native(index)
        if (self.intrinsics.width, self.intrinsics.height) != (rgb.shape[1], rgb.shape[0]):
            size = (self.intrinsics.width, self.intrinsics.height)
            rgb = cv2.resize(rgb, size, interpolation=cv2.INTER_AREA)
            depth = cv2.resize(depth, size, interpolation=cv2.INTER_NEAREST_EXACT)  # as FileRGBDSequence
        return RGBDFrame(index=index, rgb=rgb, depth=depth, intrinsics=self.intrinsics,
                         gt_pose=None if self.gt_poses is None else self.gt_poses[index].copy(),
                         timestamp=float(self.timestamps[index]))

    def read_native(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """rgb [H, W, 3] uint8 and depth [H, W] float32 metres as stored, sizes checked."""
        rgb_ns, rgb_stamp, depth_ns, depth_stamp = (int(v) for v in self._keys[index])
        (rgb_topic, depth_topic), (rgb_type, depth_type) = self.topics, self.msgtypes
        path = self.bag.path
        rgb = decode_rgb(self.bag.deserialize(self.bag.read(rgb_topic, rgb_ns, rgb_stamp), rgb_type, rgb_topic), rgb_type, rgb_topic, path)
        depth_msg = self.bag.deserialize(self.bag.read(depth_topic, depth_ns, depth_stamp), depth_type, depth_topic)
        depth = decode_depth(depth_msg, depth_type, depth_topic, path, self.depth_scale)
        native = self.native_intrinsics
        where = f"{path}: frame {index} (t={rgb_stamp * 1e-9:.6f} s)"
        if rgb.shape[:2] != depth.shape:
            raise DatasetError(f"{where}: depth on {depth_topic} is {depth.shape[1]}x{depth.shape[0]} but rgb on "
                               f"{rgb_topic} is {rgb.shape[1]}x{rgb.shape[0]}")
        if (rgb.shape[1], rgb.shape[0]) != (native.width, native.height):
            raise DatasetError(f"{where}: {rgb_topic} image is {rgb.shape[1]}x{rgb.shape[0]} but the intrinsics are for "
                               f"{native.width}x{native.height}")
        return rgb, depth


# --------------------------------------------------------------------------------------------------
# Loading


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
    _require_topic(inv, info_topic, ("camera_info",), "camera_info_topic")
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
    return [scan(Bag(p)) for p in _bag_paths(Path(path), bags)]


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
    infos = _per_agent(camera_info_topic, n, "camera_info_topic", path)
    gts, frames = _per_agent(gt_topic, n, "gt_topic", path), _per_agent(gt_frame, n, "gt_frame", path)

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
