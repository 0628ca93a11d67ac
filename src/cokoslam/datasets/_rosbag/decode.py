"""Message types, and decoding of the messages the loader reads: sensor_msgs/Image and
CompressedImage (JPEG/PNG colour, compressedDepth) into arrays, poses into 4x4 matrices."""

from __future__ import annotations

import struct
from pathlib import Path

import cv2
import numpy as np
from scipy.spatial.transform import Rotation

from cokoslam.errors import DatasetError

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


def pose_matrix(position, orientation) -> np.ndarray:
    """[4, 4] from a geometry_msgs Point/Vector3 and Quaternion (xyzw, normalised here)."""
    T = np.eye(4)
    q = np.array([orientation.x, orientation.y, orientation.z, orientation.w], dtype=np.float64)
    T[:3, :3] = Rotation.from_quat(q / np.linalg.norm(q)).as_matrix()
    T[:3, 3] = (position.x, position.y, position.z)
    return T


def stamp_ns(header) -> int:
    """A deserialised std_msgs/Header's stamp in ns."""
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)
